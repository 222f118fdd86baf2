"""A real UR arm through ur_rtde, behind the plant interface (``plant.kind = "ur5_rtde"``).

Every tick the adapter

1. reads the TCP pose and speed (``getActualTCPPose``, ``getActualTCPSpeed``) and the joints;
2. checks the commanded Cartesian acceleration against the same limits as the simulated arm
   (:class:`~npcs.plants.ur5_model.URLimits`); a command that would leave them is refused,
   counted, and the commanded velocity brakes to rest at ``brake_decel_mps2`` instead;
3. integrates the acceleration into the commanded TCP velocity and sends it with ``speedL``
   (the rotational part holds the start orientation with a small proportional term);
4. feeds the RTDE watchdog, which stops the robot by itself when no command came for longer
   than ``1 / watchdog_hz`` (a crashed or stalled process, a lost link). Each ``speedL``
   writes the register the watchdog watches, so it is the kick: a ``kickWatchdog`` after it
   would overwrite the command register within the same controller cycle (ur_rtde's control
   script reads one command per cycle) and the command would be lost.

The robot is reached through the small :class:`URRobot` interface, so the adapter's logic is
tested against a fake robot; :func:`connect_rtde` builds the real one from ur_rtde's control
and receive interfaces (imported only there), and :class:`SimulatedUR` is the MuJoCo arm
behind the same interface for dry runs (``plant.ur.host = "sim"``).

Connection is lazy (at the first reading or command, or an explicit :meth:`RTDEPlant.connect`)
so building the plants to read the reference, as a controller does, never touches the robot.
Running ``python -m npcs.plants.rtde --help`` shows a small tool to check a robot and move it
to the start point; docs/ur_robot.md is the step-by-step guide.
"""

from __future__ import annotations

import argparse
import atexit
import math
import sys
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..config import Config, ConfigError, load_config
from ..reference import Reference
from .axis import Plant
from .ur5_model import (
    REFUSE_JOINT,
    REFUSE_SPEED,
    REFUSE_WORKSPACE,
    TOOL_DOWN,
    VELOCITY_WINDUP_MPS,
    CalibrationError,
    DHKinematics,
    Kinematics,
    URLimits,
    load_calibration,
    rotation_error,
    rotation_vector,
    ur_model,
)

__all__ = [
    "URRobot",
    "RobotError",
    "RTDEPlant",
    "SimulatedUR",
    "connect_rtde",
    "make_rtde_plants",
    "robot_kinematics",
    "rtde_frequency",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "main",
]

FloatArray = NDArray[np.float64]

ROTATION_GAIN_PER_S = 2.0
"""Proportional gain of the orientation hold in the speedL command [1/s]."""
ROTATION_SPEED_MAX = 0.2
"""Largest angular speed the orientation hold commands [rad/s]."""
MAX_COMMAND_FAILURES = 3
"""Consecutive refused speedL calls after which the adapter gives up (RobotError)."""


class RobotError(OSError):
    """The robot cannot be used: not connected, stopped by its safety system, not at the start."""


class URRobot(Protocol):
    """The part of ur_rtde's ``RTDEControlInterface`` and ``RTDEReceiveInterface`` used here.

    Poses are ``[x, y, z, rx, ry, rz]`` (m, rotation vector in rad) in the robot's base frame;
    speeds ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s).
    """

    def speedL(self, xd: list[float], acceleration: float, time: float) -> bool: ...

    def speedStop(self, a: float) -> None: ...

    def setWatchdog(self, min_frequency: float) -> bool: ...

    def kickWatchdog(self) -> bool: ...

    def getActualTCPPose(self) -> list[float]: ...

    def getActualTCPSpeed(self) -> list[float]: ...

    def getActualQ(self) -> list[float]: ...

    def getActualQd(self) -> list[float]: ...

    def isProtectiveStopped(self) -> bool: ...

    def isEmergencyStopped(self) -> bool: ...

    def stopScript(self) -> None: ...


# --------------------------------------------------------------------------- rotations


def rotvec_to_matrix(rv: ArrayLike) -> FloatArray:
    """Rotation matrix of a rotation vector [rad] (Rodrigues), shape (3, 3)."""
    r = np.asarray(rv, dtype=float)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def matrix_to_rotvec(rot: FloatArray) -> FloatArray:
    """Rotation vector [rad] of a rotation matrix, shape (3,) (UR's pose convention)."""
    return rotation_vector(rot)


