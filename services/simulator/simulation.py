"""The simulated robot: integrates the model at a fixed rate, takes commands, brakes, and answers
the control queryable (`Simulation`, no transport), and the state file a restart resumes from
(`StateFile`). The contact checks are in contact.py (ContactChecks, Simulation's base), the
schedule and latency histograms in timing.py, the observations in observer.py, the transport in
service.py.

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
configured heading for a model without one; the latest command's look_yaw while the controller aims
the camera at a look's passage) at obs_hz and publishes `keys.sim_observation`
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
import errno
import json
import logging
import math
import os
import secrets
import struct
import threading
import time
import zlib
from collections.abc import Callable
from typing import cast

import numpy as np

from services.diskfault import DiskFault
from services.simulator.config import SimulatorConfig
from services.simulator.contact import ContactChecks
from services.simulator.resume import check_resume, map_id
from services.simulator.timing import CommandLatency, TickClock, TickTimes
from shared.maps.splatmap import SplatMap
from shared.safety.contact import GroundTruthContact
from shared.safety.interfaces import RelativeDegree2

log = logging.getLogger("splatpilot.simulator")

STALE_RUN_LOGGED = 3  # a run of stale ticks this long (or longer) is an outage, logged after it ends
#                        (by service.log_outages, off the tick: the tick only counts)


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
    every tick, a third of the simulator's busy time at 200 Hz in py-spy.) Both slots are
    allocated when the file is opened, so a full disk fails the open (ENOSPC), not a later write;
    Simulation.save_state then stops writing and says so (degraded: disk)."""

    SLOT = 1024
    MAGIC = b"SPST"
    _HEAD = struct.Struct("<4sQII")

    def __init__(self, path: str) -> None:
        newest = self._newest(path)
        self.n = 0 if newest is None else newest[0]
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        try:  # both slots allocated now (not a sparse file): a disk that fills later cannot fail a write
            if os.fstat(self.fd).st_size < 2 * self.SLOT:
                try:
                    os.posix_fallocate(self.fd, 0, 2 * self.SLOT)
                except OSError as e:
                    if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                        raise
                    os.ftruncate(self.fd, 2 * self.SLOT)  # a file system without fallocate
        except OSError:
            os.close(self.fd)
            raise

    def write(self, rec: dict) -> None:
        data = json.dumps(rec, separators=(",", ":")).encode()
        if len(data) > self.SLOT - self._HEAD.size:
            raise ValueError(f"state record of {len(data)} B does not fit a {self.SLOT} B slot")
        self.n += 1
        block = self._HEAD.pack(self.MAGIC, self.n, len(data), zlib.crc32(data)) + data
        os.pwrite(self.fd, block.ljust(self.SLOT, b"\0"), (self.n % 2) * self.SLOT)

    def close(self) -> None:
        try:
            os.close(self.fd)
        except OSError:
            pass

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


