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

The rule every runner drives is compiled (:func:`npcs.rules.plan`, ``predictor.pxi``);
:func:`plan_plain` is the readable numpy form it is tested against (to 1e-12).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..model import linear_model, rk4_step

__all__ = ["plan_plain"]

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