# --------------------------------------------------------------------------- the adapter


def robot_kinematics(cfg: Config) -> Kinematics:
    """The arm's kinematics: its ur_calibration file when ``plant.ur.calibration`` names one,
    else the nominal DH table of ``plant.ur.model``."""
    ur = cfg.plant.ur
    if ur.calibration is None:
        return DHKinematics(ur_model(ur.model))
    try:
        return load_calibration(ur.calibration)
    except CalibrationError as err:
        raise ConfigError(f"plant.ur.calibration: {err}") from None


def rtde_frequency(cfg: Config) -> float:
    """The RTDE rate of a run [Hz]: ``plant.ur.rtde_frequency_hz``, else one per tick; it must
    match the tick and the controller (CB3 125 Hz, e-Series 500 Hz at most)."""
    ur = cfg.plant.ur
    dt = cfg.sim.time_step_s
    hz = ur.rtde_frequency_hz if ur.rtde_frequency_hz is not None else 1.0 / dt
    if abs(hz * dt - 1.0) > 1e-6:
        raise ConfigError(f"plant.ur.rtde_frequency_hz: {hz:g} Hz does not match sim.time_step_s = {dt} s")
    model = ur_model(ur.model)
    if hz > model.rtde_hz * (1 + 1e-9):
        raise ConfigError(
            f"sim.time_step_s: {dt} s asks RTDE for {hz:g} Hz; the {ur.model}'s {model.series} controller "
            f"runs at most {model.rtde_hz:g} Hz"
        )
    return hz


