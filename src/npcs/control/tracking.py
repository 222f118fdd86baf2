"""Servo tracking: feedforward through the model, integral action, an LQI gain, anti-windup.

The paper's law ``u = -K (x - r)`` is a regulator around a moving point: it has no
feedforward, so it lags the reference, and no integral action, so the bias theta3 leaves a
static offset ``theta3 / (theta1 K1)``. The servo law adds both, per axis::

    u_ff = (r'' - theta2 r' - theta3) / theta1          the model's inverse along the reference
    u    = sat( u_ff - k1 (x1 - r) - k2 (x2 - r') - k3 z )
    z[k+1] = z[k] + T (x1[k] - r[k])               integral of the position error [m s]

with ``theta`` the estimated parameters and ``sat`` the clamp at the acceleration limit.
The gain ``(k1, k2, k3)`` is the discrete LQR of the augmented plant (LQI): the plant
sampled exactly (ZOH) at T, with the paper's continuous weights Q = diag(q1, q2), R sampled
exactly over the held input (:func:`npcs.control.lqr.sampled_weights`), augmented by the
discrete integrator ``z[k+1] = z[k] + T (x1[k] - r[k])`` weighted ``q_integral T z^2`` per
tick (the integral weight sampled by the rectangle rule the integrator itself uses). The
implemented closed loop is therefore exactly the designed one (its poles are the design's),
and at any rest point ``z`` stops only where ``x1 = r``: zero steady-state error whatever
the model gets wrong, the bias included.

Anti-windup by conditional integration (:func:`integrator_update_plain`).

Two forms compute the same law: :func:`servo_law_plain` / :func:`integrator_update_plain`,
readable numpy, and :func:`servo_law_fast` / :func:`integrator_update_fast`, the compiled rule
the control unit runs (``npcs.rules``, ``predictor.pxi``); tests hold them to 1e-12.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..model import NOMINAL_THETA
from ..rules import servo_input, servo_integrate
from .lqr import DiscreteLQR, dlqr, sampled_weights

__all__ = [
    "DEFAULT_Q_INTEGRAL",
    "THETA1_MIN",
    "ServoDesign",
    "design_servo",
    "feedforward",
    "feedforward_fast",
    "integrator_update_fast",
    "integrator_update_plain",
    "servo_gain",
    "servo_law_fast",
    "servo_law_plain",
]

FloatArray = NDArray[np.float64]

DEFAULT_Q_INTEGRAL = 2.0
"""Default weight on the integral of the position error [1/s^2, relative to q1 = 1].

