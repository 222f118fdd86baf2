"""The UR arms as arrays: DH kinematics, link masses, limits, an MJCF model and its workspace.

Nothing here imports MuJoCo, so the real-robot adapter uses the same kinematics and limits
without the simulator installed.

Every model (UR3, UR5, UR10 and their e-Series versions, UR16e) comes from the package's data
file (:mod:`npcs.ur_models`): UR's published standard Denavit-Hartenberg parameters, link
masses and centres of mass (in the DH frame of their link), joint torque, speed and range
limits. UR publishes no inertia tensors for the CB3 arms; each link is given the inertia of a
solid cylinder of its mass along its DH segment (an approximation, stated as such). The
module-level constants (``DH_D``, ``LINK_MASS``, ...) are the UR5's, the default model; every
function takes ``model=`` for another one. A robot's own calibration (ur_calibration's
kinematics YAML) is read by :func:`load_calibration` into a :class:`ChainKinematics`.

Frames: the base frame is the DH frame 0 (z up along the base joint); with all joints at zero
the arm is stretched along -x. The tool centre point (TCP) is the flange, the DH frame 6.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..ur_models import UR_MODEL_NAMES, ur_model_data

if TYPE_CHECKING:
    from ..config import Config, URConfig
    from .kernels import REFUSE_JOINT, REFUSE_SPEED, REFUSE_WORKSPACE, solve_linear

__all__ = [
    "URModel",
    "ur_model",
    "UR_MODEL_NAMES",
    "Kinematics",
    "DHKinematics",
    "ChainKinematics",
    "load_calibration",
    "CalibrationError",
    "ur_mjcf",
    "DH_D",
    "DH_A",
    "DH_ALPHA",
    "LINK_MASS",
    "LINK_COM",
    "TORQUE_LIMIT",
    "SPEED_LIMIT",
    "JOINT_RANGE",
    "HOME_Q",
    "TOOL_DOWN",
    "JOINT_NAMES",
    "dh_transform",
    "forward_kinematics",
    "link_frames",
    "geometric_jacobian",
    "rotation_error",
    "rotation_vector",
    "solve_ik",
    "ur5_mjcf",
    "Workspace",
    "URLimits",
    "REFUSE_WORKSPACE",
    "REFUSE_JOINT",
    "REFUSE_SPEED",
    "solve_linear",
    "VELOCITY_WINDUP_MPS",
]

FloatArray = NDArray[np.float64]

_FROM_KERNELS = frozenset({"REFUSE_WORKSPACE", "REFUSE_JOINT", "REFUSE_SPEED", "solve_linear"})


def __getattr__(name: str) -> Any:
    """The refusal bits and the compiled solver live with the arm's compiled code
    (:mod:`npcs.plants.kernels`), imported on first use: the kinematics, the MJCF and the
    report's pictures do not load numba."""
    if name in _FROM_KERNELS:
        from .kernels import REFUSE_JOINT, REFUSE_SPEED, REFUSE_WORKSPACE, solve_linear

        found: dict[str, Any] = {
            "REFUSE_JOINT": REFUSE_JOINT,
            "REFUSE_SPEED": REFUSE_SPEED,
            "REFUSE_WORKSPACE": REFUSE_WORKSPACE,
            "solve_linear": solve_linear,
        }
        return found[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --------------------------------------------------------------------------- published data


@dataclass(frozen=True, eq=False)
class URModel:
    """One UR arm as arrays (see :mod:`npcs.ur_models` for the data and its sources).

    Attributes
    ----------
    dh_d, dh_a, dh_alpha : ndarray, shape (6,)
        Standard DH offsets [m], lengths [m] and twists [rad].
    link_mass : ndarray, shape (6,)  [kg]
    link_com : ndarray, shape (6, 3)
        Centre of mass of link i in DH frame i [m].
    torque_limit, speed_limit : ndarray, shape (6,)
        Joint torque [N m] and speed [rad/s] limits.
    joint_range : ndarray, shape (2,)
        Range of every joint [rad].
    link_radius : ndarray, shape (6,)
        Radii of the cylinders standing in for the links [m] (geometry, inertia).
    """

    name: str
    series: str
    dh_d: FloatArray
    dh_a: FloatArray
    dh_alpha: FloatArray
    link_mass: FloatArray
    link_com: FloatArray
    torque_limit: FloatArray
    speed_limit: FloatArray
    joint_range: FloatArray
    link_radius: FloatArray
    reach_m: float
    payload_kg: float
    rtde_hz: float

    @property
    def shoulder(self) -> FloatArray:
        """The shoulder joint's centre in the base frame [m] (on the base axis at ``d1``)."""
        return np.array([0.0, 0.0, float(self.dh_d[0])])


@cache
def ur_model(name: str = "ur5") -> URModel:
    """The arrays of model ``name`` (one of :data:`~npcs.ur_models.UR_MODEL_NAMES`)."""
    d = ur_model_data(name)
    return URModel(
        name=d.name,
        series=d.series,
        dh_d=np.array(d.dh_d),
        dh_a=np.array(d.dh_a),
        dh_alpha=np.array(d.dh_alpha),
        link_mass=np.array(d.link_mass),
        link_com=np.array(d.link_com),
        torque_limit=np.array(d.torque_limit),
        speed_limit=np.array(d.joint_speed),
        joint_range=np.array(d.joint_range),
        link_radius=np.array(d.link_radius),
        reach_m=d.reach,
        payload_kg=d.payload,
        rtde_hz=d.rtde_hz,
    )


UR5 = ur_model("ur5")
DH_D = UR5.dh_d
"""DH offsets d_i [m] (UR5, CB3)."""
DH_A = UR5.dh_a
"""DH lengths a_i [m]."""
DH_ALPHA = UR5.dh_alpha
"""DH twists alpha_i [rad]."""
LINK_MASS = UR5.link_mass
"""Link masses [kg]."""
LINK_COM = UR5.link_com
"""Centre of mass of link i in DH frame i [m], shape (6, 3)."""
TORQUE_LIMIT = UR5.torque_limit
"""Joint torque limits [N m]."""
SPEED_LIMIT = UR5.speed_limit
"""Joint speed limits [rad/s] (180 deg/s)."""
JOINT_RANGE = UR5.joint_range
"""Range of every joint [rad]."""
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")

HOME_Q = np.array([0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])
"""UR's usual home pose: elbow up, tool pointing down (UR5: TCP near (-0.49, -0.11, 0.43) m)."""
TOOL_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""The flange orientation of :data:`HOME_Q` (tool z axis pointing down)."""

_LINK_RADIUS = UR5.link_radius
"""Radii of the cylinders that stand in for the links [m] (geometry and inertia)."""


def _model(model: URModel | None) -> URModel:
    return UR5 if model is None else model


# --------------------------------------------------------------------------- kinematics


def dh_transform(theta: float, d: float, a: float, alpha: float) -> FloatArray:
    """Standard DH link transform ``Rz(theta) Tz(d) Tx(a) Rx(alpha)``, shape (4, 4)."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def link_frames(q: ArrayLike, model: URModel | None = None) -> FloatArray:
    """Poses of the DH frames 0 .. 6 in the base frame.

    Parameters
    ----------
    q : array_like, shape (6,)  [rad]
    model : URModel, optional
        The arm (default the UR5).

    Returns
    -------
    ndarray, shape (7, 4, 4)
    """
    m = _model(model)
    qv = np.asarray(q, dtype=float)
    out = np.empty((7, 4, 4))
    t = np.eye(4)
    out[0] = t
    for i in range(6):
        t = t @ dh_transform(float(qv[i]), float(m.dh_d[i]), float(m.dh_a[i]), float(m.dh_alpha[i]))
        out[i + 1] = t
    return out


def forward_kinematics(q: ArrayLike, model: URModel | None = None) -> FloatArray:
    """Flange (TCP) pose in the base frame, shape (4, 4); closed form of the DH chain."""
    return link_frames(q, model)[6]


def _jacobian_of_axes(axes: FloatArray, p: FloatArray) -> FloatArray:
    """``[v; omega] = J qdot`` of point ``p`` from each joint's frame (z axis = joint axis)."""
    jac = np.empty((6, 6))
    for i in range(6):
        z = axes[i, :3, 2]
        o = axes[i, :3, 3]
        jac[:3, i] = np.cross(z, p - o)
        jac[3:, i] = z
    return jac


def geometric_jacobian(q: ArrayLike, model: URModel | None = None) -> FloatArray:
    """Geometric Jacobian of the flange: ``[v; omega] = J qdot``, shape (6, 6), base frame."""
    f = link_frames(q, model)
    return _jacobian_of_axes(f[:6], f[6, :3, 3])


class Kinematics:
    """Forward kinematics and Jacobian of an arm: the nominal DH model or a calibration."""

    def flange(self, q: ArrayLike) -> FloatArray:  # pragma: no cover - interface
        """Flange pose in the base frame, shape (4, 4)."""
        raise NotImplementedError

    def jacobian(self, q: ArrayLike) -> FloatArray:  # pragma: no cover - interface
        """Geometric Jacobian of the flange, shape (6, 6), translation rows first."""
        raise NotImplementedError

    def point_jacobian(self, q: ArrayLike, p: FloatArray) -> FloatArray:
        """Jacobian of a point ``p`` [m] fixed to the flange (a TCP off the flange)."""
        jac = self.jacobian(q)
        r = np.asarray(p, dtype=float) - self.flange(q)[:3, 3]
        skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
        jac[:3] -= skew @ jac[3:]
        return jac


class DHKinematics(Kinematics):
    """The nominal kinematics of a model from its DH table."""

    def __init__(self, model: URModel | None = None) -> None:
        self.model = _model(model)

    def flange(self, q: ArrayLike) -> FloatArray:
        return forward_kinematics(q, self.model)

    def jacobian(self, q: ArrayLike) -> FloatArray:
        return geometric_jacobian(q, self.model)

    def chain(self) -> ChainKinematics:
        """The same kinematics in the calibration's form."""
        m = self.model
        fixed = np.empty((6, 4, 4))
        for i in range(6):
            before = (
                np.eye(4)
                if i == 0
                else dh_transform(0.0, 0.0, float(m.dh_a[i - 1]), float(m.dh_alpha[i - 1]))
            )
            fixed[i] = before @ dh_transform(0.0, float(m.dh_d[i]), 0.0, 0.0)
        tool = dh_transform(0.0, 0.0, float(m.dh_a[5]), float(m.dh_alpha[5]))
        return ChainKinematics(fixed, tool)


def _rpy(roll: float, pitch: float, yaw: float) -> FloatArray:
    """``Rz(yaw) Ry(pitch) Rx(roll)``, shape (3, 3) (URDF's fixed-axis roll, pitch, yaw)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


class ChainKinematics(Kinematics):
    """A chain of fixed transforms, each followed by a turn of its joint about z.

    Frame i = frame i-1 @ ``fixed[i]`` @ Rz(q_i); the flange is frame 6 @ ``tool``. This is
    the form of ur_calibration's kinematics YAML (and of UR's ROS description), which holds a
    robot's measured kinematics: the nominal DH table is centimetres off a real arm.

    Parameters
    ----------
    fixed : ndarray, shape (6, 4, 4)
    tool : ndarray, shape (4, 4), optional
    """

    def __init__(self, fixed: FloatArray, tool: FloatArray | None = None) -> None:
        self.fixed = np.asarray(fixed, dtype=float).reshape(6, 4, 4)
        self.tool = np.eye(4) if tool is None else np.asarray(tool, dtype=float).reshape(4, 4)

    def frames(self, q: ArrayLike) -> FloatArray:
        """Joint frames 1 .. 6 (after their turn) and the flange, shape (7, 4, 4)."""
        qv = np.asarray(q, dtype=float)
        out = np.empty((7, 4, 4))
        t = np.eye(4)
        for i in range(6):
            t = t @ self.fixed[i] @ dh_transform(float(qv[i]), 0.0, 0.0, 0.0)
            out[i] = t
        out[6] = t @ self.tool
        return out

    def flange(self, q: ArrayLike) -> FloatArray:
        return self.frames(q)[6]

    def jacobian(self, q: ArrayLike) -> FloatArray:
        f = self.frames(q)
        return _jacobian_of_axes(f[:6], f[6, :3, 3])


class CalibrationError(ValueError):
    """A calibration file that cannot be used."""


CALIBRATION_JOINTS = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
"""The joints of ur_calibration's kinematics YAML, base to flange."""


