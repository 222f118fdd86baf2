"""The constrained MPC: where no limit binds it is the discrete LQR; its plans keep every
limit; a failed or late solve sends the braking sequence; the braking sequence stops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from npcs.control.mpc import AxisMPC, braking_sequence
from npcs.model import zoh_step
from npcs.reference import SineReference

pytest.importorskip("osqp")

DT = 0.008
H = 100


def _lqr_plan(mpc: AxisMPC, x0: np.ndarray, ref: np.ndarray, v: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """u_j = v_j - K (x_j - r_j) along the model, the unconstrained LQR's inputs."""
    k = mpc.design.gain[0]
    x = np.array(x0, dtype=float)
    out = np.empty(H)
    for j in range(H):
        out[j] = v[j] - k @ (x - ref[j, :2])
        x = zoh_step(x, out[j], theta, DT)
    return out


@pytest.mark.parametrize("seed", range(5))
def test_unconstrained_regulator_is_the_discrete_lqr(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mpc = AxisMPC(horizon=H, dt=DT, time_budget_s=None)
    theta = np.array([1.0, 0.0, 0.0])
    for tick in range(3):  # warm-started solves too
        x0 = rng.normal(0.0, 0.05, 2)
        res = mpc.solve(x0, np.zeros((H + 1, 2)), theta, tick=tick)
        assert res.ok, res.status
        want = _lqr_plan(mpc, x0, np.zeros((H + 1, 2)), np.zeros(H), theta)
        assert np.abs(want).max() < mpc.accel_limit  # no limit active
        np.testing.assert_allclose(res.u, want, atol=1e-6, rtol=0)


@pytest.mark.parametrize("theta", [(0.8, -0.3, 0.05), (1.2, 0.2, -0.08)])
def test_unconstrained_tracking_of_a_reachable_reference_is_the_lqr(
    theta: tuple[float, float, float],
) -> None:
    # a reference the model can follow (its own trajectory under v, bias included) and the
    # input reference v: the plan is v - K (x - r), the LQR of the error system
    th = np.asarray(theta)
    mpc = AxisMPC(horizon=H, dt=DT, design_theta=theta, time_budget_s=None)
    rng = np.random.default_rng(1)
    v = 0.3 * np.sin(np.arange(H + 1) * 0.05) + rng.normal(0, 0.05, H + 1)
    ref = np.empty((H + 1, 2))
    ref[0] = (0.02, -0.1)
    for j in range(H):
        ref[j + 1] = zoh_step(ref[j], v[j], th, DT)
    x0 = ref[0] + np.array([0.03, -0.05])
    res = mpc.solve(x0, ref, th, u_ref=v[:H])
    assert res.ok, res.status
    np.testing.assert_allclose(res.u, _lqr_plan(mpc, x0, ref, v, th), atol=1e-6, rtol=0)


def test_value_updates_equal_a_fresh_setup() -> None:
    # a solver that has seen other parameters, states and references (matrix values and
    # vectors updated, warm started) answers as one set up for this problem alone
    ref = SineReference(0.1, 0.2).at(np.arange(400) * DT)[0]
    used = AxisMPC(horizon=H, dt=DT, accel_limit=0.3, velocity_limit=0.15, time_budget_s=None)
    for k, th in enumerate([(0.9, -0.1, 0.02), (0.7, -0.5, 0.1), (1.1, 0.0, -0.05)]):
        used.solve(np.array([0.01 * k, 0.0]), ref[10 * k : 10 * k + H + 1], th, tick=10 * k)
    theta = np.array([0.75, -0.4, 0.06])
    x0 = np.array([-0.02, 0.05])
    a = used.solve(x0, ref[50 : 50 + H + 1], theta, u_fixed=[0.1, 0.2], tick=50)
    fresh = AxisMPC(horizon=H, dt=DT, accel_limit=0.3, velocity_limit=0.15, time_budget_s=None)
    b = fresh.solve(x0, ref[50 : 50 + H + 1], theta, u_fixed=[0.1, 0.2])
    assert a.ok and b.ok
    np.testing.assert_allclose(a.u, b.u, atol=1e-6)


@given(
    amp=st.floats(0.01, 0.5),
    freq=st.floats(0.05, 2.0),
    t0=st.floats(0.0, 10.0),
    offset=st.floats(-0.2, 0.2),
    limit=st.floats(0.05, 5.0),
    vmax=st.floats(0.02, 2.0),
    lo=st.floats(-0.4, -0.05),
    hi=st.floats(0.05, 0.4),
    p0=st.floats(0.0, 1.0),
    theta=st.tuples(st.floats(0.5, 1.5), st.floats(-1.0, 0.3), st.floats(-1.0, 1.0)),
    n_fixed=st.integers(0, 20),
)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_plans_keep_every_limit(
    amp: float,
    freq: float,
    t0: float,
    offset: float,
    limit: float,
    vmax: float,
    lo: float,
    hi: float,
    p0: float,
    theta: tuple[float, float, float],
    n_fixed: int,
) -> None:
    th = np.array(theta)
    th[2] *= 0.5 * limit * th[0]  # the bias can be held at rest within the limit
    mpc = AxisMPC(
        horizon=H,
        dt=DT,
        accel_limit=limit,
        velocity_limit=vmax,
        position_limits=(lo, hi),
        time_budget_s=None,
        max_iter=1000,
    )
    ref = SineReference(amp, freq).at(t0 + np.arange(H + 40) * DT)[0]
    ref[:, 0] += offset
    # start at rest inside the bounds; the fixed inputs hold it there, so the problem is feasible
    x = np.array([lo + (hi - lo) * (0.1 + 0.8 * p0), 0.0])
    fixed = np.full(n_fixed, -th[2] / th[0])
    for step in range(4):  # a short closed loop: warm starts and shifted references
        res = mpc.solve(x, ref[4 * step : 4 * step + H + 1], th, u_fixed=fixed, tick=4 * step)
        assert np.abs(res.u).max() <= limit
        np.testing.assert_array_equal(res.u[:n_fixed], np.clip(fixed, -limit, limit))
        if not res.ok:  # a solve that fails sends the braking sequence, never a broken plan
            _check_braking(res, mpc, x, th, fixed)
            return
        tol = mpc.constraint_tol
        assert np.abs(res.x[1:, 1]).max() <= vmax + tol
        assert res.x[1:, 0].min() >= lo - tol and res.x[1:, 0].max() <= hi + tol
        for j in range(4):
            x = zoh_step(x, res.u[j], th, DT)
        fixed = res.u[4 : 4 + n_fixed]


def test_closed_loop_on_active_limits_keeps_them() -> None:
    # the paper's sine against a speed limit below its peak (0.126 m/s), position bounds
    # inside its amplitude and an acceleration limit below what the bias needs on top:
    # all three limits bind, every solve succeeds, and the plant (here the model) keeps them
    theta = np.array([0.8, -0.2, 0.1])
    lim, vmax, bounds = 0.25, 0.1, (-0.07, 0.07)
    mpc = AxisMPC(
        horizon=H, dt=DT, accel_limit=lim, velocity_limit=vmax, position_limits=bounds, time_budget_s=None
    )
    ref = SineReference(0.1, 0.2).at(np.arange(900 + H + 1) * DT)[0]
    x = np.zeros(2)
    xs, us = [], []
    for k in range(900):
        res = mpc.solve(x, ref[k : k + H + 1], theta, tick=k)
        assert res.ok, (k, res.status)
        us.append(res.u[0])
        x = zoh_step(x, res.u[0], theta, DT)
        xs.append(x)
    xa, ua = np.array(xs), np.array(us)
    tol = mpc.constraint_tol
    assert np.abs(ua).max() <= lim and np.abs(xa[:, 1]).max() <= vmax + tol
    assert bounds[0] - tol <= xa[:, 0].min() and xa[:, 0].max() <= bounds[1] + tol
    # and each limit was reached (to 1 %), so each was in play
    assert np.abs(ua).max() == lim and np.abs(xa[:, 1]).max() >= 0.99 * vmax
    assert min(xa[:, 0].min() - bounds[0], bounds[1] - xa[:, 0].max()) < 1e-5


def _check_braking(res, mpc: AxisMPC, x0: np.ndarray, theta: np.ndarray, fixed: np.ndarray) -> None:  # type: ignore[no-untyped-def]
    assert not res.ok
    x = np.array(x0, dtype=float)
    for u in fixed:
        x = zoh_step(x, float(np.clip(u, -mpc.accel_limit, mpc.accel_limit)), theta, DT)
    want = braking_sequence(x, H - fixed.size, mpc.accel_limit, DT, theta=theta)
    np.testing.assert_array_equal(res.u[fixed.size :], want)
    np.testing.assert_array_equal(res.u[: fixed.size], np.clip(fixed, -mpc.accel_limit, mpc.accel_limit))


def test_infeasible_solve_brakes() -> None:
    # 0.5 m/s over a 0.2 m/s limit cannot be shed in one tick at 1 m/s^2
    mpc = AxisMPC(horizon=H, dt=DT, accel_limit=1.0, velocity_limit=0.2, time_budget_s=None)
    theta = np.array([1.0, 0.0, 0.0])
    x0 = np.array([0.0, 0.5])
    fixed = np.array([2.0, -0.5])
    res = mpc.solve(x0, np.zeros((H + 1, 2)), theta, u_fixed=fixed)
    assert res.status == "infeasible"
    _check_braking(res, mpc, x0, theta, fixed)
    assert mpc.failures == 1
    # the next, feasible solve is fine again (no warm start from the failed iterate)
    ok = mpc.solve(np.array([0.0, 0.1]), np.zeros((H + 1, 2)), theta)
    assert ok.ok


class _SlowClock:
    """Advances 100 ms on every reading: every solve looks late."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 0.1
        return self.t


def test_late_solve_brakes() -> None:
    # a budget OSQP's own (real) clock never reaches on a loaded machine, and a clock that says
    # every solve took longer than it
    mpc = AxisMPC(horizon=H, dt=DT, time_budget_s=0.05, clock=_SlowClock())
    theta = np.array([0.9, -0.2, 0.05])
    x0 = np.array([0.05, 0.3])
    res = mpc.solve(x0, np.zeros((H + 1, 2)), theta, u_fixed=[0.1])
    assert res.status == "overrun"
    assert res.solve_time_s > 0.05
    _check_braking(res, mpc, x0, theta, np.array([0.1]))
    assert mpc.overruns == 1


def test_solver_time_limit_brakes() -> None:
    # a budget no solve can meet: OSQP stops at its time limit (or the wall-clock check fires)
    mpc = AxisMPC(horizon=H, dt=DT, time_budget_s=1e-7, polish=False)
    theta = np.array([1.0, 0.0, 0.0])
    x0 = np.array([0.05, 0.3])
    res = mpc.solve(x0, np.zeros((H + 1, 2)), theta)
    assert res.status in ("time_limit", "overrun")
    _check_braking(res, mpc, x0, theta, np.zeros(0))


def test_non_finite_input_brakes_from_a_safe_state() -> None:
    mpc = AxisMPC(horizon=H, dt=DT, time_budget_s=None)
    res = mpc.solve(np.array([0.0, np.nan]), np.zeros((H + 1, 2)))
    assert res.status == "error"
    assert np.isfinite(res.u).all() and np.abs(res.u).max() <= mpc.accel_limit


@given(
    v0=st.floats(-3.0, 3.0),
    limit=st.floats(0.1, 10.0),
    theta=st.tuples(st.floats(0.5, 1.5), st.floats(-1.0, 0.0), st.floats(-0.5, 0.5)),
)
@settings(max_examples=200, deadline=None)
def test_braking_sequence_stops_within_the_limit(
    v0: float, limit: float, theta: tuple[float, float, float]
) -> None:
    th = np.array(theta)
    th[2] *= 0.5 * limit * th[0]  # the limit can hold the bias: |theta3| <= theta1 limit / 2
    # theta1 limit - |theta3| of deceleration is left to brake with; damping (theta2 <= 0)
    # only shortens the stop
    n_stop = math.ceil(abs(v0) / ((th[0] * limit - abs(th[2])) * DT)) + 1
    u = braking_sequence(np.array([0.0, v0]), n_stop + 50, limit, DT, theta=th)
    assert np.abs(u).max() <= limit
    x, speeds = np.array([0.0, v0]), [abs(v0)]
    for uj in u:
        x = zoh_step(x, uj, th, DT)
        speeds.append(abs(x[1]))
    speeds_a = np.array(speeds)
    assert np.all(np.diff(speeds_a) <= 1e-12)  # never speeds up
    assert speeds_a[n_stop:].max() <= 1e-12