With the paper's Q = diag(1, 0.5), R = 0.1 at T = 8 ms the closed loop's poles are
-1.94 and -1.21 +- 0.92j 1/s (the paper's LQR: -1.68 +- 0.58j), gain (6.91, 4.31, 4.39):
the integrator removes a bias within about 2.5 s, fast against the 20 s bias and the
10 s ramps of the paper's schedule, while the feedback stays about as slow as the paper's
(its delay robustness is what the networked loop lives on). Larger values track better
without a network (docs/controllers.md shows 0.5 .. 10) at higher gains."""

THETA1_MIN = 0.1
"""Floor on the estimated gain theta1 in the feedforward: the division by theta1 must not
blow up while the estimator is still converging (the paper's theta1 stays in [0.7, 1])."""


@dataclass(frozen=True)
class ServoDesign:
    """An LQI design of one axis.

    Attributes
    ----------
    gain : ndarray, shape (3,)
        ``(k1, k2, k3)`` on ``(x1 - r, x2 - r', z)`` [1/s^2, 1/s, 1/s^3].
    poles : ndarray, shape (3,), complex
        The closed loop's discrete poles, eigenvalues of ``Phi - Gamma K`` on the augmented plant.
    lqr : DiscreteLQR
        The whole discrete design (augmented Phi, Gamma, sampled weights, Riccati solution).
    dt : float  [s]
    theta : tuple of float
        The parameters the gain was designed on.
    """

    gain: FloatArray
    poles: NDArray[np.complex128]
    lqr: DiscreteLQR
    dt: float
    theta: tuple[float, float, float]


def design_servo(
    q: tuple[float, float] = (1.0, 0.5),
    q_integral: float = DEFAULT_Q_INTEGRAL,
    r: float = 0.1,
    *,
    dt: float = 0.008,
    theta: tuple[float, float, float] = NOMINAL_THETA,
) -> ServoDesign:
    """The LQI gain of one axis: discrete LQR of ``(x1, x2, z)`` sampled at ``dt``.

    Parameters
    ----------
    q : (float, float)
        Continuous weights on the position and velocity errors (config ``controller.q``).
    q_integral : float
        Weight on the integral of the position error, > 0 [1/s^2 relative to q1] (config
        ``controller.q_integral``: "weight on the integral of the position error in the servo
        (LQI) design; larger removes a bias faster and rings more").
    r : float
        Continuous input weight (config ``controller.r``).
    dt : float
        Sample time T [s].
    theta : (float, float, float)
        Parameters of the design model; the bias theta3 plays no part in the gain. The paper
        designs on the nominal (1, 0, 0); so does this by default.
    """
    if q_integral <= 0:
        raise ValueError(f"q_integral must be > 0, got {q_integral}")
    a = [[0.0, 1.0], [0.0, theta[1]]]
    b = [0.0, theta[0]]
    phi, gamma, qd, rd, nd = sampled_weights(a, b, np.diag(q), [[r]], dt)
    phi_a = np.zeros((3, 3))
    phi_a[:2, :2] = phi
    phi_a[2] = (dt, 0.0, 1.0)
    gamma_a = np.vstack([gamma, [[0.0]]])
    q_a = np.zeros((3, 3))
    q_a[:2, :2] = qd
    q_a[2, 2] = q_integral * dt
    design = dlqr(phi_a, gamma_a, q_a, rd, np.vstack([nd, [[0.0]]]))
    return ServoDesign(
        gain=np.ascontiguousarray(design.gain[0]),
        poles=design.poles,
        lqr=design,
        dt=float(dt),
        theta=(float(theta[0]), float(theta[1]), float(theta[2])),
    )


def servo_gain(q: tuple[float, float], q_integral: float, r: float, dt: float) -> FloatArray:
    """:func:`design_servo`'s gain on the nominal model, kept in the gains' file cache (so a run
    does not import scipy to get it)."""
    from .lqr import cached_gain

    key = (float(q[0]), float(q[1]), float(q_integral), float(r), float(dt))

    def solve() -> tuple[float, ...]:
        g = design_servo((key[0], key[1]), key[2], key[3], dt=key[4]).gain
        return float(g[0]), float(g[1]), float(g[2])

    return np.array(cached_gain("servo", key, solve, size=3))


def feedforward(r_vel: float, r_acc: float, theta: FloatArray) -> float:
    """The input that keeps the model on the reference: ``(r'' - theta2 r' - theta3) / theta1``.

    theta1 is floored at :data:`THETA1_MIN`.

    Parameters
    ----------
    r_vel, r_acc : float  [m/s, m/s^2]
    theta : ndarray, shape (3,)

    Returns
    -------
    float  [m/s^2]
    """
    return float((r_acc - theta[1] * r_vel - theta[2]) / max(float(theta[0]), THETA1_MIN))


def servo_law_plain(
    x: FloatArray,
    z: float,
    r_pos: float,
    r_vel: float,
    r_acc: float,
    theta: FloatArray,
    gain: FloatArray,
    limit: float,
) -> float:
    """The servo input of one axis for one tick (the readable reference form).

    Parameters
    ----------
    x : ndarray, shape (>= 2,)   state estimate (position, velocity) [m, m/s]
    z : float                    integral of the position error [m s]
    r_pos, r_vel, r_acc : float  reference at this tick [m, m/s, m/s^2]
    theta : ndarray, shape (3,)  estimated parameters (feedforward)
    gain : ndarray, shape (3,)   :attr:`ServoDesign.gain`
    limit : float                acceleration limit [m/s^2] (``np.inf`` for none)

    Returns
    -------
    float
        The input, clamped to ``[-limit, limit]`` [m/s^2].
    """
    e = np.array([x[0] - r_pos, x[1] - r_vel, z])
    u = feedforward(r_vel, r_acc, theta) - float(gain @ e)
    return float(np.clip(u, -limit, limit))


def integrator_update_plain(
    z: float,
    x: FloatArray,
    u: float,
    r_pos: float,
    gain: FloatArray,
    limit: float,
    dt: float,
) -> float:
    """The integrator after one tick, ``z + T (x1 - r)`` (the readable reference form).

    Anti-windup by conditional integration: while ``u`` sits at the limit and the new error
    would drive the unclamped law further past it (``-k3 dz`` of the sign of ``u``), ``z``
    stays. Chosen over back-calculation because it adds no tuning constant (a tracking time),
    leaves the linear design untouched whenever the limit is not reached, and the limit is
    met here only in transients (start, gaps, references the plant cannot follow) where
    freezing is what is wanted.

    Parameters
    ----------
    z : float                    integral before the tick [m s]
    x : ndarray, shape (>= 2,)   state estimate at the tick [m, m/s]
    u : float                    input held over the tick, as clamped [m/s^2]
    r_pos : float                reference position at the tick [m]
    gain : ndarray, shape (3,)   the servo gain (the sign of k3 decides the anti-windup)
    limit : float                acceleration limit [m/s^2]
    dt : float                   T [s]

    Returns
    -------
    float  [m s]
    """
    dz = dt * (float(x[0]) - r_pos)
    if abs(u) >= limit and -float(gain[2]) * dz * u > 0.0:
        return float(z)
    return float(z + dz)


def feedforward_fast(r_vel: float, r_acc: float, theta: FloatArray) -> float:
    """:func:`feedforward` as the compiled rule computes it (its servo law with zero gain)."""
    return float(servo_input(0.0, 0.0, 0.0, 0.0, r_vel, r_acc, theta, _ZERO_GAIN, np.inf))


def servo_law_fast(
    x: FloatArray,
    z: float,
    r_pos: float,
    r_vel: float,
    r_acc: float,
    theta: FloatArray,
    gain: FloatArray,
    limit: float,
) -> float:
    """The compiled rule (:func:`npcs.rules.servo_input`, what every engine runs), with the
    arguments of :func:`servo_law_plain`."""
    return float(servo_input(float(x[0]), float(x[1]), z, r_pos, r_vel, r_acc, theta, gain, limit))


def integrator_update_fast(
    z: float,
    x: FloatArray,
    u: float,
    r_pos: float,
    gain: FloatArray,
    limit: float,
    dt: float,
) -> float:
    """The compiled rule (:func:`npcs.rules.servo_integrate`), with the arguments of
    :func:`integrator_update_plain`."""
    return float(servo_integrate(z, float(x[0]), u, r_pos, gain, limit, dt))


_ZERO_GAIN = np.zeros(3)
