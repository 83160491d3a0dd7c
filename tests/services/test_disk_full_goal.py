"""Issue 33, item 2: the disk the services write their state to fills up during a run (a 8 MB
tmpfs, filled to the last byte while they run), then a goal is posted. Real processes behind a
real router: map store (--persist there), safety, simulator (--state-file there), controller
(--state-dir there), recorder (--out there). Every one keeps running; the goal is reached with
0 contacts; the heartbeats of the controller (goal.json), the map store (an update it cannot
commit: refused) and the recorder (out of free space) say degraded "disk".

Where no tmpfs can be mounted (not root), the disk "breaks" mid-run another way: the controller's
and the map store's directories are replaced by plain files (ENOTDIR / EEXIST on their next
write); the recorder's check then needs the tmpfs and is left out."""

from __future__ import annotations

import contextlib
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode
from tests.helpers_proc import python_module, router, start_process, wait_until

KEYS = Keys("r0")
START = (-0.6, -0.6, 0.6)
GOAL = [-0.6, -0.3, 0.6]  # 0.3 m on, clear of the tiny scene's objects (h_s 0.15 m at r_v 0.15 m)


@contextlib.contextmanager
def small_disk(d: Path, size: str = "8m"):
    d.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                             capture_output=True).returncode == 0
    try:
        yield mounted
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _fill(d: Path) -> None:
    with open(d / "filler", "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            f.write(b"\0" * 65536)


def _break_dir(d: Path) -> None:
    """Replace directory d by a plain file: the service's next write there fails."""
    shutil.rmtree(d, ignore_errors=True)
    d.write_text("not a directory")


def test_a_full_state_disk_during_a_goal_degrades_and_the_goal_is_reached(tmp_path: Path) -> None:
    disk = tmp_path / "disk"
    with small_disk(disk) as mounted, router(tmp_path) as ep, contextlib.ExitStack() as st:
        def svc(name: str, *args: str):
            return st.enter_context(start_process(python_module(f"services.{name}", "--connect", ep, *args),
                                                  tmp_path / f"{name}.log"))

        procs = {
            "map_store": svc("map_store", "--scene", "tiny", "--persist", str(disk / "map_store")),
            "safety": svc("safety", "--model", "double_integrator"),
            "simulator": svc("simulator", "--scene", "tiny", "--position=" + ",".join(map(str, START)),
                             "--state-file", str(disk / "simulator.state")),
            "controller": svc("controller", "--model", "double_integrator", "--state-dir", str(disk / "controller")),
            "recorder": svc("recorder", "--out", str(disk / "rec" / "run.rrd"), "--segment-s", "1",
                            "--max-bytes", "2M", "--min-free", "1M"),
        }
        node = st.enter_context(ServiceNode("tester", KEYS, zenoh_config(connect=[ep])))
        lock = threading.Lock()
        beats: dict[str, dict] = {}
        statuses: list[dict] = []
        collisions: list[dict] = []

        def on_beat(body: dict) -> None:
            with lock:
                beats[body["service"]] = body

        node.watch_health(on_beat)
        node.subscribe(KEYS.ctrl_goal_status, "ctrl.goal_status", statuses.append)
        node.subscribe(KEYS.sim_collision, "sim.collision", collisions.append)

        def up() -> bool:
            for name, p in procs.items():
                if p.popen.poll() is not None:
                    raise AssertionError(f"{name} exited rc={p.popen.returncode}:\n{p.log()}")
            return set(procs) <= node.alive_services(timeout=0.5)

        wait_until(up, 90, "every service alive")
        (disk / "controller").mkdir(exist_ok=True)
        # --- the disk fails mid-run
        if mounted:
            _fill(disk)
        else:
            _break_dir(disk / "controller")
            _break_dir(disk / "map_store")
        (reply,) = node.get(KEYS.ctrl_goal, "ctrl.goal", {"op": "set", "id": "g1", "position": GOAL,
                                                          "tolerance": 0.1}, timeout=10)
        assert reply.get("status") in ("planning", "active"), reply
        t0 = time.monotonic()
        wait_until(lambda: any(s["id"] == "g1" and s["status"] == "reached" for s in list(statuses)), 30,
                   "goal g1 reached")
        reached_s = time.monotonic() - t0
        (summary,) = node.get(KEYS.map_query, "map.query", {"op": "summary"}, timeout=10)
        (update,) = node.get(KEYS.map_update, "map.update", {"op": "pos_var", "base_version": summary["version"],
                                                             "indices": [0], "pos_var": [0.01]}, timeout=10)
        assert update["ok"] is False and "cannot persist" in update["error"], update  # refused, not half-committed

        degraded = ["controller", "map_store"] + (["recorder"] if mounted else [])

        def all_degraded() -> dict | None:
            with lock:
                got = {n: (beats.get(n) or {}).get("degraded", {}).get("disk") for n in degraded}
            return got if all(got.values()) else None

        reasons = wait_until(all_degraded, 15, f"degraded disk in the heartbeats of {degraded}")
        assert "goal file" in reasons["controller"] and "persist dir" in reasons["map_store"], reasons
        if mounted:
            assert "ENOSPC" in reasons["controller"] and "ENOSPC" in reasons["recorder"], reasons
        (sim,) = node.get(KEYS.sim_status, "sim.status", {"op": "status"}, timeout=5)
        assert sim["collisions"] == 0 and not collisions and not sim["collided"], sim
        with lock:
            recent = {n: time.time() - b["t_wall"] for n, b in beats.items()}
        assert all(recent[n] < 2.0 for n in procs), recent  # every one still beating
        for name, p in procs.items():
            assert p.popen.poll() is None, f"{name} exited:\n{p.log()}"
        for name in ("controller", "map_store"):
            assert procs[name].log().count("writes stopped (degraded: disk)") == 1, procs[name].log()
        for name in ("controller", "simulator", "map_store", "recorder", "safety"):
            assert procs[name].stop(signal.SIGINT) == 0, procs[name].log()
        assert reached_s < 30
