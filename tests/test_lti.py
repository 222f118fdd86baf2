"""Any linear plant (``plant.kind = "lti"``): its config's errors, the loop against
python-control at zero delay, the double integrator against the axis's own analysis, and a
three-state DC motor (examples/dc_motor.toml) through simulate and analyze (its real-time run
is in test_realtime_loopback.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from npcs import load_config, simulate
from npcs.analysis import analyze, boundary_rtt_ticks, constant_rtt_radius, simulate_check
from npcs.analysis.core import loop_spec
from npcs.cli import main
from npcs.config import ConfigError
from npcs.control.lqr import axis_lqr_gain
from npcs.control.lti import LtiDesign, lti_delay_margin

MOTOR = Path(__file__).resolve().parent.parent / "examples" / "dc_motor.toml"
T = 0.008
DOUBLE_INTEGRATOR = [
    "plant.kind=lti",
    "plant.lti.a=[[0, 1], [0, 0]]",
    "plant.lti.b=[[0], [1]]",
    "controller.q=[1, 0.5]",
    "controller.r=[0.1]",
]
ZERO_DELAY = [
    f"network.{c}.delay.{k}" for c in ("forward", "feedback") for k in ("kind=constant", "base_s=0")
]


def constant_rtt(d: int) -> list[str]:
    half = 0.5 * d * T - 1e-7
    return [
        f"network.{c}.delay.{k}" for c in ("forward", "feedback") for k in ("kind=constant", f"base_s={half}")
    ]


@pytest.mark.parametrize(
    ("overrides", "names"),
    [
        (["plant.kind=lti", "plant.lti.a=[[0, 1]]"], "plant.lti.a"),
        (["plant.kind=lti", "plant.lti.b=[[1]]"], "plant.lti.b"),
        (["plant.kind=lti", "plant.lti.c=[[1, 0], [2, 0]]"], "plant.lti.c"),
        (["plant.kind=lti", "controller.q=[1, 2, 3]"], "controller.q"),
        (["plant.kind=lti", "controller.r=[[1, 0], [0, 1]]"], "controller.r"),
        (["plant.kind=lti", "plant.noise_std=[0.001]"], "plant.noise_std"),
        (["plant.kind=lti", "controller.use_estimator=true"], "estimator"),
        (["plant.kind=lti", "controller.tracking=servo"], "tracking"),
        (["controller.q=[1, 2, 3]"], "controller.q"),
        (["plant.kind=lti", "plant.initial_state=[1, 0]"], "plant.lti.initial_state"),
        (["plant.lti.b=[[0], [2]]"], "plant.lti"),
        (["plant.kind=lti", "plant.lti.a=[[0, 1], [0, 0]]", "plant.lti.c=[[0, 1], [1, 0]]"], "zero at s = 0"),
    ],
)  # fmt: skip
def test_a_bad_lti_config_is_one_line_naming_it(overrides, names, capsys):
    code = main(["simulate", "--json", *(a for o in overrides for a in ("--set", o))])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and names in err, err
    assert "Traceback" not in err


def test_the_estimator_is_off_for_an_lti_plant_unless_asked_for():
    cfg = load_config(None, DOUBLE_INTEGRATOR)
    assert cfg.controller.use_estimator is False


def test_a_zero_delay_run_equals_python_controls_response_of_the_sampled_loop():
    """No delay, no noise: the run is the sampled loop u = -K x + (K Nx + Nu) r, which
    python-control's input_output_response of the same discrete system gives to 1e-9."""
    control = pytest.importorskip("control")
    from npcs.interop import closed_loop_statespace, plant_statespace

    cfg = load_config(MOTOR, ["plant.noise_std=[0, 0, 0]", "sim.duration_s=10", *ZERO_DELAY])
    run = simulate(cfg)
    assert run.metrics["rss"] == 0.0  # the networked loop is its ideal twin
    t = run.trace["t"]
    r = cfg.reference.amplitude_m * np.sin(2 * np.pi * cfg.reference.frequency_hz * t)
    loop = closed_loop_statespace(cfg)
    resp = control.input_output_response(loop, T=t, U=r[None, :], X0=np.zeros(3))
    for i, ax in enumerate("xyz"):
        assert np.max(np.abs(resp.outputs[i] - run.trace[f"x1_{ax}"])) < 1e-9
    assert np.max(np.abs(resp.outputs[3] - run.trace["u_x"])) < 1e-9
    assert np.max(np.abs(run.trace["u_y"])) == 0.0  # rows past the one input carry none
    # the plant, continuous and sampled, and the run in python-control's and pandas' types
    plant = plant_statespace(cfg, discrete=False)
    assert np.array_equal(plant.A, np.array(cfg.plant.lti.a))
    sampled = plant_statespace(cfg)
    assert sampled.dt == T and np.allclose(sampled.A, control.c2d(plant, T, "zoh").A, atol=1e-12)
    data = run.to_control()
    assert data.states.shape == (3, cfg.n_ticks) and data.inputs.shape == (2, cfg.n_ticks)
    assert np.array_equal(data.outputs[0], run.trace["x1_x"]) and np.array_equal(
        data.inputs[0], run.trace["u_x"]
    )
    frame = run.to_pandas()
    assert np.array_equal(frame["x2_z"].to_numpy(), data.states[2])


