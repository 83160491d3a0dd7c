"""The fleet graph (deploy/fleet.py): generated, checked, a graph file of the one format (deploy/schema.py),
run by the supervisor per host; robots by id through the gateway (HTTP and `splatpilot goal --robot`);
across network namespaces with a partition (deploy/netns.sh, benchmarks/fleet.py short version),
skipped with the reason where namespaces cannot be made."""

import argparse
import json
import os
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import httpx
import pytest

from deploy.fleet import check_graph, generate, host_of, load, to_toml
from deploy.graph import load_graph
from deploy.hosts import netns_check
from deploy.schema import GraphFile
from deploy.spawn import realtime_allowed
from tests.graph_helpers import fleet_supervisor

ROOT = Path(__file__).resolve().parents[2]


def test_generated_graph_places_the_site_and_the_robots(tmp_path):
    g = generate(8, 3, netns="spx")
    by_host: dict[str, list[str]] = {}
    for s in g["service"]:
        by_host.setdefault(s["host"], []).append(s["name"])
    assert set(by_host["h0"]) == {"map_store", "fleet_safety", "gateway"}
    assert all("optional" in s["args"] for s in g["service"] if s["role"] == "controller")
    planned = generate(8, 3, netns="spx", planner=True)  # the site planner: one for every robot, on h0
    planner = next(s for s in planned["service"] if s["name"] == "planner")
    assert planner["host"] == "h0" and planner["args"][planner["args"].index("--robots") + 1] == ",".join(
        f"r{i}" for i in range(8))
    assert all("required" in s["args"] for s in planned["service"] if s["role"] == "controller")
    check_graph(planned)
    assert {host_of(i, 3) for i in range(8)} == {1, 2}
    assert sorted(n for h in ("h1", "h2") for n in by_host[h]) == sorted(
        [f"r{i}.simulator" for i in range(8)] + [f"r{i}.controller" for i in range(8)])
    assert [h["address"] for h in g["host"]] == ["10.231.0.10", "10.231.0.11", "10.231.0.12"]
    assert g["host"][1]["link"] == "h0" and g["host"][0]["link"] == ""
    path = tmp_path / "fleet.toml"
    path.write_text(to_toml(g))
    assert load(path) == g  # the TOML holds the whole graph
    GraphFile.model_validate(tomllib.loads(path.read_text()))  # a graph file of the one format
    run = load_graph(path, tmp_path / "logs")  # as the supervisor loads it: a router and a watchdog per host
    assert [h.netns for h in run.hosts] == ["spx-h0", "spx-h1", "spx-h2"] and run.endpoint == "tcp/10.231.0.10:7447"
    names = [s.name for s in run.services]
    assert names[:3] == ["h0.router", "h1.router", "h2.router"] and names[-3:] == [f"h{i}.watchdog" for i in range(3)]
    ctrl = next(s for s in run.services if s.name == "r0.controller")
    assert (ctrl.host, ctrl.user, ctrl.connect, ctrl.netns) == ("h1", "r0.controller", "tcp/10.231.0.11:7447", "spx-h1")
    assert "tcp/10.231.0.11:7447" in ctrl.command and (ctrl.restart, ctrl.max_restarts) == ("always", 5)
    one = generate(2, 1)
    assert {s["host"] for s in one["service"]} == {"h0"}
    rt = generate(8, 3, realtime=True)  # the loop real-time, as the one-robot graph (off by default)
    assert {s["role"]: s.get("rt_priority", 0) for s in rt["service"]} == {
        "map_store": 0, "gateway": 0, "fleet_safety": 55, "simulator": 60, "controller": 50}
    assert rt["fleet"]["router_rt_priority"] == 50
    assert all("rt_priority" not in s for s in g["service"]) and g["fleet"]["router_rt_priority"] == 0


def test_graph_check_refuses_unknown_keys_and_hosts():
    g = generate(2, 2)
    g["service"][3]["subs"] = ["sim/sate"]
    with pytest.raises(ValueError, match="sim/sate"):
        check_graph(g)
    g = generate(2, 2)
    g["service"][0]["host"] = "h9"
    with pytest.raises(ValueError, match="h9"):
        check_graph(g)
    with pytest.raises(ValueError):
        generate(0, 1)