def parse_calibration(data: Any, source: str = "calibration") -> ChainKinematics:
    """The kinematics of a parsed ur_calibration YAML (``kinematics: {shoulder: {x, y, z,
    roll, pitch, yaw}, upper_arm: ..., wrist_3: ...}``, metres and radians)."""
    kin = data.get("kinematics") if isinstance(data, dict) else None
    if not isinstance(kin, dict):
        raise CalibrationError(f"{source}: no 'kinematics' table (not a ur_calibration file?)")
    fixed = np.empty((6, 4, 4))
    for i, joint in enumerate(CALIBRATION_JOINTS):
        entry = kin.get(joint)
        if not isinstance(entry, dict):
            raise CalibrationError(f"{source}: kinematics.{joint} is missing")
        vals = []
        for key in ("x", "y", "z", "roll", "pitch", "yaw"):
            v = entry.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise CalibrationError(
                    f"{source}: kinematics.{joint}.{key} must be a finite number (got {v!r})"
                )
            vals.append(float(v))
        if any(abs(x) > 2.0 for x in vals[:3]):
            raise CalibrationError(f"{source}: kinematics.{joint}: an offset beyond 2 m is no UR arm")
        t = np.eye(4)
        t[:3, :3] = _rpy(vals[3], vals[4], vals[5])
        t[:3, 3] = vals[:3]
        fixed[i] = t
    return ChainKinematics(fixed)


