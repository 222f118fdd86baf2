"""The predictor and the LQR over the horizon: from a measured state to a window of inputs.

Given the state ``y`` measured at tick ``m`` and the tick ``a`` at which the new packet is
predicted to arrive, the plan is, per axis:

* with the predictor and ``use_old_control``: run the model from ``y`` through ticks
  ``m .. a-1`` with the inputs already sent for them (``planned``), then close the loop with
  ``u[j] = -K (x_hat[j] - r[j])`` from ``a`` on;
* with the predictor but without ``use_old_control``: close the loop from ``m`` on, as if the
  new inputs applied at once;
* without the predictor, two readings: the paper's ("assumes no delay"): take ``y`` as the
  state at ``a`` and close the loop from there, with the reference at ``a`` on; or the plain
  delayed LQR (``delayed_lqr``): every value of the window is ``-K (y - r[m])``, the law of
  the local loop applied late.

The window ``[s, s + M)`` of those inputs is the packet's payload; its ticks before ``a`` keep
the inputs already sent (``use_old_control``) or, without it, whatever the plan gives there.

The model step is either one RK4 step of ``x' = f(x, u, theta_hat)``, bias included
(``integrator``), or the ZOH-discretised linear model ``Phi x + Gamma u`` without the bias.

Two forms compute the same plan: :func:`plan_plain`, readable numpy on 2-vectors and the
reference, and :func:`plan_fast`, compiled scalar code; tests hold them to 1e-12.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from ..model import linear_model, rk4_step

__all__ = ["plan_plain", "plan_fast"]

FloatArray = NDArray[np.float64]


def plan_plain(
    y: FloatArray,
    theta: FloatArray,
    gain: FloatArray,
    dt: float,
    integrator: bool,
    use_predictor: bool,
    use_old_control: bool,
    delayed_lqr: bool,
    m: int,
    a: int,
    s: int,
    planned: FloatArray,
    ref: FloatArray,
    out: FloatArray,
) -> None:
    """Fill ``out`` with the inputs for ticks ``s .. s+M-1`` (the readable reference form).

    Parameters
    ----------
    y : ndarray, shape (n_axes, >= 2)       measured state at tick m, columns 0, 1 [m, m/s]
    theta : ndarray, shape (n_axes, 3)      model parameters
    gain : ndarray, shape (2,)              LQR gain K
    dt : float                              sample time T [s]
    integrator, use_predictor, use_old_control : bool   the modes above
    delayed_lqr : bool                      without the predictor: the plain delayed LQR reading
    m, a, s : int                           measured tick, predicted arrival, window start; m <= s <= a
    planned : ndarray, shape (n_axes, >= a-m)  inputs already sent for ticks m .. a-1 [m/s^2]
    ref : ndarray, shape (n_axes, > s+M-1, 2)  reference by tick [m, m/s]
    out : ndarray, shape (n_axes, M)        result [m/s^2]
    """
    n_axes, width = out.shape
    end = s + width
    for ax in range(n_axes):
        th = theta[ax]
        model = linear_model(th, dt)
        r = ref[ax]
        if use_predictor:
            x = np.array(y[ax, :2], dtype=float)
            start_closed = a if use_old_control else m
            for j in range(m, end):
                u = float(planned[ax, j - m]) if j < start_closed else _lqr(gain, x, r[j])
                if j >= s:
                    out[ax, j - s] = u
                x = _step(x, u, th, dt, integrator, model)
        elif delayed_lqr:
            out[ax, :] = _lqr(gain, np.array(y[ax, :2], dtype=float), r[m])
        else:
            y0 = np.array(y[ax, :2], dtype=float)
            for j in range(s, a):
                out[ax, j - s] = planned[ax, j - m] if use_old_control else _lqr(gain, y0, r[j])
            x = y0
            for j in range(a, end):
                u = _lqr(gain, x, r[j])
                out[ax, j - s] = u
                x = _step(x, u, th, dt, integrator, model)


def _lqr(gain: FloatArray, x: FloatArray, r: FloatArray) -> float:
    return float(-(gain @ (x - r)))


def _step(
    x: FloatArray,
    u: float,
    theta: FloatArray,
    dt: float,
    integrator: bool,
    model: tuple[FloatArray, FloatArray],
) -> FloatArray:
    if integrator:
        return rk4_step(x, u, theta, dt)
    phi, gamma = model
    return np.asarray(phi @ x + gamma * u)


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


@njit(cache=True, nogil=True)
def plan_fast(
    y: FloatArray,
    theta: FloatArray,
    gain: FloatArray,
    dt: float,
    integrator: bool,
    use_predictor: bool,
    use_old_control: bool,
    delayed_lqr: bool,
    m: int,
    a: int,
    s: int,
    planned: FloatArray,
    ref: FloatArray,
    out: FloatArray,
) -> None:  # pragma: no cover - compiled; tested against plan_plain
    """Compiled form of :func:`plan_plain`, same arguments and result."""
    n_axes, width = out.shape
    end = s + width
    k1 = gain[0]
    k2 = gain[1]
    h = 0.5 * dt
    for ax in range(n_axes):
        t1 = theta[ax, 0]
        t2 = theta[ax, 1]
        t3 = theta[ax, 2]
        p12, p22, g1, g2 = _zoh(t2, dt)
        g1 *= t1
        g2 *= t1
        if use_predictor:
            x1 = y[ax, 0]
            x2 = y[ax, 1]
            first = m
            start_closed = a if use_old_control else m
        elif delayed_lqr:
            u0 = -(k1 * (y[ax, 0] - ref[ax, m, 0]) + k2 * (y[ax, 1] - ref[ax, m, 1]))
            for j in range(width):
                out[ax, j] = u0
            continue
        else:
            for j in range(s, a):
                if use_old_control:
                    out[ax, j - s] = planned[ax, j - m]
                else:
                    out[ax, j - s] = -(k1 * (y[ax, 0] - ref[ax, j, 0]) + k2 * (y[ax, 1] - ref[ax, j, 1]))
            x1 = y[ax, 0]
            x2 = y[ax, 1]
            first = a
            start_closed = a
        for j in range(first, end):
            if j < start_closed:
                u = planned[ax, j - m]
            else:
                u = -(k1 * (x1 - ref[ax, j, 0]) + k2 * (x2 - ref[ax, j, 1]))
            if j >= s:
                out[ax, j - s] = u
            if integrator:
                # RK4 on x1' = x2, x2' = t1 u + t2 x2 + t3, same operation order as rk4_step
                # (the position components of the stages are not needed: f1 = x2)
                d1 = x2
                e1 = t1 * u + t2 * x2 + t3
                a2 = x2 + h * e1
                d2 = a2
                e2 = t1 * u + t2 * a2 + t3
                b2 = x2 + h * e2
                d3 = b2
                e3 = t1 * u + t2 * b2 + t3
                c2 = x2 + dt * e3
                d4 = c2
                e4 = t1 * u + t2 * c2 + t3
                x1 = x1 + (dt / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
                x2 = x2 + (dt / 6.0) * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
            else:
                n1 = x1 + p12 * x2 + g1 * u
                x2 = p22 * x2 + g2 * u
                x1 = n1
