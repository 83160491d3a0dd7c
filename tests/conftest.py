"""Fixtures shared by the whole suite (helpers that are not fixtures live in tests/*.py:
numdiff, builders, gateway_helpers, helpers_proc).

    default_params   a fresh `Params()` (the validated defaults)
    tiny_map         a fresh copy of the "tiny" scene's map (1708 splats), safe to modify
    wall             the 900-splat two-walls-and-a-floor map of tests/builders.wall_map (seed 3)

The `slow` marker (pyproject.toml) labels the longest tests; the default run includes them,
`pytest -m "not slow"` skips them for a quick local run.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from shared.maps.scenes import make_scene
from shared.maps.splatmap import SplatMap
from shared.params import Params
from tests.builders import wall_map


@functools.lru_cache(maxsize=1)
def _tiny() -> SplatMap:
    return make_scene("tiny").map


@pytest.fixture
def default_params() -> Params:
    return Params()


@pytest.fixture
def tiny_map() -> SplatMap:
    m = _tiny()
    return m.subset(np.arange(len(m)))  # fancy indexing: new arrays


@pytest.fixture
def wall() -> SplatMap:
    return wall_map(900, 3)