def test_the_double_integrator_as_an_lti_plant_is_the_axis_to_the_analysis():
    """Written as (A, B), the paper's plant gets the axis's gain and the same exact boundary
    without the predictor: 46 ticks stable, 47 unstable."""
    cfg = load_config(None, [*DOUBLE_INTEGRATOR, "controller.use_predictor=false"])
    des = LtiDesign.from_config(cfg)
    assert np.allclose(des.gain[0], axis_lqr_gain((1.0, 0.5), 0.1), rtol=1e-12)
    spec = loop_spec(cfg)
    assert constant_rtt_radius(spec, 46) < 1.0 < constant_rtt_radius(spec, 47)
    assert boundary_rtt_ticks(spec) == 47
    axis = loop_spec(
        load_config(
            None, ["plant.variation=none", "controller.use_estimator=false", "controller.use_predictor=false"]
        )
    )
    for d in (10, 46, 47):
        assert abs(constant_rtt_radius(spec, d) - constant_rtt_radius(axis, d)) < 1e-12


def test_the_motors_delay_margin_is_python_controls():
    control = pytest.importorskip("control")
    cfg = load_config(MOTOR)
    des = LtiDesign.from_config(cfg)
    margin = lti_delay_margin(des)
    assert margin is not None
    mdl = des.model
    loop = control.ss(mdl.a, mdl.b, des.gain, np.zeros((1, 1)))
    _gm, pm, _wcg, wcp = control.margin(loop)
    assert abs(margin.delay_s - np.radians(pm) / wcp) < 1e-6
    assert abs(margin.crossover_rad_s - wcp) < 1e-6 * wcp


def test_the_motor_through_simulate_and_analyze_agree_under_delay_and_loss():
    """Constant 31 ticks with 10 % Bernoulli loss each way: the analysis's expected RSS
    within 15 % of the median of 6 simulated 30 s runs (seed-to-seed spread of that median is
    about 5 %; the target's 10 % is for 20 runs of 60 s, docs/analysis.md)."""
    loss = [f"network.{c}.loss.{k}" for c in ("forward", "feedback") for k in ("kind=bernoulli", "rate=0.1")]
    cfg = load_config(MOTOR, [*constant_rtt(31), *loss, "sim.duration_s=30"])
    out = analyze(cfg, boundary=False)
    assert out["ms_stable"] and out["delay_margin_s"] is not None
    check = simulate_check(cfg, seeds=6)
    assert check["simulated_unstable"] == 0 and check["simulated_clamped_runs"] == 0
    ratio = out["expected_rss"] / check["simulated_rss_median"]
    assert 0.85 < ratio < 1.15, (out["expected_rss"], check)


def test_analyze_on_the_motor_from_the_command_line(capsys):
    code = main(["analyze", str(MOTOR), "--json", *(a for o in constant_rtt(20) for a in ("--set", o))])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["ms_stable"] and out["boundary_rtt_ticks"] > 20
    assert out["spectral_radius"] < 1.0 and "predictor" in out["method"]


def test_the_compiled_engine_refuses_an_lti_plant_in_one_line():
    cfg = load_config(MOTOR, ["sim.engine=compiled"])
    with pytest.raises(ConfigError, match="compiled"):
        simulate(cfg)


def test_two_inputs_analysed_together_are_the_sum_of_each_alone():
    """Two decoupled double integrators with one input each, under one network: the expected
    RSS of the pair is the sum of each alone (the first follows the sine, the second only its
    noise: the reference is on the first output) -- the registers of two inputs per tick
    against two analyses of one input."""
    net = [
        *constant_rtt(31),
        *(f"network.{c}.loss.{k}" for c in ("forward", "feedback") for k in ("kind=bernoulli", "rate=0.25")),
    ]
    pair = load_config(
        None,
        [
            "plant.kind=lti",
            "plant.lti.a=[[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0]]",
            "plant.lti.b=[[0, 0], [1, 0], [0, 0], [0, 1]]",
            "plant.noise_std=[0.001, 0.001, 0.001, 0.001]",
            "controller.q=[1, 0.5, 1, 0.5]",
            "controller.r=[0.1, 0.1]",
            *net,
        ],
    )
    first = load_config(None, [*DOUBLE_INTEGRATOR, *net])
    second = load_config(None, [*DOUBLE_INTEGRATOR, *net, "reference.amplitude_m=0"])
    both, one, other = (analyze(c, boundary=False) for c in (pair, first, second))
    assert both["ms_stable"] and one["ms_stable"] and other["ms_stable"]
    assert both["delay_margin_s"] is None  # two inputs: no single loop to break
    assert both["expected_rss"] == pytest.approx(one["expected_rss"] + other["expected_rss"], rel=1e-6)
    assert both["expected_cost"] == pytest.approx(one["expected_cost"] + other["expected_cost"], rel=1e-6)
    assert both["spectral_radius"] == pytest.approx(one["spectral_radius"], rel=1e-9)
