"""The simulator: integrates the robot model at a fixed rate and checks ground-truth contact.

    python -m services.simulator --scene tiny --model double_integrator --position 0,0,0.6

Each tick (period dt = 1 / rate_hz, deadlines on time.perf_counter so the rate does not
drift) it
  1. publishes `keys.sim_state` (kind "sim.state"), the state x_k with stamp = seq = k (and the
     same message on `keys.sim_state_slow` once per 1/monitor_hz slot, for the services
     off the loop):
       {stamp, seq, t, t_wall, x f8[n], model, position [3], heading [3] | None, paused,
        collided, u f8[m] (the input that led to this state), cmd_stamp (stamp of the
        command applied, or None), braking (no fresh command: brake input used)}
  2. waits for the next deadline (commands answering x_k arrive meanwhile),
  3. applies the latest command from `keys.ctrl_cmd` (kind "ctrl.cmd" {stamp, u, status})
     for one dt with model.step; a brake command (status "brake*": the controller's fail-safe)
     is carried out here, on the current state every tick, like a stale command (so braking
     never lags behind the state the command was computed for: speed non-increasing, at most
     a_max); a command older than command_hold_s (command_max_age_s, at most
     command_hold_periods = 2.5 periods; wall clock since
     it was received), or none at all, means brake: the double integrator decelerates at
     a_max against its velocity (model.brake; it never overshoots through zero, and once
     the speed is below rest_speed the velocity is set to exactly 0), the unicycle stops,
  4. computes the clearance of the robot ball (radius r_v) to the 1-sigma splat
     (exact, or a certified lower bound while it has moved less than half the last exact clearance)
     ellipsoids (shared.safety.contact.GroundTruthContact); on entering contact it publishes
     `keys.sim_collision` (kind "sim.collision") {stamp, t, position, clearance, splat}
     and sets `collided` (sticky until reset). The exact checks run off the tick, on the
     contact thread (Simulation.start_contact_checker): every position the bound cannot clear
     is checked, in order, and a contact is reported with the stamp of the tick where it
     happened, a few ms late (`collided` appears in a later state, <= CONTACT_LAG_MAX ticks).
With obs_hz > 0 an observer thread renders the ground-truth map from the robot camera
(shared.perception.camera.Camera.looking(position, yaw), 64x48, 60 deg; yaw = the heading, or the
configured heading for a model without one) at obs_hz and publishes `keys.sim_observation`
(kind "sim.observation") {stamp (the sim.state seq it saw), t, pose {position [3], yaw},
rgb f4[48, 64, 3], depth f4[48, 64] (expected depth, 0 where nothing), width, height,
fov_x_deg, render_ms}. Rendering runs beside the tick loop, never in it.
While paused, states keep coming (seq increases, paused=True) but nothing moves and t stops.

Queryable `keys.sim_control` (kind "sim.control"), by "op":
  reset {x?: f8[n] | position?: [3], heading?: rad}  back to x (default: the initial state);
        t = 0, collided cleared, pending command dropped (seq keeps increasing)
  pause | resume | status
  latency  -> {"ok": True, "edges_ms": f8[B+1], "counts": i8[B], "n": int}: the command latency
        histogram since start (state t_wall -> receipt of the first command answering it, both
        this host's time.time()); a benchmark diffs two readings (benchmarks/loop.py)
Queryable `keys.sim_status` (kind "sim.status"): the read-only ops status and latency, for
operators and tools (the ACL lets the operator identity ask it, never sim/control).
  -> {"ok": True, <status>}: seq, t, x, position, heading, model, paused, collided, ticks,
     missed_ticks (deadline overruns), collisions, commands, bad_commands, stale_ticks,
     clearance, rate_hz.
A ctrl.cmd whose u is not m finite numbers is dropped and counted (bad_commands).
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import secrets
import signal
import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from services.common import ConfigError, background_thread, settle_heap
from shared.maps.source import MapSource, load_map
from shared.maps.splatmap import SplatMap
from shared.params import Params
from shared.safety.contact import GroundTruthContact
from shared.safety.dynamics import MODELS, make_model
from shared.safety.ellipsoid import DEFAULT_K_SIGMA
from shared.safety.interfaces import RelativeDegree2
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import MONITOR_HZ, Decimator, ServiceNode

log = logging.getLogger("splatpilot.simulator")

SERVICE_NAME = "simulator"
# Positions the contact checker may have unchecked before a tick waits for it: at 500 Hz,
# 0.2 s of motion (the checker reports a contact at most that late; it never skips one)
CONTACT_LAG_MAX = 100
STALE_RUN_LOGGED = 3  # a run of stale ticks this long (or longer) is an outage, logged after it ends,
STALE_LOG_EVERY_S = 1.0  # by the outage logger thread, at most one line per second (the tick only counts)
_P = Params()


@dataclass(frozen=True)
class SimulatorConfig:
    model: str = "double_integrator"
    height: float = 0.5  # unicycle sensing height [m]
    position: tuple[float, float, float] = (0.0, 0.0, 0.5)
    heading: float = 0.0  # unicycle heading [rad]
    x0: tuple[float, ...] | None = None  # full initial state (overrides position/heading)
    rate_hz: float = _P.control_hz
    map: MapSource | None = None  # ground truth; None: no contact checks
    r_v: float = _P.r_v  # robot ball radius for contact [m]
    k_sigma: float = DEFAULT_K_SIGMA
    command_max_age_s: float = _P.command_max_age_s
    # a command is held at most this many periods (then the robot brakes): the safety row
    # covers one zero-order-hold period within h_margin; a command computed for x_k and held
    # for 0.2 s (10 periods at 50 Hz) on a busy machine let a fleet robot graze floaters
    command_hold_periods: float = 2.5
    a_max: float = _P.a_max  # braking deceleration [m/s^2]
    u_max_accel: float = _P.u_max_accel
    rest_speed: float = 1e-3  # braking below this speed [m/s] ends at rest (v = 0 exactly)
    realtime: bool = True
    max_ticks: int | None = None  # stop after this many ticks (None: run until stopped)
    obs_hz: float = 0.0  # ground-truth observation rate [Hz]; 0: no observations
    obs_width: int = 64
    obs_height: int = 48
    obs_fov_x_deg: float = 60.0
    robot: str = "r0"
    prefix: str = "splatpilot"
    connect: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    zenoh_config_file: str | None = None
    state_file: str | None = None  # the last published state (StateFile: two checksummed slots); resumed at start
    monitor_hz: float = MONITOR_HZ  # states also copied to sim/state_slow once per 1/hz slot (0: none)

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model: expected one of {sorted(MODELS)}, got {self.model!r}")
        if not (math.isfinite(self.rate_hz) and 0 < self.rate_hz <= 10_000):
            raise ValueError(f"rate_hz: expected a number in (0, 10000], got {self.rate_hz}")
        if not (math.isfinite(self.r_v) and self.r_v >= 0):
            raise ValueError(f"r_v: expected a number >= 0, got {self.r_v}")
        if not self.monitor_hz >= 0:
            raise ValueError(f"monitor_hz: expected a number >= 0, got {self.monitor_hz}")
        if not (math.isfinite(self.rest_speed) and self.rest_speed >= 0):
            raise ValueError(f"rest_speed: expected a number >= 0, got {self.rest_speed}")
        if not (math.isfinite(self.command_max_age_s) and self.command_max_age_s > 0):
            raise ValueError(f"command_max_age_s: expected a positive number, got {self.command_max_age_s}")
        if not (math.isfinite(self.command_hold_periods) and self.command_hold_periods >= 1):
            raise ValueError(f"command_hold_periods: expected a number >= 1, got {self.command_hold_periods}")
        if len(self.position) != 3 or not all(math.isfinite(v) for v in self.position):
            raise ValueError(f"position: expected 3 finite numbers, got {list(self.position)}")
        if not (math.isfinite(self.obs_hz) and 0 <= self.obs_hz <= 100):
            raise ValueError(f"obs_hz: expected a number in [0, 100], got {self.obs_hz}")
        if self.max_ticks is not None and self.max_ticks < 0:
            raise ValueError(f"max_ticks: expected >= 0, got {self.max_ticks}")
        self.params()  # validates a_max, u_max_accel

    def command_hold_s(self) -> float:
        """How long a command is applied at most: command_max_age_s, and no more than
        command_hold_periods periods."""
        return min(self.command_max_age_s, self.command_hold_periods / self.rate_hz)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def params(self) -> Params:
        return Params(a_max=self.a_max, u_max_accel=self.u_max_accel, r_v=self.r_v,
                      command_max_age_s=self.command_max_age_s)

    def make_model(self):
        return make_model(self.model, height=self.height)


def _vector(value, n: int, name: str) -> np.ndarray:
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ValueError(f"{name}: expected numbers, got dtype {value.dtype}")
        a = value.astype(np.float64)
    elif isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                  for v in value):
        a = np.asarray(value, dtype=np.float64)
    else:
        raise ValueError(f"{name}: expected {n} numbers, got {type(value).__name__}")
    if a.shape != (n,):
        raise ValueError(f"{name}: expected {n} numbers, got shape {list(a.shape)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: expected finite numbers")
    return a


class StateFile:
    """The last published state on disk, cheap enough for every tick and never read torn.

    Two fixed slots of SLOT bytes; write n goes to slot n % 2 with one pwrite (no rename, no
    fsync: a kill -9 keeps the page cache; the file only has to outlive the process):
        magic "SPST" | n u8 | length u4 | crc32 u4 | JSON record, zero-padded
    n counts writes across restarts (it goes on from the file's newest), so a reader takes
    the intact slot (magic, length, crc) with the higher n, and a write torn by a crash
    leaves the previous one. (Was: a JSON file replaced by rename
    every tick, a third of the simulator's busy time at 200 Hz in py-spy.)"""

    SLOT = 1024
    MAGIC = b"SPST"
    _HEAD = struct.Struct("<4sQII")

    def __init__(self, path: str) -> None:
        newest = self._newest(path)
        self.n = 0 if newest is None else newest[0]
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        if os.fstat(self.fd).st_size < 2 * self.SLOT:
            os.ftruncate(self.fd, 2 * self.SLOT)

    def write(self, rec: dict) -> None:
        data = json.dumps(rec, separators=(",", ":")).encode()
        if len(data) > self.SLOT - self._HEAD.size:
            raise ValueError(f"state record of {len(data)} B does not fit a {self.SLOT} B slot")
        self.n += 1
        block = self._HEAD.pack(self.MAGIC, self.n, len(data), zlib.crc32(data)) + data
        os.pwrite(self.fd, block.ljust(self.SLOT, b"\0"), (self.n % 2) * self.SLOT)

    @classmethod
    def read(cls, path: str) -> dict | None:
        """The newest intact record, or None (no file, or no intact slot)."""
        newest = cls._newest(path)
        return None if newest is None else newest[1]

    @classmethod
    def _newest(cls, path: str) -> tuple[int, dict] | None:
        try:
            with open(path, "rb") as f:
                raw = f.read(2 * cls.SLOT)
        except FileNotFoundError:
            return None
        best: tuple[int, dict] | None = None
        for i in range(2):
            slot = raw[i * cls.SLOT:(i + 1) * cls.SLOT]
            if len(slot) < cls._HEAD.size:
                continue
            magic, seq, n, crc = cls._HEAD.unpack_from(slot)
            data = slot[cls._HEAD.size:cls._HEAD.size + n]
            if magic != cls.MAGIC or len(data) != n or zlib.crc32(data) != crc:
                continue
            try:
                rec = json.loads(data)
            except ValueError:
                continue
            if isinstance(rec, dict) and (best is None or seq > best[0]):
                best = (seq, rec)
        return best


class CommandLatency:
    """The loop's latency as the robot sees it: state published (t_wall) -> the first command
    answering that state received. A histogram (10 us bins below 5 ms, 0.1 ms to 50 ms, 5 ms
    to 1 s, then overflow), so a 10-minute run costs no memory; stamps of the last RING states."""

    RING = 1024
    EDGES_MS = np.concatenate([np.arange(0.0, 5.0, 0.01), np.arange(5.0, 50.0, 0.1),
                               np.arange(50.0, 1000.0 + 1e-9, 5.0), [1e9]])

    def __init__(self) -> None:
        self._stamp = np.full(self.RING, -1, dtype=np.int64)
        self._t_wall = np.zeros(self.RING)
        self.counts = np.zeros(len(self.EDGES_MS) - 1, dtype=np.int64)
        # the command's own hop: its t_wall (the controller's time.time() before the put) -> receipt
        self.hop_counts = np.zeros(len(self.EDGES_MS) - 1, dtype=np.int64)
        self.n = 0

    def published(self, stamp: int, t_wall: float) -> None:
        i = stamp % self.RING
        self._stamp[i], self._t_wall[i] = stamp, t_wall

    def answered(self, stamp: int, t_recv: float, t_sent: object = None) -> None:
        """t_sent: the command's t_wall as it came (checked here: a stranger's field)."""
        i = stamp % self.RING
        if self._stamp[i] != stamp:
            return  # older than the ring: not counted (it is an old_command anyway)
        self._stamp[i] = -1  # only the first command answering a state
        self.n += _count(self.counts, (t_recv - self._t_wall[i]) * 1e3)
        if isinstance(t_sent, (int, float)) and not isinstance(t_sent, bool) and math.isfinite(t_sent):
            _count(self.hop_counts, (t_recv - float(t_sent)) * 1e3)


def _count(counts: np.ndarray, ms: float) -> int:
    """Add ms to a histogram on CommandLatency.EDGES_MS; returns 1."""
    k = int(np.searchsorted(CommandLatency.EDGES_MS, max(ms, 0.0), side="right")) - 1
    counts[min(k, len(counts) - 1)] += 1
    return 1


def _below_the_tick() -> None:
    """Run the calling thread one SCHED_FIFO priority below the one it inherited from the tick's
    thread (a no-op at normal scheduling). At the tick's own priority an exact contact check held
    a CPU the waking tick needed; at normal priority it was preempted while holding the GIL the
    tick needed, which was worse (docs/loop.md, round 4). One below: the tick preempts it, nothing
    else of the loop does."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            prio = os.sched_getparam(0).sched_priority
            if prio > 1:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio - 1))
    except (OSError, AttributeError) as e:  # AttributeError: no sched_* on this platform
        log.warning("simulator: contact thread priority unchanged: %s", e)


class TickTimes:
    """Where a tick's period goes, for the latency benchmark (histograms as CommandLatency's):
    busy = the simulator's own work per tick (publish the state, persist it, integrate, bound
    the contact), late = how long after its deadline the tick's thread woke (the OS's share).
    `stalls`: the latest wake-ups late by, and overruns of, STALL_NOTED_MS or more, with their
    wall-clock time (t_wall, "late" | "overrun", ms), so that a benchmark can set them beside
    what the machine did then (its steal time)."""

    STALL_NOTED_MS = 4.0
    STALLS_KEPT = 64

    def __init__(self) -> None:
        self.busy = np.zeros(len(CommandLatency.EDGES_MS) - 1, dtype=np.int64)
        self.late = np.zeros(len(CommandLatency.EDGES_MS) - 1, dtype=np.int64)
        self.stalls: collections.deque[tuple[float, str, float]] = collections.deque(maxlen=self.STALLS_KEPT)
        # the contact thread's exact checks (t_wall at the start, ms): which of them ran during a stall
        self.checks: collections.deque[tuple[float, float]] = collections.deque(maxlen=4 * self.STALLS_KEPT)

    def note(self, kind: str, ms: float) -> None:
        if ms >= self.STALL_NOTED_MS:
            self.stalls.append((time.time(), kind, round(ms, 3)))


class Simulation:
    """The simulated robot (no transport; thread-safe). `tick()` advances one dt."""

    def __init__(self, config: SimulatorConfig, ground_truth: SplatMap | None) -> None:
        self.config = config
        self.model = config.make_model()
        self.params = config.params()
        self.dt = config.dt
        self.contact = GroundTruthContact(ground_truth, config.r_v, config.k_sigma) \
            if ground_truth is not None and len(ground_truth) else None
        self.x_init = (_vector(list(config.x0), self.model.n, "x0") if config.x0 is not None
                       else self.model.state_from(np.asarray(config.position, dtype=np.float64), config.heading))
        self._lock = threading.Lock()
        self.x = self.x_init.copy()
        self.t = 0.0
        self.seq = 0
        self.paused = False
        self.collided = False
        self.in_contact = False
        self.clearance: float | None = None
        self.u = np.zeros(self.model.m)
        self.cmd_stamp: int | None = None
        self.braking = True
        self.ticks = 0
        self.missed_ticks = 0
        self.collisions = 0
        self.commands = 0
        self.bad_commands = 0
        self.stale_ticks = 0
        self.stale_run = 0  # consecutive stale ticks now (logged when the run ends: an outage's length)
        self.outages: list[tuple[int, int, int]] = []  # (stale ticks, command stamp, seq) not yet logged
        self.brake_ticks = 0  # ticks braking on a brake command
        self.resumed = False  # started from state_file
        self.clipped_commands = 0  # inputs outside the model's box, clipped to it (as an actuator does)
        self.old_commands = 0  # commands for an older state than the last applied one: ignored
        self._last_cmd_stamp: int | None = None
        self.wire_drops = lambda: 0  # commands dropped before set_command (main: the node's bad_messages)
        self.epoch = secrets.token_hex(4)  # this run's id: a restarted simulator's stamps start again at 0
        self._u_lo, self._u_hi = (np.asarray(b, dtype=np.float64) for b in self.model.u_bounds(self.params))
        self._cmd: tuple[np.ndarray, float, object, str] | None = None  # u, received (perf), stamp, status
        self._exact: tuple[np.ndarray, float, int] | None = None  # last exact clearance check
        # Off-tick contact checks (start_contact_checker): the ticks' positions the certified
        # bound could not clear, oldest first, as (seq, t, position); checked in order by a thread
        self._pending: collections.deque[tuple[int, float, np.ndarray]] | None = None
        self._pending_cv = threading.Condition(self._lock)
        self._on_contact: Callable[[dict], None] = lambda body: None
        self.contact_lag_max = 0  # the most positions ever waiting for the checker
        self.contact_waits = 0  # ticks that waited for the checker (it was CONTACT_LAG_MAX behind)
        self._checker_stop = threading.Event()
        self.latency = CommandLatency()
        self.tick_times = TickTimes()
        self._hold_s = config.command_hold_s()
        self._state_file: StateFile | None = None
        self._resume()
        self._update_clearance()

    # -- persistence (the simulator is the robot: a restart resumes where it was)
    def _resume(self) -> None:
        path = self.config.state_file
        if not path:
            return
        try:
            rec = StateFile.read(path)
            if rec is None:
                return
            if rec.get("model") != self.model.name:
                raise ValueError(f"model {rec.get('model')!r}, this run {self.model.name!r}")
            x = _vector(rec["x"], self.model.n, "x")
            t = float(rec.get("t", 0.0))
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("simulator: not resuming from %s: %s", path, e)
            return
        self.x, self.t, self.collided, self.resumed = x, t if math.isfinite(t) else 0.0, bool(rec.get("collided")), True
        log.info("simulator: resumed from %s at %s (t=%.2f s)", path, np.round(x, 3).tolist(), self.t)

    def save_state(self) -> None:
        """Write the current state to state_file (StateFile: one pwrite per tick, never half-read)."""
        path = self.config.state_file
        if not path:
            return
        with self._lock:
            rec = {"model": self.model.name, "x": self.x.tolist(), "t": self.t, "seq": self.seq,
                   "epoch": self.epoch, "collided": self.collided, "t_wall": time.time()}
        try:
            if self._state_file is None:
                self._state_file = StateFile(path)
            self._state_file.write(rec)
        except (OSError, ValueError) as e:
            log.warning("simulator: could not save the state to %s: %s", path, e)

    # -- inputs
    def set_command(self, body: dict, now: float | None = None) -> bool:
        """Take a ctrl.cmd body as the latest command; False (counted) if it is malformed
        (bad_commands: u not m finite numbers, stamp not an integer or for a state not yet
        published) or for an older state than the last applied command (old_commands).
        The input is clipped to the model's box (clipped_commands), as real actuators do."""
        try:
            u = _vector(body.get("u"), self.model.m, "u")
            stamp = body.get("stamp")
            if isinstance(stamp, bool) or not isinstance(stamp, int):
                raise ValueError(f"stamp: expected an integer, got {type(stamp).__name__}")
            if stamp < 0 or stamp > self.seq:
                raise ValueError(f"stamp {stamp}: not a published state (latest {self.seq})")
        except ValueError as e:
            with self._lock:
                self.bad_commands += 1
                n = self.bad_commands
            if n <= 3 or n % 100 == 0:
                log.warning("simulator: dropped command (%d so far): %s", n, e)
            return False
        received = time.perf_counter() if now is None else now
        clipped = np.clip(u, self._u_lo, self._u_hi)
        with self._lock:
            if self._last_cmd_stamp is not None and stamp < self._last_cmd_stamp:
                self.old_commands += 1
                return False
            if not np.array_equal(clipped, u):
                self.clipped_commands += 1
            self._last_cmd_stamp = stamp
            self.latency.answered(stamp, time.time(), body.get("t_wall"))
            self._cmd = (clipped, received, stamp, str(body.get("status", ""))[:64])
            self.commands += 1
        return True

    # -- stepping
    def _brake_input(self) -> tuple[np.ndarray, bool]:
        """(brake input, whether it stops the robot within this step)."""
        u = np.asarray(self.model.brake(self.x, self.params), dtype=np.float64)
        if self.model.position_relative_degree == 2:  # do not overshoot through zero velocity
            model2 = cast(RelativeDegree2, self.model)
            v = model2.position_velocity(self.x)
            a_f, A = model2.position_accel(self.x)
            if np.linalg.norm(A @ u + a_f) * self.dt + 1e-9 >= np.linalg.norm(v):  # (brake is 0 below 1e-9 m/s)
                # the input that stops it within this step (least squares on p'' = a + A u)
                return np.linalg.lstsq(A, -v / self.dt - a_f, rcond=None)[0], True
        return u, False

    def _update_clearance(self, exact: bool = True) -> tuple[float, int] | None:
        """Clearance of the robot ball; exact, or a certified lower bound between exact checks.

        The clearance is 1-Lipschitz in the position, so after moving d from the last exact
        check (clearance c0) it is >= c0 - d. While d < c0 / 2 that bound is positive and
        no contact is possible: the exact check (ms at 500K splats) is skipped.
        """
        if self.contact is None:
            return None
        p = np.asarray(self.model.position(self.x), dtype=np.float64)
        if not exact and self._exact is not None:
            p0, c0, i0 = self._exact
            moved = float(np.linalg.norm(p - p0))
            if c0 > 0.0 and moved < 0.5 * c0:
                self.clearance = c0 - moved
                return self.clearance, i0
        c, i = self.contact.clearance(p)
        self._exact = (p, c, i)
        self.clearance = c
        return c, i

    def _certified(self, p: np.ndarray) -> bool:
        """Whether the last exact check proves p clear (1-Lipschitz bound, see _update_clearance);
        sets the clearance to that bound when it does."""
        if self._exact is None:
            return False
        p0, c0, _ = self._exact
        moved = float(np.linalg.norm(p - p0))
        if c0 > 0.0 and moved < 0.5 * c0:
            self.clearance = c0 - moved
            return True
        return False

    def _contact_at(self, clearance: float, splat: int, seq: int, t: float, p: np.ndarray) -> dict | None:
        """Contact bookkeeping for the position of tick seq (ticks in order): the sim.collision
        body if the robot just came into contact there, else None."""
        touching = clearance < 0.0
        entered = touching and not self.in_contact
        self.in_contact = touching
        if not entered:
            return None
        self.collided = True
        self.collisions += 1
        return {"stamp": seq, "t": t, "position": p.tolist(), "clearance": clearance, "splat": splat}

    def start_contact_checker(self, on_contact: Callable[[dict], None], stop: threading.Event) -> threading.Thread:
        """Move the exact contact checks off the tick: ms at 500K splats (p99 tens of ms on a busy
        machine), longer than a period at 200-500 Hz. The tick still clears every position it can
        with the certified bound; the others are checked, in tick order and every one of them, by
        this thread, which reports a contact (on_contact(sim.collision body), stamped with the tick
        where it happened) a few ms late. Ground truth is never skipped: a tick waits while
        CONTACT_LAG_MAX positions are still unchecked. The thread inherits the process's
        priority (the robot's truth, not background work)."""
        with self._lock:
            self._pending, self._on_contact, self._checker_stop = collections.deque(), on_contact, stop
        thread = threading.Thread(target=self._check_contacts, args=(stop,), name="contact", daemon=True)
        thread.start()
        return thread

    def drain_contact_checks(self, timeout_s: float) -> bool:
        """Wait until the checker has checked every pending position (True), at most timeout_s."""
        end = time.monotonic() + timeout_s
        with self._pending_cv:
            while self._pending and (left := end - time.monotonic()) > 0:
                self._pending_cv.wait(left)
            return not self._pending

    def _check_contacts(self, stop: threading.Event) -> None:
        _below_the_tick()
        assert self.contact is not None and self._pending is not None
        while True:
            with self._pending_cv:
                while not self._pending and not stop.is_set():
                    self._pending_cv.wait(0.1)
                if stop.is_set():
                    return
                seq, t, p = self._pending[0]
                done = self._certified(p)  # an exact check meanwhile may clear it
            if not done:
                t_wall, t0 = time.time(), time.perf_counter()
                c, i = self.contact.clearance(p)  # the slow part, outside the lock
                check_ms = (time.perf_counter() - t0) * 1e3
            with self._pending_cv:
                if not done and check_ms >= 1.0:
                    self.tick_times.checks.append((t_wall, round(check_ms, 3)))
                self._pending.popleft()
                if not done:
                    self._exact, self.clearance = (p, c, i), c
                    hit = self._contact_at(c, i, seq, t, p)
                else:  # cleared by the bound: no contact there
                    hit, self.in_contact = None, False
                self._pending_cv.notify_all()
            if hit is not None:
                self._on_contact(hit)

    def tick(self, now: float | None = None) -> dict | None:
        """Advance one dt with the latest fresh command (or brake); return a sim.collision
        body if the robot just came into contact, else None (with the contact checker
        started, a contact is reported by it instead)."""
        now = time.perf_counter() if now is None else now
        with self._lock:
            self.ticks += 1
            self.seq += 1
            if self.paused:
                return None
            cmd = self._cmd
            stops = False
            fresh = cmd is not None and now - cmd[1] <= self._hold_s
            if cmd is not None and fresh and cmd[3].startswith("brake"):
                (u, stops), self.cmd_stamp, self.braking = self._brake_input(), cmd[2], True
                self.brake_ticks += 1
            elif cmd is not None and fresh:
                u, self.cmd_stamp, self.braking = cmd[0], cmd[2], False
            else:
                (u, stops), self.cmd_stamp, self.braking = self._brake_input(), None, True
                self.stale_ticks += 1
                self.stale_run += 1
            if fresh and self.stale_run:
                # an outage of the loop, as the robot saw it: counted here, written by log_outages
                if self.stale_run >= STALE_RUN_LOGGED and len(self.outages) < 64:
                    self.outages.append((self.stale_run, cmd[2], self.seq))
                self.stale_run = 0
            x = np.asarray(self.model.step(self.x, u, self.dt), dtype=np.float64)
            if self.braking and self.model.position_relative_degree == 2:
                model2 = cast(RelativeDegree2, self.model)
                if stops or np.linalg.norm(model2.position_velocity(x)) < self.config.rest_speed:
                    x = model2.stopped(x)  # at rest: a braking robot stops (model.brake alone only tends to 0)
            self.x = x
            self.u = u
            self.t += self.dt
            if self._pending is not None and self.contact is not None:
                p = np.asarray(self.model.position(self.x), dtype=np.float64)
                if not self._pending and self._certified(p):
                    self.in_contact = False
                    return None
                while len(self._pending) >= CONTACT_LAG_MAX and not self._checker_stop.is_set():  # never skip it
                    self.contact_waits += 1
                    self._pending_cv.wait(0.05)
                self._pending.append((self.seq, self.t, p))
                self.contact_lag_max = max(self.contact_lag_max, len(self._pending))
                self._pending_cv.notify_all()
                return None
            hit = self._update_clearance(exact=False)
            if hit is None:
                return None
            clearance, splat = hit
            return self._contact_at(clearance, splat, self.seq, self.t,
                                    np.asarray(self.model.position(self.x), dtype=np.float64))

    def state_body(self) -> dict:
        with self._lock:
            heading = self.model.heading(self.x)
            t_wall = time.time()
            self.latency.published(self.seq, t_wall)
            return {"stamp": self.seq, "seq": self.seq, "t": self.t, "t_wall": t_wall, "x": self.x.copy(),
                    "model": self.model.name, "position": self.model.position(self.x).tolist(),
                    "heading": None if heading is None else heading.tolist(), "paused": self.paused,
                    "collided": self.collided, "u": np.array(self.u, dtype=np.float64),
                    "cmd_stamp": self.cmd_stamp, "braking": self.braking, "epoch": self.epoch}

    # -- observations
    def camera_pose(self) -> tuple[int, float, np.ndarray, float]:
        """(seq, t, camera position [3], yaw) of the current state."""
        with self._lock:
            heading = self.model.heading(self.x)
            yaw = self.config.heading if heading is None else math.atan2(heading[1], heading[0])
            return self.seq, self.t, np.asarray(self.model.position(self.x), dtype=np.float64), float(yaw)

    # -- control
    def status(self) -> dict:
        with self._lock:
            heading = self.model.heading(self.x)
            return {"seq": self.seq, "t": self.t, "x": self.x.copy(), "model": self.model.name,
                    "position": self.model.position(self.x).tolist(),
                    "heading": None if heading is None else heading.tolist(),
                    "paused": self.paused, "collided": self.collided, "ticks": self.ticks,
                    "missed_ticks": self.missed_ticks, "collisions": self.collisions, "commands": self.commands,
                    "bad_commands": self.bad_commands + self.wire_drops(), "stale_ticks": self.stale_ticks,
                    "brake_ticks": self.brake_ticks, "resumed": self.resumed, "epoch": self.epoch,
                    "clipped_commands": self.clipped_commands, "old_commands": self.old_commands,
                    "clearance": self.clearance, "rate_hz": self.config.rate_hz,
                    "contact_lag_max": self.contact_lag_max, "contact_waits": self.contact_waits}

    def control(self, body: dict) -> dict:
        op = body.get("op")
        if op == "status":
            return self.status()
        if op == "latency":
            with self._lock:
                return {"ok": True, "edges_ms": CommandLatency.EDGES_MS.copy(), "counts": self.latency.counts.copy(),
                        "n": self.latency.n, "hop_counts": self.latency.hop_counts.copy(),
                        "busy_counts": self.tick_times.busy.copy(),
                        "late_counts": self.tick_times.late.copy(),
                        "stalls": [list(x) for x in self.tick_times.stalls],
                        "contact_checks": [list(x) for x in self.tick_times.checks]}
        if op == "pause" or op == "resume":
            with self._lock:
                self.paused = op == "pause"
            return self.status()
        if op == "reset":
            try:
                if body.get("x") is not None:
                    x = _vector(body["x"], self.model.n, "x")
                elif body.get("position") is not None:
                    pos = _vector(body["position"], 3, "position")
                    heading = body.get("heading", 0.0)
                    if isinstance(heading, bool) or not isinstance(heading, (int, float)) or not math.isfinite(heading):
                        raise ValueError(f"heading: expected a finite number, got {heading!r}")
                    x = np.asarray(self.model.state_from(pos, float(heading)), dtype=np.float64)
                else:
                    x = self.x_init.copy()
            except ValueError as e:
                return {"ok": False, "error": str(e)}
            with self._lock:
                self.x, self.t, self.collided, self.in_contact = x, 0.0, False, False
                self._cmd, self.cmd_stamp, self.u = None, None, np.zeros(self.model.m)
                self._update_clearance()  # a reset into contact is reported by the next tick
            return self.status()
        ops = ['latency', 'pause', 'reset', 'resume', 'status']
        return {"ok": False, "error": f"op: expected one of {ops}, got {op!r}"}