def load_calibration(path: str | Path) -> ChainKinematics:
    """Read ur_calibration's kinematics YAML (``ros2 launch ur_calibration ...`` writes it).

    Raises
    ------
    CalibrationError
        Unreadable, not YAML, or not that format; the message is one line.
    """
    try:
        import yaml
    except ImportError:  # pragma: no cover - PyYAML comes with the [ur] extra
        raise CalibrationError("plant.ur.calibration needs PyYAML (pip install 'npcs[ur]')") from None
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{p}: cannot read: {getattr(err, 'strerror', None) or err}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise CalibrationError(f"{p}: not valid YAML: {str(err).splitlines()[0]}") from None
    return parse_calibration(data, str(p))


def rotation_vector(rot: FloatArray) -> FloatArray:
    """Rotation vector (axis times angle in [0, pi]) of a rotation matrix [rad], shape (3,).

    Robust at every angle: near a half turn, where ``rot - rot^T`` vanishes, the axis comes
    from the symmetric part ``(rot + rot^T)/2 = cos(a) I + (1 - cos(a)) k k^T``.
    """
    v = 0.5 * np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    s = float(np.linalg.norm(v))
    c = min(1.0, max(-1.0, 0.5 * (float(np.trace(rot)) - 1.0)))
    angle = math.atan2(s, c)
    if c > -0.5:  # angle below 120 degrees: v = sin(angle) k is well conditioned
        return v * (angle / s) if s > 1e-300 else v
    kk = (0.5 * (rot + rot.T) - c * np.eye(3)) / (1.0 - c)
    i = int(np.argmax(np.diag(kk)))
    k = kk[:, i] / math.sqrt(kk[i, i])
    if float(k @ v) < 0.0:
        k = -k
    return np.asarray(k * angle)


