"""A Kalman filter at the controller on the delayed, noisy measurements of each axis.

Per axis, the model the filter believes is the plant's, with the estimated parameters and
the input the plant held over the tick::

    x[k+1] = Phi x[k] + gamma (theta1 u[k] + theta3) + gamma a[k]       a ~ N(0, accel_std^2)
    y[k]   = x[k] + v[k]                                                v ~ N(0, diag(noise_std^2))

with ``Phi, gamma`` the exact ZOH of ``x1' = x2, x2' = theta2 x2 + w`` and ``a[k]`` an
acceleration disturbance held over the tick: what the model with the estimated theta gets
wrong (parameter drift the estimator has not followed yet, the bias's change, a wrong gain
times the input). The measurements arrive late (a state packet carries the tick it was
measured at); the filter keeps its estimate at the newest measured tick, and the predictor
carries it on to the arrival tick as it does a raw measurement.

A lost packet leaves a gap: the filter predicts through it with the inputs the controller
sent for those ticks (the plant reports only the input of the tick before each sample).
A reordered packet, older than the newest one filtered, is skipped and counted: refiltering
would need the states, covariances and inputs of the whole span, and an older sample adds
little to an estimate that already holds a newer one; the controller answers only newer
states anyway.

Two forms compute the same step: :func:`kalman_observe_plain`, readable numpy, and
:func:`kalman_observe_fast`, the compiled rule the control unit runs; tests hold them to 1e-12.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..model import linear_model, zoh_coefficients
from ..rules import kalman_observe

__all__ = [
    "DEFAULT_ACCEL_STD",
    "KalmanFilter",
    "kalman_observe_fast",
    "kalman_observe_plain",
    "process_noise",
    "steady_state_gain",
]

FloatArray = NDArray[np.float64]

DEFAULT_ACCEL_STD = 0.02
"""Default std of the acceleration disturbance per tick [m/s^2].

