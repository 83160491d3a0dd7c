"""The simulator service (see services/simulator/service.py)."""

from services.simulator.service import Simulation, SimulatorConfig, main

__all__ = ["Simulation", "SimulatorConfig", "main"]
