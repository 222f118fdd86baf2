"""Servo tracking: the discrete LQR design against python-control and quadrature, the LQI
loop's poles against its design, zero steady-state error under a bias, anti-windup, the
compiled law against the plain one, and the references' acceleration column."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs.control.lqr import axis_discrete_lqr, axis_lqr_gain, sampled_weights
from npcs.control.tracking import (
    THETA1_MIN,
    design_servo,
    feedforward,
    feedforward_fast,
    integrator_update_fast,
    integrator_update_plain,
    servo_law_fast,
    servo_law_plain,
)
from npcs.model import zoh_step
from npcs.reference import CircleReference, LineSineReference, ReferenceTable, SineReference

DT = 0.008


# ---------------------------------------------------------------- discrete design


@pytest.mark.parametrize("theta2", [0.0, -0.5, 0.4])
def test_sampled_weights_against_quadrature(theta2: float) -> None:
    # the tick's cost integral of x(t)'Q x(t) + u'R u, x(t) = e^{At} x0 + int e^{As} B u
    a = np.array([[0.0, 1.0], [0.0, theta2]])
    b = np.array([[0.0], [0.8]])
    q, r = np.diag([1.0, 0.5]), np.array([[0.1]])
    dt = 0.05
    _, _, qd, rd, nd = sampled_weights(a, b, q, r, dt)
    ext = np.zeros((3, 3))
    ext[:2, :2], ext[:2, 2:] = a, b
    w = scipy.linalg.block_diag(q, r)
    num, _ = scipy.integrate.quad_vec(
        lambda t: scipy.linalg.expm(ext * t).T @ w @ scipy.linalg.expm(ext * t), 0.0, dt, epsabs=1e-14
    )
    np.testing.assert_allclose(qd, num[:2, :2], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(nd, num[:2, 2:], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(rd, num[2:, 2:], rtol=1e-9)


def test_discrete_lqr_matches_python_control_and_tends_to_continuous() -> None:
    d = axis_discrete_lqr((1.0, 0.5), 0.1, DT)
    k_ref, s_ref, e_ref = control.dlqr(d.phi, d.gamma, d.qd, d.rd, d.nd)
    np.testing.assert_allclose(d.gain, k_ref, rtol=1e-9)
    np.testing.assert_allclose(d.riccati, s_ref, rtol=1e-9)
    np.testing.assert_allclose(np.sort_complex(d.poles), np.sort_complex(e_ref), rtol=1e-9)
    # the exact sampling converges to the continuous design as T -> 0 (error O(T))
    k_c = axis_lqr_gain((1.0, 0.5), 0.1)
    fine = axis_discrete_lqr((1.0, 0.5), 0.1, 1e-5).gain[0]
    np.testing.assert_allclose(fine, k_c, rtol=1e-4)
    assert not np.allclose(d.gain[0], k_c, rtol=1e-3)  # at 8 ms the sampling matters


# ---------------------------------------------------------------- LQI


def _closed_loop_matrix(design, theta: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The implemented loop (plant ZOH, servo law, integrator update) as a matrix on (x1, x2, z),
    reference and bias zero: its columns are the images of the unit vectors."""
    cols = []
    for e in np.eye(3):
        x, z = e[:2], e[2]
        u = servo_law_fast(x, z, 0.0, 0.0, 0.0, theta, design.gain, np.inf)
        z1 = integrator_update_fast(z, x, u, 0.0, design.gain, np.inf, DT)
        cols.append([*zoh_step(x, u, theta, DT), z1])
    return np.array(cols).T


@pytest.mark.parametrize("q_integral", [0.5, 2.0, 10.0])
@pytest.mark.parametrize("theta", [(1.0, 0.0, 0.0), (0.7, -0.5, 0.0)])
def test_lqi_closed_loop_poles_are_the_design(q_integral: float, theta: tuple[float, float, float]) -> None:
    design = design_servo(q_integral=q_integral, dt=DT, theta=theta)
    m = _closed_loop_matrix(design, np.asarray(theta))
    got = np.sort_complex(np.linalg.eigvals(m))
    np.testing.assert_allclose(got, np.sort_complex(design.poles), atol=1e-12)
    assert np.all(np.abs(design.poles) < 1.0)
    # and the design is the discrete LQR of the augmented system (python-control's solver)
    lq = design.lqr
    k_ref, _, _ = control.dlqr(lq.phi, lq.gamma, lq.qd, lq.rd, lq.nd)
    np.testing.assert_allclose(design.gain, k_ref[0], rtol=1e-8)


def test_zero_steady_state_error_with_constant_bias() -> None:
    # the plant has a bias and another gain and damping than the controller's model (nominal);
    # the integrator must remove the offset exactly; without it, theta3 / (theta1 k1) remains
    true = np.array([0.8, -0.3, 0.07])
    model = np.array([1.0, 0.0, 0.0])
    design = design_servo(dt=DT)
    r = 0.05

    def run(gain: np.ndarray, n: int) -> float:
        x, z = np.zeros(2), 0.0
        for _ in range(n):
            u = servo_law_fast(x, z, r, 0.0, 0.0, model, gain, np.inf)
            z = integrator_update_fast(z, x, u, r, gain, np.inf, DT)
            x = zoh_step(x, u, true, DT)
        return float(x[0] - r)

    # the true loop's slowest mode sets the time to settle to 1e-12 of the initial error
    m = _closed_loop_matrix(design, true)
    rho = float(np.max(np.abs(np.linalg.eigvals(m))))
    assert rho < 1.0
    n = int(np.ceil(np.log(1e-12) / np.log(rho)))
    assert abs(run(design.gain, n)) < 1e-12 * max(r, true[2]) * 1e3
    no_int = design.gain * np.array([1.0, 1.0, 0.0])
    offset = run(no_int, n)
    # the steady state of u = -k1 e - k2 v with x2' = 0.8 u - 0.3 v + 0.07: e = theta3 / (theta1 k1)
    np.testing.assert_allclose(offset, true[2] / (true[0] * design.gain[0]), rtol=1e-6)