class Simulation(ContactChecks):
    """The simulated robot (no transport; thread-safe). `tick()` advances one dt; the contact
    checks are ContactChecks' (services/simulator/contact.py), the schedule `clock`'s (timing.py)."""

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
        self.collisions = 0
        self.commands = 0
        self.bad_commands = 0
        self.stale_ticks = 0
        self.stale_run = 0  # consecutive stale ticks now (logged when the run ends: an outage's length)
        self.outages: list[tuple[int, int, int]] = []  # (stale ticks, command stamp, seq) not yet logged
        self.brake_ticks = 0  # ticks braking on a brake command
        self.resumed = False  # started from state_file
        self.resume_note: str | None = None  # why the state file was not resumed (or resumed at rest)
        self._map_id = map_id(config.map)  # written beside the state: a file of another map is not resumed
        self.clipped_commands = 0  # inputs outside the model's box, clipped to it (as an actuator does)
        self.old_commands = 0  # commands for an older state than the last applied one: ignored
        self._last_cmd_stamp: int | None = None
        self.wire_drops = lambda: 0  # commands dropped before set_command (main: the node's bad_messages)
        self.epoch = secrets.token_hex(4)  # this run's id: a restarted simulator's stamps start again at 0
        self._u_lo, self._u_hi = (np.asarray(b, dtype=np.float64) for b in self.model.u_bounds(self.params))
        self._cmd: tuple[np.ndarray, float, object, str] | None = None  # u, received (perf), stamp, status
        self.look_yaw: float | None = None  # the camera's yaw while the controller aims it (ctrl.cmd look_yaw)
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
        self.clock = TickClock(self.dt, self.tick_times, self._lock)  # the tick's schedule (main)
        self._hold_s = config.command_hold_s()
        self._state_file: StateFile | None = None
        self.disk = DiskFault(f"simulator: state file {config.state_file}", log)  # its writes' disk faults
        self._resume()
        self._update_clearance()

    @property
    def missed_ticks(self) -> int:
        """Deadline overruns of the tick, in periods (counted by the clock)."""
        return self.clock.missed

    # -- persistence (the simulator is the robot: a restart resumes where it was)
    def _resume(self) -> None:
        """Start from the state file's newest record if it passes resume.check_resume (age, run
        identity, bounds, contact, speed); else from the configured start, saying why
        (resume_note in the status, one log line)."""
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
            got = check_resume(rec, x, model=self.model, robot=self.config.robot, map_source=self.config.map,
                               contact=self.contact, start=np.asarray(self.model.position(self.x_init)),
                               v_max=self.config.v_max, a_max=self.config.a_max,
                               max_age_s=self.config.state_max_age_s)
        except (OSError, ValueError, KeyError, TypeError) as e:
            self.resume_note = f"not resumed: {e}"
            log.warning("simulator: not resuming from %s: %s; starting at %s", path, e,
                        np.round(self.x_init, 3).tolist())
            return
        if got.x is None:
            self.resume_note = f"not resumed: {got.note}"
            log.warning("simulator: not resuming from %s: %s; starting at %s", path, got.note,
                        np.round(self.x_init, 3).tolist())
            return
        self.x, self.t, self.collided, self.resumed, self.resume_note = got.x, got.t, got.collided, True, got.note
        if got.note is not None:
            log.warning("simulator: resuming from %s: %s", path, got.note)
        log.info("simulator: resumed from %s at %s (t=%.2f s)", path, np.round(self.x, 3).tolist(), self.t)

    def save_state(self) -> None:
        """Write the current state to state_file (StateFile: one pwrite per tick, never half-read)."""
        path = self.config.state_file
        if not path:
            return
        with self._lock:
            rec = {"model": self.model.name, "x": self.x.tolist(), "t": self.t, "seq": self.seq,
                   "epoch": self.epoch, "collided": self.collided, "t_wall": time.time(),
                   "robot": self.config.robot, "map": self._map_id}
        if not self.disk.may_try():  # a full or read-only disk: stopped, retried every RETRY_S
            return
        try:
            if self._state_file is None:
                self._state_file = StateFile(path)
            self._state_file.write(rec)
        except OSError as e:  # ENOSPC, EROFS, EIO: the loop goes on; degraded: disk (heartbeat, status)
            self.disk.failed(e)
            if self._state_file is not None:
                self._state_file.close()
                self._state_file = None
            return
        except ValueError as e:
            log.warning("simulator: could not save the state to %s: %s", path, e)
            return
        self.disk.ok()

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
            look = body.get("look_yaw")  # the controller aims the camera (a look's hold); else it follows the heading
            ok = isinstance(look, (int, float)) and not isinstance(look, bool) and math.isfinite(look)
            self.look_yaw = float(look) if ok else None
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
            return self._contact_after_step()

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
            yaw = yaw if self.look_yaw is None else self.look_yaw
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
                    "brake_ticks": self.brake_ticks, "resumed": self.resumed, "resume_note": self.resume_note,
                    "epoch": self.epoch, "degraded": {"disk": self.disk.reason} if self.disk.reason else {},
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
                self.look_yaw = None
                self._update_clearance()  # a reset into contact is reported by the next tick
            return self.status()
        ops = ['latency', 'pause', 'reset', 'resume', 'status']
        return {"ok": False, "error": f"op: expected one of {ops}, got {op!r}"}
