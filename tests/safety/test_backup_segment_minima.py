"""The filter step's Python around the backup row (issue 31): the same results, bitwise.

- local_minima (one numba call) against its numpy form on random arrays with ties and plateaus
  (quantised values: many equal neighbours and equal minima), and on the short and flat edge cases;
- the lower values of the numba rounds' wrapper (_lower_values) are sample_errors', bitwise;
- lipschitz_of: one memoised function per barrier, equal to gradient_bound at every level asked,
  which does not keep its barrier alive.
"""

import gc
import math
import weakref

import numpy as np

from shared.maps.scenes import make_scene
from shared.params import Params
from shared.safety.backup_segment import _lower_values, local_minima, local_minima_numpy, sample_errors
from shared.safety.barrier import SafetyBarrier
from shared.safety.lipschitz import LEVEL_STEP, LEVEL_TOP, gradient_bound, lipschitz_of

PRM = Params()


def test_local_minima_equals_the_numpy_form_with_ties_and_plateaus():
    rng = np.random.default_rng(11)
    n_ties = 0
    for trial in range(3000):
        k = int(rng.integers(1, 80))
        levels = int(rng.integers(2, 12)) if trial % 2 else 10_000  # few levels: ties and plateaus
        hs = np.round(rng.normal(size=k) * levels) / levels * 0.05 + (0.3 if trial % 3 == 0 else -0.01)
        band = float(rng.choice([0.0, 0.005, 0.05, 1.0]))
        rows = int(rng.integers(0, 8))
        assert local_minima(hs, band, rows) == local_minima_numpy(hs, band, rows), (hs, band, rows)
        n_ties += len(np.unique(hs)) < k
    assert n_ties > 1000
    for hs in (np.zeros(1), np.zeros(5), np.array([1.0, 1.0, 0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]),
               np.arange(6.0), np.arange(6.0)[::-1].copy(), np.array([0.2, -0.1, -0.1, 0.3, -0.1])):
        for rows in (0, 1, 6):
            assert local_minima(hs, 0.05, rows) == local_minima_numpy(hs, 0.05, rows)


def test_the_lower_values_are_sample_errors_bitwise():
    rng = np.random.default_rng(3)
    hs = np.concatenate([rng.normal(size=500) * 0.2, [0.0, -0.0, 0.1, -0.1, 1e-300, 5.0]])
    for scale, floor in ((1.00001e-4, 0.1), (1e-9, 1e-3)):
        assert np.array_equal(_lower_values(hs, scale, floor), hs - sample_errors(hs, scale, floor))


def test_lipschitz_of_is_one_memoised_function_per_barrier_that_lets_it_go():
    sm = make_scene("trained_100k", n_splats=5_000).map
    bar = SafetyBarrier(sm, PRM.eps, PRM.beta, PRM.r_v)
    lip = lipschitz_of(bar)
    assert lipschitz_of(bar) is lip
    for level in (-0.2, -0.013, 0.0, 0.004, 0.01, 0.0123, 0.2999, 0.3, 2.0, 0.0123, -0.2):
        q = round(math.floor(min(level, LEVEL_TOP) / LEVEL_STEP + 1e-9) * LEVEL_STEP, 6)
        assert lip(level) == gradient_bound(bar, q)
    assert lip(math.inf) == math.inf and lip(math.nan) == math.inf
    other = SafetyBarrier(sm, PRM.eps, PRM.beta, 2.0 * PRM.r_v)  # another r_v: its own function, its own bound
    assert lipschitz_of(other) is not lip and lipschitz_of(other)(0.0) == gradient_bound(other, 0.0)
    ref = weakref.ref(bar)
    del bar
    gc.collect()
    assert ref() is None and lip(0.05) == math.inf  # gone: no bound (the callers brake)
