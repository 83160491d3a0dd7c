"""The red team's storm, through the whole graph (issue 33 item 4): the real supervisor, router and
services on the tiny scene. 182 authorised PATCH /params (most refused with 429 and Retry-After)
interleaved with goals at (+-1e6, +-1e6, +-1e6) (refused at submission, 422 naming the map's
bounds); then a normal goal is accepted at once and reached within its usual time, and the
planner's heartbeat never went stale."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import httpx

from tests.graph_helpers import TOKEN, running_graph
from tests.helpers_proc import wait_until

START = "-1.2,0.0,0.6"
GOAL = [-0.85, 0.85, 0.6]  # along the tiny scene's free start circle (tests/deploy/test_graph.py)
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def test_storm_of_params_and_far_goals_then_a_goal_is_reached(tmp_path: Path) -> None:
    with running_graph(tmp_path, "scene=tiny", f"start={START}", alive_timeout=120) as g, \
            httpx.Client(base_url=g["base"], headers=AUTH, timeout=30) as http:
        wait_until(lambda: "planner" in http.get("/health").json()["heartbeats"], 30, "the planner's heartbeat")
        codes: list[int] = []
        far_codes: list[int] = []
        worst_age = 0.0
        corners = itertools.cycle(itertools.product((-1e6, 1e6), repeat=3))
        t0 = time.monotonic()
        for i in range(182):
            r = http.patch("/params", json={"r_v": 0.10 + 0.0005 * (i % 40)})
            codes.append(r.status_code)
            if r.status_code == 429:
                assert int(r.headers["Retry-After"]) >= 1, r.headers
            if i % 6 == 0:
                t = time.monotonic()
                r = http.post("/goals", json={"position": list(next(corners)), "tolerance": 0.2})
                far_codes.append(r.status_code)
                assert r.status_code == 422 and "bounds_min" in r.json()["detail"][0], r.text
                assert time.monotonic() - t < 2.0  # refused at submission, not after the planner's timeout
            if i % 20 == 0:
                hb = http.get("/health").json()["heartbeats"]["planner"]
                worst_age = max(worst_age, hb["heartbeat_age_s"])
        storm_s = time.monotonic() - t0
        accepted = codes.count(200)
        assert accepted >= 10 and codes.count(429) == len(codes) - accepted, codes  # the burst, then the rate
        assert accepted <= 10 + storm_s * 1.0 + 2, (accepted, storm_s)
        assert far_codes and set(far_codes) == {422}
        t = time.monotonic()
        r = http.post("/goals", json={"position": GOAL, "tolerance": 0.2})
        assert r.status_code == 201 and r.json()["status"] == "active", r.text
        accepted_s = time.monotonic() - t
        gid = r.json()["id"]
        status = wait_until(lambda: (s := http.get(f"/goals/{gid}").json())["status"] not in ("active", "planning")
                            and s, 40, "the goal finished")
        assert status["status"] == "reached", status
        health = http.get("/health").json()
        assert "planner" not in health["stalled"] and worst_age < 1.0, (health["stalled"], worst_age)
        assert health["heartbeats"]["planner"]["heartbeat_age_s"] < 1.0
        assert not any(x["status"] == "aborted" for x in http.get("/goals").json())
        print(f"storm: {len(codes)} PATCH in {storm_s:.1f} s, {accepted} accepted; goal accepted in "
              f"{accepted_s:.2f} s, reached {time.monotonic() - t:.1f} s after it was posted")
