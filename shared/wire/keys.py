"""Key expressions: every key of one robot under `<prefix>/<robot_id>/`, with checked chunks.

A fleet (issue 18, docs/design/fleet.md) shares one map per site: with `site` set, the map keys
(map/version, map/query, map/update) live under `<prefix>/<site>/` instead, and
`all_robots(rel)` names one key of every robot (`<prefix>/*/<rel>`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

_BAD_CHARS = ("/", "*", "$", "#", "?")


def _check_chunk(what: str, value: str) -> None:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what}: expected a non-empty string, got {value!r}")
    bad = [c for c in _BAD_CHARS if c in value]
    if bad:
        raise ValueError(f"{what}: {value!r} must not contain {bad[0]!r}")
    if value.startswith("@"):
        raise ValueError(f"{what}: {value!r} must not start with '@'")
    if value != value.strip() or any(c.isspace() for c in value):
        raise ValueError(f"{what}: {value!r} must not contain whitespace")


@dataclass(frozen=True)
class Keys:
    """Every key expression of one robot, under `<prefix>/<robot_id>/`."""

    robot_id: str = "r0"
    prefix: str = "splatpilot"
    site: str | None = None  # the map keys under <prefix>/<site>/ (a fleet's one map), else the robot's
    root: str = field(init=False)
    sim_state: str = field(init=False)
    sim_state_slow: str = field(init=False)
    sim_collision: str = field(init=False)
    sim_control: str = field(init=False)
    sim_status: str = field(init=False)
    sim_observation: str = field(init=False)
    safety_terms: str = field(init=False)
    safety_risk: str = field(init=False)
    ctrl_cmd: str = field(init=False)
    ctrl_telemetry: str = field(init=False)
    ctrl_telemetry_slow: str = field(init=False)
    ctrl_goal: str = field(init=False)
    ctrl_goal_status: str = field(init=False)
    params: str = field(init=False)
    map_version: str = field(init=False)
    map_query: str = field(init=False)
    map_update: str = field(init=False)
    eig_directions: str = field(init=False)
    eig_predict: str = field(init=False)
    recorder_status: str = field(init=False)
    plan_request: str = field(init=False)
    plan_path: str = field(init=False)
    alive_all: str = field(init=False)
    health_all: str = field(init=False)

    # attribute -> relative key (the key table of docs/reference/wire.md)
    RELATIVE = {
        "sim_state": "sim/state",
        # a copy of every k-th state / telemetry record, at about MONITOR_HZ, for the services
        # off the loop (gateway, planner): they need a recent state, not each one, and at 500 Hz
        # decoding every message cost them and the router a third of a core (docs/decisions/0010-monitor-streams.md)
        "sim_state_slow": "sim/state_slow",
        "sim_collision": "sim/collision",
        "sim_control": "sim/control",
        "sim_status": "sim/status",  # read-only: status and the command-latency histogram
        "sim_observation": "sim/observation",
        "safety_terms": "safety/terms",
        "safety_risk": "safety/risk",
        "ctrl_cmd": "ctrl/cmd",
        "ctrl_telemetry": "ctrl/telemetry",
        "ctrl_telemetry_slow": "ctrl/telemetry_slow",
        "ctrl_goal": "ctrl/goal",
        "ctrl_goal_status": "ctrl/goal_status",
        "params": "params",
        "map_version": "map/version",
        "map_query": "map/query",
        "map_update": "map/update",
        "eig_directions": "eig/directions",
        "eig_predict": "eig/predict",  # query: the Fisher of one candidate view (the looking planner)
        "recorder_status": "recorder/status",
        "plan_request": "plan/request",
        "plan_path": "plan/path",
        "alive_all": "alive/*",
        "health_all": "health/*",  # every service's heartbeat health/<name> (ServiceNode; the supervisor watches)
    }

    SITE_KEYS = ("map_version", "map_query", "map_update")  # shared by a site's robots when `site` is set

    def __post_init__(self) -> None:
        _check_chunk("prefix", self.prefix)
        _check_chunk("robot_id", self.robot_id)
        root = f"{self.prefix}/{self.robot_id}"
        object.__setattr__(self, "root", root)
        if self.site is not None:
            _check_chunk("site", self.site)
        for attr, rel in self.RELATIVE.items():
            base = f"{self.prefix}/{self.site}" if self.site is not None and attr in self.SITE_KEYS else root
            object.__setattr__(self, attr, f"{base}/{rel}")

    def alive(self, service: str) -> str:
        """Liveliness token key of one service: `<prefix>/<robot>/alive/<service>`."""
        _check_chunk("service", service)
        return f"{self.root}/alive/{service}"

    def health(self, service: str) -> str:
        """Heartbeat key of one service: `<prefix>/<robot>/health/<service>` (kind "health")."""
        _check_chunk("service", service)
        return f"{self.root}/health/{service}"

    def service_of(self, alive_key: str) -> str | None:
        """The service name of a liveliness key, or None if it is not one of ours."""
        head = f"{self.root}/alive/"
        key = str(alive_key)
        if not key.startswith(head) or "/" in key[len(head):]:
            return None
        return key[len(head):] or None

    def all_robots(self, rel: str) -> str:
        """One key of every robot under the prefix: `<prefix>/*/<rel>` (e.g. "sim/state")."""
        if rel not in self.RELATIVE.values():
            raise ValueError(f"rel: expected one of the relative keys, got {rel!r}")
        return f"{self.prefix}/*/{rel}"

    def robot_of(self, key: str) -> str | None:
        """The robot id of a key `<prefix>/<robot>/...`, or None if it is not under the prefix."""
        head = f"{self.prefix}/"
        k = str(key)
        if not k.startswith(head):
            return None
        rid = k[len(head):].split("/", 1)[0]
        return rid or None

    def for_robot(self, robot_id: str) -> Keys:
        """The keys of another robot of the same prefix and site."""
        return Keys(robot_id, self.prefix, self.site)

    def as_dict(self) -> dict[str, str]:
        return {attr: getattr(self, attr) for attr in self.RELATIVE}


