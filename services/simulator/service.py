"""The simulator: integrates the robot model at a fixed rate and checks ground-truth contact.

    python -m services.simulator --scene tiny --model double_integrator --position 0,0,0.6

The service: loads the ground truth, runs `Simulation` (simulation.py) at its rate on the tick's
thread, publishes each state and contact, answers the control and status queryables, and starts
the contact checker (contact.py), the observer (observer.py) and the outage logger beside it.
The tick's schedule is timing.TickClock. The state and command protocol, the queryables' ops and
the contact semantics are described in simulation.py.
"""

from __future__ import annotations

import logging
import signal
import threading

from services.common import ConfigError, settle_heap
from services.simulator.config import SimulatorConfig
from services.simulator.observer import Observer, observe_loop
from services.simulator.simulation import Simulation
from shared.maps.source import load_map
from shared.maps.splatmap import SplatMap
from shared.wire.config import zenoh_config
from shared.wire.keys import Keys
from shared.wire.node import Decimator, ServiceNode

log = logging.getLogger("splatpilot.simulator")

SERVICE_NAME = "simulator"
STALE_LOG_EVERY_S = 1.0  # log_outages writes at most one line per second (the tick only counts outages)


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
        node.degraded["disk"] = lambda: sim.disk.reason  # the state file's writes stopped (a full disk)
        node.subscribe(keys.ctrl_cmd, "ctrl.cmd", sim.set_command)
        node.queryable(keys.sim_control, sim.control, kind="sim.control")
        node.queryable(keys.sim_status, sim.control, kind="sim.status")  # the validator lets only reads through
        obs_stop = threading.Event()
        obs_thread = None
        if config.obs_hz > 0:
            if ground_truth is None:
                raise ValueError("obs_hz > 0 needs a ground-truth map (--scene or --ply)")
            obs_thread = threading.Thread(target=observe_loop, name="observer", daemon=True,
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
        monitor = Decimator(config.monitor_hz)
        sim.clock.start()
        while not stop.is_set():
            node.publish(keys.sim_state, "sim.state", sim.state_body(), express=True,
                         copy_to=keys.sim_state_slow if monitor.due() else None)
            sim.save_state()
            if config.max_ticks is not None and sim.ticks >= config.max_ticks:
                break
            if config.realtime and sim.clock.wait(stop):  # to the next deadline (timing.TickClock)
                break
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
