"""The graph file's format as a typed model (pydantic), and the JSON schema generated from it.

    python -m deploy.graph schema > graph.schema.json

`GraphFile` is one graph file (deploy/graph.toml): [graph], [zenoh], [vars], [defaults] and the
[[service]] entries, each field with its type, range and default; a fleet graph (deploy/fleet.py
writes one) adds [fleet] (the site, its robots, their starts and goals) and one [[host]] per
host, and gives each service its `host`, `robot` and `role`. deploy/graph.py's loader takes
its field names from here (SECTIONS, DEFAULT_FIELDS, SERVICE_FIELDS, STALL_FIELDS), so the schema
and the loader name the same fields; the loader keeps its own checks and messages (the file, the
service and the field), resolves the placeholders and applies `when`, --only and --set.
tests/deploy/test_graph_schema.py checks that deploy/graph.toml validates against the model.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Scalar = str | int | float | bool  # a TOML value that a placeholder, an argument or a variable may hold


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class GraphSection(_Table):
    """[graph]: the robot, the key prefix and the supervisor's deadlines."""
    robot: str = "r0"
    prefix: str = "splatpilot"
    alive_timeout_s: float = Field(default=30.0, description="per service: its alive token must appear within this")
    stop_grace_s: float = Field(default=5.0, description="SIGINT, then SIGTERM after this, SIGKILL 2 s later")
    lost_kill_s: float = Field(default=15.0, description="a running service without its token this long is restarted")


class ZenohSection(_Table):
    """[zenoh]: the router the supervisor runs (or an external one), the bus's auth, the peers."""
    router: bool = Field(default=True, description="run `python -m services.router`; false: connect to an external one")
    listen: str = Field(default="tcp/127.0.0.1:0", description="the router's endpoint (port 0: a free loopback port)")
    connect: str | None = Field(default=None, description="the external router (router = false)")
    config_file: str | None = Field(default=None, description="a Zenoh config for the router (json5)")
    auth: Literal["acl", "usrpwd", "off"] = Field(
        default="acl", description="acl: per-run credentials + shared.wire.acl's access control; usrpwd: "
                                   "credentials only; off: an open bus")
    peers: list[str] = Field(default_factory=list, description="services run as Zenoh peers linked directly")


class FleetSection(_Table):
    """[fleet]: what a fleet graph (deploy/fleet.py) was generated for; the supervisor reads site,
    robots, netns and router_rt_priority, the benchmark the starts and goals."""
    site: str = Field(default="site", description="the site's root: the map keys <prefix>/<site>/map/*")
    robots: list[str] = Field(default_factory=list, description="the robots' ids (their roots <prefix>/<id>/)")
    hosts: int = Field(default=1, ge=1, description="how many [[host]] entries")
    rate_hz: float = Field(default=50.0, gt=0, description="the control loop's rate")
    model: str = "drone"
    scene: str = "stonehenge"
    netns: str = Field(default="", description="deploy/netns.sh's NAME: the supervisor makes (and removes) the "
                                                "hosts' namespaces NAME-h<i>; '': none")
    router_rt_priority: int = Field(default=0, ge=0, le=99, description="SCHED_FIFO of the hosts' routers "
                                                                        "(while realtime = \"on\")")
    starts: list[list[float]] = Field(default_factory=list, description="each robot's start position")
    goals: list[list[float]] = Field(default_factory=list, description="each robot's first goal (its antipode)")


class HostEntry(_Table):
    """One [[host]]: its own router (h0 first, the others linked to theirs), in a namespace or not."""
    name: str = Field(description="a key chunk: its router is <name>.router, its watchdog <name>.watchdog")
    netns: str = Field(default="", description="network namespace: its processes run `ip netns exec <netns>`")
    address: str = Field(default="127.0.0.1", description="its router's address")
    port: int = Field(default=0, ge=0, le=65535, description="its router's port (0: a free port)")
    link: str = Field(default="", description="the host whose router its router dials ('': none)")


class BackoffTable(_Table):
    """A service's restart backoff: initial_s doubling to max_s."""
    initial_s: float = Field(default=0.5, gt=0)
    max_s: float = Field(default=10.0, gt=0)