class Observer:
    """Renders the ground truth from the robot camera (shared.perception.render, imported on first use)."""

    def __init__(self, config: SimulatorConfig, ground_truth: SplatMap) -> None:
        from shared.perception.render import SplatTensors

        self.config = config
        self.splats = SplatTensors.from_map(ground_truth)
        self.rendered = 0

    def observe(self, sim: Simulation) -> dict:
        import torch  # noqa: F401  (loaded with shared.perception.render)

        from shared.perception.camera import Camera
        from shared.perception.render import render

        c = self.config
        seq, t, position, yaw = sim.camera_pose()
        cam = Camera.looking(position, yaw, width=c.obs_width, height=c.obs_height, fov_x_deg=c.obs_fov_x_deg)
        t0 = time.perf_counter()
        r = render(cam, self.splats)
        self.rendered += 1
        return {"stamp": seq, "t": t, "pose": {"position": position.tolist(), "yaw": yaw},
                "rgb": r.rgb.numpy().astype(np.float32), "depth": r.depth.numpy().astype(np.float32),
                "width": c.obs_width, "height": c.obs_height, "fov_x_deg": c.obs_fov_x_deg,
                "render_ms": (time.perf_counter() - t0) * 1e3}


def log_outages(sim: Simulation, stop: threading.Event, every_s: float = STALE_LOG_EVERY_S) -> None:
    """Write the loop's outages the tick counted (sim.outages), one line per `every_s` at most,
    off the tick's thread and lock."""
    while not stop.wait(every_s):
        with sim._lock:
            outages, sim.outages = sim.outages, []
        if outages:
            n, cmd_stamp, seq = max(outages)
            log.warning("simulator: %d outage(s) of the loop since the last line; the longest: %d ticks (%.2f s) "
                        "without a fresh command, braking, ended by the command for state %d at state %d",
                        len(outages), n, n * sim.dt, cmd_stamp, seq)


