"""A UR arm (``plant.ur.model``, default the UR5) in MuJoCo, driven by Cartesian accelerations in x, y and z.

The plant side, as on the real robot, runs its own servo at every MuJoCo step inside a tick:

1. the commanded acceleration ``a`` (per axis, held over the tick) is integrated into a
   commanded TCP velocity ``v_cmd``, as the real robot's ``speedL`` does;
2. the Cartesian acceleration demand is ``a + k_v (v_cmd - v)`` in translation and a
   critically damped hold of the start orientation in rotation;
   the commanded velocity is kept within ``VELOCITY_WINDUP_MPS`` of the actual one;
3. inverse kinematics on the Jacobian: ``qdd = J^-1 (xdd - Jdot qdot)`` (damped near a
   singularity), and computed torque ``tau = M(q) qdd + c(q, qdot)``, clamped to the joint
   torque limits. The servo's model is the rigid-body model; the arm's joint friction is
   unknown to it.

Before a tick the plant checks the command: if the point where the arm would come to rest
(after the tick, braking at ``brake_decel_mps2``) leaves the workspace or a joint range, or
a TCP or joint speed limit is exceeded, the command is refused, counted, and the arm brakes
along its path instead. So the arm is the paper's double integrator per axis, up to the
servo's errors, the friction and the limits; with ``plant.variation = "paper"`` the servo
realises ``theta1 u + theta2 v + theta3`` instead of ``u`` (an emulated change of the drive
gain, viscous term and a drift, as on the axis plant), and :meth:`URArm.theta_at` reports
that schedule as the arm's equivalent one-axis parameters.
"""

from __future__ import annotations

import math
from functools import lru_cache

import mujoco
import numpy as np
from numba import njit
from numpy.typing import NDArray

from ..config import Config, ConfigError, URConfig
from ..model import theta_schedule
from ..reference import CircleReference, LineSineReference, Reference
from ..seeding import stream
from .axis import Plant
from .ur5_model import (
    REFUSE_JOINT,
    REFUSE_SPEED,
    REFUSE_WORKSPACE,
    TOOL_DOWN,
    VELOCITY_WINDUP_MPS,
    URLimits,
    rotation_error,
    solve_ik,
    solve_linear,
    ur_mjcf,
    ur_model,
)

__all__ = [
    "URArm",
    "URShared",
    "URLimits",
    "make_ur_plants",
    "make_path_reference",
    "build_model",
    "start_configuration",
]

FloatArray = NDArray[np.float64]


