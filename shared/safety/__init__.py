"""Safety: AV@R risk, the log-sum-exp barrier h_s (brute force and certified fast), robot
models, barrier rows, the conflict-aware QP, the filter, nominal controllers, ground-truth
contact and the SAFER-Splat baseline.

May import: numpy, scipy, numba, proxsuite, `shared.params`, `shared.maps`.
Must not import torch or zenoh (tests/safety/test_imports.py checks it), so a controller
on a small computer loads it without either.
"""
