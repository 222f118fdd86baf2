"""The ur_rtde plant adapter against a fake robot with the same small interface."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco", reason="the UR arm needs MuJoCo (the [robot] extra)")

from npcs.config import Config, ConfigError, load_config
from npcs.plants import make_plants, rtde
from npcs.plants.rtde import (
    ROTATION_GAIN_PER_S,
    ROTATION_SPEED_MAX,
    RobotError,
    RTDEPlant,
    SimulatedUR,
    connect_rtde,
    main,
    make_rtde_plants,
    matrix_to_rotvec,
    rotvec_to_matrix,
)
from npcs.plants.ur import start_configuration
from npcs.plants.ur5_model import TOOL_DOWN, DHKinematics, forward_kinematics, geometric_jacobian
from npcs.reference import make_reference
from npcs.sim.offline import simulate

DT = 0.008


class FakeUR:
    """A kinematic robot: speedL ramps the TCP velocity to the command at the given
    acceleration over one tick and moves the joints through the Jacobian; a watchdog that
    sees no command or kick for longer than its period raises a protective stop."""

    def __init__(self, q0: np.ndarray, *, dt: float = DT) -> None:
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(6)
        self.dt = dt
        self.calls: list[tuple[str, tuple[object, ...]]] = []
        self.speedl: list[list[float]] = []
        self.watchdog_hz: float | None = None
        self.since_kick = 0.0
        self.protective = False
        self.emergency = False
        self.script = True
        self.refuse_speedl = False

    # the interface
    def speedL(self, xd: list[float], acceleration: float, time: float) -> bool:
        self.calls.append(("speedL", (tuple(xd), acceleration, time)))
        if self.refuse_speedl or self.protective or not self.script:
            return False
        self.speedl.append(list(xd))
        self.since_kick = 0.0  # a command updates the register the watchdog watches
        self.advance(np.asarray(xd, dtype=float), acceleration)
        return True

    def speedStop(self, a: float) -> None:
        self.calls.append(("speedStop", (a,)))
        self.qd[:] = 0.0

    def setWatchdog(self, min_frequency: float) -> bool:
        self.calls.append(("setWatchdog", (min_frequency,)))
        self.watchdog_hz = min_frequency
        return True

    def kickWatchdog(self) -> bool:
        self.calls.append(("kickWatchdog", ()))
        self.since_kick = 0.0
        return True

    def getActualTCPPose(self) -> list[float]:
        t = forward_kinematics(self.q)
        return [*t[:3, 3], *matrix_to_rotvec(t[:3, :3])]

    def getActualTCPSpeed(self) -> list[float]:
        return list(geometric_jacobian(self.q) @ self.qd)

    def getActualQ(self) -> list[float]:
        return list(self.q)

    def getActualQd(self) -> list[float]:
        return list(self.qd)

    def isProtectiveStopped(self) -> bool:
        return self.protective

    def isEmergencyStopped(self) -> bool:
        return self.emergency

    def stopScript(self) -> None:
        self.calls.append(("stopScript", ()))
        self.script = False

    # the robot's own clock
    def advance(self, xd: np.ndarray, acceleration: float) -> None:
        jac = geometric_jacobian(self.q)
        v = jac @ self.qd
        dv = xd - v
        lin = float(np.linalg.norm(dv[:3]))
        if lin > acceleration * self.dt:
            dv[:3] *= acceleration * self.dt / lin
        self.qd = np.linalg.solve(jac, v + dv)
        self.q = self.q + self.qd * self.dt
        self.tick()

    def tick(self) -> None:
        self.since_kick += self.dt
        if self.watchdog_hz is not None and self.since_kick > 1.0 / self.watchdog_hz:
            self.protective = True
            self.qd[:] = 0.0

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]


def rtde_cfg(*overrides: str) -> Config:
    return load_config(None, ["plant.kind=ur5_rtde", "plant.ur.host=192.0.2.1", *overrides])


def start_q(cfg: Config) -> np.ndarray:
    _, q0 = start_configuration(cfg, make_reference(cfg))
    return q0


def adapter(*overrides: str, q0: np.ndarray | None = None) -> tuple[RTDEPlant, FakeUR]:
    cfg = rtde_cfg(*overrides)
    robot = FakeUR(start_q(cfg) if q0 is None else q0)
    plant, _, _ = make_rtde_plants(cfg, 100, connect=lambda: robot)
    assert isinstance(plant, RTDEPlant)
    return plant, robot


def test_connection_is_lazy_and_the_watchdog_comes_with_the_first_command() -> None:
    opened = []
    cfg = rtde_cfg("plant.ur.watchdog_hz=40")
    robot = FakeUR(start_q(cfg))

    def connect() -> FakeUR:
        opened.append(1)
        return robot

    plant, ideal, ref = make_rtde_plants(cfg, 100, connect=connect)
    assert opened == [] and robot.calls == []  # building the plants does not touch the robot
    y = plant.measure(0)
    assert opened == [1]
    # no watchdog yet: a runner may wait between connecting and its first tick
    assert "setWatchdog" not in robot.names() and robot.watchdog_hz is None
    np.testing.assert_allclose(y[:, 0], ref.at([0.0])[:, 0, 0], atol=1e-9)
    np.testing.assert_allclose(ideal.state[:, 0], y[:, 0], atol=1e-9)
    assert np.isnan(plant.theta_at(0)).all()
    plant.measure(1)
    assert opened == [1]
    plant.step(0, np.zeros(3))
    names = robot.names()
    assert names.index("setWatchdog") < names.index("speedL") and robot.watchdog_hz == 40
    plant.step(1, np.zeros(3))
    assert robot.names().count("setWatchdog") == 1


def test_speedl_integrates_the_commanded_acceleration() -> None:
    plant, robot = adapter()
    u = np.array([0.2, -0.1, 0.15])
    p0 = plant.measure(0)[:, 0]
    n = 50
    for k in range(n):
        plant.measure(k)
        plant.step(k, u)
    # one speedL per tick after the watchdog is set; the command itself feeds the watchdog
    # (a kick after it would overwrite the command register within the controller's cycle)
    assert robot.names() == ["setWatchdog", *["speedL"] * n]
    sent = np.array(robot.speedl)[:, :3]
    np.testing.assert_allclose(sent, np.outer(np.arange(1, n + 1), u * DT), atol=1e-12)
    # the acceleration bound of speedL lets the robot follow within every tick
    accel = robot.calls[1][1][1]
    assert isinstance(accel, float) and accel >= np.linalg.norm(u)
    # the kinematic robot then moves as the double integrator, up to its own joint-space
    # Euler steps (a curved, second-order error well below 0.5 % here)
    p = plant.measure(n)[:, 0]
    np.testing.assert_allclose(p - p0, u * DT**2 * n * (n + 1) / 2, rtol=5e-3)
    assert plant.counters()["refused_ticks"] == 0


def test_orientation_hold_commands_a_bounded_rotation() -> None:
    cfg = rtde_cfg()
    q0 = start_q(cfg)
    plant, robot = adapter()
    plant.measure(0)
    robot.q = q0 + np.array([0, 0, 0, 0, 0, 0.02])  # wrist 3 turned by 0.02 rad
    plant.measure(1)
    plant.step(1, np.zeros(3))
    w = np.array(robot.speedl[-1][3:])
    rot = forward_kinematics(q0 + np.array([0, 0, 0, 0, 0, 0.02]))[:3, :3]
    expected = ROTATION_GAIN_PER_S * matrix_to_rotvec(TOOL_DOWN @ rot.T)
    np.testing.assert_allclose(w, expected, atol=1e-9)
    robot.q = q0 + np.array([0, 0, 0, 0, 0, 1.0])
    plant.measure(2)
    plant.step(2, np.zeros(3))
    assert np.linalg.norm(robot.speedl[-1][3:]) == pytest.approx(ROTATION_SPEED_MAX)


def test_workspace_refusal_brakes_the_commanded_velocity_to_rest() -> None:
    plant, robot = adapter("plant.ur.brake_decel_mps2=1.5")
    upper = plant.limits.workspace.upper[0]
    push = np.array([0.4, 0.0, 0.0])
    xs = []
    for k in range(300):
        xs.append(plant.measure(k)[0, 0])
        plant.step(k, push)
    c = plant.counters()
    assert c["refused_workspace"] > 0 and c["plant_brake_trips"] >= 1
    assert max(xs) <= upper + 1e-4
    # while braking, the commanded speed falls by at most the brake deceleration per tick
    speeds = np.linalg.norm(np.array(robot.speedl)[:, :3], axis=1)
    falls = -np.diff(speeds)
    assert falls.max() <= 1.5 * DT + 1e-12
    assert speeds[-1] < 0.01


def test_joint_limit_refusal_through_the_tcp_jacobian() -> None:
    cfg = rtde_cfg()
    q0 = start_q(cfg)
    upper = [2 * math.pi] * 6
    upper[0] = float(q0[0] + 0.03)
    plant, robot = adapter(f"plant.ur.joint_upper_rad={upper}")
    qs = []
    for k in range(300):
        plant.measure(k)
        plant.step(k, np.array([0.0, -0.3, 0.0]))
        qs.append(robot.q[0])
    assert plant.refused_joint > 0
    assert max(qs) <= upper[0] + 1e-3


def test_tcp_off_the_flange_uses_the_jacobian_of_that_point() -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, 6)
    offset = np.array([0.0, 0.0, 0.12])  # a tool 12 cm along the flange's z

    def tcp(qq: np.ndarray) -> np.ndarray:
        t = forward_kinematics(qq)
        return t[:3, 3] + t[:3, :3] @ offset

    jac = DHKinematics().point_jacobian(q, tcp(q))
    eps = 1e-7
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        np.testing.assert_allclose(jac[:3, j], (tcp(q + dq) - tcp(q - dq)) / (2 * eps), atol=1e-8)
    np.testing.assert_allclose(jac[3:], geometric_jacobian(q)[3:])


def test_stalled_loop_trips_the_watchdog_and_the_adapter_stops() -> None:
    plant, robot = adapter("plant.ur.watchdog_hz=25")
    for k in range(5):
        plant.measure(k)
        plant.step(k, np.array([0.1, 0.0, 0.0]))
    assert not robot.protective
    for _ in range(6):  # 48 ms without a command: more than 1/25 Hz
        robot.tick()
    assert robot.protective
    with pytest.raises(RobotError, match="protective stop"):
        plant.step(5, np.zeros(3))


def test_emergency_stop_and_refused_commands_end_the_run() -> None:
    plant, robot = adapter()
    plant.measure(0)
    robot.emergency = True
    with pytest.raises(RobotError, match="emergency"):
        plant.step(0, np.zeros(3))
    plant, robot = adapter()
    plant.measure(0)
    robot.refuse_speedl = True
    plant.step(0, np.zeros(3))
    plant.step(1, np.zeros(3))
    with pytest.raises(RobotError, match="refused 3 speedL"):
        plant.step(2, np.zeros(3))
    assert plant.counters()["command_failures"] == 3
    assert robot.names()[-2:] == ["speedStop", "stopScript"]


def test_robot_away_from_the_start_or_moving_is_refused() -> None:
    cfg = rtde_cfg()
    far = start_q(cfg) + np.array([0.1, 0, 0, 0, 0, 0])
    plant, robot = adapter(q0=far)
    with pytest.raises(RobotError, match=r"from the start point.*move-to-start"):
        plant.measure(0)
    assert robot.names()[-2:] == ["speedStop", "stopScript"]
    plant, robot = adapter()
    robot.qd = np.full(6, 0.01)
    with pytest.raises(RobotError, match="moving"):
        plant.measure(0)


def test_close_brakes_and_stops_the_script_once(monkeypatch: pytest.MonkeyPatch) -> None:
    registered: list[object] = []
    monkeypatch.setattr(rtde.atexit, "register", registered.append)
    monkeypatch.setattr(rtde.atexit, "unregister", registered.remove)
    plant, robot = adapter("plant.ur.brake_decel_mps2=1.25")
    with plant:
        assert registered == [plant.close]  # also closed at interpreter exit
        plant.measure(0)
        plant.step(0, np.array([0.1, 0.0, 0.0]))
    assert robot.names()[-2:] == ["speedStop", "stopScript"]
    assert robot.calls[-2][1] == (1.25,)
    assert registered == []
    plant.close()
    assert robot.names().count("stopScript") == 1
    with pytest.raises(RobotError, match="closed"):
        plant.measure(1)


def test_non_finite_command_is_refused() -> None:
    plant, robot = adapter()
    plant.measure(0)
    plant.step(0, np.array([np.inf, 0.0, 0.0]))
    assert plant.refused_speed == 1 and plant.braking
    assert np.isfinite(robot.speedl[-1]).all()


def test_config_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match=r"^plant\.ur\.host"):
        make_plants(load_config(None, ["plant.kind=ur5_rtde"]), 10)
    with pytest.raises(ConfigError, match=r"^plant\.ur\.rtde_frequency_hz"):
        make_plants(rtde_cfg("plant.ur.rtde_frequency_hz=500"), 10)
    # ur_rtde is an optional extra; without it the message says how to install it
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    with pytest.raises(ConfigError, match=r"npcs\[ur\]"):
        connect_rtde("192.0.2.1", 125.0)


def test_rotation_vector_round_trip() -> None:
    # UR poses carry rotation vectors; tool-down orientations sit at or near a half turn
    rng = np.random.default_rng(1)
    angles = [*rng.uniform(0, math.pi, 40), math.pi - 1e-9, math.pi - 1e-4, 1e-9, 0.0]
    for angle in angles:
        axis = rng.normal(size=3)
        rv = axis / np.linalg.norm(axis) * angle
        np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(rv)), rv, atol=1e-9)
    half = matrix_to_rotvec(TOOL_DOWN)
    assert np.linalg.norm(half) == pytest.approx(math.pi)
    np.testing.assert_allclose(rotvec_to_matrix(half), TOOL_DOWN, atol=1e-12)


def test_offline_runner_refuses_a_robot_adapter() -> None:
    # unpaced, the offline runner would send speedL at loop speed: a robot only runs in real time
    from npcs.config import ConfigError

    with pytest.raises(ConfigError, match=r"plant\.kind: 'ur5_rtde' drives a real robot.*npcs realtime"):
        simulate(load_config(None, ["plant.kind=ur5_rtde", "plant.ur.host=sim", "sim.duration_s=8"]))
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "npcs.cli",
            "simulate",
            "--set",
            "plant.kind=ur5_rtde",
            "--set",
            "plant.ur.host=sim",
        ],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


def test_dry_run_through_the_simulated_robot_in_real_time() -> None:
    # the whole adapter path (limits, speedL, watchdog) on the MuJoCo arm, paced by npcs realtime
    env = {k: v for k, v in os.environ.items() if k != "NPCS_KEY"}
    p = subprocess.run(
        [sys.executable, "-m", "npcs.cli", "realtime", "--json", "--duration", "6",
         "--set", "plant.kind=ur5_rtde", "--set", "plant.ur.host=sim", "--set", "sim.eval_start_s=3"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    m = json.loads(p.stdout)
    assert not m["diverged"] and m["refused_ticks"] == 0 and m["command_failures"] == 0
    assert m["rss"] < 0.01


def test_tool_reports_and_moves_to_start(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--host", "sim"]) == 0
    out = capsys.readouterr().out
    assert "distance 0.0000 m" in out
    assert (
        main(["--host", "sim", "--set", "plant.ur.start_offset_m=[0, 0, 0.02]", "--move-to-start", "--yes"])
        == 0
    )
    assert "at the start point" in capsys.readouterr().out
    assert main([]) == 2
    assert "plant.ur.host" in capsys.readouterr().err


def test_simulated_robot_watchdog() -> None:
    robot = SimulatedUR(load_config(None, ["plant.kind=ur5"]))
    robot.setWatchdog(25.0)  # 40 ms: 5 ticks
    for _ in range(50):
        assert robot.speedL([0.0] * 6, 1.0, 0.0)  # every command feeds it
    robot.idle(5)
    assert not robot.isProtectiveStopped()
    assert robot.speedL([0.0] * 6, 1.0, 0.0)
    robot.idle(6)
    assert robot.isProtectiveStopped()
    assert not robot.speedL([0.0] * 6, 1.0, 0.0)
