"""The servo, the Kalman filter and the MPC wired into the control unit: the compiled rule
against the readable forms, the ideal loop as the same controller without the network, the
engines alike, a late solve braking and counted, and the metrics they add."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs import load_config, simulate
from npcs.control.kalman import KalmanFilter
from npcs.control.tracking import integrator_update_plain, servo_law_plain
from npcs.control.unit import ControlUnit, ideal_law
from npcs.metrics import TIMING_KEYS
from npcs.reference import make_reference
from npcs.rules import IdealLaw, ReferenceWindow

DT = 0.008


def _unit(*sets: str, immediate: bool = False) -> tuple[ControlUnit, ReferenceWindow]:
    cfg = load_config(None, list(sets))
    ref = ReferenceWindow(make_reference(cfg), cfg.sim.time_step_s, 4096)
    return ControlUnit.from_config(cfg, reference=ref, immediate=immediate), ref


def _states(n: int, seed: int) -> np.ndarray:
    """(n, 1, 4) state packet samples of a plausible axis: y1, y2, y2 of the tick before, u."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    y1 = 0.1 * np.sin(2 * np.pi * 0.2 * t) + 1e-3 * rng.standard_normal(n)
    y2 = 0.1 * 2 * np.pi * 0.2 * np.cos(2 * np.pi * 0.2 * t) + 1e-3 * rng.standard_normal(n)
    u = 0.3 * rng.standard_normal(n)
    out = np.zeros((n, 1, 4))
    out[:, 0, 0] = y1
    out[:, 0, 1] = y2
    out[1:, 0, 2] = y2[:-1]
    out[1:, 0, 3] = u[:-1]
    return out


def test_servo_unit_at_zero_delay_is_the_servo_law() -> None:
    """A servo unit answering at once applies servo_law(x, z) with z from integrator_update,
    the readable forms of control/tracking.py (estimator off: the nominal theta)."""
    unit, ref = _unit("controller.tracking=servo", "controller.use_estimator=false", immediate=True)
    states = _states(400, 1)
    z = 0.0
    limit = 5.0
    theta = np.array([1.0, 0.0, 0.0])
    r_prev = ref.at_ticks(0, 1)[0, 0]
    for k, s in enumerate(states):
        assert unit.step(k, s, -1, -1, ref)
        r = ref.at_ticks(k, k + 1)[0, 0]
        if k > 0:  # the integral over the tick before, with the input the plant reports
            z = integrator_update_plain(z, states[k - 1][0], s[0, 3], float(r_prev[0]), unit.gain, limit, DT)
        expect = servo_law_plain(s[0], z, float(r[0]), float(r[1]), float(r[2]), theta, unit.gain, limit)
        assert unit.out[0, 0] == pytest.approx(expect, abs=1e-12), k
        r_prev = r
    assert unit.gain.shape == (3,)


def test_paper_ideal_is_the_unit_at_zero_delay() -> None:
    """The ideal's own law (u = -K (y - r), clamped) and a paper control unit answering each
    state at once give the same inputs: one law, the predictor has nothing to predict."""
    cfg = load_config(None, [])
    ref = ReferenceWindow(make_reference(cfg), DT, 4096)
    fast = ideal_law(cfg, ref, 1)
    assert fast.unit is None
    unit = ControlUnit.from_config(cfg, reference=ref, immediate=True)
    slow = IdealLaw(1, unit.gain, cfg.plant.accel_limit_mps2, unit)
    for k, s in enumerate(_states(300, 2)):
        y = s[:, :2]
        a, b = fast.inputs(k, y, ref), slow.inputs(k, y, ref)
        np.testing.assert_array_equal(a, b)
        fast.record_applied(y, a)
        slow.record_applied(y, b)


@pytest.mark.parametrize("gap_every", [0, 7])
def test_unit_kalman_equals_the_readable_filter(gap_every: int) -> None:
    """The filter compiled into the unit against KalmanFilter (numpy form), with gaps filled
    by the inputs the unit sent (clamped), to 1e-12."""
    unit, ref = _unit(
        "controller.state_filter=kalman", "controller.use_estimator=false", "plant.accel_limit_mps2=0.5"
    )
    states = _states(600, 3)
    kf = KalmanFilter(1, time_step=DT, noise_std=(1e-3, 1e-3), accel_limit=0.5, fast=False)
    theta = np.array([[1.0, 0.0, 0.0]])
    seen = []
    for k, s in enumerate(states):
        if gap_every and k % gap_every in (3, 4):
            continue  # lost on the way
        unit.step(k, s, -1, -1, ref)
        seen.append((k, np.array(unit.kf_x)))
    last = -1
    for k, x in seen:
        n = k - last
        sent = None
        if last >= 0 and n > 1:
            sent = np.array(unit.buf_arr)[:, last - unit.base : k - 1 - unit.base]
        kf.observe(k, states[k][:, :2], states[k][:, 3], theta, sent=sent)
        np.testing.assert_allclose(x, kf.x, rtol=0, atol=1e-12)
        last = k
    assert unit.kf_gap_ticks == (
        0 if not gap_every else sum(1 for k in range(seen[-1][0]) if k % gap_every in (3, 4))
    )