@lru_cache(maxsize=8)
def _model_from_xml(xml: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(xml)


def build_model(ur: URConfig, time_step: float) -> mujoco.MjModel:
    """The compiled arm (``ur.model``) with ``ur.substeps`` MuJoCo steps per tick of ``time_step`` [s].

    The model is read-only and shared: each plant owns its ``MjData``.
    """
    xml = ur_mjcf(
        timestep=time_step / ur.substeps,
        joint_damping=ur.joint_damping_nms,
        armature=ur.armature_kgm2,
        payload_kg=ur.payload_kg,
        model=ur_model(ur.model),
    )
    return _model_from_xml(xml)


def make_path_reference(cfg: Config) -> Reference:
    """The 3-D reference of ``cfg.reference``: the circle, or the sine along the plane's ``e1``."""
    rc = cfg.reference
    if rc.kind == "sine":
        ref = CircleReference(rc.centre_m, rc.normal, rc.amplitude_m, rc.frequency_hz)
        return LineSineReference(rc.centre_m, ref.e1, rc.amplitude_m, rc.frequency_hz)
    return CircleReference(rc.centre_m, rc.normal, rc.amplitude_m, rc.frequency_hz)


class URShared:
    """What a run's two arms (networked and ideal) share: model, start, parameters and noise.

    Parameters
    ----------
    model : mujoco.MjModel
    q0 : ndarray, shape (6,)
        Start joint angles [rad] (at rest).
    theta : ndarray, shape (n_ticks, 3)
        Equivalent one-axis parameters per tick, the same on every axis.
    noise : ndarray, shape (n_ticks, 3, 2)
        Sensor noise per tick and axis [m, m/s].
    ur : URConfig
    time_step : float  [s]
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        q0: FloatArray,
        theta: FloatArray,
        noise: FloatArray,
        ur: URConfig,
        time_step: float,
    ) -> None:
        self.model = model
        self.q0 = np.asarray(q0, dtype=float)
        self.theta = np.ascontiguousarray(theta, dtype=float)
        self.noise = np.ascontiguousarray(noise, dtype=float)
        self.ur = ur
        self.time_step = float(time_step)
        self.limits = URLimits(ur, time_step)
        self.rotation = TOOL_DOWN.copy()
        self.torque_limit = ur_model(ur.model).torque_limit.copy()


class URArm(Plant):
    """A UR arm in MuJoCo behind the plant interface: three Cartesian axes x, y, z.

    ``state`` and ``measure(k)`` give, per axis, TCP position [m] and velocity [m/s] in the
    base frame (shape (3, 2)); ``step(k, u)`` holds the commanded TCP acceleration ``u``
    (shape (3,), [m/s^2]) over tick ``k``.

    Parameters
    ----------
    shared : URShared
    """

    n_axes = 3

    def __init__(self, shared: URShared) -> None:
        self.shared = shared
        self.model = shared.model
        self.data = mujoco.MjData(self.model)
        self.time_step = shared.time_step
        self.substeps = shared.ur.substeps
        self.h = float(self.model.opt.timestep)
        self.kv = float(shared.ur.velocity_gain_per_s)
        wn = float(shared.ur.orientation_gain_per_s)
        self.kp_rot = wn * wn
        self.kd_rot = 2.0 * wn
        self.limits = shared.limits
        self.rotation_hold = shared.rotation
        self._site = self.model.site("tcp").id
        self._body = int(self.model.site_bodyid[self._site])
        self.data.qpos[:] = shared.q0
        self.data.qvel[:] = 0.0
        # scratch
        self._jacp = np.zeros((3, 6))
        self._jacr = np.zeros((3, 6))
        self._jdot = np.zeros((6, 6))
        self._qdd = np.zeros(6)
        self._jac = np.zeros((6, 6))
        self._tau = np.zeros(6)
        self.v_cmd = np.zeros(3)
        self._refresh()
        self.braking = False
        self.applied = np.zeros(3)
        """The input applied over the last tick: the command, or the brake's acceleration."""
        self._next_tick = 0
        # counters
        self.refused_ticks = 0
        self.refused_workspace = 0
        self.refused_joint = 0
        self.refused_speed = 0
        self.brake_trips = 0
        self.torque_limited_steps = 0
        self.singular_ticks = 0
        self.windup_ticks = 0
        self._lam2 = 0.0

    # ------------------------------------------------------------------ interface

    @property
    def state(self) -> FloatArray:
        return np.stack([self.tcp_position, self.tcp_velocity], axis=1)

    def measure(self, k: int) -> FloatArray:
        return self.state + self.shared.noise[k]

    def theta_at(self, k: int) -> FloatArray:
        return np.repeat(self.shared.theta[k][None, :], 3, axis=0)

    def refuses(self, u: FloatArray) -> bool:
        """True when ``u`` over the next tick would be refused (no side effects)."""
        return self._reason(self._demand(self._next_tick, np.asarray(u, dtype=float))) != 0

    def step(self, k: int, u: FloatArray) -> None:
        uu = np.asarray(u, dtype=float).reshape(3)
        a = self._demand(k, uu)
        reason = self._reason(a) if np.all(np.isfinite(a)) else REFUSE_SPEED
        if reason:
            self.refused_ticks += 1
            self.refused_workspace += bool(reason & REFUSE_WORKSPACE)
            self.refused_joint += bool(reason & REFUSE_JOINT)
            self.refused_speed += bool(reason & REFUSE_SPEED)
            if not self.braking:
                self.brake_trips += 1
                self.v_cmd[:] = self.tcp_velocity
            self.braking = True
            a = self.limits.brake(self.v_cmd)
            self.applied = a.copy()
        else:
            self.braking = False
            self.applied = uu.copy()
        # keep the commanded velocity near the actual one (torque limits, friction)
        v = self.tcp_velocity
        gap = self.v_cmd - v
        g = float(np.linalg.norm(gap))
        if g > VELOCITY_WINDUP_MPS:
            self.windup_ticks += 1
            self.v_cmd[:] = v + gap * (VELOCITY_WINDUP_MPS / g)
        # damping of the inverse near a singularity, fixed for the tick
        smin = float(np.linalg.svd(self._jac, compute_uv=False)[-1])
        self._lam2 = 0.0
        if smin < SINGULAR_EPS:
            self.singular_ticks += 1
            self._lam2 = (SINGULAR_DAMPING * (1.0 - (smin / SINGULAR_EPS) ** 2)) ** 2
        for _ in range(self.substeps):
            self._servo(a)
        self._next_tick = k + 1

    def counters(self) -> dict[str, int]:
        """Plant-side event counts of the run so far."""
        return {
            "refused_ticks": self.refused_ticks,
            "refused_workspace": self.refused_workspace,
            "refused_joint": self.refused_joint,
            "refused_speed": self.refused_speed,
            "plant_brake_trips": self.brake_trips,
            "torque_limited_steps": self.torque_limited_steps,
            "singular_ticks": self.singular_ticks,
            "windup_ticks": self.windup_ticks,
        }

    def close(self) -> None:
        """Nothing to release for the simulated arm."""

    # ------------------------------------------------------------------ readings

    @property
    def q(self) -> FloatArray:
        """Joint angles [rad], shape (6,)."""
        return self.data.qpos.copy()

    @property
    def qd(self) -> FloatArray:
        """Joint speeds [rad/s], shape (6,)."""
        return self.data.qvel.copy()

    @property
    def tcp_position(self) -> FloatArray:
        return self._p.copy()

    @property
    def tcp_velocity(self) -> FloatArray:
        return self._jacp @ self.data.qvel

    @property
    def tcp_rotation(self) -> FloatArray:
        return self.data.site_xmat[self._site].reshape(3, 3).copy()

    def orientation_error(self) -> float:
        """Angle between the TCP orientation and the held one [rad]."""
        return float(np.linalg.norm(rotation_error(self.rotation_hold, self.tcp_rotation)))

    # ------------------------------------------------------------------ internals

    def _demand(self, k: int, u: FloatArray) -> FloatArray:
        """The TCP acceleration the servo realises for command ``u`` at tick ``k``."""
        th = self.shared.theta[k]
        return th[0] * u + th[1] * self.tcp_velocity + th[2]

    def _reason(self, a: FloatArray) -> int:
        d = self.data
        return self.limits.check(self._p, self.tcp_velocity, a, d.qpos, d.qvel, self._jac)

    def _refresh(self) -> None:
        """Position- and velocity-dependent quantities of the current state (``mj_step1``)."""
        m, d = self.model, self.data
        mujoco.mj_step1(m, d)
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self._site)
        self._jac[:3] = self._jacp
        self._jac[3:] = self._jacr
        self._p = d.site_xpos[self._site].copy()

    def _servo(self, a: FloatArray) -> None:
        """One MuJoCo step of the on-site servo with commanded TCP acceleration ``a``."""
        m, d = self.model, self.data
        mujoco.mj_jacDot(m, d, self._jdot[:3], self._jdot[3:], self._p, self._body)
        qdd = self._qdd
        rot = d.site_xmat[self._site].reshape(3, 3)
        _servo_qdd(
            self._jac, self._jdot, d.qvel, rot, self.rotation_hold, a, self.v_cmd,
            self.kv, self.kp_rot, self.kd_rot, self._lam2, qdd,
        )  # fmt: skip
        tau = self._tau
        mujoco.mj_mulM(m, d, tau, qdd)
        tau += d.qfrc_bias
        lim = self.shared.torque_limit
        if np.any(np.abs(tau) > lim):
            self.torque_limited_steps += 1
            np.clip(tau, -lim, lim, out=tau)
        d.ctrl[:] = tau
        mujoco.mj_step2(m, d)
        self.v_cmd += a * self.h
        self._refresh()