class RTDEPlant(Plant):
    """A UR arm behind the plant interface; three Cartesian axes x, y, z of the TCP.

    ``measure(k)`` and ``state`` are the robot's own readings (no noise is added);
    ``step(k, u)`` turns the commanded TCP acceleration ``u`` (shape (3,), m/s^2) into one
    ``speedL`` command. ``theta_at`` is NaN: the true parameters of a real arm are unknown.

    Parameters
    ----------
    connect : callable () -> URRobot
        Opens the connection (called once, lazily).
    cfg : Config
        ``plant.ur`` (limits, brake, watchdog, start tolerance), ``plant.accel_limit_mps2``
        and ``sim.time_step_s``.
    start : ndarray, shape (3,)
        Where the TCP must stand, at rest, before the run [m].
    """

    n_axes = 3

    def __init__(self, connect: Callable[[], URRobot], cfg: Config, start: FloatArray) -> None:
        self._connect = connect
        self.cfg = cfg
        self.ur = cfg.plant.ur
        self.time_step = cfg.sim.time_step_s
        self.limits = URLimits(self.ur, self.time_step)
        self.kinematics = robot_kinematics(cfg)
        self.start = np.asarray(start, dtype=float)
        self.robot: URRobot | None = None
        self.rotation_hold = TOOL_DOWN.copy()
        self.v_cmd = np.zeros(3)
        # the speedL acceleration must let the robot reach each new velocity within a tick
        self.speedl_accel = max(math.sqrt(3.0) * cfg.plant.accel_limit_mps2, self.ur.brake_decel_mps2)
        self.braking = False
        self.applied = np.zeros(3)
        self._reading: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray] | None = None
        self._failures = 0
        self._watchdog_armed = False
        self.closed = False
        # counters
        self.refused_ticks = 0
        self.refused_workspace = 0
        self.refused_joint = 0
        self.refused_speed = 0
        self.brake_trips = 0
        self.command_failures = 0
        self.windup_ticks = 0

    # ------------------------------------------------------------------ connection

    def connect(self) -> URRobot:
        """Connect (once) and check the robot stands still at the start point.

        The RTDE watchdog is set with the first command, not here: between connecting and the
        first tick a runner may wait (for its peer, a start signal), and a watchdog armed
        then would stop the control script before the run begins.
        """
        if self.robot is not None:
            return self.robot
        if self.closed:
            raise RobotError("the robot connection was closed")
        robot = self._connect()
        self.robot = robot
        self._watchdog_armed = False
        self._check_safety()
        p, v, rot, _, _ = self._read()
        dist = float(np.linalg.norm(p - self.start))
        if dist > self.ur.start_tolerance_m:
            self.close()
            raise RobotError(
                f"the TCP is {dist:.4f} m from the start point {np.round(self.start, 4).tolist()} m "
                f"(tolerance {self.ur.start_tolerance_m} m); move it there first: "
                "python -m npcs.plants.rtde --move-to-start"
            )
        if float(np.linalg.norm(v)) > 1e-3:
            self.close()
            raise RobotError("the robot is moving; it must stand still before a run")
        self.rotation_hold = rot
        self.v_cmd = np.zeros(3)
        # a runner that never calls close() still brakes and stops the script at exit
        atexit.register(self.close)
        return robot

    def close(self) -> None:
        """Brake to rest and stop the control script (safe to call more than once).

        Once the watchdog is armed, the brake is a ramp of ``speedL`` commands, one per tick
        at ``brake_decel_mps2``, which keeps feeding the watchdog (a blocking ``speedStop``
        longer than its period would have the controller stop the program mid-brake); the
        ``speedStop`` then starts at rest.
        """
        robot = self.robot
        self.robot = None
        self.closed = True
        if robot is None:
            return
        atexit.unregister(self.close)
        try:
            if self._watchdog_armed:
                self._ramp_to_rest(robot)
            robot.speedStop(self.ur.brake_decel_mps2)
        finally:
            robot.stopScript()

    def _ramp_to_rest(self, robot: URRobot) -> None:
        import time

        dt = self.time_step
        v = self.v_cmd.copy()
        step = self.ur.brake_decel_mps2 * dt
        deadline = time.monotonic()
        for _ in range(int(float(np.linalg.norm(v)) / step) + 2):
            speed = float(np.linalg.norm(v))
            v = v * (max(0.0, speed - step) / speed) if speed > 0 else v
            if not robot.speedL([*(float(x) for x in v), 0.0, 0.0, 0.0], self.speedl_accel, 0.0):
                return
            deadline += dt
            time.sleep(max(0.0, deadline - time.monotonic()))
        self.v_cmd = np.zeros(3)

    def __enter__(self) -> RTDEPlant:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ interface

    @property
    def state(self) -> FloatArray:
        p, v, _, _, _ = self._reading if self._reading is not None else self._read()
        return np.stack([p, v], axis=1)

    def measure(self, k: int) -> FloatArray:
        p, v, _, _, _ = self._read()
        return np.stack([p, v], axis=1)

    def theta_at(self, k: int) -> FloatArray:
        return np.full((3, 3), np.nan)

    def refuses(self, u: FloatArray) -> bool:
        p, v, _, q, qd = self._reading if self._reading is not None else self._read()
        a = np.asarray(u, dtype=float).reshape(3)
        return self.limits.check(p, v, a, q, qd, self._jacobian(q, p)) != 0

    def step(self, k: int, u: FloatArray) -> None:
        robot = self.connect()
        self._check_safety()
        p, v, rot, q, qd = self._reading if self._reading is not None else self._read()
        a = np.asarray(u, dtype=float).reshape(3)
        reason = REFUSE_SPEED
        if np.all(np.isfinite(a)):
            reason = self.limits.check(p, v, a, q, qd, self._jacobian(q, p))
        if reason:
            self.refused_ticks += 1
            self.refused_workspace += bool(reason & REFUSE_WORKSPACE)
            self.refused_joint += bool(reason & REFUSE_JOINT)
            self.refused_speed += bool(reason & REFUSE_SPEED)
            if not self.braking:
                self.brake_trips += 1
            self.braking = True
            a = self.limits.brake(self.v_cmd)
        else:
            self.braking = False
        self.applied = a.copy()
        # keep the commanded velocity near the measured one (the robot may lag or be held)
        gap = self.v_cmd - v
        g = float(np.linalg.norm(gap))
        if g > VELOCITY_WINDUP_MPS:
            self.windup_ticks += 1
            self.v_cmd = v + gap * (VELOCITY_WINDUP_MPS / g)
        self.v_cmd = self.v_cmd + a * self.time_step
        w = ROTATION_GAIN_PER_S * rotation_error(self.rotation_hold, rot)
        wn = float(np.linalg.norm(w))
        if wn > ROTATION_SPEED_MAX:
            w *= ROTATION_SPEED_MAX / wn
        xd = [*(float(x) for x in self.v_cmd), *(float(x) for x in w)]
        if not self._watchdog_armed:
            if not robot.setWatchdog(self.ur.watchdog_hz):
                self.close()
                raise RobotError("could not set the RTDE watchdog")
            self._watchdog_armed = True
        if robot.speedL(xd, self.speedl_accel, 0.0):
            self._failures = 0
        else:
            self.command_failures += 1
            self._failures += 1
            if self._failures >= MAX_COMMAND_FAILURES:
                self.close()
                raise RobotError(f"the robot refused {self._failures} speedL commands in a row")
        self._reading = None

    def counters(self) -> dict[str, int]:
        """Plant-side event counts of the run so far."""
        return {
            "refused_ticks": self.refused_ticks,
            "refused_workspace": self.refused_workspace,
            "refused_joint": self.refused_joint,
            "refused_speed": self.refused_speed,
            "plant_brake_trips": self.brake_trips,
            "command_failures": self.command_failures,
            "windup_ticks": self.windup_ticks,
        }

    # ------------------------------------------------------------------ internals

    def _check_safety(self) -> None:
        robot = self.robot
        if robot is None:
            return
        if robot.isEmergencyStopped():
            self.robot = None
            raise RobotError("the robot is emergency stopped")
        if robot.isProtectiveStopped():
            self.robot = None
            raise RobotError("the robot is protective stopped")

    def _read(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        robot = self.connect()
        pose = np.asarray(robot.getActualTCPPose(), dtype=float)
        speed = np.asarray(robot.getActualTCPSpeed(), dtype=float)
        q = np.asarray(robot.getActualQ(), dtype=float)
        qd = np.asarray(robot.getActualQd(), dtype=float)
        if pose.shape != (6,) or speed.shape != (6,) or q.shape != (6,) or qd.shape != (6,):
            raise RobotError("the robot sent readings of the wrong size")
        reading = (pose[:3], speed[:3], rotvec_to_matrix(pose[3:]), q, qd)
        self._reading = reading
        return reading

    def _jacobian(self, q: FloatArray, p_tcp: FloatArray) -> FloatArray:
        """Jacobian of the TCP point from the arm's kinematics (calibrated, else nominal DH);
        the TCP may sit off the flange."""
        return self.kinematics.point_jacobian(q, p_tcp)


# --------------------------------------------------------------------------- robots


class _RTDEConnection:
    """ur_rtde's control and receive interfaces joined into one :class:`URRobot`."""

    def __init__(self, control: Any, receive: Any) -> None:
        self.control = control
        self.receive = receive

    def speedL(self, xd: list[float], acceleration: float, time: float) -> bool:
        return bool(self.control.speedL(xd, acceleration, time))

    def speedStop(self, a: float) -> None:
        self.control.speedStop(a)

    def setWatchdog(self, min_frequency: float) -> bool:
        return bool(self.control.setWatchdog(min_frequency))

    def kickWatchdog(self) -> bool:
        return bool(self.control.kickWatchdog())

    def getActualTCPPose(self) -> list[float]:
        return list(self.receive.getActualTCPPose())

    def getActualTCPSpeed(self) -> list[float]:
        return list(self.receive.getActualTCPSpeed())

    def getActualQ(self) -> list[float]:
        return list(self.receive.getActualQ())

    def getActualQd(self) -> list[float]:
        return list(self.receive.getActualQd())

    def isProtectiveStopped(self) -> bool:
        return bool(self.receive.isProtectiveStopped())

    def isEmergencyStopped(self) -> bool:
        return bool(self.receive.isEmergencyStopped())

    def stopScript(self) -> None:
        self.control.stopScript()

    def moveL(self, pose: list[float], speed: float, acceleration: float) -> bool:
        return bool(self.control.moveL(pose, speed, acceleration))


def connect_rtde(host: str, frequency_hz: float) -> URRobot:
    """Open ur_rtde's control and receive interfaces to ``host`` at ``frequency_hz``."""
    try:
        import rtde_control
        import rtde_receive
    except ImportError:
        raise ConfigError("plant.kind: 'ur5_rtde' needs ur_rtde (pip install 'npcs[ur]')") from None
    try:
        control = rtde_control.RTDEControlInterface(host, frequency_hz)
        receive = rtde_receive.RTDEReceiveInterface(host, frequency_hz)
    except RuntimeError as err:
        raise RobotError(f"cannot connect to the robot at {host}: {err}") from None
    return _RTDEConnection(control, receive)


class SimulatedUR:
    """The MuJoCo arm behind the :class:`URRobot` interface, for dry runs of the adapter.

    Each ``speedL`` call advances the arm one tick: it accelerates towards the commanded TCP
    velocity at most at the given acceleration (the robot's ramp) and holds its orientation.
    The watchdog trips (a protective stop here) when no command (``speedL``, a kick) came for
    longer than ``1 / min_frequency``: :meth:`idle` lets robot time pass without one.
    Readings come without noise.

    Parameters
    ----------
    cfg : Config
        The run's config; the arm starts at the reference's start point.
    """

    def __init__(self, cfg: Config) -> None:
        from .ur import URArm, URShared, build_model, make_path_reference, start_configuration

        dt = cfg.sim.time_step_s
        reference = make_path_reference(cfg)
        _, q0 = start_configuration(cfg, reference)
        theta = np.tile([1.0, 0.0, 0.0], (2, 1))
        shared = URShared(build_model(cfg.plant.ur, dt), q0, theta, np.zeros((2, 3, 2)), cfg.plant.ur, dt)
        self.arm = URArm(shared)
        self.dt = dt
        self.tick = 0
        self.watchdog_ticks: float | None = None
        self._since_kick = 0
        self.protective_stop = False
        self.script_running = True
        self.commands: list[list[float]] = []

    def speedL(self, xd: list[float], acceleration: float, time: float) -> bool:
        if self.protective_stop or not self.script_running:
            return False
        self.commands.append(list(xd))
        self._since_kick = 0  # a command feeds the watchdog, as on the robot
        self._advance(np.asarray(xd[:3], dtype=float), acceleration)
        return True

    def idle(self, ticks: int) -> None:
        """Robot time passes without a command; the watchdog trips past its period."""
        for _ in range(ticks):
            self._since_kick += 1
            if self.watchdog_ticks is not None and self._since_kick > self.watchdog_ticks:
                self.protective_stop = True
            self._advance(self.arm.v_cmd.copy() if not self.protective_stop else np.zeros(3), 1e9)

    def speedStop(self, a: float) -> None:
        for _ in range(10_000):
            if float(np.linalg.norm(self.arm.tcp_velocity)) < 1e-6:
                break
            self._advance(np.zeros(3), a)

    def setWatchdog(self, min_frequency: float) -> bool:
        self.watchdog_ticks = 1.0 / (min_frequency * self.dt)
        return True

    def kickWatchdog(self) -> bool:
        self._since_kick = 0
        return True

    def getActualTCPPose(self) -> list[float]:
        return [*self.arm.tcp_position.tolist(), *matrix_to_rotvec(self.arm.tcp_rotation).tolist()]

    def getActualTCPSpeed(self) -> list[float]:
        return [*self.arm.tcp_velocity.tolist(), 0.0, 0.0, 0.0]

    def getActualQ(self) -> list[float]:
        return [float(x) for x in self.arm.q]

    def getActualQd(self) -> list[float]:
        return [float(x) for x in self.arm.qd]

    def isProtectiveStopped(self) -> bool:
        return self.protective_stop

    def isEmergencyStopped(self) -> bool:
        return False

    def stopScript(self) -> None:
        self.script_running = False

    def moveL(self, pose: list[float], speed: float, acceleration: float) -> bool:
        """Straight to ``pose[:3]`` at ``speed`` (the orientation is held as it is)."""
        target = np.asarray(pose[:3], dtype=float)
        for _ in range(100_000):
            gap = target - self.arm.tcp_position
            dist = float(np.linalg.norm(gap))
            if dist < 1e-5:
                self.speedStop(acceleration)
                return True
            v = gap * (min(speed, math.sqrt(acceleration * dist), dist / self.dt) / dist)
            self._advance(v, acceleration)
        return False  # pragma: no cover - unreachable for a reachable target

    def _advance(self, v_target: FloatArray, acceleration: float) -> None:
        dv = v_target - self.arm.v_cmd
        n = float(np.linalg.norm(dv))
        reach = acceleration * self.dt
        a = dv / self.dt if n <= reach else dv * (acceleration / n)
        self.arm.step(0, a)
        self.tick += 1


# --------------------------------------------------------------------------- factory


def make_rtde_plants(
    cfg: Config, n_ticks: int, *, connect: Callable[[], URRobot] | None = None
) -> tuple[Plant, Plant, Reference]:
    """The real arm, its ideal twin (the simulated arm, controlled locally) and the path.

    Parameters
    ----------
    n_ticks : int
        Ticks the ideal's tables must cover.
    connect : callable () -> URRobot, optional
        How to reach the robot; by default ur_rtde to ``plant.ur.host``, or a
        :class:`SimulatedUR` when the host is ``"sim"``.
    """
    from .ur import make_ur_plants, start_configuration

    ur = cfg.plant.ur
    hz = rtde_frequency(cfg)
    robot_kinematics(cfg)  # a bad calibration file fails now, before any connection
    sim_cfg = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"kind": "ur5"})})
    _, ideal, reference = make_ur_plants(sim_cfg, n_ticks)
    start, _ = start_configuration(sim_cfg, reference)
    if connect is None:
        host = ur.host
        if host is None:
            raise ConfigError("plant.ur.host: 'ur5_rtde' needs the robot's address (or 'sim' for a dry run)")
        if host == "sim":

            def connect() -> URRobot:
                return SimulatedUR(sim_cfg)

        else:

            def connect() -> URRobot:
                return connect_rtde(host, hz)

    return RTDEPlant(connect, cfg, start), ideal, reference