def test_kalman_skips_reordered_states() -> None:
    unit, ref = _unit("controller.state_filter=kalman")
    states = _states(20, 4)
    for k in (0, 1, 2, 5, 4, 6):
        unit.step(k, states[k], -1, -1, ref)
    assert unit.kf_skipped == 1 and unit.kf_tick == 6 and unit.old_states == 1


CONTROLLER_CASES = st.fixed_dictionaries(
    {
        "sim.seed": st.integers(0, 1000),
        "controller.tracking": st.sampled_from(["paper", "servo"]),
        "controller.state_filter": st.sampled_from(["none", "kalman"]),
        "controller.use_predictor": st.booleans(),
        "controller.answer_every": st.sampled_from([1, 3]),
        "controller.q_integral": st.sampled_from([0.5, 2.0, 10.0]),
        "plant.accel_limit_mps2": st.sampled_from([0.3, 5.0]),
        "network.forward.loss.kind": st.sampled_from(["none", "gilbert"]),
        "network.forward.delay.variation_s": st.sampled_from([0.1, 0.3]),
    }
)


def _sets(case: dict[str, object]) -> list[str]:
    out = ["sim.duration_s=6", "sim.eval_start_s=1"]
    for k, v in case.items():
        out.append(f"{k}={str(v).lower() if isinstance(v, bool) else v}")
    if case["network.forward.loss.kind"] != "none":
        out.append("network.forward.loss.rate=0.3")
    return out


@given(case=CONTROLLER_CASES)
@settings(max_examples=15, deadline=None)
def test_engines_agree_with_servo_and_filter(case: dict[str, object]) -> None:
    """The compiled and the object engine run the same controllers: identical traces."""
    sets = _sets(case)
    a = simulate(load_config(None, [*sets, "sim.engine=objects"]))
    b = simulate(load_config(None, [*sets, "sim.engine=compiled"]))
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name
    for key, value in a.metrics.items():
        if key not in TIMING_KEYS:
            assert b.metrics[key] == value, key


def test_engines_agree_with_mpc() -> None:
    pytest.importorskip("osqp")
    sets = ["sim.duration_s=2", "sim.eval_start_s=0.5", "controller.kind=mpc", "controller.horizon=40",
            "plant.accel_limit_mps2=0.5"]  # fmt: skip
    a = simulate(load_config(None, [*sets, "sim.engine=objects"]))
    b = simulate(load_config(None, [*sets, "sim.engine=compiled"]))
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name
    assert a.metrics["mpc_infeasible"] == b.metrics["mpc_infeasible"] == 0


def test_a_late_mpc_solve_sends_the_braking_sequence_and_is_counted() -> None:
    """With a budget no solve can meet, every answer is the braking sequence: the axis comes to
    rest and stays (|velocity| small; a plant without drift, so the model it brakes is the
    plant), and every solve is counted as an overrun."""
    pytest.importorskip("osqp")
    sets = ["sim.duration_s=3", "sim.eval_start_s=1", "controller.kind=mpc", "controller.horizon=40",
            "controller.mpc.time_budget_s=1e-9", "plant.initial_state=[0.0, 0.2]", "plant.noise_std=[0, 0]",
            "plant.variation=none"]  # fmt: skip
    r = simulate(load_config(None, sets))
    m = r.metrics
    assert m["mpc_overruns"] >= m["control_packets_sent"] > 100  # the ideal's solves count too
    v = np.asarray(r.trace["x2"])
    t = np.asarray(r.trace["t"])
    assert np.abs(v[t > 2.0]).max() < 1e-3  # braked to rest


def test_servo_metrics_and_limits_on_a_networked_run() -> None:
    """Servo + Kalman on the paper's delays: the inputs sent stay within the acceleration limit
    (the law clamps them), the new metrics are there and consistent."""
    r = simulate(load_config(None, ["sim.duration_s=20", "controller.tracking=servo",
                                    "controller.state_filter=kalman", "plant.accel_limit_mps2=0.4"]))  # fmt: skip
    m = r.metrics
    assert m["clamped_ticks"] == 0
    u = np.asarray(r.trace["u"])
    assert np.abs(u).max() <= 0.4 + 1e-12
    assert 0 < m["reference_rms_error_m"] <= m["reference_max_error_m"]
    assert 0 < m["ideal_reference_rms_error_m"] <= m["ideal_reference_max_error_m"]
    assert 0 < m["controller_compute_p50_s"] <= m["controller_compute_p99_s"] < 1.0
    assert m["mpc_infeasible"] == 0 and m["mpc_overruns"] == 0
    assert not m["unstable"] and math.isfinite(m["rss"])