SINGULAR_EPS = 0.02
"""Below this smallest singular value of the Jacobian [m or 1] the servo damps its inverse."""
SINGULAR_DAMPING = 0.01
"""Largest damping of the inverse (reached at the singularity)."""


@njit(cache=True, nogil=True)
def _servo_qdd(
    jac: FloatArray,
    jdot: FloatArray,
    qvel: FloatArray,
    rot: FloatArray,
    rot_hold: FloatArray,
    a: FloatArray,
    v_cmd: FloatArray,
    kv: float,
    kp: float,
    kd: float,
    lam2: float,
    out: FloatArray,
) -> None:  # pragma: no cover - compiled; its result is tested through the arm's motion
    """Joint accelerations of the servo, written to ``out`` [rad/s^2].

    ``xdd = [a + kv (v_cmd - v); kp e_rot - kd w]`` with ``e_rot`` the rotation vector from
    ``rot`` to ``rot_hold``, and ``out = J^-1 (xdd - Jdot qdot)``; with ``lam2 > 0`` the damped
    least-squares ``(J^T J + lam2 I)^-1 J^T (...)`` instead.
    """
    nu = np.zeros(6)
    bias = np.zeros(6)
    for i in range(6):
        for j in range(6):
            nu[i] += jac[i, j] * qvel[j]
            bias[i] += jdot[i, j] * qvel[j]
    e = np.zeros((3, 3))  # rot_hold rot^T
    for i in range(3):
        for j in range(3):
            for m in range(3):
                e[i, j] += rot_hold[i, m] * rot[j, m]
    vx = 0.5 * (e[2, 1] - e[1, 2])
    vy = 0.5 * (e[0, 2] - e[2, 0])
    vz = 0.5 * (e[1, 0] - e[0, 1])
    sn = math.sqrt(vx * vx + vy * vy + vz * vz)
    cs = 0.5 * (e[0, 0] + e[1, 1] + e[2, 2] - 1.0)
    f = math.atan2(sn, cs) / sn if sn > 1e-12 else 1.0
    b = np.empty(6)
    for i in range(3):
        b[i] = a[i] + kv * (v_cmd[i] - nu[i]) - bias[i]
    b[3] = kp * f * vx - kd * nu[3] - bias[3]
    b[4] = kp * f * vy - kd * nu[4] - bias[4]
    b[5] = kp * f * vz - kd * nu[5] - bias[5]
    mat = np.empty((6, 6))
    rhs = np.empty(6)
    if lam2 > 0.0:  # (J^T J + lam2 I) x = J^T b
        for i in range(6):
            rhs[i] = 0.0
            for m in range(6):
                rhs[i] += jac[m, i] * b[m]
            for j in range(6):
                acc = lam2 if i == j else 0.0
                for m in range(6):
                    acc += jac[m, i] * jac[m, j]
                mat[i, j] = acc
    else:
        for i in range(6):
            rhs[i] = b[i]
            for j in range(6):
                mat[i, j] = jac[i, j]
    solve_linear(mat, rhs, out)