def rotation_error(r_target: FloatArray, r: FloatArray) -> FloatArray:
    """Rotation vector taking ``r`` to ``r_target`` in the base frame [rad], shape (3,):
    the :func:`rotation_vector` of ``r_target r^T``."""
    return rotation_vector(r_target @ r.T)


def solve_ik(
    position: ArrayLike,
    rotation: FloatArray = TOOL_DOWN,
    *,
    seed: ArrayLike = HOME_Q,
    tol: float = 1e-12,
    max_iter: int = 200,
    model: URModel | None = None,
) -> FloatArray:
    """Joint angles placing the flange at ``position`` with ``rotation`` (damped Newton).

    Converges to the solution on the branch of ``seed`` (elbow up, wrist as at home).

    Parameters
    ----------
    position : array_like, shape (3,)  [m]
    rotation : ndarray, shape (3, 3)
    seed : array_like, shape (6,)  [rad]
    model : URModel, optional
        The arm (default the UR5).

    Returns
    -------
    ndarray, shape (6,)  [rad]

    Raises
    ------
    ValueError
        If the pose is out of reach (no convergence to ``tol``).
    """
    target = np.asarray(position, dtype=float)
    q = np.array(seed, dtype=float)
    err = np.inf
    for _ in range(max_iter):
        t = forward_kinematics(q, model)
        e = np.concatenate([target - t[:3, 3], rotation_error(rotation, t[:3, :3])])
        err = float(e @ e)
        if err < tol * tol:
            return q
        jac = geometric_jacobian(q, model)
        lam2 = 1e-6
        q += jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(6), e)
    raise ValueError(f"pose out of reach: position {target.tolist()} (residual {math.sqrt(err):.3g})")