@pytest.mark.slow
def test_loopback_fleet_robots_by_id(tmp_path):
    """Two robots on one host (loopback): the gateway lists both, a goal for r1 by HTTP and one
    for r0 by the CLI (`goal --robot r0 --wait`) are reached; an unknown robot is a 404."""
    g = generate(2, 1, realtime=True)
    with fleet_supervisor(g, tmp_path) as fr:
        url = fr.gateway_url()
        assert url
        auth = {"Authorization": f"Bearer {fr.token}"}
        with httpx.Client(base_url=url, timeout=30.0) as c:
            robots = c.get("/robots").json()
            assert [r["id"] for r in robots] == ["r0", "r1"]
            assert c.post("/robots/r9/goals", json={"position": [0, 0, 1]}, headers=auth).status_code == 404
            assert c.post("/robots/r1/goals", json={"position": [0, 0, 1]}).status_code == 401
            start1 = g["fleet"]["starts"][1]
            r = c.post("/robots/r1/goals", json={"position": [start1[0] + 0.8, start1[1], 1.0], "tolerance": 0.25},
                       headers=auth)
            assert r.status_code == 201, r.text
            gid = r.json()["id"]
            start0 = g["fleet"]["starts"][0]
            cli = subprocess.run(
                [sys.executable, "-m", "services.cli", "goal", str(start0[0] - 0.8), str(start0[1]), "1.0",
                 "--robot", "r0", "--tolerance", "0.25", "--wait", "--timeout", "60", "--url", url,
                 f"--token={fr.token}"], cwd=ROOT, capture_output=True, text=True, timeout=90)
            assert cli.returncode == 0, cli.stdout + cli.stderr
            assert "of r0: reached" in cli.stdout
            rec = c.get(f"/robots/r1/goals/{gid}").json()
            for _ in range(120):
                if rec["status"] == "reached":
                    break
                time.sleep(0.25)  # polling the goal table
                rec = c.get(f"/robots/r1/goals/{gid}").json()
            assert rec["status"] == "reached", rec
            assert c.get("/robots/r0/goals").json()[-1]["status"] == "reached"
        if realtime_allowed():  # the loop's processes run SCHED_FIFO at their priority, the others do not
            pids = fr.pids()
            assert os.sched_getscheduler(pids["r0.simulator"]) == os.SCHED_FIFO
            assert os.sched_getparam(pids["r0.simulator"]).sched_priority == 60
            assert os.sched_getscheduler(pids["h0.router"]) == os.SCHED_FIFO
            assert os.sched_getscheduler(pids["gateway"]) == os.SCHED_OTHER


@pytest.mark.slow
def test_partition_across_namespace_hosts(tmp_path):
    """2 robots on 2 robot hosts + the site (3 namespaces): no collisions, goals reached; cutting
    h1's link makes its robot brake and the other go on; after the rejoin it resumes."""
    why = netns_check()
    if why is not None:
        pytest.skip(f"network namespaces unavailable: {why}")
    from benchmarks.fleet import run

    args = argparse.Namespace(robots=2, hosts=3, rate_hz=50.0, duration_s=40.0, cut_at=1.5, cut_s=2.0,
                              model="drone", scene="stonehenge", obs_hz=0.0, goal_timeout_s=60.0,
                              until_reached=1, netns="spt", log_dir=str(tmp_path / "logs"),
                              out=str(tmp_path / "f.json"))
    s = run(args)["summary"]
    assert s["collisions_robot_robot"] == 0 and s["collisions_robot_map"] == 0, s
    assert s["pair_samples_compared"] > 1000
    assert s["partition_brake_s"] is not None and s["partition_brake_s"] < 1.0, s  # braking, not coasting
    assert s["partition_resume_s"] is not None and s["partition_resume_s"] < 5.0, s
    assert s["cut_ok_during_cut"] == 0.0, s  # the cut side brakes throughout the cut
    # the other side goes on: most of its commands are filtered ones (late terms on a loaded
    # machine also make brakes, 12-19% of all commands at loadavg 20-35). The cut comes early,
    # while the two robots (head-on on one diameter) are still far apart: a robot within reach
    # of a frozen neighbour (its margin grows to ~0.8 m at 0.5 m/s) rightly holds too.
    assert s["others_ok_during_cut"] is not None and s["others_ok_during_cut"] > 0.5, s
    assert "spt-h0" not in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    # the head-on pair on one diameter gives way by priority (shared.safety.fleet.give_way):
    # both first goals are reached (quiet machine: r1 at 22.6 s, r0, which the cut held for
    # ~3 s, at 25.0 s; free flight across the circle among stonehenge's stones is ~20 s), well
    # inside the 40 s run, which ends once both are in (until_reached=1)
    assert s["goals_completed"] >= 2, s


PROBE = r"""
import json, sys, time
import zenoh
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
ep, users = sys.argv[1], json.loads(open(sys.argv[2]).read())

def cfg(user=None):
    c = zenoh_config(connect=[ep], connect_timeout_ms=3000)
    if user:
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": users[user]}))
    return c

out = {}
try:
    zenoh.open(cfg()).close()
    out["stranger"] = "admitted"
except zenoh.ZError:
    out["stranger"] = "refused"
r0 = Keys("r0", "splatpilot")
seen = []
mon = ServiceNode("monitor_h1", Keys("h1", "splatpilot"), cfg("h1.monitor")).open()
mon.subscribe(r0.ctrl_cmd, "ctrl.cmd", lambda b: seen.append(str(b.get("who", "r0.controller"))))
forger = ServiceNode("controller", Keys("r1", "splatpilot"), cfg("r1.controller")).open()
t_end = time.monotonic() + 3.0
while time.monotonic() < t_end:
    forger.publish(r0.ctrl_cmd, "ctrl.cmd", {"stamp": 1, "u": [0.0, 0.0, -2.0, 0.0], "who": "forger"})
    time.sleep(0.02)
out["forged"] = seen.count("forger")
out["genuine"] = seen.count("r0.controller")
mon.close()
forger.close()
print(json.dumps(out))
"""


