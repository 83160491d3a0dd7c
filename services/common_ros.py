"""The bridge's ROS 2 topic set from splatpilot's wire messages, for the services that publish
or record it without rclpy: rmw_zenoh native mode (services/ros_zenoh) and the recorder's MCAP
bags (services/recorder/mcap_bags.py). The messages themselves are built by shared.ros (messages,
views); this module only decides which wire message makes which topic, and how often.

    sim.state       -> odom (every state), tf map -> base_link (every state), markers (<= markers_hz)
    plan.path       -> plan (an ok plan; a failed one clears it: an empty Path)
    goal status     -> goal_status (std_msgs/String, JSON, as the bridge's; `goal_status`)
    ctrl.telemetry  -> kept; diagnostics (<= diagnostics_hz, with the services' heartbeats)
    health.<name>   -> kept for diagnostics
    map (SplatMap)  -> splat_map (PointCloud2, decimated to cloud_budget)

Every wire body is a stranger's: a malformed one yields nothing (counted in `rejected`), never an
exception. Topic names are relative to `namespace` (default '/<robot>', as the bridge's: /r0/odom);
frames are `frame_id` (the map) and `child_frame_id` (the robot's body, base_link).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.ros import messages as rm
from shared.ros import rmw_zenoh as rz
from shared.ros import views


@dataclass(frozen=True)
class RosTopic:
    name: str  # relative to the namespace ('odom'), or absolute ('/tf')
    typename: str
    qos: rz.QoS


# The bridge's topics (services/ros_bridge: names under the robot's namespace, QoS as Nav2 chooses
# it), and /tf, which the bridge cannot publish (tf2_msgs has no wheel) but rosbags can write.
TOPICS: dict[str, RosTopic] = {
    "odom": RosTopic("odom", "nav_msgs/msg/Odometry", rz.SENSOR_DATA),
    "tf": RosTopic("/tf", "tf2_msgs/msg/TFMessage", rz.QoS(depth=100)),
    "plan": RosTopic("plan", "nav_msgs/msg/Path", rz.MAP),
    "goal_status": RosTopic("goal_status", "std_msgs/msg/String", rz.MAP),
    "diagnostics": RosTopic("diagnostics", "diagnostic_msgs/msg/DiagnosticArray", rz.RELIABLE_10),
    "splat_map": RosTopic("splat_map", "sensor_msgs/msg/PointCloud2", rz.MAP),
    "markers": RosTopic("markers", "visualization_msgs/msg/MarkerArray", rz.RELIABLE_10),
}
GOAL = RosTopic("goal_pose", "geometry_msgs/msg/PoseStamped", rz.RELIABLE_10)
CANCEL = RosTopic("cancel_goal", "std_msgs/msg/Empty", rz.RELIABLE_10)
MAX_STATE = 64  # entries of a state vector we accept


@dataclass(frozen=True)
class Out:
    """One message to publish or record: its topic (TOPICS key), full name, type, message, time [ns]."""

    topic: str
    name: str
    typename: str
    msg: Any
    t_ns: int


def _vec(v: Any, n: int | None = None) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if (n is not None and len(a) != n) or len(a) > MAX_STATE or not np.isfinite(a).all():
        return None
    return a


def _t_ns(t_wall: Any) -> int:
    """A wire message's wall time in ns (its own t_wall when sane, else now)."""
    ok = isinstance(t_wall, (int, float)) and not isinstance(t_wall, bool)
    if ok and math.isfinite(t_wall) and 0 < t_wall < 1e11:
        return int(t_wall * 1e9)
    return time.time_ns()


