"""What a ROS 2 user watches: diagnostics, the splat map as a point cloud, markers.

    diagnostics  ctrl.telemetry + every service's heartbeat -> diagnostic_msgs/DiagnosticArray
    splat_cloud  a SplatMap -> sensor_msgs/PointCloud2 (x y z opacity scale_x..z rot_w..z, float32),
                 decimated to a budget (the most opaque splats first: they are what the barrier sees)
    markers      the robot and its plan -> visualization_msgs/MarkerArray
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from shared.maps.splatmap import SplatMap
from shared.ros.messages import header, new, point, pose

DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3
HEALTH_STALE_S = 3.0  # a heartbeat older than this: the service is STALE in /diagnostics
MAX_DIAG_SERVICES = 64

# telemetry fields copied into the safety status's values, in this order (absent ones are left out)
SAFETY_VALUES = ("status", "h_s", "h_pi", "h_eta", "delta_pi", "delta_eta", "lambda_s", "qp_iter", "qp_ms",
                 "safety_residual", "psi1", "rho_min", "map_version", "goal_id", "goal_status", "latency_ms",
                 "plan_kind", "look_hold", "plan_decision", "viewpoint")  # (the last two: from plan.path)

CLOUD_FIELDS = ("x", "y", "z", "opacity", "scale_x", "scale_y", "scale_z", "rot_w", "rot_x", "rot_y", "rot_z")
MAX_CLOUD_POINTS = 200_000  # the cap on any budget: 8.8 MB of PointCloud2


def _value(v: Any) -> str:
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    if isinstance(v, (bool, int, str)) or v is None:
        return str(v)
    return str(np.asarray(v).round(6).tolist())[:200]


def _key_values(items: Mapping[str, Any]) -> list[Any]:
    return [new("diagnostic_msgs/msg/KeyValue", key=str(k)[:64], value=_value(v)) for k, v in items.items()]


def safety_level(status: str | None) -> int:
    """OK for a solved QP ("ok"), ERROR when braking or the safety row could not be met, else WARN."""
    if status is None:
        return DIAG_STALE
    if status.startswith("brake") or status in ("safety_infeasible", "solver_failed"):
        return DIAG_ERROR
    return DIAG_OK if status == "ok" else DIAG_WARN


def diagnostics(robot: str, telemetry: Mapping[str, Any] | None, telemetry_age_s: float | None,
                health: Mapping[str, tuple[Mapping[str, Any], float]], t_ns: int) -> Any:
    """DiagnosticArray: one status for the safety filter (h_s, the QP's status, slacks and
    multipliers from the newest ctrl.telemetry) and one per service (its heartbeat body and age
    [s]: STALE when older than HEALTH_STALE_S, WARN when it reports a degraded part)."""
    statuses = []
    if telemetry is None or telemetry_age_s is None or telemetry_age_s > HEALTH_STALE_S:
        statuses.append(new("diagnostic_msgs/msg/DiagnosticStatus", level=DIAG_STALE,
                            name=f"splatpilot/{robot}/safety_filter", message="no controller telemetry",
                            hardware_id=robot))
    else:
        st = telemetry.get("status")
        values = {k: telemetry[k] for k in SAFETY_VALUES if k in telemetry}
        values["age_s"] = round(float(telemetry_age_s), 3)
        statuses.append(new("diagnostic_msgs/msg/DiagnosticStatus", level=safety_level(st if isinstance(st, str)
                                                                                       else None),
                            name=f"splatpilot/{robot}/safety_filter", message=f"QP {st}", hardware_id=robot,
                            values=_key_values(values)))
    for service in sorted(health)[:MAX_DIAG_SERVICES]:
        body, age = health[service]
        degraded = body.get("degraded") or {}
        if age > HEALTH_STALE_S:
            level, message = DIAG_STALE, f"no heartbeat for {age:.1f} s"
        elif degraded:
            level, message = DIAG_WARN, "degraded: " + ", ".join(f"{k}: {v}" for k, v in dict(degraded).items())
        else:
            level, message = DIAG_OK, "alive"
        values = {"age_s": round(age, 3), "pid": body.get("pid"), "seq": body.get("seq")}
        values.update({f"gauge.{k}": v for k, v in dict(body.get("gauges") or {}).items()})
        statuses.append(new("diagnostic_msgs/msg/DiagnosticStatus", level=level,
                            name=f"splatpilot/{robot}/{str(service)[:64]}", message=message[:256],
                            hardware_id=robot, values=_key_values(values)))
    return new("diagnostic_msgs/msg/DiagnosticArray", header=header(t_ns, ""), status=statuses)


def diagnostic_values(status: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def splat_cloud(splats: SplatMap, budget: int, t_ns: int, frame_id: str) -> Any:
    """PointCloud2 of at most `budget` splats (the most opaque; ties by index), one point each:
    mean, opacity, the std-devs along the principal axes [m] and the unit rotation (w, x, y, z)."""
    budget = max(0, min(int(budget), MAX_CLOUD_POINTS))
    n = len(splats)
    if n > budget:
        keep = np.sort(np.argsort(-splats.opacities, kind="stable")[:budget])
    else:
        keep = np.arange(n)
    cols = np.concatenate([splats.means[keep].astype(np.float64), splats.opacities[keep, None],
                           splats.scales[keep], splats.unit_quats[keep]], axis=1).astype("<f4")
    fields = [new("sensor_msgs/msg/PointField", name=name, offset=4 * i, datatype=7, count=1)  # 7: FLOAT32
              for i, name in enumerate(CLOUD_FIELDS)]
    step = 4 * len(CLOUD_FIELDS)
    return new("sensor_msgs/msg/PointCloud2", header=header(t_ns, frame_id), height=1, width=len(keep),
               fields=fields, is_bigendian=False, point_step=step, row_step=step * len(keep),
               data=np.frombuffer(cols.tobytes(), dtype=np.uint8), is_dense=True)


def cloud_columns(msg: Any) -> dict[str, np.ndarray]:
    """The float32 columns of a PointCloud2 by field name (a reader's check of splat_cloud)."""
    names = [f.name for f in msg.fields]
    rows = np.frombuffer(bytes(msg.data), dtype="<f4").reshape(int(msg.width) * int(msg.height), len(names))
    return {name: rows[:, i] for i, name in enumerate(names)}


def _color(r: float, g: float, b: float, a: float = 1.0) -> Any:
    return new("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a)


def markers(robot: str, position: np.ndarray, yaw: float, plan: np.ndarray | None,  # position [3], plan [K, 3]
            t_ns: int, frame_id: str, radius: float = 0.2) -> Any:
    """MarkerArray: the robot (a sphere of `radius` and an arrow along its heading) and its plan
    (a line strip; deleted when there is none). Namespace `splatpilot/<robot>`."""
    h = header(t_ns, frame_id)
    ns = f"splatpilot/{robot}"
    p = np.asarray(position, dtype=np.float64)
    d = 2.0 * radius
    body = new("visualization_msgs/msg/Marker", header=h, ns=ns, id=0, type=2, action=0, pose=pose(p, yaw),
               scale=new("geometry_msgs/msg/Vector3", x=d, y=d, z=d), color=_color(0.1, 0.5, 1.0, 0.8))
    arrow = new("visualization_msgs/msg/Marker", header=h, ns=ns, id=1, type=0, action=0, pose=pose(p, yaw),
                scale=new("geometry_msgs/msg/Vector3", x=2.5 * radius, y=0.1 * d, z=0.1 * d),
                color=_color(1.0, 0.6, 0.0))
    out = [body, arrow]
    if plan is not None and len(plan) >= 2:
        out.append(new("visualization_msgs/msg/Marker", header=h, ns=ns, id=2, type=4, action=0,
                       pose=pose(np.zeros(3)), scale=new("geometry_msgs/msg/Vector3", x=0.05, y=0.0, z=0.0),
                       color=_color(0.2, 0.9, 0.3), points=[point(q) for q in np.asarray(plan, dtype=np.float64)]))
    else:
        out.append(new("visualization_msgs/msg/Marker", header=h, ns=ns, id=2, action=2))  # DELETE the old plan
    return new("visualization_msgs/msg/MarkerArray", markers=out)
