"""The planner with look-then-pass on (services/planner/looks.py):

    python -m services.planner.looking --connect tcp/127.0.0.1:7447 [the planner's arguments, --look-hold 4]

The same service as `python -m services.planner`, its view prediction through the eig service
(services/planner/predicting.py: the Fisher of a candidate view is a get on `eig/predict`, the
pos_var after n views computed here; no answer: the decision is a fallback). The eig service must
run beside it (`python -m services.eig --predict` where the model has no heading). Its own entry
because the prediction's maths (shared.perception.belief) brings torch (about 3 s of CPU at every
start): the plain planner, which most graphs and tests start, stays without it.
"""

from __future__ import annotations

import dataclasses
import threading

from services.common import run
from services.planner.__main__ import parse_args as planner_args
from services.planner.predicting import EigPredict
from services.planner.service import PlannerConfig, main


def parse_args(argv: list[str] | None = None) -> PlannerConfig:
    return dataclasses.replace(planner_args(argv), look_then_pass=True)


def looking_main(config: PlannerConfig, stop: threading.Event | None = None) -> int:
    return main(config, stop, predict=EigPredict())


if __name__ == "__main__":
    run(looking_main, parse_args)