class RosTopics:
    def __init__(self, robot: str, model: str, namespace: str | None = None, frame_id: str = "map",
                 child_frame_id: str = "base_link", cloud_budget: int = 20_000, markers_hz: float = 10.0,
                 diagnostics_hz: float = 1.0) -> None:
        namespace = f"/{robot}" if namespace is None else namespace  # the bridge's default: /r0/odom
        self.robot, self.model, self.namespace, self.frame_id = robot, model, namespace, frame_id
        self.child_frame_id = child_frame_id
        self.cloud_budget = cloud_budget
        self.markers_period_ns = int(1e9 / markers_hz) if markers_hz > 0 else 0
        self.diagnostics_period_ns = int(1e9 / diagnostics_hz) if diagnostics_hz > 0 else 0
        self.names = {k: rz.fully_qualified_name(t.name, namespace) for k, t in TOPICS.items()}
        self.goal_name = rz.fully_qualified_name(GOAL.name, namespace)
        self.cancel_name = rz.fully_qualified_name(CANCEL.name, namespace)
        self.telemetry: dict[str, Any] | None = None
        self.telemetry_at = 0.0  # monotonic
        self.health: dict[str, tuple[dict[str, Any], float]] = {}  # service -> (body, monotonic time)
        self.plan: np.ndarray | None = None
        self.plan_info: dict[str, Any] = {}  # the newest plan's decision (plan_decision, viewpoint), for diagnostics
        self.rejected = 0
        self._next_markers = 0
        self._next_diagnostics = 0

    def _out(self, topic: str, msg: Any, t_ns: int) -> Out:
        return Out(topic, self.names[topic], TOPICS[topic].typename, msg, t_ns)

    def sim_state(self, body: dict[str, Any]) -> list[Out]:
        x = _vec(body.get("x"))
        p = _vec(body.get("position"), 3)
        if x is None or p is None or body.get("model", self.model) != self.model:
            self.rejected += 1
            return []
        u = _vec(body.get("u"))
        t_ns = _t_ns(body.get("t_wall"))
        try:
            odom = rm.odometry(self.model, x, p, u, t_ns, self.frame_id, self.child_frame_id)
        except (IndexError, ValueError):  # a state vector too short for the model
            self.rejected += 1
            return []
        tf = rm.new("geometry_msgs/msg/TransformStamped", header=odom.header, child_frame_id=self.child_frame_id,
                    transform=rm.new("geometry_msgs/msg/Transform", translation=rm.vector3(p),
                                     rotation=odom.pose.pose.orientation))
        out = [self._out("odom", odom, t_ns), self._out("tf", rm.new("tf2_msgs/msg/TFMessage", transforms=[tf]), t_ns)]
        if t_ns >= self._next_markers:
            self._next_markers = t_ns + self.markers_period_ns
            yaw = rm.yaw_of(np.array([odom.pose.pose.orientation.x, odom.pose.pose.orientation.y,
                                      odom.pose.pose.orientation.z, odom.pose.pose.orientation.w]))
            out.append(self._out("markers", views.markers(self.robot, p, yaw, self.plan, t_ns, self.frame_id), t_ns))
        return out + self._maybe_diagnostics(t_ns)

    def plan_path(self, body: dict[str, Any]) -> list[Out]:
        pts = body.get("points")
        t_ns = time.time_ns()
        words, vp = body.get("decision"), _vec(body.get("viewpoint"), 3)
        self.plan_info = {"plan_decision": words[:200] if isinstance(words, str) else "",
                          "viewpoint": None if vp is None else vp.round(3).tolist()}
        if not body.get("ok"):
            self.plan = None
            return [self._out("plan", rm.path(np.zeros((0, 3)), t_ns, self.frame_id), t_ns)]
        try:
            a = np.asarray(pts, dtype=np.float64)
        except (TypeError, ValueError):
            a = np.zeros((0, 0))
        if a.ndim != 2 or a.shape[1] != 3 or not np.isfinite(a).all() or len(a) > 1_000_000:
            self.rejected += 1
            return []
        self.plan = a
        return [self._out("plan", rm.path(a, t_ns, self.frame_id), t_ns)]

    def ctrl_telemetry(self, body: dict[str, Any]) -> list[Out]:
        self.telemetry, self.telemetry_at = body, time.monotonic()
        return self._maybe_diagnostics(time.time_ns())

    def heartbeat(self, service: str, body: dict[str, Any]) -> None:
        if isinstance(service, str) and len(service) <= 64 and (service in self.health or len(self.health) < 64):
            self.health[service] = (body, time.monotonic())

    def _maybe_diagnostics(self, t_ns: int) -> list[Out]:
        if t_ns < self._next_diagnostics:
            return []
        self._next_diagnostics = t_ns + self.diagnostics_period_ns
        return [self.diagnostics(t_ns)]

    def diagnostics(self, t_ns: int) -> Out:
        now = time.monotonic()
        age = None if self.telemetry is None else now - self.telemetry_at
        health = {k: (b, now - t) for k, (b, t) in self.health.items()}
        tel = None if self.telemetry is None else {**self.telemetry, **self.plan_info}
        return self._out("diagnostics", views.diagnostics(self.robot, tel, age, health, t_ns), t_ns)

    def splat_map(self, splats: Any) -> Out:
        t_ns = time.time_ns()
        return self._out("splat_map", views.splat_cloud(splats, self.cloud_budget, t_ns, self.frame_id), t_ns)

    def goal_status(self, body: dict[str, Any]) -> Out:
        """std_msgs/String of a goal's status, JSON {id, status, reason, source} (the bridge's form)."""
        t_ns = time.time_ns()
        return self._out("goal_status", rm.string(json.dumps(body)), t_ns)