class StallTable(_Table):
    """A service's progress rule (shared/wire/stall.py): keys as in its subs (input) and pubs (output)."""
    input: str | None = Field(default=None, description="one of its subs; needs an output")
    output: str | None = Field(default=None, description="one of its pubs")
    after_s: float = Field(gt=0, description="no heartbeat (or no output growth) this long: stalled")
    startup_s: float = Field(default=30.0, gt=0, description="the deadline before its first output since a start")


RestartPolicy = Literal["always", "on-failure", "never"]


class DefaultsSection(_Table):
    """[defaults]: what every [[service]] gets unless it states its own (env is merged)."""
    restart: RestartPolicy | None = None
    max_restarts: int | None = Field(default=None, ge=0)
    backoff: BackoffTable | None = None
    alive_timeout_s: float | None = None
    env: dict[str, Scalar] | None = None


class ServiceEntry(_Table):
    """One [[service]]: a module (`python -m`) or a command, its arguments, keys and policies."""
    name: str = Field(description="a key chunk: its liveliness token is <prefix>/<robot>/alive/<name>")
    module: str | None = Field(default=None, description="run as `python -m <module> <args>` (or command)")
    command: list[Scalar] | None = Field(default=None, description="run as `<command> <args>`")
    args: list[Scalar] = Field(default_factory=list, description="placeholders {name} filled at load")
    env: dict[str, Scalar] = Field(default_factory=dict, description="merged over [defaults] env")
    restart: RestartPolicy = "always"
    max_restarts: int = Field(default=5, ge=0)
    backoff: BackoffTable = Field(default_factory=BackoffTable)
    alive_timeout_s: float | None = Field(default=None, description="default: [graph] alive_timeout_s")
    doc: Any = ""
    stall: StallTable | None = None
    nice: int = Field(default=0, ge=0, le=19, description="CPU niceness: off the control loop, yield to it")
    rt_priority: int = Field(default=0, ge=0, le=99, description="SCHED_FIFO priority while the var realtime = \"on\"")
    when: str | None = Field(default=None, description="\"var=value\" or \"var!=value\": run it only then")
    spare: bool = Field(default=False, description="a warm spare (deploy/spare.py) to restart from")
    pubs: list[str] = Field(default_factory=list, description="keys relative to <prefix>/<robot>/ (Keys.RELATIVE)")
    subs: list[str] = Field(default_factory=list)
    queryables: list[str] = Field(default_factory=list)
    gets: list[str] = Field(default_factory=list)
    host: str | None = Field(default=None, description="a fleet graph: the [[host]] it runs on (then required)")
    robot: str | None = Field(default=None, description="its bus root (default: [graph] robot)")
    role: str | None = Field(default=None, description="a fleet graph: its role (shared.wire.acl.TABLE's, or a "
                                                       "site role): its bus identity is <robot>.<role>")


class GraphFile(_Table):
    """A splatpilot process graph (deploy/graph.toml), run by `python -m deploy.supervisor`."""
    graph: GraphSection = Field(default_factory=GraphSection)
    zenoh: ZenohSection = Field(default_factory=ZenohSection)
    vars: dict[str, Scalar] = Field(default_factory=dict, description="free placeholders; *_port = 0: a free port")
    defaults: DefaultsSection = Field(default_factory=DefaultsSection)
    service: list[ServiceEntry] = Field(default_factory=list)
    fleet: FleetSection | None = None
    host: list[HostEntry] = Field(default_factory=list)


SECTIONS = tuple(GraphFile.model_fields)
DEFAULT_FIELDS = tuple(DefaultsSection.model_fields)
SERVICE_FIELDS = frozenset(ServiceEntry.model_fields)
STALL_FIELDS = tuple(StallTable.model_fields)
FLEET_FIELDS = tuple(FleetSection.model_fields)
HOST_FIELDS = tuple(HostEntry.model_fields)


def json_schema() -> dict[str, Any]:
    """The JSON schema of a graph file, generated from GraphFile."""
    return GraphFile.model_json_schema()
