"""The offline runner against analytic oracles, and the two engines against each other."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from npcs.config import Config, load_config
from npcs.control.lqr import axis_lqr_gain
from npcs.metrics import TIMING_KEYS
from npcs.network.wire import control_packet_size
from npcs.sim.offline import simulate


def make_cfg(*overrides: str) -> Config:
    return load_config(None, list(overrides))


ZERO_DELAY = (
    "network.forward.delay.kind=constant",
    "network.feedback.delay.kind=constant",
    "network.forward.delay.base_s=0",
    "network.feedback.delay.base_s=0",
)


@pytest.mark.parametrize("engine", ["compiled", "objects"])
def test_zero_delay_equals_ideal(engine: str) -> None:
    # noise and parameter changes on, every feature on: with no delay the networked loop
    # applies u[k] = -K (y[k] - r[k]) exactly like the local loop
    r = simulate(make_cfg("sim.duration_s=20", f"sim.engine={engine}", *ZERO_DELAY))
    assert np.array_equal(r.trace["x1"], r.trace["x1_ideal"])
    assert np.array_equal(r.trace["u"], r.trace["u_ideal"])
    assert r.metrics["rss"] == 0.0
    assert r.metrics["mean_rtt_s"] == 0.0


def test_perfect_model_constant_delay_converges(quiet_constant: Config) -> None:
    r = simulate(quiet_constant)
    t, e = r.trace["t"], np.abs(r.trace["x1"] - r.trace["x1_ideal"])
    rtt = r.metrics["mean_rtt_s"]
    assert rtt == pytest.approx(0.256, abs=1e-9)  # 250 ms rounded up to whole ticks
    # once the RTT is known (about 2 RTT in) the prediction is exact, and the remaining error
    # decays like the closed loop: poles of s^2 + K2 s + K1, real part -K2/2
    k = axis_lqr_gain((1.0, 0.5), 0.1)
    sigma = k[1] / 2
    t0 = 3 * rtt
    e0 = e[t >= t0].max()
    late = t >= t0
    bound = 4 * e0 * np.exp(-sigma * (t[late] - t0)) + 1e-13
    assert (e[late] <= bound).all()
    assert e[t >= 15].max() < 1e-9


def test_features_off_with_perfect_model_still_converge(quiet_constant: Config) -> None:
    # with a perfect model and a constant delay, the matrix predictor (no bias to miss) and
    # the recomputed inputs give the same plan as the integrator with old controls
    for flag in ("controller.use_integrator=false", "controller.use_old_control=false"):
        cfg = make_cfg(*_as_overrides(quiet_constant), flag)
        r = simulate(cfg)
        assert r.metrics["rss"] < 1e-10


def _as_overrides(cfg: Config) -> list[str]:
    return [
        f"sim.duration_s={cfg.sim.duration_s}",
        f"plant.variation={cfg.plant.variation}",
        "plant.noise_std=[0, 0]",
        f"network.forward.delay.kind={cfg.network.forward.delay.kind}",
        f"network.feedback.delay.kind={cfg.network.feedback.delay.kind}",
    ]


def test_without_predictor_it_lags(quiet_constant: Config) -> None:
    # without the predictor the delayed state is taken as current: a much larger error
    with_pred = simulate(quiet_constant).metrics["rss"]
    cfg = make_cfg(*_as_overrides(quiet_constant), "controller.use_predictor=false")
    without = simulate(cfg).metrics["rss"]
    assert without > 1e4 * with_pred


def test_bandwidth_counts_encoded_packets() -> None:
    r = simulate(make_cfg("sim.duration_s=10", "controller.delay_margin=8"))
    m = r.metrics
    size = control_packet_size(1, 8)
    assert m["control_bytes"] == m["control_packets_sent"] * size
    assert m["controller_bytes_per_s"] == pytest.approx(m["control_bytes"] / 10.0)
    # one control packet per delivered state packet
    assert m["control_packets_sent"] == m["state_packets_delivered"] - m["old_states"]


def test_loss_counts() -> None:
    r = simulate(
        make_cfg(
            "sim.duration_s=30",
            "network.forward.loss.kind=bernoulli",
            "network.forward.loss.rate=0.25",
            "network.feedback.loss.kind=bernoulli",
            "network.feedback.loss.rate=0.25",
        )
    )
    m = r.metrics
    n = m["state_packets_sent"]
    delivered_fb = m["state_packets_delivered"] / n
    delivered_fw = m["control_packets_delivered"] / m["control_packets_sent"]
    assert abs(delivered_fb - 0.75) < 0.03
    assert abs(delivered_fw - 0.75) < 0.03
    assert not m["diverged"]


def test_same_seed_same_trace_other_seed_differs() -> None:
    a = simulate(make_cfg("sim.duration_s=10", "sim.seed=3"))
    b = simulate(make_cfg("sim.duration_s=10", "sim.seed=3"))
    c = simulate(make_cfg("sim.duration_s=10", "sim.seed=4"))
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name
    assert not np.array_equal(a.trace["x1"], c.trace["x1"])


def test_divergence_stops_the_run() -> None:
    # a wildly wrong delay margin placement cannot hold the loop: huge delay, no predictor
    r = simulate(
        make_cfg(
            "sim.duration_s=60",
            "controller.use_predictor=false",
            "network.forward.delay.kind=constant",
            "network.feedback.delay.kind=constant",
            "network.forward.delay.base_s=0.4",
            "network.feedback.delay.base_s=0.4",
            "controller.horizon=300",
        )
    )
    assert r.metrics["diverged"]
    assert r.metrics["sim_time_s"] < 60
    assert np.abs(r.trace["x1"] - r.trace["x1_ideal"]).max() > 1.0


def _trace_file() -> str:
    """A measured-looking delay trace (falling fast enough to reorder packets, with lost probes)."""
    import tempfile

    rng = np.random.default_rng(42)
    t = np.arange(0.0, 12.0, 0.05)
    d = 0.08 + 0.06 * np.abs(np.sin(1.3 * t)) + rng.exponential(0.01, t.size)
    lost = rng.random(t.size) < 0.05
    rows = "".join(f"{a:.3f},{b:.6f},{int(c)}\n" for a, b, c in zip(t, d, lost, strict=True))
    with tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False) as f:
        f.write("send_time_s,delay_s,lost\n" + rows)
    return f.name


TRACE = _trace_file()

ENGINE_CASES = st.fixed_dictionaries(
    {
        "sim.seed": st.integers(0, 1000),
        "controller.delay_margin": st.integers(1, 32),
        "controller.use_predictor": st.booleans(),
        "controller.without_predictor": st.sampled_from(["paper", "delayed_lqr"]),
        "controller.answer_every": st.sampled_from([1, 3]),
        "controller.use_integrator": st.booleans(),
        "controller.use_old_control": st.booleans(),
        "controller.use_estimator": st.booleans(),
        "controller.estimator_baseline_ticks": st.sampled_from([1, 25]),
        "controller.forgetting_factor": st.sampled_from([0.999, 0.98]),
        "controller.rtt_smoothing": st.sampled_from([1.0, 0.3]),
        "controller.initial_rtt_s": st.sampled_from([0.0, 0.2]),
        "plant.variation": st.sampled_from(["none", "paper"]),
        "network.forward.delay.kind": st.sampled_from(["constant", "sines", "trace"]),
        "network.feedback.delay.variation_s": st.sampled_from([0.05, 0.2]),
        "network.forward.delay.base_s": st.sampled_from([0.0, 0.05, 0.15, 0.3]),
        # 0.3 s of variation at 0.3 s makes d(t) fall faster than 1 s/s: packets overtake
        "network.forward.delay.variation_s": st.sampled_from([0.1, 0.3]),
        "network.forward.loss.kind": st.sampled_from(["none", "bernoulli", "gilbert"]),
        "network.forward.loss.rate": st.sampled_from([0.0, 0.3]),
        "network.feedback.loss.kind": st.sampled_from(["none", "bernoulli", "gilbert"]),
        "network.feedback.loss.rate": st.sampled_from([0.0, 0.2]),
        "network.forward.rate_bps": st.sampled_from([None, 20_000.0]),
        "network.forward.queue_bytes": st.sampled_from([None, 600]),
        "network.feedback.rate_bps": st.sampled_from([None, 12_000.0]),
        "network.feedback.queue_bytes": st.sampled_from([None, 300]),
        "compensator.brake_timeout_s": st.sampled_from([None, 0.05]),
    }
)


@given(case=ENGINE_CASES)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_compiled_engine_equals_object_engine(case: dict[str, object]) -> None:
    overrides = ["sim.duration_s=8", "sim.eval_start_s=1"]
    if case["network.forward.delay.kind"] == "trace":
        overrides.append(f"network.forward.delay.path={TRACE}")
    for k, v in case.items():
        if k.endswith("loss.rate") and case[k.replace("rate", "kind")] == "none":
            continue  # a rate without a loss kind is refused
        if k.endswith("queue_bytes") and case[k.replace("queue_bytes", "rate_bps")] is None:
            continue  # a queue needs a link rate
        if (
            case["network.forward.delay.kind"] == "trace"
            and k.startswith("network.forward.delay.")
            and k != ("network.forward.delay.kind")
        ):
            continue  # a trace has no base or variation
        if v is None:
            overrides.append(f"{k}=null")
        elif isinstance(v, bool):
            overrides.append(f"{k}={str(v).lower()}")
        else:
            overrides.append(f"{k}={v}")
    a = simulate(make_cfg(*overrides, "sim.engine=objects"))
    b = simulate(make_cfg(*overrides, "sim.engine=compiled"))
    assert a.trace.keys() == b.trace.keys()
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name
    for key, value in a.metrics.items():
        if key not in TIMING_KEYS:
            assert b.metrics[key] == value, key


@pytest.mark.parametrize(
    "extra",
    [
        [],
        ["network.forward.delay.netem=60ms 20ms 25% distribution paretonormal", "network.feedback.loss.kind=gemodel",
         "network.feedback.loss.p=0.02", "network.feedback.loss.r=0.25"],
        ["controller.estimator_baseline_ticks=25", "network.feedback.loss.kind=gilbert", "network.feedback.loss.rate=0.2"],
    ],
)  # fmt: skip
def test_engines_agree_over_a_long_run(extra: list[str]) -> None:
    # five minutes: chunk boundaries, the reference window moving, the in-flight pools growing
    a = simulate(make_cfg("sim.duration_s=300", "sim.engine=objects", *extra))
    b = simulate(make_cfg("sim.duration_s=300", "sim.engine=compiled", *extra))
    assert a.trace["t"].size == b.trace["t"].size == 37_500
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name
    assert {k: v for k, v in a.metrics.items() if k not in TIMING_KEYS} == {
        k: v for k, v in b.metrics.items() if k not in TIMING_KEYS
    }


def test_predictor_close_to_ideal_and_long_baseline_survives_velocity_noise() -> None:
    # DESIGN.md's defaults (1 mm, 1 mm/s noise; lambda 0.98): the paper's one-tick regression
    # keeps the predictor's RMS deviation from the ideal below 10 % of the 0.1 m amplitude
    paper = simulate(make_cfg("sim.duration_s=30")).metrics["rss"]
    assert paper**0.5 < 0.1 * 0.1
    # with tenfold velocity noise the one-tick regression is biased (errors in variables) and
    # the loop falls far from the ideal; the 25-tick regression cancels the shared noise
    noisy = "plant.noise_std=[1e-3, 1e-2]"
    one_tick = simulate(make_cfg("sim.duration_s=30", noisy)).metrics["rss"]
    long_baseline = simulate(
        make_cfg("sim.duration_s=30", noisy, "controller.estimator_baseline_ticks=25")
    ).metrics["rss"]
    assert one_tick**0.5 > 0.1 * 0.1
    assert long_baseline < one_tick / 10
    assert long_baseline**0.5 < 0.1 * 0.1


def test_reordering_happens_and_is_handled() -> None:
    # a delay variation of 0.3 s makes d(t) fall faster than 1 s/s: packets overtake
    r = simulate(
        make_cfg(
            "sim.duration_s=30",
            "network.forward.delay.variation_s=0.3",
            "network.forward.delay.base_s=0.3",
        )
    )
    assert r.metrics["stale_packets"] > 0
    assert not r.metrics["diverged"]
