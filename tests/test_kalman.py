"""The Kalman filter: its gain settles on the discrete Riccati solution, its innovations are
white when the world is its model, the compiled step equals the plain one, gaps are
predicted through and reordered samples skipped."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs.control.kalman import (
    KalmanFilter,
    kalman_observe_fast,
    kalman_observe_plain,
    process_noise,
    steady_state_gain,
)
from npcs.model import linear_model, zoh_coefficients

DT = 0.008
NOISE = (1e-3, 1e-3)


def _simulate(theta: np.ndarray, accel_std: float, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The filter's own model: held acceleration disturbance, noisy position and velocity."""
    rng = np.random.default_rng(seed)
    _, _, g1, g2 = (float(c) for c in zoh_coefficients(float(theta[1]), DT))
    phi, _ = linear_model(theta, DT)
    x = np.zeros(2)
    ys = np.empty((n, 2))
    us = 0.2 * np.sin(np.arange(n) * DT * 2.0)  # a known input, so the bias and gain matter
    for k in range(n):
        ys[k] = x + rng.standard_normal(2) * NOISE
        w = theta[0] * us[k] + theta[2] + accel_std * rng.standard_normal()
        x = phi @ x + np.array([g1, g2]) * w
    return ys, us


@pytest.mark.parametrize("theta", [(1.0, 0.0, 0.0), (0.7, -0.5, 0.1)])
@pytest.mark.parametrize("accel_std", [0.005, 0.02, 0.2])
def test_gain_settles_on_the_riccati_solution(theta: tuple[float, float, float], accel_std: float) -> None:
    th = np.asarray(theta)
    phi, _ = linear_model(th, DT)
    q = process_noise(th, DT, accel_std)
    r = np.diag(np.square(NOISE))
    p_dare = scipy.linalg.solve_discrete_are(phi.T, np.eye(2), q, r)
    gain_dare = p_dare @ np.linalg.inv(p_dare + r)
    # the filter's own recursion from its first sample, 4000 ticks
    x, p, inn = np.zeros(2), np.diag(np.square(NOISE)), np.zeros(2)
    for _ in range(4000):
        kalman_observe_fast(x, p, np.zeros(2), np.zeros(1), th, DT, accel_std, np.asarray(NOISE), inn)
    p_prior = phi @ p @ phi.T + q
    np.testing.assert_allclose(p_prior, p_dare, rtol=1e-7)
    np.testing.assert_allclose(p_prior @ np.linalg.inv(p_prior + r), gain_dare, rtol=1e-7, atol=1e-12)
    gain, p_ss = steady_state_gain(th, DT, NOISE, accel_std)
    np.testing.assert_allclose(gain, gain_dare, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(p_ss, p_dare, rtol=1e-9)


def _ljung_box_p(e: np.ndarray, lags: int) -> float:
    e = e - e.mean()
    n = e.size
    c0 = float(e @ e)
    rho = np.array([float(e[k:] @ e[:-k]) / c0 for k in range(1, lags + 1)])
    q = n * (n + 2) * float(np.sum(rho**2 / (n - np.arange(1, lags + 1))))
    return float(scipy.stats.chi2.sf(q, lags))


def _innovations(accel_std_filter: float, accel_std_world: float, seed: int) -> np.ndarray:
    theta = np.array([0.8, -0.3, 0.05])
    ys, us = _simulate(theta, accel_std_world, 6000, seed)
    kf = KalmanFilter(1, time_step=DT, noise_std=NOISE, accel_std=accel_std_filter)
    out = []
    for k in range(ys.shape[0]):
        kf.observe(k, ys[k][None, :], np.array([us[k - 1] if k else 0.0]), theta[None, :])
        if k >= 500:  # past the transient
            out.append(kf.innovation[0].copy())
    return np.array(out)


def test_innovations_are_white_when_the_filter_matches_the_world() -> None:
    inn = _innovations(0.02, 0.02, seed=7)
    n = inn.shape[0]
    bound = 2.0 / np.sqrt(n)
    for ch in range(2):
        e = inn[:, ch] - inn[:, ch].mean()
        rho = np.array([e[k:] @ e[:-k] for k in range(1, 31)]) / (e @ e)
        # at most a few of the 30 lags outside +-2/sqrt(N) (5 % expected), and Ljung-Box at 1 %
        assert np.sum(np.abs(rho) > bound) <= 4, rho
        assert _ljung_box_p(inn[:, ch], 20) > 0.01
    # and their size is the one the filter predicts: mean NIS = 2 (chi-square, 2 dof)
    _, p_prior = steady_state_gain(np.array([0.8, -0.3, 0.05]), DT, NOISE, 0.02)
    s_inv = np.linalg.inv(p_prior + np.diag(np.square(NOISE)))
    nis = np.einsum("ki,ij,kj->k", inn, s_inv, inn)
    assert abs(nis.mean() - 2.0) < 4.0 * 2.0 / np.sqrt(n)  # 4 standard errors of the mean


def test_whiteness_check_has_power_against_a_wrong_model() -> None:
    # the same data through a filter that believes 50x less disturbance: coloured innovations
    inn = _innovations(0.0004, 0.02, seed=7)
    assert min(_ljung_box_p(inn[:, ch], 20) for ch in range(2)) < 1e-6


@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 12),
    accel_std=st.sampled_from([0.0, 0.01, 0.3]),
    noise=st.sampled_from([(1e-3, 1e-3), (1e-2, 1e-4), (0.0, 0.0)]),
)
@settings(max_examples=150, deadline=None)
def test_fast_equals_plain(seed: int, n: int, accel_std: float, noise: tuple[float, float]) -> None:
    rng = np.random.default_rng(seed)
    theta = np.array([rng.uniform(0.5, 1.5), rng.uniform(-1.0, 0.5), rng.uniform(-0.2, 0.2)])
    a = rng.normal(0, 1e-3, (2, 2))
    p0 = a @ a.T + np.diag(np.square(np.maximum(noise, 1e-6)))
    x0 = rng.normal(0, 0.1, 2)
    y = rng.normal(0, 0.1, 4)
    u = rng.normal(0, 0.5, n)
    out = []
    for fn in (kalman_observe_plain, kalman_observe_fast):
        x, p, inn = x0.copy(), p0.copy(), np.zeros(2)
        fn(x, p, y, u, theta, DT, accel_std, np.asarray(noise), inn)
        out.append((x, p, inn))
    (xp, pp, ip), (xf, pf, if_) = out
    # states of order 0.1 m: agreement to 1e-12 of that scale (a gain near one, with no
    # measurement noise, cancels most digits of the update)
    np.testing.assert_allclose(xf, xp, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pf, pp, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(if_, ip, rtol=1e-12, atol=1e-12)


def test_gap_is_predicted_with_the_sent_inputs() -> None:
    # noise-free world and a filter that trusts its model: across a gap of 10 ticks the
    # estimate is the model's prediction with the inputs sent, and the covariance grows
    theta = np.array([0.9, -0.2, 0.03])
    x_true = np.array([0.01, 0.05])
    kf = KalmanFilter(1, time_step=DT, noise_std=(1e-3, 1e-3), accel_std=0.02)
    kf.observe(0, x_true[None, :], np.zeros(1), theta[None, :])
    p_before = kf.p[0].copy()
    u = np.linspace(-0.3, 0.4, 10)
    x = x_true.copy()
    _, _, g1, g2 = (float(c) for c in zoh_coefficients(float(theta[1]), DT))
    phi, _ = linear_model(theta, DT)
    for k in range(10):
        x = phi @ x + np.array([g1, g2]) * (theta[0] * u[k] + theta[2])
    # the sample at tick 10 is the truth; the innovation is zero when the prediction used u
    kf.observe(10, x[None, :], u[-1:], theta[None, :], sent=u[None, :-1])
    np.testing.assert_allclose(kf.innovation[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(kf.x[0], x, atol=1e-15)
    assert kf.gap_ticks == 9
    # holding u_prev through the gap instead (no sent inputs) predicts wrongly
    kf2 = KalmanFilter(1, time_step=DT, noise_std=(1e-3, 1e-3), accel_std=0.02)
    kf2.observe(0, x_true[None, :], np.zeros(1), theta[None, :])
    kf2.observe(10, x[None, :], u[-1:], theta[None, :])
    assert np.abs(kf2.innovation[0]).max() > 1e-5
    # a gap leaves more uncertainty than a tick
    kf3 = KalmanFilter(1, time_step=DT, noise_std=(1e-3, 1e-3), accel_std=0.02)
    kf3.observe(0, x_true[None, :], np.zeros(1), theta[None, :])
    kf3.observe(1, x_true[None, :], np.zeros(1), theta[None, :])
    assert np.trace(kf.p[0]) > np.trace(kf3.p[0])
    assert np.trace(p_before) > 0


def test_reordered_samples_are_skipped() -> None:
    theta = np.array([[1.0, 0.0, 0.0]])
    kf = KalmanFilter(1, time_step=DT)
    assert kf.observe(5, np.array([[0.1, 0.0]]), np.zeros(1), theta)
    assert kf.observe(7, np.array([[0.1, 0.0]]), np.zeros(1), theta)
    x = kf.x.copy()
    assert not kf.observe(6, np.array([[5.0, 5.0]]), np.zeros(1), theta)
    assert not kf.observe(7, np.array([[5.0, 5.0]]), np.zeros(1), theta)
    np.testing.assert_array_equal(kf.x, x)
    assert kf.skipped == 2 and kf.tick == 7


def test_sent_inputs_are_clamped_as_the_plant_clamps_them() -> None:
    theta = np.array([[1.0, 0.0, 0.0]])
    a = KalmanFilter(1, time_step=DT, accel_limit=1.0, accel_std=0.0)
    b = KalmanFilter(1, time_step=DT, accel_limit=1.0, accel_std=0.0)
    for f in (a, b):
        f.observe(0, np.zeros((1, 2)), np.zeros(1), theta)
    a.observe(5, np.zeros((1, 2)), np.array([0.5]), theta, sent=np.array([[9.0, 9.0, 9.0, 9.0]]))
    b.observe(5, np.zeros((1, 2)), np.array([0.5]), theta, sent=np.array([[1.0, 1.0, 1.0, 1.0]]))
    np.testing.assert_array_equal(a.x, b.x)
