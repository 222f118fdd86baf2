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

from functools import lru_cache
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import NDArray

from ..config import Config, ConfigError, URConfig
from ..model import theta_schedule
from ..reference import Reference, make_reference
from ..seeding import stream
from .base import Plant
from .kernels import (
    BRAKING,
    COUNT_NAMES,
    N_COUNTS,
    P_LOWER,
    P_QDMAX,
    P_QLOWER,
    P_QUPPER,
    P_REACH,
    P_ROT,
    P_SHOULDER,
    P_SIZE,
    P_UPPER,
    SINGULAR_DAMPING,
    SINGULAR_EPS,
    ST_APPLIED,
    ST_JAC,
    ST_SIZE,
    ST_VCMD,
    ST_X,
    arm_reason,
    arm_refresh,
    arm_step,
    mj_functions,
)
from .ur5_model import (
    TOOL_DOWN,
    VELOCITY_WINDUP_MPS,
    URLimits,
    rotation_error,
    solve_ik,
    ur_mjcf,
    ur_model,
)

if TYPE_CHECKING:
    from ..rules import ArmArrays

__all__ = [
    "URArm",
    "URShared",
    "URLimits",
    "make_ur_plants",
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

    A tick (the command's check, the brake, the servo over its MuJoCo steps) is one compiled
    call, :func:`arm_step`, that calls MuJoCo's C functions itself (:mod:`npcs.plants.mjc`)
    on this arm's ``MjData`` and keeps the arm's state in one array.

    Parameters
    ----------
    shared : URShared
    """

    n_axes = 3

    def __init__(self, shared: URShared) -> None:
        self.shared = shared
        self.model = shared.model
        if self.model.nv != 6:
            raise ValueError(f"URArm: the model has {self.model.nv} degrees of freedom, not 6")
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
        d = self.data
        d.qpos[:] = shared.q0
        d.qvel[:] = 0.0
        # the state the compiled tick keeps, and views of it
        self._st = np.zeros(ST_SIZE)
        self._jac = self._st[ST_JAC : ST_JAC + 36].reshape(6, 6)
        """The TCP Jacobian of the current state, translation rows first."""
        self._x = self._st[ST_X : ST_X + 6].reshape(3, 2)
        """TCP position and velocity of the current state, per axis."""
        self.v_cmd = self._st[ST_VCMD : ST_VCMD + 3]
        """The commanded TCP velocity the servo tracks [m/s]."""
        self._applied = self._st[ST_APPLIED : ST_APPLIED + 3]
        self.applied = np.zeros(3)
        """The input applied over the last tick: the command, or the brake's acceleration."""
        self._counts = np.zeros(N_COUNTS, dtype=np.int64)
        self.braking = False
        """True while the arm brakes on a refused command."""
        self._ip = np.array(
            [
                *mj_functions().tolist(),
                self.model._address,
                d._address,
                self.substeps,
                self._site,
                self._body,
            ],
            dtype=np.int64,
        )
        self._par = _parameters(self)
        self._views = (d.qpos, d.qvel, d.qfrc_bias, d.ctrl, d.site_xpos[self._site], d.site_xmat[self._site])
        arm_refresh(self._ip, self._views[4], d.qvel, self._st)
        self._next_tick = 0

    # ------------------------------------------------------------------ interface

    @property
    def state(self) -> FloatArray:
        return self._x.copy()

    def measure(self, k: int) -> FloatArray:
        return self._x + self.shared.noise[k]

    def theta_at(self, k: int) -> FloatArray:
        out = np.empty((3, 3))
        out[:] = self.shared.theta[k]
        return out

    def refuses(self, u: FloatArray) -> bool:
        """True when ``u`` over the next tick would be refused (no side effects)."""
        a = np.array(u, dtype=float).reshape(3)  # a copy: overwritten with the demand
        qpos, qvel = self._views[:2]
        return bool(arm_reason(a, self.shared.theta[self._next_tick], qpos, qvel, self._st, self._par))

    def step(self, k: int, u: FloatArray) -> None:
        uu = np.ascontiguousarray(u, dtype=float).reshape(3)
        qpos, qvel, bias, ctrl, xpos, xmat = self._views
        arm_step(
            self._ip, self._par, uu, self.shared.theta[k], qpos, qvel, bias, ctrl, xpos, xmat, self._st,
            self._counts, self.shared.torque_limit,
        )  # fmt: skip
        self.applied = self._applied.copy()
        self.braking = bool(self._counts[BRAKING])
        self._next_tick = k + 1

    def compiled_arrays(self) -> ArmArrays:
        """The arrays :meth:`step` runs the compiled tick on, for the compiled offline loop
        (:class:`npcs.rules.ArmEngine`): the same memory, so :meth:`counters` and
        :attr:`state` read what that loop did. :attr:`applied` and :attr:`braking` are
        updated by :meth:`step` only."""
        from ..rules import ArmArrays

        qpos, qvel, bias, ctrl, xpos, xmat = self._views
        return ArmArrays(self._ip, self._par, qpos, qvel, bias, ctrl, xpos, xmat, self._st, self._counts)

    def counters(self) -> dict[str, int]:
        """Plant-side event counts of the run so far."""
        return {name: int(n) for name, n in zip(COUNT_NAMES, self._counts[:BRAKING], strict=True)}

    def close(self) -> None:
        """Nothing to release for the simulated arm."""

    # ------------------------------------------------------------------ readings

    @property
    def refused_ticks(self) -> int:
        return int(self._counts[0])

    @property
    def refused_workspace(self) -> int:
        return int(self._counts[1])

    @property
    def refused_joint(self) -> int:
        return int(self._counts[2])

    @property
    def refused_speed(self) -> int:
        return int(self._counts[3])

    @property
    def brake_trips(self) -> int:
        return int(self._counts[4])

    @property
    def torque_limited_steps(self) -> int:
        return int(self._counts[5])

    @property
    def singular_ticks(self) -> int:
        return int(self._counts[6])

    @property
    def windup_ticks(self) -> int:
        return int(self._counts[7])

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
        return self._x[:, 0].copy()

    @property
    def tcp_velocity(self) -> FloatArray:
        return self._x[:, 1].copy()

    @property
    def tcp_rotation(self) -> FloatArray:
        return self.data.site_xmat[self._site].reshape(3, 3).copy()

    def orientation_error(self) -> float:
        """Angle between the TCP orientation and the held one [rad]."""
        return float(np.linalg.norm(rotation_error(self.rotation_hold, self.tcp_rotation)))


def _parameters(arm: URArm) -> FloatArray:
    """The arm's constants as the compiled tick reads them."""
    lim = arm.limits
    ws = lim.workspace
    par = np.empty(P_SIZE)
    par[:P_REACH] = [
        arm.kv,
        arm.kp_rot,
        arm.kd_rot,
        arm.h,
        VELOCITY_WINDUP_MPS,
        SINGULAR_EPS,
        SINGULAR_DAMPING,
    ]
    par[P_REACH:P_LOWER] = [ws.reach, lim.v_max, lim.decel, lim.dt]
    for at, values in (
        (P_LOWER, ws.lower), (P_UPPER, ws.upper), (P_SHOULDER, ws.shoulder), (P_QLOWER, lim.q_lower),
        (P_QUPPER, lim.q_upper), (P_QDMAX, lim.qd_max), (P_ROT, arm.rotation_hold.ravel()),
    ):  # fmt: skip
        par[at : at + len(values)] = values
    return par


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
    dt = cfg.sim.time_step_s
    reference = make_reference(cfg)
    _, q0 = start_configuration(cfg, reference)
    t_mid = (np.arange(n_ticks) + 0.5) * dt
    theta = theta_schedule(cfg.plant.variation, t_mid)
    noise = stream(cfg.sim.seed, "noise").standard_normal((n_ticks, 3, 2)) * np.asarray(cfg.plant.noise_std)
    shared = URShared(build_model(cfg.plant.ur, dt), q0, theta, noise, cfg.plant.ur, dt)
    return URArm(shared), URArm(shared), reference