def _observe_loop(observer: Observer, sim: Simulation, node: ServiceNode, keys: Keys, hz: float,
                  stop: threading.Event) -> None:
    background_thread()  # rendering observations never holds a CPU against the tick
    period = 1.0 / hz
    deadline = time.perf_counter()
    while not stop.is_set():
        try:
            node.publish(keys.sim_observation, "sim.observation", observer.observe(sim))
        except Exception:
            log.exception("simulator: observation failed")
        deadline += period
        now = time.perf_counter()
        if now > deadline:
            deadline = now  # rendering overran the period: no burst
        elif stop.wait(deadline - now):
            break


def _share_with_host(ground_truth: SplatMap | None) -> SplatMap | None:
    """The ground truth as read-only maps of the host's map file (shared.maps.mapfile.shared_base,
    the base the map store writes for the same map), not a private copy; as loaded when the
    host has no map directory or it cannot be written."""
    from shared.maps.mapfile import default_map_dir, shared_base
    from shared.maps.mapformat import MapFileError

    d = default_map_dir()
    if ground_truth is None or d is None or not len(ground_truth):
        return ground_truth
    try:
        return shared_base(ground_truth, d)
    except (OSError, MapFileError) as e:
        log.warning("simulator: ground truth not shared through %s (%s); keeping a private copy", d, e)
        return ground_truth


