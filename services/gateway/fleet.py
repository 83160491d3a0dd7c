"""The gateway's view of a fleet (issue 18): every robot by id, its latest state and its goals.

With `--robots r0,r1,...` the gateway subscribes `<prefix>/<id>/sim/state` and
`<prefix>/<id>/ctrl/goal_status` of each robot and routes_fleet serves
`GET /robots`, `POST /robots/{id}/goals` (forwarded to `<prefix>/<id>/ctrl/goal`),
`GET /robots/{id}/goals`, `GET /robots/{id}/goals/{goal_id}` and `DELETE` of one.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import numpy as np

from shared.wire.keys import Keys
from shared.wire.node import ServiceNode

MAX_GOALS_PER_ROBOT = 200


class FleetView:
    def __init__(self, robots: tuple[str, ...], prefix: str) -> None:
        self.keys = {r: Keys(r, prefix) for r in robots}
        self._lock = threading.Lock()
        self.states: dict[str, dict[str, Any]] = {}
        self.goals: dict[str, collections.OrderedDict[str, dict[str, Any]]] = {
            r: collections.OrderedDict() for r in robots}

    def start(self, node: ServiceNode) -> None:
        for r, k in self.keys.items():
            node.subscribe(k.sim_state_slow, "sim.state", lambda b, r=r: self.on_state(r, b))  # ~20 Hz
            node.subscribe(k.ctrl_goal_status, "ctrl.goal_status", lambda b, r=r: self.on_goal_status(r, b))

    def on_state(self, robot: str, body: dict[str, Any]) -> None:
        x = np.asarray(body["x"], dtype=np.float64)
        rec = {"stamp": int(body["stamp"]), "t": float(body.get("t", 0.0)), "position": x[0:3].tolist(),
               "velocity": x[3:6].tolist() if x.size >= 6 else None, "received": time.time()}
        with self._lock:
            self.states[robot] = rec

    def on_goal_status(self, robot: str, body: dict[str, Any]) -> None:
        gid = str(body["id"])
        with self._lock:
            table = self.goals[robot]
            rec = table.get(gid)
            if rec is None:
                return  # not one of ours (set before this gateway started): listed once re-sent with a position
            rec.update(status=str(body["status"]), reason=str(body.get("reason", "")), updated=time.time())

    def add_goal(self, robot: str, gid: str, position: list[float], tolerance: float) -> dict[str, Any]:
        rec = {"id": gid, "robot": robot, "position": position, "tolerance": tolerance, "status": "submitted",
               "reason": "", "created": time.time(), "updated": time.time()}
        with self._lock:
            table = self.goals[robot]
            table[gid] = rec
            while len(table) > MAX_GOALS_PER_ROBOT:
                table.popitem(last=False)
        return rec

    def set_status(self, robot: str, gid: str, status: str, reason: str = "") -> None:
        with self._lock:
            rec = self.goals[robot].get(gid)
            if rec is not None:
                rec.update(status=status, reason=reason, updated=time.time())

    def drop_goal(self, robot: str, gid: str) -> None:
        with self._lock:
            self.goals[robot].pop(gid, None)

    def goal(self, robot: str, gid: str) -> dict[str, Any] | None:
        with self._lock:
            rec = self.goals[robot].get(gid)
            return dict(rec) if rec is not None else None

    def robot_goals(self, robot: str) -> list[dict[str, Any]]:
        with self._lock:
            return [dict(g) for g in self.goals[robot].values()]

    def robots(self) -> list[dict[str, Any]]:
        now = time.time()
        with self._lock:
            out = []
            for r in self.keys:
                st = self.states.get(r)
                last = next(reversed(self.goals[r].values()), None)
                out.append({"id": r, "state": st, "state_age_s": None if st is None else now - st["received"],
                            "goal": dict(last) if last else None})
            return out
