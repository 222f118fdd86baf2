"""Every UR arm from the package's data: kinematics, masses and limits per model, the
configuration's per-model defaults and checks, and a robot's own calibration."""

from __future__ import annotations

import math
import typing
from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco", reason="the UR arm needs MuJoCo (the [robot] extra)")

from npcs.config import ConfigError, URModelName, load_config
from npcs.plants.ur5_model import (
    REFUSE_SPEED,
    ChainKinematics,
    DHKinematics,
    URLimits,
    forward_kinematics,
    geometric_jacobian,
    load_calibration,
    ur_mjcf,
    ur_model,
)
from npcs.sim.offline import simulate
from npcs.ur_models import DATA_FILE, UR_MODEL_NAMES, ur_model_data

MODELS = list(UR_MODEL_NAMES)


def test_the_config_knows_exactly_the_data_files_models() -> None:
    import tomllib

    assert set(tomllib.loads(DATA_FILE.read_text())) == set(MODELS) == set(typing.get_args(URModelName))


@pytest.mark.parametrize("name", MODELS)
def test_data_is_consistent_with_the_published_figures(name: str) -> None:
    m = ur_model(name)
    # UR's DH convention: twists pi/2, 0, 0, pi/2, -pi/2, 0; the arm in joints 2 and 3
    np.testing.assert_array_equal(m.dh_alpha, [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0])
    assert m.dh_a[0] == m.dh_a[3] == m.dh_a[4] == m.dh_a[5] == 0.0 and m.dh_a[1] < 0 and m.dh_a[2] < 0
    # the published reach lies between the two arm segments' length and the farthest flange
    rng = np.random.default_rng(3)
    far = max(
        float(np.linalg.norm(forward_kinematics(q, m)[:3, 3] - m.shoulder))
        for q in rng.uniform(-3.2, 3.2, (2000, 6))
    )
    assert abs(m.dh_a[1] + m.dh_a[2]) < m.reach_m < far
    # heavier links near the base, torque limits falling towards the wrist
    assert m.link_mass[1] == m.link_mass.max()
    assert np.all(np.diff(m.torque_limit) <= 0)
    # CB3 runs RTDE at 125 Hz, the e-Series at 500 Hz
    assert m.rtde_hz == (500.0 if name.endswith("e") else 125.0)


@pytest.mark.parametrize("name", MODELS)
def test_mjcf_of_each_model_is_its_dh_chain(name: str) -> None:
    m = ur_model(name)
    mj = mujoco.MjModel.from_xml_string(ur_mjcf(model=m, payload_kg=1.0))
    data = mujoco.MjData(mj)
    site = mj.site("tcp").id
    rng = np.random.default_rng(7)
    for q in rng.uniform(-math.pi, math.pi, (10, 6)):
        data.qpos[:] = q
        mujoco.mj_kinematics(mj, data)
        t = forward_kinematics(q, m)
        np.testing.assert_allclose(data.site_xpos[site], t[:3, 3], atol=1e-12)
        np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3), t[:3, :3], atol=1e-12)
    np.testing.assert_allclose([mj.body(f"link{i}").mass[0] for i in range(1, 7)], m.link_mass)
    np.testing.assert_allclose(mj.actuator_ctrlrange[:, 1], m.torque_limit)


@pytest.mark.parametrize("name", MODELS)
def test_each_model_defaults_to_its_own_limits(name: str) -> None:
    d = ur_model_data(name)
    cfg = load_config(None, ["plant.kind=ur5", f"plant.ur.model={name}"])
    ur = cfg.plant.ur
    assert ur.joint_speed_rad_s == d.joint_speed and ur.reach_m == d.reach_limit <= d.reach
    assert (ur.workspace_lower_m, ur.workspace_upper_m) == (d.workspace_lower, d.workspace_upper)
    assert cfg.reference.centre_m == d.centre and cfg.reference.amplitude_m == d.amplitude
    # a given value wins over the model's default
    cfg = load_config(None, ["plant.kind=ur5", f"plant.ur.model={name}", "reference.amplitude_m=0.03"])
    assert cfg.reference.amplitude_m == 0.03


@pytest.mark.parametrize("name", MODELS)
def test_each_model_runs_its_default_path_inside_its_limits(name: str) -> None:
    cfg = load_config(
        None, ["plant.kind=ur5", f"plant.ur.model={name}", "sim.duration_s=8", "sim.eval_start_s=2"]
    )
    m = simulate(cfg).metrics
    assert not m["diverged"]
    assert m["refused_ticks"] == 0 and m["torque_limited_steps"] == 0 and m["singular_ticks"] == 0
    # tracks its ideal twin as the UR5 does: within the base scenario's transient (< 0.1 m)
    assert m["max_abs_error_m"] < 0.1


