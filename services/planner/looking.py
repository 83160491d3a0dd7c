"""The planner with look-then-pass on (services/planner/looks.py):

    python -m services.planner.looking --connect tcp/127.0.0.1:7447 [the planner's arguments, --look-hold 4]

The same service as `python -m services.planner`, given the view predictor
(shared.perception.belief.ViewPredictor: the Fisher of a view, the map store's observation camera).
Its own entry because the predictor brings torch (about 3 s of CPU at every start): the plain
planner, which most graphs and tests start, stays without it.
"""

from __future__ import annotations

import dataclasses
import threading

from services.common import run
from services.planner.__main__ import parse_args as planner_args
from services.planner.service import PlannerConfig, main
from shared.perception.belief import ViewPredictor
from shared.perception.eig import ViewModel


def parse_args(argv: list[str] | None = None) -> PlannerConfig:
    return dataclasses.replace(planner_args(argv), look_then_pass=True)


def looking_main(config: PlannerConfig, stop: threading.Event | None = None) -> int:
    return main(config, stop, predict=ViewPredictor(ViewModel()))


if __name__ == "__main__":
    run(looking_main, parse_args)
