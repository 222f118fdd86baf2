"""LQR gain and plant discretisation against closed forms and python-control."""

from __future__ import annotations

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs.control.lqr import axis_lqr_gain, delay_margin_s, frozen_delay_margin_s, lqr_gain
from npcs.model import linear_model, rk4_step, theta_schedule, zoh_coefficients, zoh_step


def test_paper_gain() -> None:
    k = axis_lqr_gain((1.0, 0.5), 0.1)
    np.testing.assert_allclose(k, [3.1623, 3.3652], atol=5e-5)


@given(q1=st.floats(0.01, 100), q2=st.floats(0.0, 100), r=st.floats(0.01, 10))
@settings(max_examples=50, deadline=None)
def test_double_integrator_closed_form(q1: float, q2: float, r: float) -> None:
    # For x1' = x2, x2' = u: K = [sqrt(q1/r), sqrt(q2/r + 2 sqrt(q1/r))]
    k = axis_lqr_gain((q1, q2), r)
    k1 = np.sqrt(q1 / r)
    np.testing.assert_allclose(k, [k1, np.sqrt(q2 / r + 2 * k1)], rtol=1e-7)


@pytest.mark.parametrize("theta", [(1.0, 0.0, 0.0), (0.7, -0.5, 0.0), (1.3, 0.4, 0.0)])
def test_gain_matches_python_control(theta: tuple[float, float, float]) -> None:
    a = np.array([[0.0, 1.0], [0.0, theta[1]]])
    b = np.array([[0.0], [theta[0]]])
    q, r = np.diag([1.0, 0.5]), np.array([[0.1]])
    k_ref, _, _ = control.lqr(a, b, q, r)
    np.testing.assert_allclose(lqr_gain(a, b, q, r), k_ref, rtol=1e-9)
    np.testing.assert_allclose(axis_lqr_gain((1.0, 0.5), 0.1, theta), np.ravel(k_ref), rtol=1e-9)


@given(theta2=st.floats(-5, 5), dt=st.sampled_from([0.001, 0.008, 0.05]))
@settings(max_examples=100, deadline=None)
def test_zoh_matches_matrix_exponential(theta2: float, dt: float) -> None:
    from scipy.linalg import expm

    # augmented [A B; 0 0] exponential gives Phi and Gamma for the input w
    m = np.zeros((3, 3))
    m[0, 1] = 1.0
    m[1, 1] = theta2
    m[1, 2] = 1.0
    e = expm(m * dt)
    phi12, phi22, g1, g2 = (float(c) for c in zoh_coefficients(theta2, dt))
    np.testing.assert_allclose(
        [phi12, phi22, g1, g2], [e[0, 1], e[1, 1], e[0, 2], e[1, 2]], rtol=1e-10, atol=1e-15
    )


@pytest.mark.parametrize("side", [1 - 1e-9, 1 + 1e-9, -(1 - 1e-9), -(1 + 1e-9)])
def test_zoh_accurate_at_series_switch(side: float) -> None:
    # the closed form is replaced by a series for |theta2 T| < 1e-2; both sides stay exact
    from scipy.linalg import expm

    dt = 0.008
    theta2 = 1e-2 / dt * side
    m = np.zeros((3, 3))
    m[0, 1], m[1, 1], m[1, 2] = 1.0, theta2, 1.0
    e = expm(m * dt)
    c = [float(v) for v in zoh_coefficients(theta2, dt)]
    np.testing.assert_allclose(c, [e[0, 1], e[1, 1], e[0, 2], e[1, 2]], rtol=1e-12)


def test_rk4_exact_for_double_integrator() -> None:
    # x'' = theta1 u + theta3 is a polynomial of degree 2 in t: RK4 integrates it exactly
    x = np.array([0.3, -0.7])
    th = np.array([0.8, 0.0, 0.05])
    np.testing.assert_allclose(rk4_step(x, 1.7, th, 0.008), zoh_step(x, 1.7, th, 0.008), rtol=0, atol=1e-15)


def test_linear_model_is_zoh_without_bias() -> None:
    th = np.array([0.9, -0.4, 0.3])
    phi, gamma = linear_model(th, 0.008)
    x = np.array([0.1, 0.2])
    expected = zoh_step(x, 2.0, np.array([0.9, -0.4, 0.0]), 0.008)
    np.testing.assert_allclose(phi @ x + gamma * 2.0, expected, rtol=1e-14)


def test_paper_schedule() -> None:
    t = np.array([0.0, 14.9, 20.0, 25.0, 29.9, 30.0, 45.0, 55.0])
    th = theta_schedule("paper", t)
    np.testing.assert_allclose(th[:, 0], [1.0, 1.0, 0.85, 0.7, 0.7, 0.7, 0.85, 1.0])
    np.testing.assert_allclose(th[:, 1], [-0.2, -0.2, -0.2, -0.2, -0.2, -0.5, -0.5, -0.5])
    np.testing.assert_allclose(th[:, 2], 0.1 * np.sin(2 * np.pi * t / 20.0))
    assert (theta_schedule("none", t) == [1.0, 0.0, 0.0]).all()


@pytest.mark.parametrize("theta", [(1.0, 0.0, 0.0), (0.7, -0.5, 0.0), (1.0, -0.2, 0.3), (1.3, 0.4, 0.0)])
def test_delay_margin_equals_python_control(theta: tuple[float, float, float]) -> None:
    # the loop without predictor, u(t) = -K x(t - tau): phase margin over crossover of
    # L(s) = theta1 (K2 s + K1) / (s (s - theta2)), against python-control's margin()
    gain = axis_lqr_gain((1.0, 0.5), 0.1)
    loop = control.tf([theta[0] * gain[1], theta[0] * gain[0]], [1.0, -theta[1], 0.0])
    _, pm_deg, _, wc = control.margin(loop)
    assert delay_margin_s(gain, theta) == pytest.approx(np.deg2rad(pm_deg) / wc, abs=1e-9)


def test_frozen_delay_margin_of_the_paper_schedule() -> None:
    # the schedule's damping only adds phase: its frozen-parameter margin exceeds the nominal 375 ms
    gain = axis_lqr_gain((1.0, 0.5), 0.1)
    theta = theta_schedule("paper", np.arange(0.0, 60.0, 0.008))
    worst = frozen_delay_margin_s(gain, theta)
    assert delay_margin_s(gain) == pytest.approx(0.3751, abs=1e-4)
    # more gain shortens the margin, more damping lengthens it: the worst corner is theta1 = 1
    # with the lighter damping theta2 = -0.2
    assert worst == pytest.approx(delay_margin_s(gain, (1.0, -0.2, 0.0)), abs=1e-12)
    assert worst > delay_margin_s(gain)