# --------------------------------------------------------------------------- MJCF


def _rx_quat(alpha: float) -> str:
    return f"{math.cos(alpha / 2):.17g} {math.sin(alpha / 2):.17g} 0 0"


def _rx(alpha: float) -> FloatArray:
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _cylinder_inertia(mass: float, radius: float, axis: FloatArray, length: float) -> FloatArray:
    """Inertia [kg m^2] about the centre of a solid cylinder along unit ``axis``, shape (3, 3)."""
    i_ax = 0.5 * mass * radius**2
    i_perp = mass * (3.0 * radius**2 + length**2) / 12.0
    return i_perp * np.eye(3) + (i_ax - i_perp) * np.outer(axis, axis)


def _vec(v: ArrayLike) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.ravel(v))


def ur_mjcf(
    *,
    timestep: float = 0.002,
    joint_damping: float = 0.0,
    armature: float = 0.0,
    payload_kg: float = 0.0,
    model: URModel | None = None,
) -> str:
    """A UR arm (default the UR5) as an MJCF document, built from its DH table and link data.

    Body ``link{i}`` carries joint ``i`` (1-based) about its z axis; its frame before the
    joint turns is DH frame i-1, and its child sits at ``(a_i, 0, d_i)`` turned by
    ``Rx(alpha_i)``, so the site ``tcp`` in ``link6`` is exactly the DH flange frame.
    Joints are torque-driven (``motor`` actuators, ctrl in N m clamped to the data-sheet
    limits); contacts are off (the plant side keeps the arm inside its workspace).

    Parameters
    ----------
    timestep : float
        MuJoCo step [s].
    joint_damping : float
        Viscous joint friction [N m s/rad], same on every joint; unknown to the servo.
    armature : float
        Reflected rotor inertia added on every joint [kg m^2].
    payload_kg : float
        A point-like mass at the flange [kg].
    model : URModel, optional
    """
    m = _model(model)
    lines = [
        f'<mujoco model="npcs_{m.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{timestep:.17g}" gravity="0 0 -9.81" integrator="Euler">',
        '    <flag contact="disable"/>',
        "  </option>",
        "  <visual>",
        '    <global offwidth="1280" offheight="960"/>',
        '    <quality shadowsize="2048"/>',
        '    <map shadowclip="3"/>',
        '    <headlight ambient="0.3 0.3 0.3" diffuse="0.45 0.45 0.45" specular="0.1 0.1 0.1"/>',
        "  </visual>",
        "  <asset>",
        '    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.93 0.95 0.97" '
        'rgb2="0.62 0.67 0.73" width="256" height="256"/>',
        '    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.84 0.86" '
        'rgb2="0.72 0.74 0.77" width="512" height="512"/>',
        '    <material name="floor" texture="grid" texrepeat="8 8"/>',
        '    <material name="arm" rgba="0.62 0.72 0.82 1"/>',
        '    <material name="joint" rgba="0.25 0.28 0.33 1"/>',
        "  </asset>",
        "  <default>",
        '    <geom contype="0" conaffinity="0"/>',
        f'    <joint type="hinge" axis="0 0 1" damping="{joint_damping:.17g}" armature="{armature:.17g}"/>',
        "  </default>",
        "  <worldbody>",
        '    <light pos="0.3 0.3 3" dir="-0.1 -0.1 -1" directional="true" diffuse="0.5 0.5 0.5"/>',
        '    <geom name="floor" type="plane" size="1.5 1.5 0.05" pos="0 0 -0.0005" material="floor"/>',
        '    <geom name="base" type="cylinder" size="0.075 0.03" pos="0 0 0.03" material="joint"/>',
    ]
    lines += _mjcf_chain(m, payload_kg)
    lines += ["  </worldbody>", "  <actuator>"]
    for i, name in enumerate(JOINT_NAMES):
        lim = float(m.torque_limit[i])
        lines.append(f'    <motor name="{name}" joint="{name}" ctrlrange="{-lim:g} {lim:g}"/>')
    lines += ["  </actuator>", "</mujoco>", ""]
    return "\n".join(lines)