def main(config: SimulatorConfig, stop: threading.Event | None = None) -> int:
    """Run the simulator until `stop` is set (or SIGINT/SIGTERM when run as the main thread)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    try:
        ground_truth = load_map(config.map) if config.map is not None else None
    except (OSError, ValueError) as e:  # a PLY that cannot be read: restarting cannot help
        raise ConfigError(f"ground-truth map {config.map}: {e}") from e
    ground_truth = _share_with_host(ground_truth)
    if ground_truth is None:
        log.warning("simulator: no ground-truth map: contact is not checked")
    sim = Simulation(config, ground_truth)
    if sim.contact is not None:  # compile (or load) the contact kernel now, not on the contact
        sim.contact.clearance(sim.model.position(sim.x_init))  # thread while the tick waits for the GIL
    keys = Keys(config.robot, config.prefix)
    cfg = zenoh_config(connect=config.connect or None, config_file=config.zenoh_config_file)
    with ServiceNode(SERVICE_NAME, keys, cfg) as node:
        sim.wire_drops = lambda: node.bad_messages[keys.ctrl_cmd]  # malformed on the wire (shared.wire.validate)
        node.subscribe(keys.ctrl_cmd, "ctrl.cmd", sim.set_command)
        node.queryable(keys.sim_control, sim.control, kind="sim.control")
        node.queryable(keys.sim_status, sim.control, kind="sim.status")  # the validator lets only reads through
        obs_stop = threading.Event()
        obs_thread = None
        if config.obs_hz > 0:
            if ground_truth is None:
                raise ValueError("obs_hz > 0 needs a ground-truth map (--scene or --ply)")
            obs_thread = threading.Thread(target=_observe_loop, name="observer", daemon=True,
                                          args=(Observer(config, ground_truth), sim, node, keys, config.obs_hz,
                                                obs_stop))
            obs_thread.start()
        settle_heap()  # the loop's GC passes scan only what the loop allocates
        node.announce()
        print(f"simulator: ready model={config.model} rate_hz={config.rate_hz:g} "
              f"splats={0 if ground_truth is None else len(ground_truth)}", flush=True)
        def report_contact(collision: dict) -> None:
            log.warning("simulator: contact at %s (clearance %.4f m, splat %d)", collision["position"],
                        collision["clearance"], collision["splat"])
            node.publish(keys.sim_collision, "sim.collision", collision)

        checker_stop = threading.Event()
        threading.Thread(target=log_outages, args=(sim, checker_stop), name="outages", daemon=True).start()
        if sim.contact is not None:
            sim.start_contact_checker(report_contact, checker_stop)
        dt = config.dt
        deadline = woke = time.perf_counter()
        monitor = Decimator(config.monitor_hz)
        while not stop.is_set():
            node.publish(keys.sim_state, "sim.state", sim.state_body(), express=True,
                         copy_to=keys.sim_state_slow if monitor.due() else None)
            sim.save_state()
            if config.max_ticks is not None and sim.ticks >= config.max_ticks:
                break
            if config.realtime:
                deadline += dt
                now = time.perf_counter()
                with sim._lock:
                    _count(sim.tick_times.busy, (now - woke) * 1e3)
                if now > deadline:  # the loop overran: count the missed periods, re-anchor (no burst)
                    missed = 1 + int((now - deadline) / dt)
                    with sim._lock:
                        sim.missed_ticks += missed
                        sim.tick_times.note("overrun", (now - deadline) * 1e3)
                    deadline = now
                elif stop.wait(deadline - now):
                    break
                woke = time.perf_counter()
                with sim._lock:
                    _count(sim.tick_times.late, (woke - deadline) * 1e3)
                    sim.tick_times.note("late", (woke - deadline) * 1e3)
            collision = sim.tick()
            if collision is not None:
                report_contact(collision)
        sim.drain_contact_checks(5.0)
        checker_stop.set()
        obs_stop.set()
        if obs_thread is not None:
            obs_thread.join(5.0)
        status = sim.status()
    log.info("simulator: closed after %d ticks (%d missed, %d collisions)", status["ticks"],
             status["missed_ticks"], status["collisions"])
    return 0
