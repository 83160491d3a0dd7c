"""Central differences, the one helper every derivative test uses.

    directional(f, x, d, h)  (f(x + h d) - f(x - h d)) / (2 h): the derivative of f at x
                             along d (d = x' gives a time derivative along the flow)
    partials(f, x, h)        row k is d f / d x_k (f scalar: the gradient [n]; f array-valued:
                             [n, ...], so a Hessian is partials of the gradient)

The truncation error is O(h^2 |f'''|); the round-off error O(eps |f| / h). h = 1e-6 suits
float64 functions of order 1.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def directional(f: Callable[[Any], Any], x: Any, d: Any, h: float = 1e-6) -> Any:
    """(f(x + h d) - f(x - h d)) / (2 h)."""
    return (f(x + h * d) - f(x - h * d)) / (2 * h)


def partials(f: Callable[[np.ndarray], Any], x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """np.array([directional(f, x, e_k, h) for each unit vector e_k]): [n] or [n, ...]."""
    x = np.asarray(x, dtype=np.float64)
    return np.array([directional(f, x, e, h) for e in np.eye(x.size)])
