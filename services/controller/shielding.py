"""The tick-to-tick backup shield in the split loop (issue 29): the controller's half.

The safety service says per state whether the shield could replace any input of the box
(safety.terms `shield`: "clear" or "check", shared.safety.backup_shield.shield_clear). On "check"
the controller runs the exact shield (shared.safety.backup_shield.shield) on its QP answer, with
the barrier of the SAME map version and parameters as the terms: it follows the map store's
versions as the safety service does (the version's file is memory-mapped from the host's map
directory, the index structure shared: a second reader is cheap). Without that barrier (not loaded
yet, another version, a load that failed) a "check" brakes: the unchecked answer is never flown.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import cast

import numpy as np

from services.common import background_thread
from shared.maps.mapfile import default_map_dir
from shared.params import Params
from shared.safety.backup_shield import SHIELD_MODES, shield
from shared.safety.barrier import SafetyBarrier
from shared.safety.interfaces import RelativeDegree2, RobotModel
from shared.safety.spatial_index import SpatialIndex, shared_index
from shared.wire.keys import Keys
from shared.wire.mapwire import fetch_map
from shared.wire.node import ServiceNode, run_on_event

log = logging.getLogger("splatpilot.controller")
MAP_RETRY_S = 1.0  # a map that could not be fetched is asked for again after this


class ShieldMap:
    """The current map version's index, and a barrier over it per parameter set (the shield's)."""

    def __init__(self, node: ServiceNode | None, keys: Keys | None, timeout: float = 30.0) -> None:
        self.node, self.keys, self.timeout = node, keys, timeout
        self._map: tuple[int, SpatialIndex] | None = None  # (version, its index): swapped in whole
        # barriers of the current index by barrier settings (eps, beta, r_v, barrier_tol): a params
        # change in flight keeps the old version's barrier beside the new one's (the terms name theirs)
        self._barriers: tuple[SpatialIndex, dict[tuple[float, ...], SafetyBarrier]] | None = None
        self._event = threading.Event()
        self._event.set()  # the first load
        self.loads = 0

    @property
    def version(self) -> int | None:
        cur = self._map
        return None if cur is None else cur[0]

    def use(self, version: int, index: SpatialIndex | None) -> None:
        """Take `index` as map version `version` (None: no map); one assignment, never half-applied."""
        self._map = None if index is None else (version, index)

    def load(self) -> None:
        assert self.node is not None and self.keys is not None
        version, splat_map = fetch_map(self.node, self.keys, timeout=self.timeout)
        cur = self._map
        if cur is not None and cur[0] == version:  # a notice of the version this load had already fetched
            return
        index = cur[1].updated(splat_map) if cur is not None else shared_index(splat_map, default_map_dir())
        prm = Params()
        barrier = SafetyBarrier.from_index(index, prm.eps, prm.beta, prm.r_v, prm.barrier_tol)
        barrier.warm_up()  # the kernels compiled here (numba), before the tick can use this version
        self._barriers = (index, {_settings(prm): barrier})
        self.use(version, index)
        self.loads += 1
        log.info("controller: shield map version %d, %d splats", version, len(splat_map))

    def on_map_version(self, body: dict) -> None:
        v = body.get("version")
        if isinstance(v, int) and not isinstance(v, bool) and v != self.version:
            self._event.set()

    def follow(self, stop: threading.Event) -> None:
        """The loader thread: loads on each new version notice; a failed load is retried every
        MAP_RETRY_S (a "check" brakes meanwhile); a notice during a load makes it load again."""
        background_thread()  # loading a map never holds a CPU against the tick
        run_on_event(self._event, stop, self.load,
                     lambda: f"controller: shield map load failed; keeping version {self.version}", log,
                     retry_s=MAP_RETRY_S)

    def barrier_for(self, version: int, params: Params) -> SafetyBarrier | None:
        """The barrier of map `version` with `params`' barrier settings; None without that version.
        A barrier for settings not seen yet is made here, on the tick: it is a view of the shared
        index (about 20 us on the donut; the kernels were compiled by `load`)."""
        cur = self._map
        if cur is None or cur[0] != version:
            return None
        index = cur[1]
        cached = self._barriers
        if cached is None or cached[0] is not index:
            cached = self._barriers = (index, {})
        key = _settings(params)
        b = cached[1].get(key)
        if b is None:
            if len(cached[1]) >= 4:  # the settings of the last few params versions, no more
                cached[1].pop(next(iter(cached[1])))
            b = cached[1][key] = SafetyBarrier.from_index(index, params.eps, params.beta, params.r_v,
                                                          params.barrier_tol)
        return b


def _settings(params: Params) -> tuple[float, ...]:
    return (params.eps, params.beta, params.r_v, params.barrier_tol)


def _number(v: object) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v)


BarrierOf = Callable[[int, Params], "SafetyBarrier | None"]  # (map version, params) -> that version's barrier
ParamsOf = Callable[[object], "Params | None"]  # a params version (as the terms give it) -> its Params, if known


def _within(u: list[float], lo: list[float], hi: list[float]) -> bool:
    """lo - 1e-9 <= u <= hi + 1e-9 componentwise (a NaN is outside), on floats: this runs every tick."""
    return len(u) == len(lo) == len(hi) and all(
        lo_i - 1e-9 <= u_i <= hi_i + 1e-9 for u_i, lo_i, hi_i in zip(u, lo, hi, strict=True))


def shield_step(model: RobotModel, x: np.ndarray, u: np.ndarray, status: str, terms: dict, params: Params,
                params_of: ParamsOf, barrier_of: BarrierOf | None,
                absent: str = "check") -> tuple[np.ndarray, str, bool, bool]:
    """(u to command, status, whether the shield braked, whether it checked) for the QP's answer u.

    Runs the exact shield when the terms say "check" (or say nothing of it in a backup mode and
    `absent` is "check": the safety services always send it, so a sender that does not know the
    field is not taken as clear). The check uses the parameters the terms were computed with
    (`params_of` their params_version: h_bk and h_cert are that version's), so a params change in
    flight is checked, not braked for. Brakes (with `params`, the controller's own) as
    "brake_shield_unchecked" when it cannot: that params version not known here, no barrier of
    the terms' map version, or h_bk / h_cert malformed. A "clear" answer outside the box is checked too."""
    mode = terms.get("safety_mode")
    if status != "ok" or model.position_relative_degree != 2 or mode not in SHIELD_MODES:
        return u, status, False, False
    tp = params_of(terms.get("params_version"))
    if tp is None:
        return model.brake(x, params), "brake_shield_unchecked", False, False
    lo, hi = model.u_bounds(tp)
    flag = terms.get("shield", absent)
    if flag == "clear" and _within(u.tolist(), lo.tolist(), hi.tolist()):
        return u, status, False, False
    h_bk, h_cert, version = _number(terms.get("h_bk")), _number(terms.get("h_cert")), terms.get("map_version")
    ok_version = isinstance(version, int) and not isinstance(version, bool)
    barrier = barrier_of(int(cast(int, version)), tp) if barrier_of is not None and ok_version else None
    if h_bk is None or h_cert is None or barrier is None:
        return model.brake(x, params), "brake_shield_unchecked", False, False
    hold = _number(terms.get("hold_s"))  # the simulator's period the safety service bounded the check for
    dt = hold if hold is not None and 1e-4 <= hold <= 1.0 else 1.0 / tp.control_hz
    u_out, braked, _ = shield(cast(RelativeDegree2, model), x, u, h_bk, h_cert, barrier, tp, dt)
    return np.asarray(u_out, dtype=np.float64), status, braked, True