@pytest.mark.slow
def test_namespace_fleet_bus_refuses_strangers_and_other_robots(tmp_path):
    """In the namespaces: a session without credentials is refused at a robot host's router;
    r1's controller identity publishing r0's commands reaches no one, while r0's own
    commands flow (seen by h1's monitor identity)."""
    why = netns_check()
    if why is not None:
        pytest.skip(f"network namespaces unavailable: {why}")
    g = generate(2, 2, netns="spa")
    with fleet_supervisor(g, tmp_path) as fr:
        h1 = next(h for h in g["host"] if h["name"] == "h1")
        env = {k: v for k, v in os.environ.items() if not k.startswith("SPLATPILOT_")}
        env["PYTHONPATH"] = str(ROOT)
        creds = tmp_path / "probe.json"  # the two identities the probe uses (0600, as the run's own file)
        creds.touch(0o600)
        creds.write_text(json.dumps({u: fr.users[u] for u in ("h1.monitor", "r1.controller")}))
        r = subprocess.run(["ip", "netns", "exec", h1["netns"], sys.executable, "-c", PROBE, fr.endpoints["h1"],
                            str(creds)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["stranger"] == "refused", out
    assert out["forged"] == 0, out
    assert out["genuine"] > 20, out  # r0's controller at 50 Hz for 3 s: the monitor does hear r0's keys


@pytest.mark.slow
def test_loopback_fleet_restarts_a_killed_service_and_the_robot_goes_on(tmp_path):
    """kill -9 of r0's controller and of its simulator: the supervisor restarts each (same command and
    credentials); the simulator resumes where it was (no jump back to its start), and a goal
    sent afterwards is reached."""
    import signal as sig

    g = generate(1, 1)
    with fleet_supervisor(g, tmp_path) as fr:
        url = fr.gateway_url()
        auth = {"Authorization": f"Bearer {fr.token}"}
        start = g["fleet"]["starts"][0]
        with httpx.Client(base_url=url, timeout=30.0) as c:
            # 0.8 m in from its start (test_loopback_fleet_robots_by_id's goal for r0: clear of the
            # stones, no planner in this graph): far enough that a jump back to the start shows
            goal = [start[0] - 0.8, start[1], 1.0]
            r = c.post("/robots/r0/goals", json={"position": goal, "tolerance": 0.2}, headers=auth)
            assert r.status_code == 201, r.text

            def position():
                return c.get("/robots").json()[0]["state"]["position"]

            def reached(gid):
                return c.get(f"/robots/r0/goals/{gid}").json()["status"] == "reached"

            gid = r.json()["id"]
            deadline = time.monotonic() + 60
            while not reached(gid):
                assert time.monotonic() < deadline, "first goal not reached"
                time.sleep(0.25)  # polling the goal table
            before = position()
            for name in ("r0.controller", "r0.simulator"):
                pid = fr.pids()[name]
                os.kill(pid, sig.SIGKILL)
                deadline = time.monotonic() + 60
                while fr.restarts().get(name, 0) < 1 or fr.pids()[name] == pid:
                    assert time.monotonic() < deadline, f"{name} not restarted"
                    time.sleep(0.2)  # waiting for the supervisor's restart
                log = fr.log_dir / f"{name}.log"
                deadline = time.monotonic() + 90
                while log.read_text(errors="replace").count(": ready") < 2:
                    assert time.monotonic() < deadline, f"{name} restarted but not ready"
                    time.sleep(0.2)  # polling its log for the second ready line
            time.sleep(1.0)  # fresh states from the restarted simulator
            after = position()
            assert sum((a - b) ** 2 for a, b in zip(after, before, strict=True)) ** 0.5 < 0.3, (before, after)
            goal2 = [start[0], start[1], 1.0]
            r = c.post("/robots/r0/goals", json={"position": goal2, "tolerance": 0.2}, headers=auth)
            assert r.status_code == 201, r.text
            gid2 = r.json()["id"]
            deadline = time.monotonic() + 60
            while not reached(gid2):
                assert time.monotonic() < deadline, "goal after the restarts not reached"
                time.sleep(0.25)  # polling the goal table
        assert fr.restarts() == {"r0.controller": 1, "r0.simulator": 1}
