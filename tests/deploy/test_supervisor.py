"""deploy.supervisor with real processes: a router, test-only fake services, SIGKILL and SIGINT."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from deploy.graph import GraphError, load_graph
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import ROOT, Proc, python_module, start_process, wait_until

KEYS = Keys("r0")


def fake(name: str, *, restart: str = "always", max_restarts: int = 5, extra: str = "") -> str:
    return f"""
[[service]]
name = "{name}"
module = "tests.fake_service"
args = ["--name", "{name}", "--zenoh-connect", "{{zenoh_connect}}", "--robot", "{{robot}}", "--tag", "{{tag}}"{extra}]
restart = "{restart}"
max_restarts = {max_restarts}
backoff = {{ initial_s = 0.1, max_s = 1.0 }}
"""


HEAD = """
[graph]
robot = "r0"
alive_timeout_s = 15
stop_grace_s = 5

[zenoh]
listen = "tcp/127.0.0.1:0"
auth = "usrpwd"   # authenticated; the fake services declare no keys, so no ACL here (tests/wire/test_acl.py)

[vars]
tag = "default"
"""


def state(log_dir: Path) -> dict:
    path = log_dir / "supervisor.state.json"
    return json.loads(path.read_text()) if path.exists() else {}


def service_state(log_dir: Path, name: str) -> dict:
    return state(log_dir).get("services", {}).get(name, {})


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie waiting for its (new) parent to reap it counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split(")")[1].split()[0] == "Z"
    except OSError:
        return True


def start_supervisor(graph: Path, log_dir: Path, *args: str) -> Proc:
    return start_process(python_module("deploy.supervisor", str(graph), "--log-dir", str(log_dir), *args),
                         log_dir.parent / f"{log_dir.name}-supervisor.out")


def test_start_alive_restart_and_clean_stop(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    graph = tmp_path / "graph.toml"
    graph.write_text(HEAD + fake("a") + fake("b", restart="on-failure") + fake("c"))
    log_dir = tmp_path / "logs"
    sup = start_supervisor(graph, log_dir, "--only", "a,b", "--set", "tag=hello")
    with sup:
        sup.wait_for_log("supervisor: all 2 services alive", timeout=30)
        st = state(log_dir)
        assert set(st["services"]) == {"router", "a", "b"}  # --only: c is not started
        assert all(s["state"] == "alive" for s in st["services"].values())
        endpoint = st["router"]

        events: list[tuple[str, bool]] = []
        lock = threading.Lock()

        def on_alive(name: str, up: bool) -> None:
            with lock:
                events.append((name, up))

        auth = log_dir / "zenoh-auth"
        assert all(oct(p.stat().st_mode & 0o777) == "0o600" for p in auth.iterdir()), "credentials: owner only"
        env = {e.split("=", 1)[0]: e.split("=", 1)[1]
               for e in Path(f"/proc/{service_state(log_dir, 'a')['pid']}/environ").read_text().split("\0") if "=" in e}
        assert env["SPLATPILOT_ZENOH_USER"] == "a" and env["SPLATPILOT_ZENOH_PASSWORD"]
        with pytest.raises(zenoh.ZError):  # no credentials: the router refuses the session
            ServiceNode("tester", KEYS, zenoh_config(connect=[endpoint], connect_timeout_ms=1000)).open().close()
        monkeypatch.setenv("SPLATPILOT_ZENOH_CREDENTIALS", str(auth / "operator.json"))
        with ServiceNode("tester", KEYS, zenoh_config(connect=[endpoint])) as node:
            node.watch_alive(on_alive)
            wait_until(lambda: {"router", "a", "b", "supervisor"} <= node.alive_services(), 10, "tokens")

            # SIGKILL a: restarted with a new pid, its token comes back
            pid_a = service_state(log_dir, "a")["pid"]
            os.kill(pid_a, signal.SIGKILL)
            wait_until(lambda: ("a", False) in events, 10, "a's token gone")
            wait_until(lambda: (s := service_state(log_dir, "a"))["state"] == "alive" and s["pid"] != pid_a, 15,
                       "a restarted and alive")
            wait_until(lambda: events.index(("a", False)) < len(events) - 1 - events[::-1].index(("a", True)), 5,
                       "a's token back after the restart")
            assert service_state(log_dir, "a")["starts"] == 2

            # b crashes on request (rc 7, policy on-failure): restarted too
            pid_b = service_state(log_dir, "b")["pid"]
            node.publish(f"{KEYS.root}/test/b/crash", "test.crash", {"code": 7})
            wait_until(lambda: (s := service_state(log_dir, "b"))["state"] == "alive" and s["pid"] != pid_b, 15,
                       "b restarted")
            assert service_state(log_dir, "b")["last_rc"] == 7
            pids = [service_state(log_dir, n)["pid"] for n in ("router", "a", "b")]

        # SIGINT: everything stops, supervisor exits 0
        assert sup.stop(signal.SIGINT, grace=20) == 0, sup.log()
    for pid in pids:
        wait_until(lambda pid=pid: gone(pid), 10, f"pid {pid} gone")
    assert all(s["state"] == "stopped" for s in state(log_dir)["services"].values())

    logs = sorted(p.name for p in log_dir.iterdir() if p.suffix == ".log")
    assert logs == ["a.log", "b.log", "router.log", "supervisor.log"]
    a_log = (log_dir / "a.log").read_text()
    assert a_log.count("fake_service a: ready") == 2 and "tag=hello" in a_log
    assert a_log.count("--- supervisor: start #") == 2
    sup_log = (log_dir / "supervisor.log").read_text()
    for text in ("started a pid=", "a alive after", "a crashed rc=-9", "restarting a in",
                 "b crashed rc=7", "restarting b in", "a stopped rc=0", "router stopped rc=0"):
        assert text in sup_log, text


def test_restart_policies(tmp_path: Path) -> None:
    exit_after = ', "--exit-after", "0.3", "--exit-code", '
    graph = tmp_path / "graph.toml"
    graph.write_text(
        HEAD
        + fake("never", restart="never", extra=exit_after + '"3"')
        + fake("clean", restart="on-failure", extra=exit_after + '"0"')
        + fake("flaky", restart="on-failure", max_restarts=2, extra=exit_after + '"5"')
    )
    log_dir = tmp_path / "logs"
    with start_supervisor(graph, log_dir) as sup:
        wait_until(lambda: [service_state(log_dir, n).get("state") for n in ("never", "clean", "flaky")]
                   == ["exited", "exited", "failed"], 30, "terminal states")
        assert service_state(log_dir, "never")["starts"] == 1 and service_state(log_dir, "never")["last_rc"] == 3
        assert service_state(log_dir, "clean")["starts"] == 1 and service_state(log_dir, "clean")["last_rc"] == 0
        assert service_state(log_dir, "flaky")["starts"] == 3  # 1 + max_restarts
        assert service_state(log_dir, "router")["state"] == "alive"
        assert sup.stop(signal.SIGTERM, grace=20) == 0
    sup_log = (log_dir / "supervisor.log").read_text()
    assert "never not restarted (policy never)" in sup_log
    assert "clean not restarted (policy on-failure)" in sup_log
    assert "flaky gave up after 2 restarts in a row" in sup_log


# ----------------------------------------------------------------------------- graph file checks


@pytest.mark.parametrize(
    "body,message",
    [
        (
            fake("a").replace("{{zenoh_connect}}", "{{nope}}").replace("{zenoh_connect}", "{nope}"),
            "unknown placeholder {nope}",
        ),
        (fake("a", restart="sometimes"), "restart must be one of"),
        (fake("a") + fake("a"), "duplicate name"),
        (fake("router"), "duplicate name"),
        (fake("a").replace('module = "tests.fake_service"', ""), "exactly one of module or command"),
        (fake("a").replace("max_restarts = 5", "max_restarts = true"), "max_restarts must be int"),
        (fake("a").replace('name = "a"', 'name = "a/b"'), "must not contain '/'"),
        (fake("a") + 'colour = "red"\n', "unknown field 'colour'"),
        (fake("a") + 'keys = ["sim/state (sub)"]\n', "unknown field 'keys' .keys became pubs"),
        (fake("a") + 'pubs = ["sim/stat"]\n', "pubs: 'sim/stat' is not a key of shared.wire.keys.Keys"),
        (fake("a") + 'gets = [3]\n', "gets: 3 is not a key"),
        ("[defaults]\ncolour = 1\n" + fake("a"), r"\[defaults\]: unknown field 'colour'"),
        (fake("a") + "nice = 20\n", r"nice must be in \[0, 19\]"),
    ],
)
def test_graph_errors_name_the_problem(tmp_path: Path, body: str, message: str) -> None:
    graph = tmp_path / "graph.toml"
    graph.write_text(HEAD + body)
    with pytest.raises(GraphError, match=message):
        load_graph(graph, tmp_path)


def test_graph_cli_errors(tmp_path: Path) -> None:
    graph = tmp_path / "graph.toml"
    graph.write_text(HEAD + fake("a"))
    with pytest.raises(GraphError, match="--only zz: no such service"):
        load_graph(graph, tmp_path, only=["zz"])
    with pytest.raises(GraphError, match="--set colour: not a var"):
        load_graph(graph, tmp_path, overrides={"colour": "red"})
    g = load_graph(graph, tmp_path, overrides={"tag": "x", "robot": "r3"})
    assert g.robot == "r3" and g.services[1].command[-1] == "x"
    assert g.endpoint.startswith("tcp/127.0.0.1:") and not g.endpoint.endswith(":0")


def test_deploy_graph_file_loads(tmp_path: Path) -> None:
    g = load_graph(ROOT / "deploy" / "graph.toml", tmp_path)
    names = [s.name for s in g.services]
    assert names[0] == "router" and "gateway" in names
    gateway = next(s for s in g.services if s.name == "gateway")
    assert "--zenoh-connect" in gateway.command and g.endpoint in gateway.command


def test_defaults_fill_what_a_service_does_not_state(tmp_path: Path) -> None:
    graph = tmp_path / "graph.toml"
    plain = fake("a").replace('restart = "always"\n', "").replace("max_restarts = 5\n", "")
    plain = plain.replace("backoff = { initial_s = 0.1, max_s = 1.0 }\n", "")
    graph.write_text(HEAD + '[defaults]\nrestart = "on-failure"\nmax_restarts = 7\nalive_timeout_s = 3.0\n'
                     'backoff = { initial_s = 0.2, max_s = 2.0 }\nenv = { A = "1", B = "2" }\n'
                     + plain + 'env = { B = "3" }\n' + fake("b", restart="never", max_restarts=1)
                     + 'pubs = ["sim/state"]\nsubs = ["ctrl/cmd"]\n')
    g = load_graph(graph, tmp_path)
    a, b = (next(s for s in g.services if s.name == n) for n in "ab")
    assert (a.restart, a.max_restarts, a.alive_timeout_s, a.backoff.initial_s, a.backoff.max_s) == (
        "on-failure", 7, 3.0, 0.2, 2.0)
    assert a.env == {"A": "1", "B": "3"} and a.keys == {}
    assert (b.restart, b.max_restarts, b.backoff.initial_s) == ("never", 1, 0.1)  # its own values win
    assert b.keys == {"pubs": ["sim/state"], "subs": ["ctrl/cmd"]}


def test_deploy_graph_keys_are_keys_of_the_wire(tmp_path: Path) -> None:
    g = load_graph(ROOT / "deploy" / "graph.toml", tmp_path)
    known = set(Keys.RELATIVE.values())
    used = {k for s in g.services for ks in s.keys.values() for k in ks}
    assert used <= known and "sim/state" in used
    sim = next(s for s in g.services if s.name == "simulator")
    assert "sim/state" in sim.keys["pubs"] and sim.restart == "always" and sim.max_restarts == 10


def test_first_restart_after_a_long_run_is_immediate() -> None:
    """Backoff.restart_delay: a service that had stayed alive for max_s restarts at once (the loop
    brakes while it is away: this was 0.5 s of every restart's recovery in the chaos soak); a
    crash loop still backs off, doubling to max_s."""
    from deploy.graph import Backoff

    b = Backoff(0.5, 10.0)
    assert b.restart_delay(1, was_alive_for=10.0) == 0.0
    assert b.restart_delay(1, was_alive_for=200.0) == 0.0
    assert b.restart_delay(1, was_alive_for=2.0) == 0.5  # died young: not a one-off
    assert [b.restart_delay(k, was_alive_for=0.3) for k in (2, 3, 4, 5, 6, 7)] == [1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    assert b.restart_delay(2, was_alive_for=200.0) == 1.0  # a second failure in a row backs off


def _nice_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])  # field 19: nice


def test_services_off_the_loop_run_niced(tmp_path: Path) -> None:
    """`nice` in the graph: the process (and the threads it starts) runs at that niceness, a
    restarted one too; the others at the supervisor's. The shipped graph nices the services off
    the control loop, never the loop's own (simulator, safety, controller, router)."""
    g = load_graph(ROOT / "deploy" / "graph.toml", tmp_path / "g")
    nice = {s.name: s.nice for s in g.services}
    assert all(nice[n] == 0 for n in ("router", "simulator", "safety", "controller")), nice
    assert all(nice[n] > 0 for n in ("gateway", "planner", "recorder", "eig")), nice

    graph = tmp_path / "graph.toml"
    graph.write_text(HEAD + fake("low") + "nice = 7\n" + fake("plain"))
    log_dir = tmp_path / "logs"
    base = os.getpriority(os.PRIO_PROCESS, 0)
    with start_supervisor(graph, log_dir) as sup:
        sup.wait_for_log("supervisor: all 2 services alive", timeout=30)
        pid = service_state(log_dir, "low")["pid"]
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
        assert len(tasks) > 1 and all(_nice_of(int(t.name)) == min(base + 7, 19) for t in tasks)  # Zenoh's too
        assert _nice_of(service_state(log_dir, "plain")["pid"]) == base
        os.kill(pid, signal.SIGKILL)
        wait_until(lambda: (s := service_state(log_dir, "low"))["state"] == "alive" and s["pid"] != pid, 15,
                   "low restarted")
        assert _nice_of(service_state(log_dir, "low")["pid"]) == min(base + 7, 19)
        assert sup.stop(signal.SIGTERM, grace=20) == 0


def _policy_of(tid_dir: Path) -> tuple[int, int]:
    """(rt_priority, policy) of a thread: fields 40 and 41 of /proc/<pid>/task/<tid>/stat."""
    f = tid_dir.joinpath("stat").read_text().rsplit(")", 1)[1].split()
    return int(f[37]), int(f[38])


def _rt_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (PermissionError, AttributeError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def test_rt_priority_is_checked_and_follows_the_realtime_var(tmp_path: Path) -> None:
    """The shipped graph runs the loop's processes (and only those) real-time, the robot highest;
    realtime = "off" turns it off; a bad value is an error that names it."""
    g = load_graph(ROOT / "deploy" / "graph.toml", tmp_path / "g")
    rt = {s.name: s.rt_priority for s in g.services}
    assert rt["simulator"] > rt["router"] > rt["safety"] == rt["controller"] > 0, rt
    assert all(rt[n] == 0 for n in ("gateway", "planner", "recorder", "eig", "map_store")), rt
    off = load_graph(ROOT / "deploy" / "graph.toml", tmp_path / "g", overrides={"realtime": "off"})
    assert all(s.rt_priority == 0 for s in off.services)
    with pytest.raises(GraphError, match=r"realtime = 'yes': expected one of on, off"):
        load_graph(ROOT / "deploy" / "graph.toml", tmp_path / "g", overrides={"realtime": "yes"})
    bad = tmp_path / "bad.toml"
    bad.write_text(HEAD + fake("a") + "rt_priority = 100\n")
    with pytest.raises(GraphError, match=r"rt_priority must be in \[0, 99\]"):
        load_graph(bad, tmp_path)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO and /proc are Linux's")
def test_realtime_services_run_fifo_and_their_background_threads_do_not(tmp_path: Path) -> None:
    """Where the OS allows it, every thread of an rt_priority service runs SCHED_FIFO at that
    priority (Zenoh's too, a restarted process too), except a thread that called
    services.common.background_thread; a service without rt_priority runs normally. Where the OS
    refuses (here: the supervisor run without CAP_SYS_NICE, as a user would be), one warning and
    every service runs normally: the graph still comes up."""
    graph = tmp_path / "graph.toml"
    graph.write_text(HEAD.replace("[vars]", '[vars]\nrealtime = "on"')
                     + fake("loop", extra=', "--background-thread"') + "rt_priority = 42\n" + fake("plain"))
    if _rt_allowed():
        log_dir = tmp_path / "logs"
        with start_supervisor(graph, log_dir) as sup:
            sup.wait_for_log("supervisor: all 2 services alive", timeout=30)
            for start in (1, 2):
                pid = service_state(log_dir, "loop")["pid"]
                # the background thread of this process (its line may come before or after its
                # ready line, and "alive" may come before both): a tid among this pid's tasks
                background = wait_until(lambda pid=pid: next(
                    (int(t) for t in re.findall(r"fake_service loop: background tid=(\d+)",
                                                (log_dir / "loop.log").read_text())
                     if Path(f"/proc/{pid}/task/{t}").exists()), None), 10, "the background thread")
                tasks = {int(t.name): _policy_of(t) for t in Path(f"/proc/{pid}/task").iterdir()}
                assert tasks.pop(background) == (0, os.SCHED_OTHER)
                assert len(tasks) > 1 and set(tasks.values()) == {(42, os.SCHED_FIFO)}, tasks  # Zenoh's threads too
                plain = service_state(log_dir, "plain")["pid"]
                assert {_policy_of(t) for t in Path(f"/proc/{plain}/task").iterdir()} == {(0, os.SCHED_OTHER)}
                if start == 1:
                    os.kill(pid, signal.SIGKILL)
                    wait_until(lambda old=pid: (s := service_state(log_dir, "loop"))["state"] == "alive"
                               and s["pid"] != old, 15, "loop restarted")
            assert sup.stop(signal.SIGTERM, grace=20) == 0
    refuse = shutil.which("setpriv") if os.geteuid() == 0 else None
    if os.geteuid() == 0 and refuse is None:
        pytest.skip("root without setpriv: cannot run the supervisor without CAP_SYS_NICE here")
    log_dir = tmp_path / "logs-refused"
    prefix = [refuse, "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice"] if refuse else []
    cmd = [*prefix, *python_module("deploy.supervisor", str(graph), "--log-dir", str(log_dir))]
    with start_process(cmd, log_dir.parent / "refused-supervisor.out") as sup:
        sup.wait_for_log("supervisor: all 2 services alive", timeout=30)
        assert sup.log().count("real-time scheduling refused") == 1
        pid = service_state(log_dir, "loop")["pid"]
        assert {_policy_of(t)[1] for t in Path(f"/proc/{pid}/task").iterdir()} == {os.SCHED_OTHER}
        assert sup.stop(signal.SIGTERM, grace=20) == 0


def test_when_picks_a_graph_variant_and_peers_are_checked(tmp_path: Path) -> None:
    """`when = "var=value"` / "var!=value" runs a service only in that variant; a bad
    condition, an --only of a service the variant leaves out and an unknown peer are errors
    that name the problem; the peers get their mode, loopback port and peers dictionary."""
    graph = tmp_path / "graph.toml"
    graph.write_text(HEAD.replace("[vars]", '[vars]\nloop = "split"') + fake("a") + 'when = "loop=split"\n'
                     + fake("b") + 'when = "loop!=split"\n')
    assert [s.name for s in load_graph(graph, tmp_path).services] == ["router", "a"]
    assert [s.name for s in load_graph(graph, tmp_path, overrides={"loop": "fused"}).services] == ["router", "b"]
    with pytest.raises(GraphError, match=r"--only b: not run in this graph \(when = 'loop!=split'\)"):
        load_graph(graph, tmp_path, only=["b"])
    g = load_graph(graph, tmp_path, overrides={"peers": "a"})
    assert g.peers == ("a",)
    assert load_graph(graph, tmp_path, overrides={"peers": "a,b"}).peers == ("a",)  # b: another variant's
    with pytest.raises(GraphError, match="peers: 'c' is not a service"):
        load_graph(graph, tmp_path, overrides={"peers": "a,c"})
    bad = tmp_path / "bad.toml"
    bad.write_text(HEAD.replace("[vars]", '[vars]\nloop = "split"') + fake("a") + 'when = "colour=red"\n')
    with pytest.raises(GraphError, match="'colour' is not a var"):
        load_graph(bad, tmp_path)
    bad.write_text(HEAD.replace("[vars]", '[vars]\nloop = "split"') + fake("a") + 'when = "loop"\n')
    with pytest.raises(GraphError, match="expected \"var=value\""):
        load_graph(bad, tmp_path)


def test_a_warm_spare_takes_over(tmp_path: Path) -> None:
    """`spare = true`: beside the running service the supervisor keeps a warm spare
    (deploy/spare.py, its imports done, no session); a restart tells it to go, so the new
    process is the spare's (same pid), it comes alive, and a fresh spare is made. The supervisor
    stops every spare on exit, and a spare that is never told to go never announces itself."""
    graph = tmp_path / "graph.toml"
    graph.write_text(HEAD + fake("a") + "spare = true\n")
    log_dir = tmp_path / "logs"
    with start_supervisor(graph, log_dir) as sup:
        sup.wait_for_log("supervisor: all 1 services alive", timeout=30)
        spare = wait_until(lambda: service_state(log_dir, "a").get("spare_pid"), 10, "a spare")
        pid = service_state(log_dir, "a")["pid"]
        assert spare != pid and not gone(spare)
        os.kill(pid, signal.SIGKILL)
        wait_until(lambda: (s := service_state(log_dir, "a"))["state"] == "alive" and s["pid"] != pid, 20,
                   "a restarted")
        assert service_state(log_dir, "a")["pid"] == spare  # the spare went
        spare2 = wait_until(lambda: service_state(log_dir, "a").get("spare_pid"), 10, "a new spare")
        assert spare2 not in (spare, pid)
        assert "(start #2, from its warm spare)" in (log_dir / "supervisor.log").read_text()
        a_log = (log_dir / "a.log").read_text()
        assert a_log.count("fake_service a: ready") == 2  # the first process and the spare, not spare2
        assert sup.stop(signal.SIGTERM, grace=20) == 0
    for p in (spare, spare2):
        wait_until(lambda p=p: gone(p), 10, f"spare {p} gone")


def test_spare_needs_a_module(tmp_path: Path) -> None:
    graph = tmp_path / "graph.toml"
    graph.write_text(HEAD + fake("a").replace('module = "tests.fake_service"', 'command = ["sleep"]')
                     + "spare = true\n")
    with pytest.raises(GraphError, match="spare needs module"):
        load_graph(graph, tmp_path / "logs")
