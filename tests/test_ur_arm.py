"""The simulated UR5 plant: on-site inverse kinematics, orientation hold, limits, offline runs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco", reason="the UR arm needs MuJoCo (the [robot] extra)")

from npcs.cli import main
from npcs.config import Config, ConfigError, load_config
from npcs.plants import make_plants
from npcs.plants.ur import URArm, make_ur_plants
from npcs.plants.ur5_model import VELOCITY_WINDUP_MPS
from npcs.reference import CircleReference, plane_basis
from npcs.sim.offline import simulate

ARM = ("plant.kind=ur5",)
ZERO_DELAY = (
    "network.forward.delay.kind=constant",
    "network.feedback.delay.kind=constant",
    "network.forward.delay.base_s=0",
    "network.feedback.delay.base_s=0",
)


def arm_cfg(*overrides: str) -> Config:
    return load_config(None, [*ARM, *overrides])


def make_arm(*overrides: str, n_ticks: int = 2000) -> URArm:
    plant, _, _ = make_ur_plants(arm_cfg("plant.variation=none", *overrides), n_ticks)
    assert isinstance(plant, URArm)
    return plant


def wavy_commands(n: int) -> np.ndarray:
    """Smooth commands in every direction, up to about 0.6 m/s^2 (inside the workspace)."""
    k = np.arange(n)[:, None]
    return np.array([0.5, -0.3, 0.4]) * np.cos(k * np.array([0.05, 0.07, 0.04]))


def accel_errors(arm: URArm, commands: np.ndarray) -> np.ndarray:
    """Per tick: mean TCP acceleration over the tick (velocity change / T) minus the command."""
    out = []
    for k, u in enumerate(commands):
        v0 = arm.tcp_velocity
        arm.step(k, u)
        out.append((arm.tcp_velocity - v0) / arm.time_step - u)
    return np.array(out)


def friction_accel(arm: URArm) -> tuple[float, float]:
    """Cartesian (translation, rotation) accelerations the unmodelled joint friction causes now:
    ``|J M^-1 D qdot|`` [m/s^2, rad/s^2]."""
    m, d = arm.model, arm.data
    full = np.zeros((6, 6))
    mujoco.mj_fullM(m, d, full)
    qdd = np.linalg.solve(full, -m.dof_damping * d.qvel)
    x = arm._jac @ qdd
    return float(np.linalg.norm(x[:3])), float(np.linalg.norm(x[3:]))


# --------------------------------------------------------------------------- the start


def test_arm_starts_at_rest_at_the_path_start() -> None:
    plant, ideal, ref = make_plants(arm_cfg(), 100)
    assert plant.n_axes == 3 and ideal.n_axes == 3
    r0 = ref.at([0.0])[:, 0, 0]
    np.testing.assert_allclose(plant.state[:, 0], r0, atol=1e-11)
    np.testing.assert_allclose(plant.state[:, 1], 0.0, atol=1e-12)
    np.testing.assert_array_equal(plant.state, ideal.state)
    # the twins share the noise samples; measurements are state plus noise
    np.testing.assert_array_equal(plant.measure(7) - plant.state, ideal.measure(7) - ideal.state)
    assert plant.theta_at(0).shape == (3, 3)


def test_default_reference_is_a_tilted_circle_in_front() -> None:
    cfg = arm_cfg()
    _, _, ref = make_plants(cfg, 10)
    assert isinstance(ref, CircleReference)
    t = np.linspace(0, 5, 501)
    r = ref.at(t)
    centre = np.asarray(cfg.reference.centre_m)
    dist = np.linalg.norm(r[:, :, 0].T - centre, axis=1)
    np.testing.assert_allclose(dist, 0.1, atol=1e-12)
    # the velocity is the derivative of the position
    np.testing.assert_allclose(np.gradient(r[:, :, 0], t, axis=1)[:, 1:-1], r[:, 1:-1, 1], atol=2e-3)
    # all three axes move; the plane faces the robot (front is -x)
    assert (np.ptp(r[:, :, 0], axis=1) > 0.1).all()
    e1, e2, n = plane_basis(cfg.reference.normal)
    assert np.allclose(np.cross(e1, e2), n) and n[0] > 0 and centre[0] < 0


# --------------------------------------------------------------------------- inverse kinematics


def test_commanded_acceleration_is_realised_to_first_order_in_the_step() -> None:
    # Without unmodelled friction the servo inverts the arm's own rigid-body model, so the only
    # error left is the integration: semi-implicit Euler holds the joint accelerations over each
    # MuJoCo step h while J and Jdot move on, an error of order h. Halving h must halve it, and
    # at the default h = 2 ms it stays below 2e-4 m/s^2 (0.03 % of these commands).
    commands = wavy_commands(150)
    errs = {}
    for substeps in (4, 8):
        arm = make_arm("plant.ur.joint_damping_nms=0", f"plant.ur.substeps={substeps}")
        errs[substeps] = np.abs(accel_errors(arm, commands)).max()
        assert arm.counters()["refused_ticks"] == 0
    assert errs[4] < 2e-4
    assert 0.4 < errs[8] / errs[4] < 0.6


def test_friction_error_is_bounded_by_its_cartesian_effect() -> None:
    # With joint friction D the servo does not know of, the arm's acceleration misses the command
    # by f = J M^-1 D qdot; the velocity loop (a first-order filter of f) adds at most |f| more.
    arm = make_arm()
    commands = wavy_commands(150)
    worst = 0.0
    bound = 0.0
    for k, u in enumerate(commands):
        f, _ = friction_accel(arm)
        bound = max(bound, f)
        v0 = arm.tcp_velocity
        arm.step(k, u)
        worst = max(worst, float(np.abs((arm.tcp_velocity - v0) / arm.time_step - u).max()))
    assert bound > 1e-3  # the friction does act
    assert worst <= 2 * bound + 2e-4


def test_orientation_is_held() -> None:
    commands = wavy_commands(150)
    arm = make_arm("plant.ur.joint_damping_nms=0")
    accel_errors(arm, commands)
    assert arm.orientation_error() < 1e-9
    # with friction, the critically damped hold (natural frequency wn) leaves an error of the
    # rotational disturbance over wn^2
    arm = make_arm()
    wn = arm.shared.ur.orientation_gain_per_s
    worst, dist = 0.0, 0.0
    for k, u in enumerate(commands):
        dist = max(dist, friction_accel(arm)[1])
        arm.step(k, u)
        worst = max(worst, arm.orientation_error())
    assert 0 < worst <= 2 * dist / wn**2 + 1e-9


# --------------------------------------------------------------------------- limits


def test_workspace_refusal_brakes_to_rest_and_recovers() -> None:
    arm = make_arm()
    upper = arm.limits.workspace.upper[0]
    push = np.array([0.3, 0.0, 0.0])  # towards the +x face of the box
    xs, first_refusal = [], None
    for k in range(400):
        arm.step(k, push)
        xs.append(arm.tcp_position[0])
        if first_refusal is None and arm.refused_ticks:
            first_refusal = k
    c = arm.counters()
    assert c["refused_workspace"] > 0 and c["refused_ticks"] == c["refused_workspace"]
    assert c["plant_brake_trips"] >= 1
    # the arm accelerated freely until its stopping point reached the face (0.25 m away)
    assert first_refusal is not None and first_refusal > 100
    assert max(xs) <= upper + 1e-4
    assert np.linalg.norm(arm.tcp_velocity) < 1e-6  # at rest against the limit
    assert xs[-1] > upper - 0.01
    # a command back inside is accepted again
    before = arm.refused_ticks
    arm.step(400, -push)
    assert arm.refused_ticks == before and not arm.braking
    np.testing.assert_array_equal(arm.applied, -push)


def test_joint_limit_refusal_brakes_to_rest() -> None:
    arm0 = make_arm()
    q_base = float(arm0.q[0])
    upper = [2 * math.pi] * 6
    upper[0] = q_base + 0.05
    arm = make_arm(f"plant.ur.joint_upper_rad={upper}")
    qs = []
    for k in range(400):
        arm.step(k, np.array([0.0, -0.3, 0.0]))  # -y turns the base joint up
        qs.append(arm.q[0])
    assert arm.refused_joint > 0 and arm.refused_workspace == 0
    # the braking path is straight in Cartesian space; its joint motion is linearised through
    # the Jacobian, leaving a second-order overshoot far below 1e-3 rad
    assert max(qs) <= upper[0] + 1e-3
    assert max(qs) > upper[0] - 0.01
    assert np.linalg.norm(arm.qd) < 1e-5


def test_speed_limit_refusal() -> None:
    arm = make_arm()
    v_max = arm.limits.v_max
    speeds = []
    for k in range(120):
        arm.step(k, np.array([0.0, 3.0, 0.0]))
        speeds.append(np.linalg.norm(arm.tcp_velocity))
    assert arm.refused_speed > 0
    assert max(speeds) <= v_max + 1e-3


def test_torque_limits_within_and_past_the_payload_rating() -> None:
    # the UR5's rated 5 kg at the clamp's largest acceleration stays inside the torque limits
    arm = make_arm("plant.ur.payload_kg=5")
    for k in range(20):
        arm.step(k, np.array([0.0, 0.0, arm.shared.ur.brake_decel_mps2 * 2.5]))
    assert arm.torque_limited_steps == 0
    # past what the joints can hold (the config refuses a payload over the rating, so the joints
    # are weakened instead): the saturation is counted, and the servo's commanded velocity is
    # pulled back to within the windup bound of the actual one each tick
    arm = make_arm("plant.ur.payload_kg=5")
    arm.shared.torque_limit = arm.shared.torque_limit / 6.0
    u = np.array([0.0, 0.0, 3.0])
    for k in range(15):
        arm.step(k, u)
        assert np.linalg.norm(arm.v_cmd - arm.tcp_velocity) <= VELOCITY_WINDUP_MPS + 3 * 3.0 * arm.time_step
    c = arm.counters()
    assert c["torque_limited_steps"] > 0 and c["windup_ticks"] > 0


def test_non_finite_command_is_refused_and_brakes() -> None:
    arm = make_arm()
    arm.step(0, np.array([0.2, 0.0, 0.0]))
    v = arm.tcp_velocity
    arm.step(1, np.array([np.nan, 0.0, 0.0]))
    assert arm.refused_speed == 1 and arm.braking
    assert np.linalg.norm(arm.tcp_velocity) < np.linalg.norm(v)
    assert np.isfinite(arm.state).all()


def test_refuses_is_a_pure_query() -> None:
    arm = make_arm()
    assert not arm.refuses(np.array([0.1, 0.0, 0.0]))
    assert arm.refuses(np.array([0.0, 80.0, 0.0]))  # past the TCP speed limit within a tick
    assert arm.counters()["refused_ticks"] == 0
    np.testing.assert_allclose(arm.tcp_velocity, 0.0, atol=1e-12)


def test_path_outside_the_workspace_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"reference\.centre_m.*workspace"):
        make_plants(arm_cfg("reference.centre_m=[-0.25, -0.11, 0.35]"), 10)
    with pytest.raises(ConfigError, match=r"reference\.centre_m.*outside"):
        make_plants(arm_cfg("reference.centre_m=[0.5, 0.5, 0.35]"), 10)
    with pytest.raises(ConfigError, match=r"^reference: kind 'circle' needs a 3-D plant"):
        load_config(None, ["reference.kind=circle"])


# --------------------------------------------------------------------------- offline runs


def test_zero_delay_arm_equals_its_ideal() -> None:
    r = simulate(arm_cfg("sim.duration_s=6", *ZERO_DELAY))
    assert r.metrics["rss"] == 0.0
    for ax in "xyz":
        np.testing.assert_array_equal(r.trace[f"x1_{ax}"], r.trace[f"x1_ideal_{ax}"])


def test_networked_arm_tracks_its_ideal_like_the_axis_plant() -> None:
    # The controller's model is the one-axis plant; per Cartesian axis the arm should behave as
    # that plant does, up to the servo's errors and friction, which the estimator absorbs. So
    # each axis' RSS is held to that of the axis plant on a sine of that axis' amplitude, same
    # seed and network (over six seeds of 15 s the ratio ranged 0.45-1.22; allowed: 2).
    base = ("sim.duration_s=15", "sim.engine=objects")
    arm = simulate(arm_cfg(*base))
    m = arm.metrics
    assert not m["diverged"] and m["refused_ticks"] == 0 and m["n_axes"] == 3
    e1, e2, _ = plane_basis(arm.config.reference.normal)
    amplitudes = arm.config.reference.amplitude_m * np.sqrt(e1**2 + e2**2)
    for i, amp in enumerate(amplitudes):
        axis = simulate(load_config(None, [*base, f"reference.amplitude_m={amp}"])).metrics
        assert m["rss_axes"][i] <= 2.0 * axis["rss"], (i, m["rss_axes"][i], axis["rss"])
    assert m["max_abs_error_m"] < 0.15
    # the metrics agree with the trace
    sel = arm.trace["t"] >= 5.0
    per_axis = [np.mean((arm.trace[f"x1_{a}"][sel] - arm.trace[f"x1_ideal_{a}"][sel]) ** 2) for a in "xyz"]
    np.testing.assert_allclose(m["rss_axes"], per_axis, rtol=1e-12)
    assert m["rss"] == pytest.approx(sum(per_axis), rel=1e-12)
    assert m["rms_error_m"] == pytest.approx(math.sqrt(m["rss"]), rel=1e-12)


def test_same_seed_same_trace() -> None:
    cfg = arm_cfg("sim.duration_s=3", "sim.eval_start_s=1")
    a, b = simulate(cfg), simulate(cfg)
    assert a.trace.keys() == b.trace.keys()
    for name in a.trace:
        np.testing.assert_array_equal(a.trace[name], b.trace[name], err_msg=name)
    c = simulate(arm_cfg("sim.duration_s=3", "sim.eval_start_s=1", "sim.seed=1"))
    assert not np.array_equal(a.trace["x1_x"], c.trace["x1_x"])


def test_cli_simulate_arm(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--set", "plant.kind=ur5", "--set", "sim.duration_s=6", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["n_axes"] == 3 and len(m["rss_axes"]) == 3 and m["rss"] > 0
    assert main(["simulate", "--set", "plant.kind=ur5", "--set", "reference.centre_m=[0,0,0]"]) == 2
    assert "reference.centre_m" in capsys.readouterr().err


# --------------------------------------------------------------------------- the two engines

ENGINE_CASES = {
    "paper": ("sim.duration_s=8",),
    "loss and reordering": (
        "sim.duration_s=20",
        "network.forward.delay.variation_s=0.3",  # falls faster than 1 s/s at times: packets overtake
        "network.forward.delay.base_s=0.3",
        "network.forward.loss.kind=bernoulli",
        "network.forward.loss.rate=0.2",
        "network.feedback.loss.kind=gilbert",
        "network.feedback.loss.rate=0.1",
        "network.feedback.rate_bps=20000",
        "network.feedback.queue_bytes=400",
    ),
    "refusals and brakes": ("sim.duration_s=8", "plant.ur.tcp_speed_mps=0.09"),
    "servo and Kalman": ("sim.duration_s=6", "controller.tracking=servo", "controller.state_filter=kalman"),
}


@pytest.mark.parametrize("case", list(ENGINE_CASES))
def test_compiled_loop_of_the_arm_equals_the_object_engine(case: str) -> None:
    """The compiled loop (npcs.rules.ArmEngine) runs the object engine's tick: the same trace,
    bit for bit, and the same metrics and arm counters (all but wall-clock timings)."""
    from npcs.metrics import TIMING_KEYS

    sets = (*ENGINE_CASES[case], "sim.eval_start_s=2")
    a = simulate(arm_cfg(*sets, "sim.engine=objects"))
    b = simulate(arm_cfg(*sets, "sim.engine=compiled"))
    assert a.trace.keys() == b.trace.keys()
    for name in a.trace:
        np.testing.assert_array_equal(a.trace[name], b.trace[name], err_msg=name)
    ma, mb = (
        {k: v for k, v in r.metrics.items() if k not in TIMING_KEYS and k != "wall_time_s"} for r in (a, b)
    )
    assert json.dumps(ma, sort_keys=True, default=str) == json.dumps(mb, sort_keys=True, default=str)
    m = a.metrics
    if case == "refusals and brakes":  # the case exercises what it is named for
        assert m["refused_speed"] > 0 and m["plant_brake_trips"] > 0, m
    if case == "loss and reordering":
        assert m["stale_packets"] > 0 and m["control_packets_delivered"] < m["control_packets_sent"], m