def test_anti_windup_freezes_the_integrator_only_into_the_limit() -> None:
    gain = design_servo(dt=DT).gain
    lim = 0.2
    x = np.array([-0.5, 0.0])  # far below the reference: the law wants a large positive u
    u = servo_law_fast(x, 0.0, 0.0, 0.0, 0.0, np.array([1.0, 0.0, 0.0]), gain, lim)
    assert u == lim
    # integrating e = x1 - r < 0 gives dz < 0, -k3 dz > 0: further into the limit: frozen
    assert integrator_update_fast(1.0, x, u, 0.0, gain, lim, DT) == 1.0
    # the opposite error unwinds it
    assert integrator_update_fast(1.0, -x, u, 0.0, gain, lim, DT) == pytest.approx(1.0 + DT * 0.5)
    # below the limit it integrates
    assert integrator_update_fast(1.0, x, 0.1, 0.0, gain, lim, DT) == pytest.approx(1.0 - DT * 0.5)


def test_anti_windup_shortens_the_overshoot_after_saturation() -> None:
    # a step the limit cannot follow quickly: with windup the integrator overshoots further
    theta = np.array([1.0, 0.0, 0.0])
    design = design_servo(dt=DT)
    lim = 0.3

    def overshoot(windup: bool) -> float:
        x, z, peak = np.zeros(2), 0.0, 0.0
        for _ in range(2500):
            u = servo_law_fast(x, z, 0.5, 0.0, 0.0, theta, design.gain, lim)
            big = np.inf if windup else lim
            z = integrator_update_fast(z, x, u, 0.5, design.gain, big, DT)
            x = zoh_step(x, u, theta, DT)
            peak = max(peak, x[0] - 0.5)
        return peak

    assert overshoot(windup=False) < 0.5 * overshoot(windup=True)


@given(
    x=st.tuples(st.floats(-1, 1), st.floats(-1, 1)),
    z=st.floats(-1, 1),
    r=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-5, 5)),
    theta=st.tuples(st.floats(-0.5, 2), st.floats(-1, 1), st.floats(-0.5, 0.5)),
    limit=st.sampled_from([0.1, 1.0, np.inf]),
    q_integral=st.sampled_from([0.5, 2.0]),
)
@settings(max_examples=200, deadline=None)
def test_fast_equals_plain(
    x: tuple[float, float],
    z: float,
    r: tuple[float, float, float],
    theta: tuple[float, float, float],
    limit: float,
    q_integral: float,
) -> None:
    gain = design_servo(q_integral=q_integral, dt=DT).gain
    xa, th = np.array(x), np.array(theta)
    u_p = servo_law_plain(xa, z, *r, th, gain, limit)
    u_f = servo_law_fast(xa, z, *r, th, gain, limit)
    assert abs(u_p - u_f) <= 1e-12 * max(1.0, abs(u_p))
    assert abs(u_p) <= limit
    assert abs(feedforward(r[1], r[2], th) - feedforward_fast(r[1], r[2], th)) <= 1e-12 * max(
        1.0, abs(feedforward(r[1], r[2], th))
    )
    z_p = integrator_update_plain(z, xa, u_p, r[0], gain, limit, DT)
    z_f = integrator_update_fast(z, xa, u_f, r[0], gain, limit, DT)
    assert abs(z_p - z_f) <= 1e-12


def test_feedforward_inverts_the_model_and_floors_theta1() -> None:
    theta = np.array([0.7, -0.5, 0.1])
    u = feedforward(0.2, 0.3, theta)
    assert theta[0] * u + theta[1] * 0.2 + theta[2] == pytest.approx(0.3, rel=1e-12)
    assert feedforward(0.0, 1.0, np.array([0.0, 0.0, 0.0])) == pytest.approx(1.0 / THETA1_MIN)


# ---------------------------------------------------------------- reference acceleration


@pytest.mark.parametrize(
    "ref",
    [
        SineReference(0.1, 0.2),
        CircleReference((-0.45, -0.11, 0.35), (1.0, 0.0, 1.0), 0.1, 0.2),
        LineSineReference((0.1, 0.2, 0.3), (1.0, -2.0, 0.5), 0.1, 0.3),
    ],
)
def test_reference_columns_are_derivatives(ref) -> None:  # type: ignore[no-untyped-def]
    t = np.linspace(0.0, 7.0, 701)
    h = 1e-5
    out = ref.at(t)
    assert out.shape == (ref.n_axes, t.size, 3)
    # central differences: velocity of the position, acceleration of the velocity
    dp = (ref.at(t + h)[:, :, 0] - ref.at(t - h)[:, :, 0]) / (2 * h)
    dv = (ref.at(t + h)[:, :, 1] - ref.at(t - h)[:, :, 1]) / (2 * h)
    np.testing.assert_allclose(out[:, :, 1], dp, atol=1e-8)
    np.testing.assert_allclose(out[:, :, 2], dv, atol=1e-7)
    table = ReferenceTable(ref, DT, 10).ensure(50)
    assert table.shape[2] == 3 and table.flags.c_contiguous
