"""The ``unstable`` metric against the analytic stability boundary of the loop without predictor.

With a perfect model, no noise and a constant round trip of d ticks, the loop without
predictor is the sampled double integrator under ``u[k] = -K x[k - d]``. Its lifted closed
loop (the state and the d states before it) is stable exactly when its spectral radius is
below one: at the paper's gain and T = 8 ms that is d <= 46. The simulator's ``unstable``
metric must find the same boundary, both with the clamp out of reach (the error grows) and
with a clamp that holds the unstable loop in a limit cycle.
"""

from __future__ import annotations

import numpy as np
import pytest

from npcs import load_config, simulate
from npcs.control.lqr import axis_lqr_gain
from oracles import delayed_loop_radius

T = 0.008
GAIN = axis_lqr_gain((1.0, 0.5), 0.1)


def test_analytic_boundary_is_46_ticks() -> None:
    radii = {d: delayed_loop_radius(d) for d in (45, 46, 47, 48)}
    assert radii[45] < radii[46] < 1.0 < radii[47] < radii[48]


def _run(d: int, *, limit: float, x0: float, reading: str) -> dict[str, object]:
    # a round trip of exactly d ticks: the answer to state k is applied from tick k + d
    half = 0.5 * d * T - 1e-7
    cfg = load_config(
        None,
        [
            "sim.duration_s=300",
            "sim.divergence_m=1e9",
            "plant.variation=none",
            "plant.noise_std=[0, 0]",
            "reference.amplitude_m=0",
            f"plant.initial_state=[{x0}, 0]",
            f"plant.accel_limit_mps2={limit}",
            "controller.use_predictor=false",
            f"controller.without_predictor={reading}",
            "controller.use_estimator=false",
            *(f"network.{c}.delay.kind=constant" for c in ("forward", "feedback")),
            *(f"network.{c}.delay.base_s={half}" for c in ("forward", "feedback")),
        ],
    )
    return simulate(cfg).metrics


@pytest.mark.parametrize("reading", ["delayed_lqr", "paper"])
@pytest.mark.parametrize("d", [45, 46, 47, 48, 49])
def test_unstable_metric_finds_the_boundary_without_clamp(d: int, reading: str) -> None:
    m = _run(d, limit=1e30, x0=1e-5, reading=reading)
    assert round(m["mean_rtt_s"] / T) == d  # type: ignore[operator]
    assert m["clamped_ticks"] == 0
    assert m["unstable"] == (delayed_loop_radius(d) > 1.0), m["unstable_reason"]
    if m["unstable"] and not m["diverged"]:
        assert m["unstable_reason"] == "growing"


@pytest.mark.parametrize("d", [45, 46, 47, 48])
def test_unstable_metric_sees_the_limit_cycle_the_clamp_holds(d: int) -> None:
    # the clamp keeps the unstable loop bounded (a limit cycle), far from the divergence bound
    m = _run(d, limit=0.05, x0=0.05, reading="delayed_lqr")
    assert not m["diverged"]
    assert m["unstable"] == (delayed_loop_radius(d) > 1.0)
    if m["unstable"]:
        assert m["unstable_reason"] == "saturated oscillation" and m["clamped_ticks"] > 0  # type: ignore[operator]


@pytest.mark.parametrize("seed", range(3))
def test_the_stable_base_scenario_is_not_unstable(seed: int) -> None:
    # noise, drifting parameters and a varying delay: bounded errors that must not trip it
    for extra in ([], ["controller.use_predictor=false"]):
        m = simulate(load_config(None, [f"sim.seed={seed}", *extra])).metrics
        assert m["unstable"] is False and m["unstable_reason"] is None


@pytest.mark.parametrize("engine", ["compiled", "objects"])
def test_non_finite_controller_is_unstable_not_a_crash(engine: str) -> None:
    # a forgetting factor of 5e-324 makes the estimator non-finite: no NaN reaches the plant
    cfg = load_config(
        None, ["controller.forgetting_factor=5e-324", f"sim.engine={engine}", "sim.duration_s=20"]
    )
    r = simulate(cfg)
    assert r.metrics["unstable"] is True
    assert r.metrics["nonfinite_plans"] > 0  # type: ignore[operator]
    assert np.isfinite(r.trace["u"]).all() and np.isfinite(r.trace["x1"]).all()
