"""The predictor and estimator: compiled and plain forms agree; the model modes agree where
the model makes them equal; RLS recovers constant parameters."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs.control.estimator import RLSEstimator, rls_update_fast, rls_update_plain
from npcs.control.lqr import axis_lqr_gain
from npcs.control.predictor import plan_fast, plan_plain
from npcs.model import zoh_step

GAIN = axis_lqr_gain((1.0, 0.5), 0.1)
DT = 0.008


def _case(seed: int, n_axes: int, m: int, rtt: int, width: int) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    a = m + rtt
    s = max(m, a - width // 2)
    return {
        "y": rng.normal(0, 0.1, (n_axes, 4)),
        "theta": np.column_stack(
            [rng.uniform(0.5, 1.5, n_axes), rng.uniform(-1, 0.5, n_axes), rng.uniform(-0.2, 0.2, n_axes)]
        ),
        "m": m,
        "a": a,
        "s": s,
        "planned": rng.normal(0, 0.3, (n_axes, rtt)),
        "ref": rng.normal(0, 0.1, (n_axes, s + width + 5, 2)),
        "width": width,
    }


def _plan(fn, c, integrator: bool, pred: bool, old: bool, delayed: bool = False) -> np.ndarray:  # type: ignore[no-untyped-def]
    out = np.zeros((c["y"].shape[0], c["width"]))
    fn(
        c["y"],
        c["theta"],
        GAIN,
        DT,
        integrator,
        pred,
        old,
        delayed,
        c["m"],
        c["a"],
        c["s"],
        c["planned"],
        c["ref"],
        out,
    )
    return out


@given(
    seed=st.integers(0, 2**32 - 1),
    n_axes=st.integers(1, 3),
    m=st.integers(0, 50),
    rtt=st.integers(0, 60),
    width=st.integers(1, 32),
    integrator=st.booleans(),
    pred=st.booleans(),
    old=st.booleans(),
    delayed=st.booleans(),
)
@settings(max_examples=300, deadline=None)
def test_fast_plan_equals_plain(
    seed: int,
    n_axes: int,
    m: int,
    rtt: int,
    width: int,
    integrator: bool,
    pred: bool,
    old: bool,
    delayed: bool,
) -> None:
    c = _case(seed, n_axes, m, rtt, width)
    fast = _plan(plan_fast, c, integrator, pred, old, delayed)
    plain = _plan(plan_plain, c, integrator, pred, old, delayed)
    np.testing.assert_allclose(fast, plain, rtol=1e-12, atol=1e-12)


def test_delayed_lqr_reading_is_the_local_law_applied_late() -> None:
    # without the predictor, the plain delayed LQR: the whole window is -K (y[m] - r[m]), whatever
    # the model, the RTT or the inputs already sent; the paper's reading uses the reference at a
    c = _case(11, 2, 7, 25, 16)
    out = _plan(plan_plain, c, True, False, True, True)
    for ax in range(2):
        expected = -(GAIN @ (c["y"][ax, :2] - c["ref"][ax, c["m"]]))
        np.testing.assert_allclose(out[ax], expected, rtol=0, atol=1e-15)
    paper = _plan(plan_plain, c, True, False, False, False)
    a, s = c["a"], c["s"]
    np.testing.assert_allclose(paper[0, a - s], -(GAIN @ (c["y"][0, :2] - c["ref"][0, a])), atol=1e-15)


@given(seed=st.integers(0, 2**32 - 1), rtt=st.integers(0, 60), old=st.booleans())
@settings(max_examples=100, deadline=None)
def test_integrator_and_matrix_agree_without_bias(seed: int, rtt: int, old: bool) -> None:
    # theta2 = theta3 = 0: RK4 is exact on the double integrator, as is the ZOH model
    c = _case(seed, 1, 10, rtt, 16)
    c["theta"] = np.array([[np.random.default_rng(seed).uniform(0.5, 1.5), 0.0, 0.0]])
    a = _plan(plan_fast, c, True, True, old)
    b = _plan(plan_fast, c, False, True, old)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_modes_differ_by_rk4_error_with_damping() -> None:
    # with theta2 != 0, RK4 differs from the exact ZOH only by its truncation error O((theta2 T)^5)
    c = _case(3, 1, 0, 40, 16)
    c["theta"] = np.array([[1.0, -0.5, 0.0]])
    diff = np.abs(_plan(plan_fast, c, True, True, True) - _plan(plan_fast, c, False, True, True)).max()
    assert 0 < diff < 1e-9


def test_prediction_matches_exact_plant() -> None:
    # with use_old_control and a perfect model, the closed loop from a starts at the plant's state
    c = _case(5, 1, 0, 30, 16)
    theta = np.array([0.8, -0.3, 0.05])
    c["theta"] = theta[None, :]
    out = _plan(plan_plain, c, True, True, True)
    x = c["y"][0, :2].copy()
    for u in c["planned"][0]:
        x = zoh_step(x, u, theta, DT)
    expected_first = -(GAIN @ (x - c["ref"][0, c["a"]]))
    # RK4 vs exact ZOH over 30 ticks: agreement to RK4's error
    assert abs(out[0, c["a"] - c["s"]] - expected_first) < 1e-9


@given(seed=st.integers(0, 2**32 - 1), lam=st.floats(0.9, 1.0))
@settings(max_examples=100, deadline=None)
def test_rls_fast_equals_plain(seed: int, lam: float) -> None:
    rng = np.random.default_rng(seed)
    t1, p1 = rng.normal(size=3), np.eye(3) * rng.uniform(0.1, 10)
    t2, p2 = t1.copy(), p1.copy()
    for _ in range(50):
        phi = np.array([rng.normal(), rng.normal(), 1.0])
        z = rng.normal()
        rls_update_plain(t1, p1, phi, z, lam)
        rls_update_fast(t2, p2, phi, z, lam)
    np.testing.assert_allclose(t2, t1, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(p2, p1, rtol=1e-9, atol=1e-12)


def test_rls_recovers_constant_parameters() -> None:
    # noise-free samples of the regression with persistent excitation; the prior is forgotten
    # (0.995^4000 ~ 2e-9), so the estimate is exact
    theta = np.array([0.7, -0.5, 0.08])
    est = RLSEstimator(1, forgetting_factor=0.995, p0=100.0)
    rng = np.random.default_rng(0)
    y2 = 0.0
    for _ in range(4000):
        u = rng.normal()
        y2_next = y2 + DT * (theta[0] * u + theta[1] * y2 + theta[2])
        est.update(u, y2, y2_next, DT)
        y2 = y2_next
    np.testing.assert_allclose(est.theta[0], theta, atol=1e-6)


def test_rls_forgetting_tracks_a_step() -> None:
    rng = np.random.default_rng(1)
    est = RLSEstimator(1, forgetting_factor=0.99, p0=10.0)
    y2 = 0.0
    for k in range(3000):
        gain = 1.0 if k < 1500 else 0.6
        u = rng.normal()
        y2_next = y2 + DT * gain * u
        est.update(u, y2, y2_next, DT)
        y2 = y2_next
    assert abs(est.theta[0, 0] - 0.6) < 1e-3


def test_rls_ignores_non_finite() -> None:
    est = RLSEstimator(1, forgetting_factor=0.999)
    est.update(np.nan, 0.0, 0.1, DT)
    est.update(1.0, np.inf, 0.1, DT)
    assert est.n_updates == 0
    assert np.isfinite(est.theta).all()


def _noisy_plant_samples(n: int, sigma: float, seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """State packets of a plant with constant theta under a multi-sine input, noisy velocity."""
    rng = np.random.default_rng(seed)
    theta = np.array([0.8, -0.4, 0.05])
    t = np.arange(n) * DT
    u = 0.5 * np.sin(2 * np.pi * 0.3 * t) + 0.3 * np.sin(2 * np.pi * 1.1 * t + 1.0)
    x = np.zeros(2)
    y2 = np.empty(n)
    for k in range(n):
        y2[k] = x[1] + sigma * rng.standard_normal()
        x = zoh_step(x, u[k], theta, DT)
    packets = []
    for k in range(n):
        packets.append(np.array([[0.0, y2[k], y2[k - 1] if k else 0.0, u[k - 1] if k else 0.0]]))
    return theta, packets


def test_one_tick_regression_is_biased_by_noise_as_theory_says() -> None:
    # errors in variables: the regressor y2[k-1] carries the noise that the target
    # (y2[k] - y2[k-1]) / T carries with weight -1/T, so theta2 is biased by about
    # -(sigma^2 / T) / var(y2) (with the other regressors nearly uncorrelated)
    sigma, n = 1e-2, 40_000
    theta, packets = _noisy_plant_samples(n, sigma)
    est = RLSEstimator(1, forgetting_factor=1.0, p0=1e3, time_step=DT, baseline_ticks=1)
    for k, p in enumerate(packets):
        est.observe(k, p)
    var_y2 = float(np.var([p[0, 1] for p in packets]))
    predicted = -(sigma**2 / DT) / var_y2
    assert abs((est.theta[0, 1] - theta[1]) / predicted - 1) < 0.35


def test_long_baseline_regression_is_unbiased_and_survives_loss() -> None:
    sigma, n = 1e-2, 40_000
    theta, packets = _noisy_plant_samples(n, sigma)
    for loss in (0.0, 0.25):
        keep = np.random.default_rng(1).random(n) >= loss
        est = RLSEstimator(1, forgetting_factor=1.0, p0=1e3, time_step=DT, baseline_ticks=25)
        for k, p in enumerate(packets):
            if keep[k]:
                est.observe(k, p)
        # the one-tick bias above is about -1.4 here; the long baseline leaves a few per cent
        assert np.abs(est.theta[0] - theta).max() < 0.05, (loss, est.theta[0])
        assert est.n_updates > 0.5 * keep.sum()


def test_long_baseline_exact_without_noise() -> None:
    theta, packets = _noisy_plant_samples(4000, 0.0)
    est = RLSEstimator(1, forgetting_factor=0.999, p0=1e3, time_step=DT, baseline_ticks=25)
    for k, p in enumerate(packets):
        est.observe(k, p)
    # trapezoid mean of x2 and the ZOH step differ only at O(T^2): a small, known-sign residual
    np.testing.assert_allclose(est.theta[0], theta, atol=2e-3)