# --------------------------------------------------------------------------- factory


def start_configuration(cfg: Config, reference: Reference) -> tuple[FloatArray, FloatArray]:
    """Start TCP point [m] and joint angles [rad] of a run; ConfigError if they do not fit."""
    ur = cfg.plant.ur
    p0 = reference.at(np.zeros(1))[:, 0, 0] + np.asarray(ur.start_offset_m, dtype=float)
    limits = URLimits(ur, cfg.sim.time_step_s)
    if not limits.workspace.contains(p0):
        raise ConfigError(
            f"reference.centre_m: the start point {np.round(p0, 4).tolist()} m is outside the plant.ur workspace"
        )
    period = 1.0 / cfg.reference.frequency_hz if cfg.reference.frequency_hz > 0 else 0.0
    path = reference.at(np.linspace(0.0, period, 181))[:, :, 0].T
    worst = max(limits.workspace.violation(p) for p in path)
    if worst > 0.0:
        raise ConfigError(
            f"reference.centre_m: the path leaves the plant.ur workspace by {worst:.4f} m "
            "(move the centre, shrink reference.amplitude_m or widen the workspace)"
        )
    try:
        q0 = solve_ik(p0, TOOL_DOWN, seed=np.asarray(ur.ik_seed_rad, dtype=float), model=ur_model(ur.model))
    except ValueError as err:
        raise ConfigError(f"reference.centre_m: {err}") from None
    if np.any(limits.joint_excess(q0) > 0):
        raise ConfigError("plant.ur.joint_lower_rad: the start configuration is outside the joint ranges")
    return p0, q0


def make_ur_plants(cfg: Config, n_ticks: int) -> tuple[Plant, Plant, Reference]:
    """The networked arm, its ideal twin (same model, start, parameters and noise) and the path.

    Parameters
    ----------
    n_ticks : int
        Ticks the shared tables must cover.
    """
    if cfg.plant.kind == "ur5_rtde":
        from .rtde import make_rtde_plants

        return make_rtde_plants(cfg, n_ticks)
    dt = cfg.sim.time_step_s
    reference = make_path_reference(cfg)
    _, q0 = start_configuration(cfg, reference)
    t_mid = (np.arange(n_ticks) + 0.5) * dt
    theta = theta_schedule(cfg.plant.variation, t_mid)
    noise = stream(cfg.sim.seed, "noise").standard_normal((n_ticks, 3, 2)) * np.asarray(cfg.plant.noise_std)
    shared = URShared(build_model(cfg.plant.ur, dt), q0, theta, noise, cfg.plant.ur, dt)
    return URArm(shared), URArm(shared), reference
