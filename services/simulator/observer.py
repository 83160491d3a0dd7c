"""The simulator's observer: with obs_hz > 0, a thread renders the ground-truth map from the robot
camera (shared.perception.camera.Camera.looking(position, yaw), 64x48, 60 deg; yaw = the heading,
or the configured heading for a model without one) at obs_hz and publishes `keys.sim_observation`
(kind "sim.observation") {stamp (the sim.state seq it saw), t, pose {position [3], yaw},
rgb f4[48, 64, 3], depth f4[48, 64] (expected depth, 0 where nothing), width, height,
fov_x_deg, render_ms}. Rendering runs beside the tick loop, never in it."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from services.common import background_thread
from services.simulator.config import SimulatorConfig
from services.simulator.simulation import Simulation
from shared.maps.splatmap import SplatMap
from shared.wire.keys import Keys
from shared.wire.node import ServiceNode

log = logging.getLogger("splatpilot.simulator")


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



def observe_loop(observer: Observer, sim: Simulation, node: ServiceNode, keys: Keys, hz: float,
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