def test_the_default_model_is_the_ur5() -> None:
    plain = load_config(None, ["plant.kind=ur5"])
    named = load_config(None, ["plant.kind=ur5", "plant.ur.model=ur5"])
    assert plain == named and plain.plant.ur.model == "ur5"
    # the axis plant's reference is not touched by an arm model
    assert load_config(None, ["plant.ur.model=ur3"]).reference == load_config().reference


def test_joint_speed_limits_differ_per_model() -> None:
    # a TCP speed that needs 2.5 rad/s at the base joint: within the UR5's 180 deg/s,
    # beyond the UR10's 120 deg/s
    jac = np.diag([0.1] * 6)
    a = np.array([0.25 / 0.008, 0.0, 0.0])
    reasons = {}
    for name in ("ur5", "ur10"):
        ur = load_config(
            None, ["plant.kind=ur5", f"plant.ur.model={name}", "plant.ur.tcp_speed_mps=1.0"]
        ).plant.ur
        lim = URLimits(ur, 0.008)
        p = np.array(ur.workspace_lower_m) + 0.2
        reasons[name] = lim.check(p, np.zeros(3), a, np.zeros(6), np.zeros(6), jac)
    assert reasons["ur5"] & REFUSE_SPEED == 0
    assert reasons["ur10"] & REFUSE_SPEED


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["plant.ur.model=ur3", "plant.ur.payload_kg=4"],
            "plant.ur.payload_kg: 4 kg exceeds the ur3's rated 3 kg",
        ),
        (["plant.ur.model=ur16e", "plant.ur.payload_kg=16"], None),
        (
            ["plant.ur.model=ur10", "plant.ur.joint_speed_rad_s=3"],
            "plant.ur.joint_speed_rad_s: joint 1 at 3 rad/s exceeds",
        ),
        (["plant.ur.joint_speed_rad_s=2"], None),
        (["plant.ur.model=ur3", "plant.ur.reach_m=0.6"], "plant.ur.reach_m: 0.6 m exceeds the ur3's reach"),
        (["plant.ur.rtde_frequency_hz=500"], "plant.ur.rtde_frequency_hz: 500 Hz exceeds the ur5's CB3"),
        (["plant.ur.model=ur5e", "plant.ur.rtde_frequency_hz=500"], None),
        (["plant.ur.model=ur7"], "plant.ur.model: Input should be"),
    ],
)
def test_model_limits_in_the_config(overrides: list[str], message: str | None) -> None:
    if message is None:
        load_config(None, overrides)
        return
    with pytest.raises(ConfigError) as err:
        load_config(None, overrides)
    assert str(err.value).startswith(message)


def test_e_series_runs_at_2_ms_and_cb3_does_not() -> None:
    from npcs.plants.rtde import rtde_frequency

    fast = ["plant.kind=ur5_rtde", "plant.ur.host=sim", "sim.time_step_s=0.002"]
    assert rtde_frequency(load_config(None, [*fast, "plant.ur.model=ur5e"])) == pytest.approx(500.0)
    assert rtde_frequency(load_config(None, ["plant.kind=ur5_rtde"])) == pytest.approx(125.0)
    with pytest.raises(ConfigError, match="the ur5's CB3 controller runs at most 125 Hz"):
        rtde_frequency(load_config(None, fast))
    # the simulated e-Series arm at 500 Hz over a short link (10 ms each way, well inside the
    # 100-tick horizon of 0.2 s): 3000 ticks inside its limits, following its ideal twin
    link = [
        f"network.{d}.delay.{k}" for d in ("forward", "feedback") for k in ("kind=constant", "base_s=0.01")
    ]
    ticks = {}
    for dt in (0.002, 0.008):
        base = ["plant.kind=ur5", "plant.ur.model=ur5e", "sim.duration_s=6", "sim.eval_start_s=2"]
        r = simulate(load_config(None, [*base, f"sim.time_step_s={dt}", *link]))
        m = r.metrics
        assert not m["diverged"] and m["refused_ticks"] == 0 and m["max_abs_error_m"] < 0.05
        ticks[dt] = len(r.trace["t"])
    assert ticks == {0.002: 3000, 0.008: 750}


# ---------------------------------------------------------------------- calibration

UR5E_NOMINAL_YAML = """\
kinematics:
  shoulder: {x: 0, y: 0, z: 0.1625, roll: 0, pitch: 0, yaw: 0}
  upper_arm: {x: 0, y: 0, z: 0, roll: 1.570796327, pitch: 0, yaw: 0}
  forearm: {x: -0.425, y: 0, z: 0, roll: 0, pitch: 0, yaw: 0}
  wrist_1: {x: -0.3922, y: 0, z: 0.1333, roll: 0, pitch: 0, yaw: 0}
  wrist_2: {x: 0, y: -0.0997, z: -2.044881182297852e-11, roll: 1.570796327, pitch: 0, yaw: 0}
  wrist_3: {x: 0, y: 0.0996, z: -2.042830148012698e-11, roll: 1.570796326589793, pitch: 3.141592653589793, yaw: 3.141592653589793}
  hash: calib_nominal
"""


