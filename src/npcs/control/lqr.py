"""Continuous-time LQR gain from the Riccati equation."""

from __future__ import annotations

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

__all__ = ["axis_lqr_gain", "delay_margin_s", "frozen_delay_margin_s", "lqr_gain"]


def lqr_gain(a: ArrayLike, b: ArrayLike, q: ArrayLike, r: ArrayLike) -> NDArray[np.float64]:
    """Gain ``K`` minimising the integral of x'Qx + u'Ru for x' = Ax + Bu, with u = -Kx.

    Returns
    -------
    ndarray, shape (n_inputs, n_states)
    """
    a_ = np.atleast_2d(np.asarray(a, dtype=float))
    b_ = np.asarray(b, dtype=float)
    if b_.ndim == 1:
        b_ = b_[:, None]
    q_ = np.atleast_2d(np.asarray(q, dtype=float))
    r_ = np.atleast_2d(np.asarray(r, dtype=float))
    s = scipy.linalg.solve_continuous_are(a_, b_, q_, r_)
    return np.asarray(np.linalg.solve(r_, b_.T @ s), dtype=float)


def axis_lqr_gain(
    q: tuple[float, float], r: float, theta: tuple[float, float, float] = (1.0, 0.0, 0.0)
) -> NDArray[np.float64]:
    """The gain of one axis, ``x1' = x2, x2' = theta1 u + theta2 x2``.

    For the paper's weights Q = diag(1, 0.5), R = 0.1 and the nominal model this is
    K = [3.1623, 3.3652].

    Returns
    -------
    ndarray, shape (2,)
    """
    a = [[0.0, 1.0], [0.0, theta[1]]]
    b = [0.0, theta[0]]
    return lqr_gain(a, b, np.diag(q), [[r]])[0]


def delay_margin_s(gain: ArrayLike, theta: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> float:
    """Largest round-trip delay the plain loop ``u(t) = -K x(t - tau)`` of one axis tolerates:
    phase margin over crossover frequency of ``L(s) = theta1 (K2 s + K1) / (s (s - theta2))``.

    This is the loop without the predictor (continuous time; the sampled loop's boundary is
    about half a sample shorter, see :mod:`npcs.analysis`); the bias theta3 does not enter.

    Returns
    -------
    float  [s]
    """
    k1, k2 = (float(v) for v in np.ravel(gain))
    t1, t2 = float(theta[0]), float(theta[1])
    # |L(j w)| = 1  <=>  w^4 + (t2^2 - t1^2 k2^2) w^2 - t1^2 k1^2 = 0
    b = t2 * t2 - t1 * t1 * k2 * k2
    w2 = 0.5 * (-b + np.sqrt(b * b + 4.0 * t1 * t1 * k1 * k1))
    wc = float(np.sqrt(w2))
    # phase margin = pi + arg L(j wc) = pi/2 + atan2(k2 wc, k1) - atan2(wc, -t2)
    phase_margin = 0.5 * np.pi + float(np.arctan2(k2 * wc, k1)) - float(np.arctan2(wc, -t2))
    return phase_margin / wc


def frozen_delay_margin_s(gain: ArrayLike, theta: ArrayLike) -> float:
    """The smallest :func:`delay_margin_s` over the parameter values in ``theta`` (rows of
    theta1, theta2, theta3): the delay margin of a loop whose parameters drift, taken
    parameter by parameter as if each were frozen (an approximation for slow drift)."""
    rows = np.unique(np.round(np.atleast_2d(np.asarray(theta, dtype=float))[:, :2], 12), axis=0)
    return min(delay_margin_s(gain, (float(a), float(b), 0.0)) for a, b in rows)
