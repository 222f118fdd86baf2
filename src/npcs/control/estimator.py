"""Online parameter estimator: recursive least squares with one forgetting factor.

The regression (DESIGN.md section 2), per axis, on the samples the plant reports::

    (y2[k] - y2[k-1]) / T = theta1 * u[k-1] + theta2 * y2[k-1] + theta3

with ``u[k-1]`` the input the plant reports as applied over that tick. Every state packet
carries its own sample, so a lost or reordered packet only removes or reorders one sample.

Beyond the paper, ``baseline_ticks = n > 1`` regresses over ``n`` ticks instead of one::

    (y2[k] - y2[k-n]) / (n T) = theta1 * mean(u[k-n .. k-1]) + theta2 * mean(y2 over the span) + theta3

with the velocity mean taken by the trapezoidal rule. A one-tick difference of a noisy
velocity divides its noise by T (1 cm/s of sensor noise becomes 1.8 m/s^2 of regression
noise) and its regressor shares that noise with the target, which biases theta2; over ``n``
ticks the target noise falls by ``n`` and the trapezoid's endpoint weights cancel the shared
noise exactly. The samples come from the controller's history of received packets; a lost
packet leaves a gap that the trapezoid bridges and the input mean skips.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..rules import EstimatorCore

__all__ = ["RLSEstimator", "rls_update_plain"]

FloatArray = NDArray[np.float64]


def rls_update_plain(theta: FloatArray, p: FloatArray, phi: FloatArray, z: float, lam: float) -> None:
    """One RLS step in place (the readable numpy form the compiled rule is tested against).

    Parameters
    ----------
    theta : ndarray, shape (3,)   estimate, updated in place
    p : ndarray, shape (3, 3)     covariance, updated in place
    phi : ndarray, shape (3,)     regressor (u, y2, 1)
    z : float                     measured (y2[k] - y2[k-1]) / T
    lam : float                   forgetting factor in (0, 1]
    """
    pphi = p @ phi
    gain = pphi / (lam + phi @ pphi)
    theta += gain * (z - phi @ theta)
    p[:] = (p - np.outer(gain, pphi)) / lam
    p[:] = 0.5 * (p + p.T)


class RLSEstimator(EstimatorCore):
    """Per-axis RLS estimates of ``theta`` (the compiled rule, :class:`npcs.rules.EstimatorCore`).

    Parameters
    ----------
    n_axes : int
    forgetting_factor : float in (0, 1]
    p0 : float
        Initial covariance, times the identity.
    time_step : float
        T [s], for :meth:`observe`.
    baseline_ticks : int
        1: the paper's one-tick regression; n > 1: the long-baseline regression over n ticks.
    """

    def __init__(
        self,
        n_axes: int,
        *,
        forgetting_factor: float,
        p0: float = 1.0,
        time_step: float = 0.008,
        baseline_ticks: int = 1,
    ) -> None:
        super().__init__(
            n_axes,
            forgetting_factor=forgetting_factor,
            p0=p0,
            time_step=time_step,
            baseline_ticks=baseline_ticks,
        )
