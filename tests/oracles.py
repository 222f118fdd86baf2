"""Oracles shared by the tests: closed forms the code under test must agree with."""

from __future__ import annotations

import numpy as np

from npcs.control.lqr import axis_lqr_gain
from npcs.model import linear_model

T = 0.008
GAIN = axis_lqr_gain((1.0, 0.5), 0.1)


def delayed_loop_radius(d: int, dt: float = T, gain: np.ndarray = GAIN) -> float:
    """Spectral radius of the double integrator's ``x[k+1] = Phi x[k] - Gamma K x[k-d]``,
    lifted over d + 1 stacked states (the loop without predictor at a constant RTT of d ticks)."""
    phi, gamma = linear_model(np.array([1.0, 0.0, 0.0]), dt)
    n = 2 * (d + 1)
    a = np.zeros((n, n))
    a[0:2, 0:2] = phi
    a[0:2, 2 * d : 2 * d + 2] -= np.outer(gamma, gain)
    for i in range(1, d + 1):
        a[2 * i : 2 * i + 2, 2 * (i - 1) : 2 * i] = np.eye(2)
    return float(np.max(np.abs(np.linalg.eigvals(a))))
