"""Big maps: the whole graph on a PLY of N splats; memory (PSS), start, version switch, PLY read.

    python -m benchmarks.bigmap [--sizes 500000,2000000,6000000] [--out docs/experiments/bigmap/latest.json]

For each size: a random 3DGS PLY with SH degree 3 (shared.maps.ply.write_ply; written once
under --work), `read_ply` timed in a fresh process (`ply_read_s`), then the graph of
deploy/graph.toml under the supervisor (auth off, so this tool may send a map update) on
that PLY: `graph_start_s` is supervisor start until "all services alive"; after `--settle-s`
every service's proportional set size is read from /proc/<pid>/smaps_rollup
(`rss_by_service`, MB PSS; `total_rss_mb` their sum, the map files counted once across the
host because PSS divides shared pages among the processes mapping them; plain RSS is in
`rss_plain_by_service`); then map updates are sent (pos_var of 1000 splats each: what a belief
update from observations changes) and each is timed until every map consumer (safety,
planner, eig, recorder) logs that version (each logs it once it acts on it: the safety
service's index swapped in, the planner's map and index swapped in): `version_switch_s` for the 1000 splats
nearest a point inside the map (the common case: one camera view's splats), then
`version_switch_spread_s` for 1000 splats spread over the whole map (every N/1000-th: the
worst case for the planner's grid, whose update is local). The planner's grid worker then
updates its risk grid for the version (a plan asked meanwhile waits for it):
`planner_grid_update[_spread]_s` is the time from the update until it logs that, and
`first_grid_s` the time from supervisor start until the first grid is built (measured before
the updates). `--settle-s` passes between them.
`loadavg` (1/5/15 min) is recorded before and after each size: the machine
is shared with other jobs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.results import archive_previous, latest

ROOT = Path(__file__).resolve().parents[1]
CONSUMERS = {"safety": r"safety: map version (\d+)", "planner": r"planner: map version (\d+)",
             "eig": r"eig: map version (\d+)", "recorder": r"recorder: map version (\d+)"}
GRID_PATTERN = r"planner: risk grid of map version (\d+) (?:updated|built)"  # after the swap: the grid worker


def _loadavg() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


def _mem_available_mb() -> float:
    text = Path("/proc/meminfo").read_text()
    m = re.search(r"^MemAvailable:\s+(\d+) kB", text, re.MULTILINE)
    return round(int(m.group(1)) / 1024, 1) if m else float("nan")


def _pss_mb(pid: int) -> tuple[float, float] | None:
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    vals = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\w+):\s+(\d+) kB", text, re.MULTILINE)}
    return vals.get("Pss", 0) / 1024, vals.get("Rss", 0) / 1024


def _make_ply(path: Path, n: int) -> None:
    from shared.maps.ply import write_ply
    from shared.maps.splatmap import SplatMap

    rng = np.random.default_rng(0)
    side = max(4.0, (n / 2000) ** (1 / 3))  # ~2000 splats per m^3, away from the start point

    def f(*shape: int) -> np.ndarray:
        return rng.standard_normal(shape, dtype=np.float32)

    means = rng.uniform([-side, -side, 0], [side, side, side / 4], (n, 3)).astype(np.float32)
    means[np.linalg.norm(means[:, :2] - [-5, 0], axis=1) < 2.0, 2] += side  # a clear volume at the start
    m = SplatMap(means=means, quats=f(n, 4) + [2, 0, 0, 0], log_scales=f(n, 3) * 0.3 - 4.0,
                 opacity_logits=f(n), sh_dc=f(n, 3), sh_rest=f(n, 45) * 0.1)
    tmp = path.with_suffix(".tmp")
    write_ply(tmp, m)
    os.replace(tmp, path)


def _ply_read_s(path: Path) -> float:
    code = ("import time, sys; from shared.maps.ply import read_ply; t = time.perf_counter(); "
            f"m = read_ply({str(path)!r}); print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    return round(float(out.stdout.strip().splitlines()[-1]), 3)


def _graph_toml(log_dir: Path, alive_timeout_s: float) -> Path:
    text = (ROOT / "deploy" / "graph.toml").read_text()
    text = text.replace("[zenoh]\n", '[zenoh]\nauth = "off"\n', 1)
    # a big map on a small, loaded machine: the services that read it need longer to announce
    text = re.sub(r"^alive_timeout_s = [0-9.]+", lambda m: f"alive_timeout_s = {max(alive_timeout_s, 30.0):g}",
                  text, flags=re.MULTILINE)
    p = log_dir / "graph.bigmap.toml"
    p.write_text(text)
    return p


def _latest_versions(log_dir: Path) -> dict[str, int]:
    out = {}
    for name, pat in CONSUMERS.items():
        try:
            found = re.findall(pat, (log_dir / f"{name}.log").read_text(errors="replace"))
        except OSError:
            continue
        if found:
            out[name] = int(found[-1])
    return out


def _nearest_splats(maps: Path, k: int) -> np.ndarray:
    """Indices of the k splats nearest the median centre of the current map (read from the host's
    map file, memory-mapped)."""
    from shared.maps.mapfile import list_versions, open_mapfile

    _, m = open_mapfile(list_versions(maps)[-1][1], verify=False)
    mu = np.asarray(m.means, dtype=np.float64)
    c = np.median(mu, axis=0)
    d2 = ((mu - c) ** 2).sum(axis=1)
    return np.sort(np.argpartition(d2, k)[:k]).astype(np.int64)


def _switch(node: Any, log_dir: Path, idx: np.ndarray) -> dict[str, Any]:
    """One pos_var update of the splats `idx`; the time until every consumer logs its version."""
    (summary,) = node.get(node.keys.map_query, "map.query", {"op": "summary"}, timeout=10)
    v = int(summary["version"])
    rng = np.random.default_rng(v)
    t1 = time.monotonic()
    (r,) = node.get(node.keys.map_update, "map.update",
                    {"op": "pos_var", "base_version": v, "indices": idx,
                     "pos_var": rng.uniform(0.5e-4, 2e-4, len(idx))}, timeout=30)
    if not r.get("ok"):
        raise RuntimeError(f"map update refused: {r}")
    new = int(r["version"])
    reply_s = round(time.monotonic() - t1, 3)
    seen: dict[str, float] = {}
    grid_s: float | None = None
    while (len(seen) < len(CONSUMERS) or grid_s is None) and time.monotonic() - t1 < 60:
        for name, ver in _latest_versions(log_dir).items():
            if ver >= new and name not in seen:
                seen[name] = round(time.monotonic() - t1, 3)
        if grid_s is None and _grid_version(log_dir) >= new:
            grid_s = round(time.monotonic() - t1, 3)
        time.sleep(0.01)
    return {"version": new, "reply_s": reply_s, "seen": seen, "planner_grid_s": grid_s,
            "switch_s": max(seen.values()) if len(seen) == len(CONSUMERS) else None}


def _grid_version(log_dir: Path) -> int:
    """The newest map version the planner's risk grid was updated or built for (-1: none yet)."""
    try:
        found = re.findall(GRID_PATTERN, (log_dir / "planner.log").read_text(errors="replace"))
    except OSError:
        return -1
    return max((int(v) for v in found), default=-1)


