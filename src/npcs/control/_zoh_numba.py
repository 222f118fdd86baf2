"""The ZOH coefficients as a numba function, for the numba twins of the Kalman filter and the
MPC rollout (the same closed forms as the compiled rule ``predictor.pxi``'s
``zoh_coefficients``; tests hold the two equal)."""

from __future__ import annotations

import math

from numba import njit

__all__ = ["_zoh"]


@njit(cache=True, nogil=True)
def _zoh(theta2: float, dt: float) -> tuple[float, float, float, float]:  # pragma: no cover
    z = theta2 * dt
    if abs(z) < 1e-2:
        g2 = dt * (1 + z * (1 / 2 + z * (1 / 6 + z * (1 / 24 + z * (1 / 120 + z / 720)))))
        g1 = dt * dt * (1 / 2 + z * (1 / 6 + z * (1 / 24 + z * (1 / 120 + z * (1 / 720 + z / 5040)))))
    else:
        em1 = math.expm1(z)
        g2 = em1 / theta2
        g1 = (em1 - z) / (theta2 * theta2)
    return g2, math.exp(z), g1, g2
