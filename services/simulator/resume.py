"""Whether a state file may be resumed (issue 33, item 3): the simulator is the robot, so a
restart resumes where it was, but only from a state it could have written itself, lately.

`check_resume(record, ...)` takes the newest intact record of the state file
(simulation.StateFile) and returns a `Resume`:
  - refused (start from the configured start, as if there were no file), with the reason, when
      the record is malformed (x not n finite numbers, t or t_wall not finite numbers),
      it is of another model, robot or map (the run's identity written beside the state),
      it was written more than CLOCK_SKEW_S in the future, or more than max_age_s ago,
      its position is outside the map's bounds (grown by bounds_margin()), or in contact
      (the ground-truth clearance of the robot ball, h_s, below 0: the simulator's own check);
  - accepted at rest (the position kept, the velocity set to 0: the robot holds there), with
      the reason, when its speed is above max_speed() or it could not brake to rest before
      contact (v^2 / (2 a_max) >= h_s);
  - accepted as written otherwise.
A state file stamped a year ahead, at 3 m/s (6x v_max), 0.6 m before a stone was resumed as it
was before this check: two contacts within 1.2 s, before the first command arrived.
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from shared.safety.contact import GroundTruthContact
from shared.safety.interfaces import RelativeDegree2

CLOCK_SKEW_S = 5.0  # a record stamped at most this far in the future is this host's own (clock steps)
BOUNDS_MARGIN_M = 1.0  # the map's splat bounds grown by at least this (and 10 % of the extent)
# The PD nominal clips each axis at v_max, so a 3-axis robot may fly sqrt(3) v_max; the filter
# only bends that command. A speed above SPEED_FACTOR * v_max is not a state of this robot.
SPEED_FACTOR = 1.25 * math.sqrt(3.0)


def max_speed(v_max: float) -> float:
    """The highest speed a resumed state may have [m/s]."""
    return SPEED_FACTOR * v_max


def map_id(source: Any) -> str | None:
    """A short identity of the ground-truth map's source (written beside the state), or None."""
    return None if source is None else f"{zlib.crc32(repr(source).encode()):08x}"


def bounds_margin(lo: np.ndarray, hi: np.ndarray) -> float:
    return max(BOUNDS_MARGIN_M, 0.1 * float(np.max(hi - lo)))


@dataclass(frozen=True)
class Resume:
    x: np.ndarray | None  # the state to start from; None: refused (start from the configured start)
    t: float
    collided: bool
    note: str | None  # why it was refused or changed; None: resumed as written


def _finite(rec: dict, key: str) -> float:
    v = rec.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{key}: expected a finite number, got {v!r}")
    return float(v)


def check_resume(rec: dict, x: np.ndarray, *, model: Any, robot: str, map_source: Any,
                 contact: GroundTruthContact | None, start: np.ndarray, v_max: float, a_max: float,
                 max_age_s: float, now: float | None = None) -> Resume:
    """Whether (and how) the record `rec` with state `x` (already n finite numbers) is resumed:
    see the module docstring. `start` is the configured start's position (always within bounds)."""
    now = time.time() if now is None else now
    try:
        t = _finite(rec, "t")
        t_wall = _finite(rec, "t_wall")
    except ValueError as e:
        return Resume(None, 0.0, False, str(e))
    for key, mine in (("robot", robot), ("map", map_id(map_source))):
        if key in rec and rec[key] != mine:
            return Resume(None, 0.0, False, f"{key} {rec[key]!r}, this run {mine!r}")
    age = now - t_wall
    if age < -CLOCK_SKEW_S:
        return Resume(None, 0.0, False, f"written {-age:.0f} s in the future (t_wall {t_wall:.0f}, now {now:.0f})")
    if age > max_age_s:
        return Resume(None, 0.0, False, f"written {age:.0f} s ago, more than the {max_age_s:g} s a resume may be old")
    p = np.asarray(model.position(x), dtype=np.float64)
    clearance = math.inf
    if contact is not None:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in contact.map.bounds())
        m = bounds_margin(lo, hi)
        lo, hi = np.minimum(lo - m, start), np.maximum(hi + m, start)
        if np.any(p < lo) or np.any(p > hi):
            return Resume(None, 0.0, False, f"position {np.round(p, 3).tolist()} outside the map's bounds "
                                             f"{np.round(lo, 2).tolist()}..{np.round(hi, 2).tolist()}")
        clearance = float(contact.clearance(p)[0])
        if clearance < 0.0:
            return Resume(None, 0.0, False, f"position {np.round(p, 3).tolist()} in contact (h_s {clearance:.3f} m)")
    collided = bool(rec.get("collided"))
    if model.position_relative_degree != 2:
        return Resume(x, t, collided, None)
    m2 = cast(RelativeDegree2, model)
    speed = float(np.linalg.norm(m2.position_velocity(x)))
    note = None
    if speed > max_speed(v_max):
        note = f"speed {speed:.2f} m/s above the limit {max_speed(v_max):.2f} m/s: resumed at rest"
    elif speed * speed / (2.0 * a_max) >= clearance:
        note = (f"speed {speed:.2f} m/s cannot brake to rest within the clearance {clearance:.3f} m "
                f"(a_max {a_max:g} m/s^2): resumed at rest")
    if note is not None:
        return Resume(np.asarray(m2.stopped(x), dtype=np.float64), t, collided, note)
    return Resume(x, t, collided, None)