def _mjcf_chain(m: URModel, payload_kg: float) -> list[str]:
    """The six links as nested bodies (DH frames), the flange site and the payload."""
    lines: list[str] = []
    indent = "    "
    for i in range(6):
        d, a, alpha = float(m.dh_d[i]), float(m.dh_a[i]), float(m.dh_alpha[i])
        if i == 0:
            pos, quat = "0 0 0", "1 0 0 0"
        else:
            pd, pa, palpha = float(m.dh_d[i - 1]), float(m.dh_a[i - 1]), float(m.dh_alpha[i - 1])
            pos, quat = f"{pa:.17g} 0 {pd:.17g}", _rx_quat(palpha)
        seg = np.array([a, 0.0, d])
        length = float(np.linalg.norm(seg))
        axis = seg / length
        com = seg + _rx(alpha) @ m.link_com[i]
        inertia = _cylinder_inertia(float(m.link_mass[i]), float(m.link_radius[i]), axis, length)
        full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
        r = float(m.link_radius[i])
        lines += [
            f'{indent}<body name="link{i + 1}" pos="{pos}" quat="{quat}">',
            f'{indent}  <joint name="{JOINT_NAMES[i]}"/>',
            f'{indent}  <inertial pos="{_vec(com)}" mass="{m.link_mass[i]:.17g}" fullinertia="{_vec(full)}"/>',
            f'{indent}  <geom type="cylinder" size="{r * 1.08:.4g} {r * 1.1:.4g}" material="joint"/>',
            f'{indent}  <geom type="capsule" fromto="0 0 0 {_vec(seg)}" size="{r * 0.8:.4g}" material="arm"/>',
        ]
        indent += "  "
    flange = _vec([m.dh_a[5], 0.0, m.dh_d[5]])
    lines += [
        f'{indent}<site name="tcp" pos="{flange}" size="0.012" rgba="0.9 0.3 0.2 1"/>',
        f'{indent}<geom type="cylinder" pos="{_vec([0.0, 0.0, m.dh_d[5] - 0.01])}" size="{m.link_radius[5]:.4g} 0.01" material="joint"/>',
    ]
    if payload_kg > 0:
        lines.append(
            f'{indent}<body name="payload" pos="{flange}"><inertial pos="0 0 0.02" mass="{payload_kg:.17g}" '
            f'diaginertia="{1e-4 * payload_kg:.6g} {1e-4 * payload_kg:.6g} {1e-4 * payload_kg:.6g}"/></body>'
        )
    for _ in range(6):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    return lines


ur5_mjcf = ur_mjcf
"""The former name of :func:`ur_mjcf` (the UR5 is its default)."""


# --------------------------------------------------------------------------- workspace


@dataclass(frozen=True)
class Workspace:
    """Where the TCP may go: a box in the base frame and a sphere around the shoulder.

    Parameters
    ----------
    lower, upper : ndarray, shape (3,)  [m]
        Corners of the box.
    reach : float  [m]
        Largest distance of the TCP from the shoulder joint (base z at ``d1``).
    shoulder_z : float  [m]
    """

    lower: FloatArray
    upper: FloatArray
    reach: float
    shoulder_z: float = float(DH_D[0])
    """Height of the shoulder joint above the base [m] (the model's ``d1``)."""

    @property
    def shoulder(self) -> FloatArray:
        return np.array([0.0, 0.0, self.shoulder_z])

    def violation(self, p: FloatArray) -> float:
        """How far ``p`` (shape (3,) [m]) is outside, 0 inside [m]: the largest excess."""
        box = float(max(np.max(self.lower - p), np.max(p - self.upper), 0.0))
        sphere = float(np.linalg.norm(p - self.shoulder)) - self.reach
        return max(box, sphere, 0.0)

    def contains(self, p: FloatArray) -> bool:
        return self.violation(p) == 0.0