def _switch_lines(log_dir: Path, version: int) -> dict[str, str]:
    """Each consumer's log line for `version` (what it kept or rebuilt, and how long it took)."""
    out = {}
    for name, pat in CONSUMERS.items():
        try:
            text = (log_dir / f"{name}.log").read_text(errors="replace")
        except OSError:
            continue
        for line in text.splitlines():
            m = re.search(pat, line)
            if m and int(m.group(1)) == version:
                out[name] = line.split(": ", 1)[-1][-160:]
    return out


def run_size(n: int, work: Path, settle_s: float, start_timeout_s: float,
             alive_timeout_s: float = 600.0) -> dict[str, Any]:
    from shared.wire.config import zenoh_config
    from shared.wire.keys import Keys
    from shared.wire.node import ServiceNode

    ply = work / f"bigmap_{n}.ply"
    if not ply.exists():
        t0 = time.perf_counter()
        _make_ply(ply, n)
        print(f"bigmap: wrote {ply} ({n} splats) in {time.perf_counter() - t0:.1f} s", flush=True)
    res: dict[str, Any] = {"splats": n, "ply_bytes": ply.stat().st_size, "loadavg_before": _loadavg(),
                           "mem_available_mb_before": _mem_available_mb()}
    res["ply_read_s"] = _ply_read_s(ply)
    log_dir = work / f"graph_{n}"
    if log_dir.exists():
        subprocess.run(["rm", "-rf", str(log_dir)], check=True)
    log_dir.mkdir(parents=True)
    toml = _graph_toml(log_dir, alive_timeout_s)
    cmd = [sys.executable, "-m", "deploy.supervisor", str(toml), "--log-dir", str(log_dir),
           "--set", "gateway_port=0", "--set", "scene=", "--set", f"ply={ply}"]
    out_path = log_dir / "supervisor.out"
    t0 = time.monotonic()
    with open(out_path, "w") as out:
        sup = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    try:
        router = None
        while time.monotonic() - t0 < start_timeout_s and sup.poll() is None:
            m = re.search(r"services alive \(router (tcp/[0-9.]+:[0-9]+)\)", out_path.read_text(errors="replace"))
            if m:
                router = m.group(1)
                break
            time.sleep(0.1)
        if router is None:
            raise RuntimeError(f"the graph did not come up in {start_timeout_s} s; see {log_dir}")
        res["graph_start_s"] = round(time.monotonic() - t0, 2)
        deadline = time.monotonic() + 120  # the consumers load their first version
        while len(_latest_versions(log_dir)) < len(CONSUMERS) and time.monotonic() < deadline:
            time.sleep(0.2)
        deadline = time.monotonic() + 300  # the planner's first risk grid (built once the robot is seen)
        while _grid_version(log_dir) < 1 and time.monotonic() < deadline:
            time.sleep(0.2)
        res["first_grid_s"] = round(time.monotonic() - t0, 2) if _grid_version(log_dir) >= 1 else None
        time.sleep(settle_s)
        state = json.loads((log_dir / "supervisor.state.json").read_text())
        pss: dict[str, float] = {}
        rss: dict[str, float] = {}
        for name, s in state["services"].items():
            got = _pss_mb(s["pid"]) if s.get("pid") else None
            if got is not None:
                pss[name], rss[name] = round(got[0], 1), round(got[1], 1)
        res["rss_by_service"] = dict(sorted(pss.items(), key=lambda kv: -kv[1]))
        res["rss_plain_by_service"] = dict(sorted(rss.items(), key=lambda kv: -kv[1]))
        res["total_rss_mb"] = round(sum(pss.values()), 1)
        res["total_plain_rss_mb"] = round(sum(rss.values()), 1)
        maps = log_dir / "maps"
        res["map_dir_mb"] = round(sum(p.stat().st_size for p in maps.glob("*.spm")) / 2**20, 1) if maps.is_dir() else 0
        with ServiceNode("bigmap", Keys("r0"), zenoh_config(connect=[router])) as node:
            local = _nearest_splats(maps, 1000)
            spread = np.arange(0, n, max(1, n // 1000))[:1000]
            for tag, idx in (("", local), ("_spread", spread)):
                sw = _switch(node, log_dir, idx)
                res[f"update_reply{tag}_s"] = sw["reply_s"]
                res[f"version_switch{tag}_by_service_s"] = sw["seen"]
                res[f"version_switch{tag}_s"] = sw["switch_s"]
                res[f"planner_grid_update{tag}_s"] = sw["planner_grid_s"]
                res[f"switch_log{tag}"] = _switch_lines(log_dir, sw["version"])
                time.sleep(settle_s)
    finally:
        sup.send_signal(signal.SIGINT)
        try:
            sup.wait(30)
        except subprocess.TimeoutExpired:
            sup.kill()
    res["loadavg_after"] = _loadavg()
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bigmap", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="500000,2000000,6000000")
    ap.add_argument("--work", default="/tmp/splatpilot-bigmap")
    ap.add_argument("--settle-s", type=float, default=10.0)
    ap.add_argument("--start-timeout-s", type=float, default=900.0)
    ap.add_argument("--alive-timeout-s", type=float, default=600.0,
                    help="every service's alive_timeout_s in the benchmark's graph (the supervisor kills a "
                         "service that has not announced by then)")
    ap.add_argument("--out", default=str(latest("bigmap")))
    ap.add_argument("--merge", action="store_true", help="keep the runs of other sizes already in --out")
    a = ap.parse_args(argv)
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    runs = []
    for n in (int(float(s)) for s in a.sizes.split(",")):
        r = run_size(n, work, a.settle_s, a.start_timeout_s, a.alive_timeout_s)
        print(json.dumps(r), flush=True)
        runs.append(r)
    keys = ("splats", "total_rss_mb", "rss_by_service", "graph_start_s", "version_switch_s", "ply_read_s",
            "version_switch_spread_s", "planner_grid_update_s", "planner_grid_update_spread_s", "first_grid_s",
            "loadavg_before", "loadavg_after")
    command = " ".join(["python -m benchmarks.bigmap", *(argv if argv is not None else sys.argv[1:])])
    doc: dict[str, Any] = {"benchmark": "bigmap", "cpus": os.cpu_count(), "command": command,
                           "summary": [{k: r.get(k) for k in keys} for r in runs], "runs": runs}
    if a.merge and Path(a.out).exists():  # keep the other sizes of an earlier run
        old = json.loads(Path(a.out).read_text())
        have = {r["splats"] for r in runs}
        keep = [r for r in old.get("runs", []) if r.get("splats") not in have]
        doc["runs"] = sorted(keep + runs, key=lambda r: r["splats"])
        doc["summary"] = [{k: r.get(k) for k in keys} for r in doc["runs"]]
        doc["command"] = f"{old.get('command', '?')}; then {doc['command']}"
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    archive_previous(Path(a.out))
    Path(a.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"bigmap: wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