The model error of the paper's scenario: the RLS estimate (forgetting 0.98, a memory of
about 50 ticks = 0.4 s) trails the bias 0.1 sin(2 pi t / 20 s), whose rate is up to
0.031 m/s^3, by about 0.013 m/s^2, and the gain's ramp (0.03 /s times inputs of 0.2 m/s^2)
and the damping step (0.3 /s times 0.13 m/s) add a few mm/s^2 more; the estimate's own
noise adds about as much again. docs/controllers.md shows the RMS error to the reference
for 0.005 .. 0.08."""

NOISE_FLOOR = 1e-9
"""Smallest measurement std the filter assumes [m, m/s], so a noise-free sensor keeps the
innovation covariance invertible."""


def process_noise(theta: FloatArray, dt: float, accel_std: float) -> FloatArray:
    """Covariance of ``gamma a[k]``, the disturbance held over one tick.

    Returns
    -------
    ndarray, shape (2, 2)  [m^2, m^2/s, m^2/s^2]
    """
    _, _, g1, g2 = (float(c) for c in zoh_coefficients(float(theta[1]), dt))
    g = np.array([g1, g2])
    return np.asarray(accel_std**2 * np.outer(g, g))


def steady_state_gain(
    theta: FloatArray, dt: float, noise_std: tuple[float, float], accel_std: float = DEFAULT_ACCEL_STD
) -> tuple[FloatArray, FloatArray]:
    """The filter's gain after it has settled at fixed ``theta`` and a sample every tick.

    Returns
    -------
    gain : ndarray, shape (2, 2)
        ``L = P C' (C P C' + R)^-1`` with ``C = I``.
    p_prior : ndarray, shape (2, 2)
        The predicted covariance ``P``, the solution of the discrete Riccati equation.
    """
    phi, _ = linear_model(np.asarray(theta, dtype=float), dt)
    r = np.diag(np.maximum(np.asarray(noise_std, dtype=float), NOISE_FLOOR) ** 2)
    import scipy.linalg

    p = scipy.linalg.solve_discrete_are(phi.T, np.eye(2), process_noise(theta, dt, accel_std), r)
    return np.asarray(p @ np.linalg.inv(p + r)), np.asarray(p)


def kalman_observe_plain(
    x: FloatArray,
    p: FloatArray,
    y: FloatArray,
    inputs: FloatArray,
    theta: FloatArray,
    dt: float,
    accel_std: float,
    noise_std: FloatArray,
    innovation: FloatArray,
) -> None:
    """Predict through ``len(inputs)`` ticks, then correct with ``y`` (the readable form).

    Parameters
    ----------
    x : ndarray, shape (2,)       estimate at the last filtered tick, updated in place [m, m/s]
    p : ndarray, shape (2, 2)     its covariance, updated in place
    y : ndarray, shape (>= 2,)    measurement at the new tick [m, m/s]
    inputs : ndarray, shape (n,)  inputs held over the ticks in between, oldest first [m/s^2]
    theta : ndarray, shape (3,)   model parameters
    dt : float                    T [s]
    accel_std : float             disturbance std per tick [m/s^2]
    noise_std : ndarray, shape (2,)  measurement std [m, m/s]
    innovation : ndarray, shape (2,)  out: ``y - x_predicted``
    """
    phi, _ = linear_model(theta, dt)
    _, _, g1, g2 = (float(c) for c in zoh_coefficients(float(theta[1]), dt))
    g = np.array([g1, g2])
    q = accel_std**2 * np.outer(g, g)
    xp = np.array(x[:2], dtype=float)
    pp = np.array(p, dtype=float)
    for u in inputs:
        xp = phi @ xp + g * (theta[0] * u + theta[2])
        pp = phi @ pp @ phi.T + q
    r = np.diag(np.maximum(noise_std, NOISE_FLOOR) ** 2)
    nu = np.asarray(y[:2], dtype=float) - xp
    s = pp + r
    gain = pp @ np.linalg.inv(s)
    x[:2] = xp + gain @ nu
    ikh = np.eye(2) - gain
    p[:] = ikh @ pp @ ikh.T + gain @ r @ gain.T  # Joseph form
    p[:] = 0.5 * (p + p.T)
    innovation[:2] = nu


kalman_observe_fast = kalman_observe
"""The compiled rule (:func:`npcs.rules.kalman_observe`, what the control unit runs), with the
arguments of :func:`kalman_observe_plain`."""


class KalmanFilter:
    """Per-axis Kalman filters on the measurements the state packets carry.

    Parameters
    ----------
    n_axes : int
    time_step : float
        T [s].
    noise_std : (float, float)
        Measurement std of position and velocity [m, m/s] (config ``controller.kalman.noise_std``:
        "measurement std the filter assumes; defaults to plant.noise_std").
    accel_std : float
        Std of the acceleration disturbance held over each tick [m/s^2] (config
        ``controller.kalman.accel_std``: "model error the filter allows per tick; larger
        follows the measurements more closely, smaller smooths more"). Default
        :data:`DEFAULT_ACCEL_STD`.
    accel_limit : float
        The plant's acceleration limit [m/s^2]: sent inputs used through a gap are clamped
        to it as the plant clamps them.
    fast : bool
        Use the compiled step (True) or the numpy reference (False).

    Attributes
    ----------
    x : ndarray, shape (n_axes, 2)
        The estimate at tick :attr:`tick` [m, m/s].
    p : ndarray, shape (n_axes, 2, 2)
        Its covariance.
    tick : int
        The newest filtered tick, -1 before the first sample.
    innovation : ndarray, shape (n_axes, 2)
        The newest correction's innovation ``y - x_predicted``.
    skipped, gap_ticks : int
        Samples skipped as older than :attr:`tick`; ticks predicted through without a sample.
    """

    def __init__(
        self,
        n_axes: int,
        *,
        time_step: float,
        noise_std: tuple[float, float] = (1e-3, 1e-3),
        accel_std: float = DEFAULT_ACCEL_STD,
        accel_limit: float = np.inf,
        fast: bool = True,
    ) -> None:
        if accel_std < 0 or min(noise_std) < 0:
            raise ValueError("kalman: accel_std and noise_std must be >= 0")
        self.n_axes = int(n_axes)
        self.dt = float(time_step)
        self.noise_std = np.asarray(noise_std, dtype=float)
        self.accel_std = float(accel_std)
        self.accel_limit = float(accel_limit)
        self._observe = kalman_observe_fast if fast else kalman_observe_plain
        self.x = np.zeros((self.n_axes, 2))
        self.p = np.zeros((self.n_axes, 2, 2))
        self.innovation = np.zeros((self.n_axes, 2))
        self.tick = -1
        self.skipped = 0
        self.gap_ticks = 0
        self._inputs = np.empty(1)

    def observe(
        self,
        tick: int,
        y: FloatArray,
        u_prev: FloatArray,
        theta: FloatArray,
        sent: FloatArray | None = None,
    ) -> bool:
        """Filter the sample of tick ``tick``; False when it is not newer than :attr:`tick`.

        Parameters
        ----------
        tick : int
        y : ndarray, shape (n_axes, >= 2)
            Measured position and velocity at ``tick`` (a state packet's samples).
        u_prev : ndarray, shape (n_axes,)
            The input the plant reports as applied over ``tick - 1``.
        theta : ndarray, shape (n_axes, 3)
            The estimated parameters.
        sent : ndarray, shape (n_axes, >= tick - self.tick - 1), optional
            Through a gap, the inputs sent for ticks ``self.tick .. tick - 2``; without it
            the filter holds ``u_prev`` through the gap.
        """
        if tick <= self.tick:
            self.skipped += 1
            return False
        if self.tick < 0:
            self.x[:] = y[:, :2]
            self.p[:] = np.diag(np.maximum(self.noise_std, NOISE_FLOOR) ** 2)
            self.tick = tick
            return True
        n = tick - self.tick
        if self._inputs.shape[0] < n:
            self._inputs = np.empty(max(n, 2 * self._inputs.shape[0]))
        inputs = self._inputs[:n]
        self.gap_ticks += n - 1
        for ax in range(self.n_axes):
            if n > 1:
                if sent is not None:
                    inputs[: n - 1] = np.clip(sent[ax, : n - 1], -self.accel_limit, self.accel_limit)
                else:
                    inputs[: n - 1] = u_prev[ax]
            inputs[n - 1] = u_prev[ax]
            self._observe(
                self.x[ax],
                self.p[ax],
                y[ax],
                inputs,
                theta[ax],
                self.dt,
                self.accel_std,
                self.noise_std,
                self.innovation[ax],
            )
        self.tick = tick
        return True