@pytest.mark.parametrize("name", MODELS)
def test_the_dh_table_in_calibration_form_is_the_same_arm(name: str) -> None:
    dh = DHKinematics(ur_model(name))
    chain = dh.chain()
    rng = np.random.default_rng(11)
    for q in rng.uniform(-math.pi, math.pi, (20, 6)):
        np.testing.assert_allclose(chain.flange(q), dh.flange(q), atol=1e-12)
        np.testing.assert_allclose(chain.jacobian(q), dh.jacobian(q), atol=1e-12)


def test_ur_calibration_yaml_of_a_nominal_arm_is_its_dh_table(tmp_path: Path) -> None:
    f = tmp_path / "ur5e_calibration.yaml"
    f.write_text(UR5E_NOMINAL_YAML)
    cal = load_calibration(f)
    dh = DHKinematics(ur_model("ur5e"))
    rng = np.random.default_rng(5)
    for q in rng.uniform(-math.pi, math.pi, (20, 6)):
        # the file rounds pi/2 to 1e-9: sub-micrometre agreement
        np.testing.assert_allclose(cal.flange(q)[:3, 3], dh.flange(q)[:3, 3], atol=1e-8)
        np.testing.assert_allclose(cal.jacobian(q), geometric_jacobian(q, ur_model("ur5e")), atol=1e-8)


def test_a_calibrated_offset_moves_the_flange_by_that_offset(tmp_path: Path) -> None:
    f = tmp_path / "cal.yaml"
    f.write_text(UR5E_NOMINAL_YAML.replace("forearm: {x: -0.425", "forearm: {x: -0.437"))
    cal, nominal = load_calibration(f), DHKinematics(ur_model("ur5e"))
    rng = np.random.default_rng(2)
    for q in rng.uniform(-math.pi, math.pi, (10, 6)):
        # 12 mm more upper arm: the flange moves 12 mm along the upper arm's direction
        shift = cal.flange(q)[:3, 3] - nominal.flange(q)[:3, 3]
        upper_arm = nominal.chain().frames(q)[1][:3, 0]  # x of the frame after the shoulder lift
        np.testing.assert_allclose(shift, -0.012 * upper_arm, atol=1e-8)


def test_the_adapter_uses_the_calibration(tmp_path: Path) -> None:
    from npcs.plants.rtde import RTDEPlant, make_rtde_plants

    f = tmp_path / "cal.yaml"
    f.write_text(UR5E_NOMINAL_YAML.replace("z: 0.1625", "z: 0.1725"))
    cfg = load_config(
        None, ["plant.kind=ur5_rtde", "plant.ur.host=sim", "plant.ur.model=ur5e", f"plant.ur.calibration={f}"]
    )
    plant, _, _ = make_rtde_plants(cfg, 10, connect=lambda: None)  # type: ignore[arg-type,return-value]
    assert isinstance(plant, RTDEPlant) and isinstance(plant.kinematics, ChainKinematics)
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.5, 0.2])
    np.testing.assert_allclose(
        plant.kinematics.flange(q)[2, 3] - forward_kinematics(q, ur_model("ur5e"))[2, 3], 0.01, atol=1e-8
    )
    # a TOML config names the file relative to itself
    toml = tmp_path / "robot.toml"
    toml.write_text(
        '[plant]\nkind = "ur5_rtde"\n[plant.ur]\nmodel = "ur5e"\nhost = "sim"\ncalibration = "cal.yaml"\n'
    )
    assert load_config(toml).plant.ur.calibration == f


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("kinematics: [1, 2]\n", "no 'kinematics' table"),
        (
            "kinematics:\n  shoulder: {x: 0, y: 0, z: 0.1, roll: 0, pitch: 0, yaw: 0}\n",
            "kinematics.upper_arm is missing",
        ),
        (UR5E_NOMINAL_YAML.replace("z: 0.1625", "z: .nan"), "kinematics.shoulder.z must be a finite number"),
        (UR5E_NOMINAL_YAML.replace("x: -0.425", "x: -42.5"), "an offset beyond 2 m"),
        ("kinematics: {shoulder: [\n", "not valid YAML"),
    ],
)
def test_bad_calibration_files_are_one_line_config_errors(tmp_path: Path, text: str, message: str) -> None:
    from npcs.plants.rtde import make_rtde_plants

    f = tmp_path / "cal.yaml"
    f.write_text(text)
    cfg = load_config(None, ["plant.kind=ur5_rtde", "plant.ur.host=sim", f"plant.ur.calibration={f}"])
    with pytest.raises(ConfigError) as err:
        make_rtde_plants(cfg, 10)
    assert str(err.value).startswith("plant.ur.calibration: ") and message in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_calibration_file_names_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^plant\.ur\.calibration: file not found"):
        load_config(None, [f"plant.ur.calibration={tmp_path / 'nope.yaml'}"])