# --------------------------------------------------------------------------- limits

VELOCITY_WINDUP_MPS = 0.05
"""The servos keep their commanded TCP velocity within this distance of the actual one [m/s]."""


class URLimits:
    """The plant-side limits and the check of a command against them (simulated and real arm).

    Parameters
    ----------
    ur : URConfig
    time_step : float
        Plant tick T [s].
    """

    def __init__(self, ur: URConfig, time_step: float) -> None:
        self.model = ur_model(ur.model)
        self.workspace = Workspace(
            np.asarray(ur.workspace_lower_m, dtype=float),
            np.asarray(ur.workspace_upper_m, dtype=float),
            ur.reach_m,
            float(self.model.dh_d[0]),
        )
        self.q_lower = np.asarray(ur.joint_lower_rad, dtype=float)
        self.q_upper = np.asarray(ur.joint_upper_rad, dtype=float)
        self.qd_max = np.asarray(ur.joint_speed_rad_s, dtype=float)
        self.v_max = float(ur.tcp_speed_mps)
        self.decel = float(ur.brake_decel_mps2)
        self.dt = float(time_step)

    def stopping_point(self, p: FloatArray, v: FloatArray) -> FloatArray:
        """Where the TCP at ``p`` [m] with velocity ``v`` [m/s] comes to rest under the brake,
        with one tick of margin [m]."""
        speed = float(np.linalg.norm(v))
        return p + v * (speed / (2.0 * self.decel) + self.dt)

    def joint_excess(self, q: FloatArray) -> FloatArray:
        """How far each joint is outside its range [rad], 0 inside; shape (6,)."""
        return np.maximum(np.maximum(self.q_lower - q, q - self.q_upper), 0.0)

    def check(
        self, p: FloatArray, v: FloatArray, a: FloatArray, q: FloatArray, qd: FloatArray, jac: FloatArray
    ) -> int:
        """Why acceleration ``a`` over the next tick must be refused (bit mask), 0 if it may run.

        The command may run when, after one tick of ``a`` and braking at ``brake_decel_mps2``
        from there, the TCP stays in the workspace and every joint in its range (the joint
        motion of the braking path linearised through the Jacobian), and no TCP or joint
        speed limit is passed. A limit already violated does not block a command that reduces
        the violation, so the arm can always be brought back.

        Parameters
        ----------
        p, v : ndarray, shape (3,)
            TCP position [m] and velocity [m/s] now.
        a : ndarray, shape (3,)
            TCP acceleration the command would produce [m/s^2].
        q, qd : ndarray, shape (6,)
            Joint angles [rad] and speeds [rad/s] now.
        jac : ndarray, shape (6, 6)
            TCP Jacobian at ``q``, translation rows first.
        """
        from .kernels import check_kernel

        ws = self.workspace
        return int(
            check_kernel(
                p, v, a, q, qd, jac, ws.lower, ws.upper, ws.shoulder, ws.reach,
                self.q_lower, self.q_upper, self.qd_max, self.v_max, self.decel, self.dt,
            )
        )  # fmt: skip

    def brake(self, v: FloatArray) -> FloatArray:
        """Acceleration [m/s^2] braking velocity ``v`` to rest along its line: at the brake
        deceleration, or less in the last tick so the velocity ends at exactly zero."""
        speed = float(np.linalg.norm(v))
        if speed == 0.0:
            return np.zeros(3)
        return -v * (min(self.decel, speed / self.dt) / speed)


def arm_joint_path(positions: FloatArray, cfg: Config | None = None) -> FloatArray:
    """Joint angles [rad] placing the flange at each TCP position (shape (n, 3) [m]) with the
    plant's held orientation, each solved from the previous one (one continuous branch)."""
    seed = np.asarray(cfg.plant.ur.ik_seed_rad if cfg is not None else HOME_Q, dtype=float)
    model = ur_model(cfg.plant.ur.model) if cfg is not None else None
    out = np.empty((len(positions), 6))
    for i, p in enumerate(positions):
        seed = solve_ik(p, TOOL_DOWN, seed=seed, tol=1e-10, model=model)
        out[i] = seed
    return out