# --------------------------------------------------------------------------- tool


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m npcs.plants.rtde``: check a robot, and move it to the run's start point."""
    p = argparse.ArgumentParser(
        prog="python -m npcs.plants.rtde",
        description="Check a UR robot for an npcs run and optionally move it to the start point.",
    )
    p.add_argument("config", nargs="?", help="TOML config file (defaults if omitted)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--host", help="robot address (overrides plant.ur.host)")
    p.add_argument("--move-to-start", action="store_true", help="moveL to the start point, slowly")
    p.add_argument("--speed", type=float, default=0.05, help="moveL speed [m/s] (default 0.05)")
    p.add_argument("--yes", action="store_true", help="do not ask before moving")
    args = p.parse_args(argv)
    try:
        overrides = ["plant.kind=ur5", *args.overrides]
        if args.host:
            overrides.append(f"plant.ur.host={args.host}")
        cfg = load_config(args.config, overrides)
        from .ur import make_path_reference, start_configuration

        reference = make_path_reference(cfg)
        start, _ = start_configuration(cfg, reference)
        host = cfg.plant.ur.host
        if host is None:
            raise ConfigError("plant.ur.host: give the robot's address (--host)")
        robot: Any = SimulatedUR(cfg) if host == "sim" else connect_rtde(host, rtde_frequency(cfg))
        pose = np.asarray(robot.getActualTCPPose(), dtype=float)
        dist = float(np.linalg.norm(pose[:3] - start))
        print(
            f"TCP at {np.round(pose[:3], 4).tolist()} m, rotation vector {np.round(pose[3:], 4).tolist()} rad"
        )
        print(f"start point {np.round(start, 4).tolist()} m, distance {dist:.4f} m")
        q = np.asarray(robot.getActualQ(), dtype=float)
        flange = robot_kinematics(cfg).flange(q)[:3, 3]
        which = "calibrated" if cfg.plant.ur.calibration is not None else "nominal"
        print(
            f"{cfg.plant.ur.model.upper()} {which} kinematics at the reported joints: flange {np.round(flange, 4).tolist()} m, "
            f"{float(np.linalg.norm(flange - pose[:3])):.4f} m from the reported TCP "
            "(about 0 with the TCP at the flange: the base frames agree)"
        )
        print(f"protective stop: {robot.isProtectiveStopped()}, emergency stop: {robot.isEmergencyStopped()}")
        if args.move_to_start:
            target = [*start.tolist(), *matrix_to_rotvec(TOOL_DOWN).tolist()]
            if not args.yes:
                answer = input(
                    f"move the robot to {np.round(target, 4).tolist()} at {args.speed} m/s? [y/N] "
                )
                if answer.strip().lower() not in ("y", "yes"):
                    print("not moved")
                    return 1
            if not hasattr(robot, "moveL") or not robot.moveL(target, args.speed, 0.2):
                print("moveL failed", file=sys.stderr)
                return 1
            print("at the start point")
        robot.stopScript()
    except (ConfigError, RobotError) as err:
        print(f"npcs.plants.rtde: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
