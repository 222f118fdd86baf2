"""Configuration: frozen pydantic models of every knob, TOML loading and ``--set`` overrides.

The defaults are the paper's offline base scenario (DESIGN.md section 2): 60 s at T = 8 ms,
H = 100, M = 16, every feature on, a sum-of-sines delay of 125 ms +- 100 ms on each channel
with independent phases, and no loss.
"""

from __future__ import annotations

import json
import math
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

__all__ = [
    "Config",
    "ConfigError",
    "SimConfig",
    "PlantConfig",
    "URConfig",
    "ReferenceConfig",
    "ControllerConfig",
    "CompensatorConfig",
    "DelayConfig",
    "LossConfig",
    "ChannelConfig",
    "NetworkConfig",
    "RealtimeConfig",
    "TestbedDelayConfig",
    "TestbedPathConfig",
    "CrossTrafficConfig",
    "TestbedConfig",
    "load_config",
    "apply_overrides",
    "parse_override",
    "config_to_toml",
]

MAX_TICKS = 2**31
"""Longest run [ticks]: about 200 days at T = 8 ms; far beyond it a run is a typo."""
MAX_TRACE_BYTES = 256 * 2**20
"""Largest delay trace file read [bytes] (read whole into memory)."""

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Probability = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


class ConfigError(ValueError):
    """A configuration that cannot be used; the message is one line naming the key."""


def _takes_bool(annotation: Any) -> bool:
    """Whether a field's type admits a boolean (bool, or a union or tuple with one)."""
    if annotation is bool:
        return True
    return any(_takes_bool(a) for a in get_args(annotation))


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_numbers(cls, v: Any, info: ValidationInfo) -> Any:
        """true/false where a number is meant (pydantic would read them as 1/0)."""
        items = v if isinstance(v, (list, tuple)) else (v,)
        name = info.field_name
        if name is not None and any(isinstance(x, bool) for x in items):  # noqa: SIM102 - cheap test first
            if not _takes_bool(cls.model_fields[name].annotation):
                raise ValueError("expected a number, not a boolean")
        return v


class _KeyError(ValueError):
    """A model-level check that blames one of the model's own keys (``field``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _unused_keys(model: BaseModel, used: set[str], what: str, hint: str = "") -> None:
    """Refuse a key that differs from its default but that ``what`` does not use: it would be
    accepted and change nothing."""
    for name, info in type(model).model_fields.items():
        if name in used:
            continue
        value = getattr(model, name)
        if value != info.default:
            raise _KeyError(name, f"set to {value!r}, but {what} does not use it{hint}")


class SimConfig(_Model):
    duration_s: PositiveFloat = 60.0
    time_step_s: Annotated[float, Field(gt=0, le=1.0, allow_inf_nan=False)] = 0.008
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    eval_start_s: NonNegFloat = 5.0
    divergence_m: PositiveFloat = 1.0
    """The run counts as diverged, and stops, once |x1 - x1_ideal| exceeds this."""
    engine: Literal["auto", "compiled", "objects"] = "auto"
    """Offline engine: 'compiled' (the axis plant and the simulated arm, fast), 'objects'
    (every plant; the reference the compiled one is tested against), 'auto' picks compiled
    where it applies."""

    @model_validator(mode="after")
    def _ticks_bounded(self) -> SimConfig:
        ticks = self.duration_s / self.time_step_s
        if not ticks <= MAX_TICKS:
            raise ValueError(
                f"duration_s / time_step_s = {ticks:.3g} ticks; at most {MAX_TICKS} (2^31) ticks in a run"
            )
        return self


Vector3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
Vector6 = tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat]
_TWO_PI = 6.283185307179586


URModelName = Literal["ur3", "ur5", "ur10", "ur3e", "ur5e", "ur10e", "ur16e"]

_UR_MODEL_DEFAULTS = {
    # URConfig key: the model's data (npcs.ur_models) it defaults to
    "workspace_lower_m": "workspace_lower",
    "workspace_upper_m": "workspace_upper",
    "reach_m": "reach_limit",
    "joint_speed_rad_s": "joint_speed",
    "tcp_speed_mps": "tcp_speed",
}


class URConfig(_Model):
    """The UR arm (``plant.kind`` 'ur5' in MuJoCo, 'ur5_rtde' a real robot through ur_rtde).

    ``model`` picks the arm (UR's published DH parameters, masses and limits, from the
    package's data file); the workspace, reach, joint speeds and TCP speed default to that
    model's, and what is given may not exceed its data sheet.

    The on-site servo integrates the commanded Cartesian acceleration into a commanded TCP
    velocity, tracks it through the inverse of the arm's Jacobian with computed torque, and
    holds the TCP orientation. Limits are enforced on the plant side: a command whose
    stopping point (at ``brake_decel_mps2``) leaves the workspace or the joint ranges, or that
    exceeds a speed limit, is refused and counted, and the arm brakes instead.
    """

    model: URModelName = "ur5"
    """The arm: 'ur3', 'ur5', 'ur10' (CB3 series), 'ur3e', 'ur5e', 'ur10e', 'ur16e' (e-Series)."""
    substeps: Annotated[int, Field(ge=1, le=64)] = 4
    """MuJoCo steps per plant tick; the servo runs at every step (4: 2 ms at T = 8 ms)."""
    velocity_gain_per_s: PositiveFloat = 40.0
    """Servo gain on the error of the TCP velocity to the commanded velocity [1/s]."""
    orientation_gain_per_s: PositiveFloat = 40.0
    """Natural frequency of the critically damped orientation hold [rad/s]."""
    joint_damping_nms: NonNegFloat = 0.5
    """Viscous joint friction of the simulated arm [N m s/rad]; the servo does not model it."""
    armature_kgm2: NonNegFloat = 0.05
    """Reflected rotor inertia per joint [kg m^2] (modelled)."""
    payload_kg: NonNegFloat = 0.0
    """Mass at the flange [kg] (modelled); at most the model's rated payload."""
    workspace_lower_m: Vector3 = (-0.70, -0.40, 0.10)
    """Lower corner of the TCP box, base frame [m] (default: the model's)."""
    workspace_upper_m: Vector3 = (-0.20, 0.20, 0.65)
    """Upper corner of the TCP box, base frame [m] (default: the model's)."""
    reach_m: PositiveFloat = 0.80
    """Largest TCP distance from the shoulder joint [m] (default: the model's; the UR5 reaches 0.85 m)."""
    joint_lower_rad: Vector6 = (-_TWO_PI,) * 6
    joint_upper_rad: Vector6 = (_TWO_PI,) * 6
    joint_speed_rad_s: Vector6 = (3.141592653589793,) * 6
    """Joint speed limits [rad/s], one number for all or one per joint (default: the model's
    data sheet; UR5: 180 deg/s)."""
    tcp_speed_mps: PositiveFloat = 0.5
    """TCP speed limit [m/s]."""
    brake_decel_mps2: PositiveFloat = 2.0
    """Deceleration of the plant-side brake [m/s^2], straight along the velocity."""
    start_offset_m: Vector3 = (0.0, 0.0, 0.0)
    """The arm starts at rest at the reference's start point plus this offset [m]."""
    ik_seed_rad: Vector6 = (
        0.0,
        -1.5707963267948966,
        1.5707963267948966,
        -1.5707963267948966,
        -1.5707963267948966,
        0.0,
    )
    """Joint angles the start configuration is solved from (picks the IK branch) [rad]."""
    host: str | None = None
    """'ur5_rtde': the robot's address."""
    calibration: Path | None = None
    """'ur5_rtde': the robot's kinematics YAML from ur_calibration; the adapter's Jacobian then
    uses the measured kinematics instead of the nominal DH table (centimetres off a real arm)."""
    watchdog_hz: PositiveFloat = 25.0
    """'ur5_rtde': the RTDE watchdog stops the robot when no kick came for 1/watchdog_hz."""
    rtde_frequency_hz: PositiveFloat | None = None
    """'ur5_rtde': RTDE rate; None: 1 / sim.time_step_s. CB3 controllers run at most 125 Hz,
    e-Series at most 500 Hz (sim.time_step_s = 0.002)."""
    start_tolerance_m: PositiveFloat = 0.005
    """'ur5_rtde': the robot must stand this close to the start point before a run."""

    @model_validator(mode="before")
    @classmethod
    def _model_defaults(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        from .ur_models import ur_model_data

        name = data.get("model", "ur5")
        if not isinstance(name, str) or name not in typing.get_args(URModelName):
            return data  # the field's own check names it
        model = ur_model_data(name)
        out = dict(data)
        for key, attr in _UR_MODEL_DEFAULTS.items():
            if key not in out:
                out[key] = getattr(model, attr)
        for key in ("joint_lower_rad", "joint_upper_rad"):
            if key not in out:
                out[key] = (model.joint_range[key == "joint_upper_rad"],) * 6
        speed = out.get("joint_speed_rad_s")
        if isinstance(speed, (int, float)) and not isinstance(speed, bool):
            out["joint_speed_rad_s"] = (speed,) * 6
        return out

    @model_validator(mode="after")
    def _ordered(self) -> URConfig:
        for name, lo, hi in (
            ("workspace", self.workspace_lower_m, self.workspace_upper_m),
            ("joint", self.joint_lower_rad, self.joint_upper_rad),
        ):
            if any(a >= b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(f"{name} lower bounds must be below the upper bounds")
        from .ur_models import ur_model_data

        model = ur_model_data(self.model)
        if any(v <= 0 for v in self.joint_speed_rad_s):
            raise _KeyError("joint_speed_rad_s", f"must be positive (got {self.joint_speed_rad_s})")
        fast = [
            i
            for i, (v, m) in enumerate(zip(self.joint_speed_rad_s, model.joint_speed, strict=True))
            if v > m + 1e-12
        ]
        if fast:
            i = fast[0]
            raise _KeyError(
                "joint_speed_rad_s",
                f"joint {i + 1} at {self.joint_speed_rad_s[i]:g} rad/s exceeds the {self.model}'s {model.joint_speed[i]:.4g} rad/s",
            )
        if self.payload_kg > model.payload:
            raise _KeyError(
                "payload_kg", f"{self.payload_kg:g} kg exceeds the {self.model}'s rated {model.payload:g} kg"
            )
        if self.reach_m > model.reach:
            raise _KeyError(
                "reach_m", f"{self.reach_m:g} m exceeds the {self.model}'s reach of {model.reach:g} m"
            )
        if self.rtde_frequency_hz is not None and self.rtde_frequency_hz > model.rtde_hz:
            raise _KeyError(
                "rtde_frequency_hz",
                f"{self.rtde_frequency_hz:g} Hz exceeds the {self.model}'s {model.series} controller ({model.rtde_hz:g} Hz)",
            )
        if self.calibration is not None and not Path(self.calibration).is_file():
            raise _KeyError("calibration", f"file not found: {self.calibration}")
        return self


Matrix = tuple[tuple[FiniteFloat, ...], ...]

LTI_MAX_DIM = 6
"""Largest state, input and output dimension of an ``lti`` plant (each is a row of a packet)."""


def _matrix_shape(name: str, m: Matrix) -> tuple[int, int]:
    if not m or not m[0]:
        raise _KeyError(name, "must be a non-empty matrix (a list of rows)")
    cols = {len(row) for row in m}
    if len(cols) != 1:
        raise _KeyError(name, f"rows of different lengths {sorted(cols)}")
    return len(m), len(m[0])


class LtiConfig(_Model):
    """A linear plant ``x' = A x + B u``, ``y = C x`` (``plant.kind = "lti"``), continuous time,
    stepped exactly with the input held over each tick (zero-order hold)."""

    a: Matrix = ((0.0, 1.0), (0.0, 0.0))
    """A (n x n); the default is the double integrator."""
    b: Matrix = ((0.0,), (1.0,))
    """B (n x m)."""
    c: Matrix | None = None
    """C (p x n) of full column rank (the controller takes the state as C's least-squares
    inverse of the measurement); None: the identity, the whole state measured."""
    initial_state: tuple[FiniteFloat, ...] | None = None
    """x(0) (n values); None: zero."""

    @model_validator(mode="after")
    def _shapes(self) -> LtiConfig:
        n, n2 = _matrix_shape("a", self.a)
        if n != n2:
            raise _KeyError("a", f"must be square (got {n} x {n2})")
        nb, m = _matrix_shape("b", self.b)
        if nb != n:
            raise _KeyError("b", f"must have n = {n} rows like a (got {nb})")
        p = n
        if self.c is not None:
            p, nc = _matrix_shape("c", self.c)
            if nc != n:
                raise _KeyError("c", f"must have n = {n} columns like a (got {nc})")
            import numpy as np

            if np.linalg.matrix_rank(np.array(self.c, dtype=float)) < n:
                raise _KeyError(
                    "c", "must have full column rank (the state is reconstructed from the outputs)"
                )
        for what, dim in (("states", n), ("inputs", m), ("outputs", p)):
            if dim > LTI_MAX_DIM:
                raise ValueError(f"at most {LTI_MAX_DIM} {what} (got {dim})")
        if self.initial_state is not None and len(self.initial_state) != n:
            raise _KeyError("initial_state", f"must have n = {n} values (got {len(self.initial_state)})")
        return self

    @property
    def n_states(self) -> int:
        return len(self.a)

    @property
    def n_inputs(self) -> int:
        return len(self.b[0])

    @property
    def n_outputs(self) -> int:
        return len(self.a) if self.c is None else len(self.c)


class PlantConfig(_Model):
    kind: Literal["axis", "ur5", "ur5_rtde", "lti"] = "axis"
    """'axis': the paper's one-axis plant; 'ur5': a UR5 in MuJoCo, driven in x, y, z;
    'ur5_rtde': a real UR through ur_rtde (see docs/ur_robot.md); 'lti': any linear plant
    (plant.lti; docs/analysis.md)."""
    noise_std: tuple[NonNegFloat, ...] = (1e-3, 1e-3)
    """Std of the Gaussian sensor noise on position [m] and velocity [m/s], independent per tick
    and output (DESIGN.md: one distribution, 1 mm and 1 mm/s); an lti plant: one value per
    output."""
    variation: Literal["none", "paper"] = "paper"
    accel_limit_mps2: PositiveFloat = 5.0
    """Commands beyond this magnitude are clamped (and counted) at the plant (an lti plant:
    each input's bound)."""
    initial_state: tuple[FiniteFloat, FiniteFloat] = (0.0, 0.0)
    """Axis plant only; the arm starts at rest at the reference's start point."""
    ur: URConfig = URConfig()
    lti: LtiConfig = LtiConfig()

    @model_validator(mode="after")
    def _fits_kind(self) -> PlantConfig:
        if self.kind == "lti" and self.initial_state != (0.0, 0.0):
            raise _KeyError("initial_state", "is the axis's; an lti plant's is plant.lti.initial_state")
        if self.kind != "lti" and self.lti != LtiConfig():
            raise _KeyError(
                "lti", f"set, but plant.kind {self.kind!r} does not use it (plant.kind = 'lti' does)"
            )
        want = self.lti.n_outputs if self.kind == "lti" else 2
        if len(self.noise_std) != want:
            what = "one per output of plant.lti" if self.kind == "lti" else "position and velocity"
            raise _KeyError("noise_std", f"needs {want} values ({what}), got {len(self.noise_std)}")
        return self


class ReferenceConfig(_Model):
    kind: Literal["auto", "sine", "circle"] = "auto"
    """'sine': the paper's sine (on the arm: along the plane's first in-plane axis);
    'circle': a circle in 3-D (arm only); 'auto': sine for the axis plant, circle for the arm."""
    amplitude_m: NonNegFloat = 0.1
    """Sine amplitude, or circle radius [m]."""
    frequency_hz: NonNegFloat = 0.2
    centre_m: Vector3 = (-0.45, -0.11, 0.35)
    """3-D references: centre of the path in the robot's base frame [m] (in front of the arm,
    whose front is -x with the base joint at zero)."""
    normal: Vector3 = (1.0, 0.0, 1.0)
    """3-D references: normal of the path's plane (normalised); the default tilts the plane
    45 degrees back from vertical, facing the robot, so all three axes move."""

    @field_validator("normal")
    @classmethod
    def _nonzero(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if sum(x * x for x in v) < 1e-12:
            raise ValueError("must not be the zero vector")
        return v


class KalmanConfig(_Model):
    """The Kalman filter at the controller (``controller.state_filter = "kalman"``)."""

    noise_std: tuple[NonNegFloat, NonNegFloat] | None = None
    """Measurement std the filter assumes, position [m] and velocity [m/s]; None: plant.noise_std."""
    accel_std: NonNegFloat = 0.02
    """Model error the filter allows per tick, an acceleration held over it [m/s^2]; larger
    follows the measurements more closely, smaller smooths more (docs/controllers.md)."""


class MPCConfig(_Model):
    """The constrained MPC (``controller.kind = "mpc"``); the acceleration limit is the plant's."""

    velocity_limit_mps: PositiveFloat | None = None
    """Speed limit of the plan [m/s]; None for none."""
    position_limits_m: tuple[FiniteFloat, FiniteFloat] | None = None
    """Lower and upper position bounds of the plan [m]; None for none."""
    time_budget_s: PositiveFloat | None = None
    """A solve longer than this (wall clock) sends the braking sequence instead, and counts as
    an overrun. None: no budget, which an offline run that must repeat bit for bit needs; a real
    controller should set one within its tick."""
    max_iter: Annotated[int, Field(ge=1, le=1_000_000)] = 4000
    eps_abs: PositiveFloat = 1e-4
    eps_rel: PositiveFloat = 1e-4
    rho: PositiveFloat = 1.0
    polish: bool = True
    warm_start: bool = True

    @model_validator(mode="after")
    def _limits_increase(self) -> MPCConfig:
        if self.position_limits_m is not None and not self.position_limits_m[0] < self.position_limits_m[1]:
            raise ValueError(f"position_limits_m must be increasing, got {list(self.position_limits_m)}")
        return self

    @property
    def velocity_limit(self) -> float:
        return math.inf if self.velocity_limit_mps is None else float(self.velocity_limit_mps)

    @property
    def position_limits(self) -> tuple[float, float]:
        return (-math.inf, math.inf) if self.position_limits_m is None else self.position_limits_m


class ControllerConfig(_Model):
    kind: Literal["lqr", "mpc"] = "lqr"
    """'lqr': the paper's predictor and LQR over the horizon; 'mpc': a constrained quadratic
    program over the horizon from the predicted state each packet (OSQP, pip "npcs[mpc]"),
    with the plant's acceleration limit and controller.mpc's limits."""
    tracking: Literal["paper", "servo"] = "paper"
    """'paper': u = -K (x - r). 'servo': feedforward from the reference's derivatives through
    the estimated model plus integral action on the position error, the gain designed on the
    augmented system (LQI, weight q_integral), clamped at the acceleration limit with
    anti-windup (docs/controllers.md). With kind = "mpc" the feedforward is the plan's input
    reference."""
    q_integral: PositiveFloat = 2.0
    """Weight on the integral of the position error in the servo (LQI) design [1/s^2, relative
    to q1]; larger removes a bias faster and rings more."""
    state_filter: Literal["none", "kalman"] = "none"
    """'kalman': a Kalman filter on the delayed noisy measurements with the estimated
    parameters and the inputs applied; the estimator and the predictor use its state."""
    kalman: KalmanConfig = KalmanConfig()
    mpc: MPCConfig = MPCConfig()
    horizon: Annotated[int, Field(ge=1, le=4096)] = 100
    delay_margin: Annotated[int, Field(ge=1, le=1024)] = 16
    use_predictor: bool = True
    without_predictor: Literal["paper", "delayed_lqr"] = "paper"
    """How the loop runs with use_predictor = false. 'paper' (the paper's "assumes no delay"):
    the received state is taken as the current one and the loop is closed from the predicted
    arrival tick with the reference there. 'delayed_lqr': the plain delayed LQR, every value of
    the window -K (y[m] - r[m]), the local law applied late."""
    answer_every: Annotated[int, Field(ge=1, le=1024)] = 1
    """Answer only every n-th new state packet received (a slow or rate-limited controller);
    the others still feed the RTT estimate and the estimator. 1: answer each one (the paper)."""
    use_integrator: bool = True
    use_old_control: bool = True
    use_estimator: bool = True
    forgetting_factor: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 0.98
    """RLS forgetting factor, one for all parameters (DESIGN.md: 0.98; 0.999 lags the schedule)."""
    estimator_p0: PositiveFloat = 1.0
    """Initial covariance of the RLS estimator (times the identity)."""
    estimator_baseline_ticks: Annotated[int, Field(ge=1, le=1024)] = 1
    """1: the paper's regression on one-tick velocity differences. n > 1 (beyond the paper):
    regress over n ticks, which removes the sensor noise's bias and most of its variance; with
    n = 25 and forgetting_factor = 0.98 the base scenario's RSS falls about a hundredfold."""
    q: tuple[NonNegFloat, ...] | Matrix = (1.0, 0.5)
    """Continuous LQR state weights: the axis's (q1, q2) on position and velocity; an lti
    plant's n values (diagonal) or n x n."""
    r: PositiveFloat | tuple[PositiveFloat, ...] | Matrix = 0.1
    """Continuous LQR input weight: a number for the axis and the arm; an lti plant's m values
    (diagonal) or m x m."""
    initial_rtt_s: NonNegFloat = 0.0
    """RTT assumed before the first measurement arrives."""
    rtt_smoothing: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = 1.0
    """Weight of a new RTT sample in the running estimate (1 = use the newest sample)."""
    numerics: Literal["fast"] = "fast"
    """Kept so that configs written by earlier versions load: the compiled rules are the only
    implementation ('plain', the numpy forms, remain as the tests' oracles)."""

    @model_validator(mode="after")
    def _margin_fits_horizon(self) -> ControllerConfig:
        if self.delay_margin > self.horizon:
            raise ValueError(f"delay_margin ({self.delay_margin}) must not exceed horizon ({self.horizon})")
        return self

    @property
    def axis_q(self) -> tuple[float, float]:
        """(q1, q2) of an axis (the config checks their shape for every plant but lti)."""
        q = self.q
        if len(q) != 2 or not isinstance(q[0], float | int) or not isinstance(q[1], float | int):
            raise ConfigError(f"controller.q: an axis needs two numbers (q1, q2), got {list(q)}")
        return float(q[0]), float(q[1])

    @property
    def axis_r(self) -> float:
        """r of an axis (a number)."""
        if not isinstance(self.r, float | int):
            raise ConfigError(f"controller.r: an axis needs one number, got {self.r}")
        return float(self.r)


class CompensatorConfig(_Model):
    brake_timeout_s: NonNegFloat | None = None
    """Past the end of the newest sequence, hold its last value for this long, then brake to
    rest. None keeps the paper's behaviour: hold the last value until a packet arrives."""
    brake_gain_per_s: PositiveFloat = 5.0
    """Braking applies u = -gain * v (within the acceleration limit)."""


NETEM_KINDS = ("uniform", "normal", "pareto", "paretonormal", "table")
"""Delay kinds drawn per packet as netem draws them (npcs.network.netem)."""


class DelayConfig(_Model):
    kind: Literal["constant", "sines", "trace", "uniform", "normal", "pareto", "paretonormal", "table"] = (
        "sines"
    )
    """'constant', 'sines' (the paper's), 'trace' (a measured CSV), or netem's per-packet
    draws: 'uniform', 'normal', 'pareto', 'paretonormal', 'table' (base_s the mean, jitter_s,
    correlation; see docs/netem.md)."""
    base_s: NonNegFloat = 0.125
    """Constant delay, the sines' a0, or a netem kind's mean [s]."""
    variation_s: NonNegFloat = 0.1
    base_freq_hz: PositiveFloat = 0.4
    n_freqs: Annotated[int, Field(ge=1, le=200)] = 20
    seed: Annotated[int, Field(ge=0, lt=2**63)] | None = None
    """Seed of the phases (or of a netem kind's draws); None derives it from sim.seed and the channel."""
    path: Path | None = None
    """CSV of send time [s], delay [s] (and optionally lost) for kind = 'trace'; for kind =
    'table', the distribution: a netem .dist file, or delay samples (docs/netem.md)."""
    jitter_s: NonNegFloat = 0.0
    """netem kinds: the jitter [s], the distribution's scale (uniform: within +- jitter_s)."""
    correlation: Probability = 0.0
    """netem kinds: how much each packet's draw depends on the previous one's (0 .. 1)."""
    netem: str | None = None
    """The same as tc-netem(8) writes it, e.g. '100ms 20ms 25% distribution pareto': sets
    kind, base_s, jitter_s, correlation (and path for a table file)."""

    @model_validator(mode="before")
    @classmethod
    def _from_netem(cls, data: Any) -> Any:
        if not isinstance(data, dict) or data.get("netem") is None:
            return data
        from .netem_syntax import NetemError, parse_netem_delay

        text = data["netem"]
        if not isinstance(text, str):
            return data  # the field's own check names it
        try:
            spec = parse_netem_delay(text)
        except NetemError as err:
            raise ValueError(f"netem: {err}") from None
        parsed = {
            "kind": spec.distribution,
            "base_s": spec.mean_s,
            "jitter_s": spec.jitter_s,
            "correlation": spec.correlation,
        }
        if spec.table_path is not None:
            parsed["path"] = spec.table_path
        out = dict(data)
        for key, value in parsed.items():
            given = out.get(key)
            same = given == value or (
                key == "path" and given is not None and Path(str(given)) == Path(str(value))
            )
            if key in out and not same:
                raise ValueError(f"netem {text!r} sets {key} = {value!r}, but {key} = {given!r} is given too")
            out.setdefault(key, value)
        return out

    @model_validator(mode="after")
    def _trace_needs_path(self) -> DelayConfig:
        if self.kind in ("trace", "table"):
            if self.path is None:
                raise ValueError(f"kind {self.kind!r} needs a path")
            if not Path(self.path).is_file():
                raise ValueError(f"{self.kind} file not found: {self.path}")
            size = Path(self.path).stat().st_size
            if size > MAX_TRACE_BYTES:
                raise ValueError(
                    f"{self.kind} file {self.path} is {size / 2**20:.0f} MiB; at most {MAX_TRACE_BYTES // 2**20} MiB "
                    "(resample it)"
                )
        if self.kind in NETEM_KINDS[1:] and self.jitter_s == 0.0:
            raise _KeyError(
                "jitter_s", f"kind {self.kind!r} draws from a distribution scaled by jitter_s; give it (> 0)"
            )
        if self.kind not in NETEM_KINDS:
            _unused_keys(
                self,
                {"kind", "base_s", "variation_s", "base_freq_hz", "n_freqs", "seed", "path"},
                f"delay kind {self.kind!r}",
            )
        return self


class LossConfig(_Model):
    kind: Literal["none", "bernoulli", "gilbert", "gemodel"] = "none"
    """'bernoulli', 'gilbert' (Gilbert-Elliott by rate and mean burst), or 'gemodel':
    netem's Gilbert-Elliott with its four parameters p, r, 1-h, 1-k."""
    rate: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.0
    """Long-run fraction of packets lost."""
    mean_burst: Annotated[float, Field(ge=1, allow_inf_nan=False)] = 4.0
    """Gilbert-Elliott: mean number of packets in a loss burst (the bad state's mean stay)."""
    seed: Annotated[int, Field(ge=0, lt=2**63)] | None = None
    p: Probability = 0.0
    """gemodel: probability of going from the good to the bad state, per packet."""
    r: Probability | None = None
    """gemodel: probability of going from the bad to the good state (None: 1 - p, as netem)."""
    one_minus_h: Probability = 1.0
    """gemodel: loss probability in the bad state (netem's 1-h)."""
    one_minus_k: Probability = 0.0
    """gemodel: loss probability in the good state (netem's 1-k)."""

    @model_validator(mode="after")
    def _keys_of_kind(self) -> LossConfig:
        used = {
            "none": {"kind"},
            "bernoulli": {"kind", "rate", "seed"},
            "gilbert": {"kind", "rate", "mean_burst", "seed"},
            "gemodel": {"kind", "p", "r", "one_minus_h", "one_minus_k", "seed"},
        }[self.kind]
        hint = "; set the loss kind as well (bernoulli, gilbert or gemodel)" if self.kind == "none" else ""
        _unused_keys(self, used, f"loss kind {self.kind!r}", hint)
        return self


class ChannelConfig(_Model):
    delay: DelayConfig = DelayConfig()
    loss: LossConfig = LossConfig()
    rate_bps: PositiveFloat | None = None
    """Link capacity for serialisation delay; None for unlimited."""
    queue_bytes: Annotated[int, Field(gt=0)] | None = None
    """Drop-tail queue bound in bytes (with rate_bps); None for unbounded."""


class NetworkConfig(_Model):
    forward: ChannelConfig = ChannelConfig()
    feedback: ChannelConfig = ChannelConfig()


class RealtimeConfig(_Model):
    spin_s: NonNegFloat = 0.0003
    """The tick loop sleeps until this long before a deadline, then spins."""
    watchdog_s: NonNegFloat = 0.2
    """Real time: brake when no valid packet came for this long past the end of the sequence."""
    late_tick_s: NonNegFloat = 0.0005
    """A tick that starts more than this after its deadline is counted as late."""
    replay_window: Annotated[int, Field(ge=1, le=65536)] = 1024
    """Width of the anti-replay window [packets]; must exceed the link's reordering depth."""
    session_idle_s: PositiveFloat = 1.0
    """A controller without a fixed session adopts a new one only after this long without
    a valid packet of the current one (a restarted plant)."""
    priority: Annotated[int, Field(ge=0, le=99)] = 0
    """0: normal scheduling (needs no privileges). 1..99: the plant and controller nodes ask
    for SCHED_FIFO at this priority; where that is not permitted they warn and run normally."""


class TestbedDelayConfig(DelayConfig):
    """A :class:`DelayConfig` whose kind defaults to 'constant' (the paper's real-time runs)."""

    kind: Literal["constant", "sines", "trace"] = "constant"


class TestbedPathConfig(_Model):
    """One direction of the testbed's C-D bottleneck: its delay function and its loss."""

    delay: TestbedDelayConfig = TestbedDelayConfig()
    """Added one-way delay; the default is the paper's constant 125 ms. Any kind of the core
    works ('sines' with its seed derived from sim.seed as offline, or a 'trace')."""
    loss: LossConfig = LossConfig()


class CrossTrafficConfig(_Model):
    """Internet-like traffic between hosts E and F across the bottleneck, in both directions."""

    load: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = 0.4
    """Mean offered load per direction as a fraction of testbed.capacity_bps (IP bytes)."""
    tcp_share: Probability = 0.5
    """Part of the load sent as paced TCP bulk transfers (iperf3); the rest is UDP
    Pareto on/off flows (D-ITG)."""
    tcp_streams: Annotated[int, Field(ge=1, le=16)] = 2
    """Parallel iperf3 TCP streams per direction."""
    pareto_flows: Annotated[int, Field(ge=1, le=32)] = 4
    """D-ITG on/off flows per direction; their sum is self-similar-like."""
    pareto_shape: Annotated[float, Field(gt=1, le=10, allow_inf_nan=False)] = 1.5
    """Shape of the Pareto ON and OFF period lengths (1 < shape < 2: heavy-tailed)."""
    mean_on_s: PositiveFloat = 0.2
    mean_off_s: PositiveFloat = 0.2
    packet_bytes: tuple[Annotated[int, Field(ge=16, le=1472)], Annotated[int, Field(ge=16, le=1472)]] = (
        64,
        1472,
    )
    """D-ITG UDP payload sizes, uniform between the two bounds [bytes]."""

    @model_validator(mode="after")
    def _sizes_ordered(self) -> CrossTrafficConfig:
        if self.packet_bytes[0] > self.packet_bytes[1]:
            raise ValueError(f"packet_bytes: lower bound exceeds upper bound ({self.packet_bytes})")
        return self


class TestbedConfig(_Model):
    """The six-node testbed (npcs testbed): the C-D bottleneck and the cross traffic.

    forward is the direction D -> C (controller B to plant A, plus F -> E), feedback the
    direction C -> D (plant to controller, plus E -> F), as in ``network.forward/feedback``.
    """

    capacity_bps: PositiveFloat = 25e6
    """Bottleneck capacity in each direction [bit/s], counted in IP bytes."""
    queue_bytes: Annotated[int, Field(ge=1500)] = 312_500
    """Drop-tail queue bound per direction [bytes] (the default holds 100 ms at 25 Mbit/s)."""
    forward: TestbedPathConfig = TestbedPathConfig()
    feedback: TestbedPathConfig = TestbedPathConfig()
    channels: Literal["testbed", "network"] = "testbed"
    """'network' takes each direction's delay and loss from network.forward/feedback instead,
    so an offline config's channels run unchanged on the bottleneck."""
    loss_scope: Literal["all", "loop"] = "all"
    """Which packets the bottleneck's loss applies to: all, or only the plant's and controller's."""
    keep_order: bool = False
    """Never deliver a packet before one that entered earlier in the same direction; by default a
    falling delay reorders packets, as it does offline."""
    cross: CrossTrafficConfig = CrossTrafficConfig()
    priority: Literal["fifo", "nice", "none"] = "fifo"
    """Scheduling of the link emulator: SCHED_FIFO, nice -20, or left alone."""
    spin_s: Annotated[float, Field(ge=0, le=0.01, allow_inf_nan=False)] = 0.0001
    """The emulator sleeps until this long before a release time, then spins (0.1 ms: releases
    within 0.04 ms at p99 for about a third of a core at 40 % cross load)."""


class Config(_Model):
    sim: SimConfig = SimConfig()
    plant: PlantConfig = PlantConfig()
    reference: ReferenceConfig = ReferenceConfig()
    controller: ControllerConfig = ControllerConfig()
    compensator: CompensatorConfig = CompensatorConfig()
    network: NetworkConfig = NetworkConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    testbed: TestbedConfig = TestbedConfig()

    @model_validator(mode="before")
    @classmethod
    def _lti_has_no_estimator(cls, data: Any) -> Any:
        """An lti plant's model is known: its estimator is off unless asked for (and then the
        check below says why it cannot be)."""
        plant = data.get("plant") if isinstance(data, dict) else None
        if not isinstance(plant, dict) or plant.get("kind") != "lti":
            return data
        ctl = data.get("controller", {})
        if isinstance(ctl, dict) and "use_estimator" not in ctl:
            return {**data, "controller": {**ctl, "use_estimator": False}}
        return data

    @model_validator(mode="before")
    @classmethod
    def _path_of_the_arm(cls, data: Any) -> Any:
        """On an arm, the reference's centre and amplitude default to the model's (in front of
        it, inside its workspace)."""
        plant = data.get("plant") if isinstance(data, dict) else None
        if not isinstance(plant, dict) or plant.get("kind") not in ("ur5", "ur5_rtde"):
            return data
        ur = plant.get("ur")
        name = ur.get("model") if isinstance(ur, dict) else None
        ref = data.get("reference", {})
        from .ur_models import UR_MODEL_NAMES, ur_model_data

        if name not in UR_MODEL_NAMES or not isinstance(ref, dict):
            return data
        model = ur_model_data(name)
        return {**data, "reference": {"centre_m": model.centre, "amplitude_m": model.amplitude, **ref}}

    @field_validator("sim")
    @classmethod
    def _eval_inside(cls, v: SimConfig) -> SimConfig:
        if v.eval_start_s >= v.duration_s:
            raise ValueError(f"eval_start_s ({v.eval_start_s}) must be less than duration_s ({v.duration_s})")
        return v

    @field_validator("reference")
    @classmethod
    def _reference_fits_plant(cls, v: ReferenceConfig, info: ValidationInfo) -> ReferenceConfig:
        plant = info.data.get("plant")
        if plant is not None and plant.kind == "axis" and v.kind == "circle":
            raise ValueError("kind 'circle' needs a 3-D plant (plant.kind 'ur5' or 'ur5_rtde')")
        return v

    @model_validator(mode="after")
    def _controller_fits_plant(self) -> Config:
        ctl = self.controller
        if self.plant.kind != "lti":
            if len(ctl.q) != 2 or not all(isinstance(v, float | int) for v in ctl.q):
                raise _KeyError(
                    "controller.q",
                    f"needs two numbers (position, velocity) for plant.kind {self.plant.kind!r}",
                )
            if not isinstance(ctl.r, float | int):
                raise _KeyError("controller.r", f"needs one number for plant.kind {self.plant.kind!r}")
            return self
        from .lti import LtiModel, check_weights

        check_weights(self.plant.lti, ctl.q, ctl.r)
        LtiModel.from_config(self.plant.lti, self.sim.time_step_s)  # its steady state, or why none
        bad = []
        if ctl.kind != "lqr" or ctl.tracking != "paper" or ctl.state_filter != "none":
            bad.append("controller.kind = 'lqr', tracking = 'paper', state_filter = 'none'")
        if ctl.use_estimator:
            bad.append("controller.use_estimator = false (the lti plant's model is known; no estimator)")
        if self.reference.kind == "circle":
            bad.append("reference.kind = 'sine' (on the first output)")
        if bad:
            raise ValueError("plant.kind 'lti' needs " + "; ".join(bad))
        return self

    @property
    def n_ticks(self) -> int:
        return round(self.sim.duration_s / self.sim.time_step_s)


# --------------------------------------------------------------------------- loading


def _submodel(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model a field holds (through ``X | None``), or None for a plain value."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        for arg in typing.get_args(annotation):
            found = _submodel(arg)
            if found is not None:
                return found
    return None


def _model_at(root: type[BaseModel], loc: tuple[Any, ...]) -> type[BaseModel] | None:
    model: type[BaseModel] | None = root
    for part in loc:
        if model is None or not isinstance(part, str) or part not in model.model_fields:
            return None
        model = _submodel(model.model_fields[part].annotation)
    return model


def _all_keys(model: type[BaseModel], prefix: str = "") -> list[str]:
    out: list[str] = []
    for name, info in model.model_fields.items():
        out.append(prefix + name)
        sub = _submodel(info.annotation)
        if sub is not None:
            out.extend(_all_keys(sub, f"{prefix}{name}."))
    return out


def did_you_mean(loc: tuple[Any, ...], root: type[BaseModel] | None = None) -> str | None:
    """The known key closest to the unknown key ``loc`` (dotted, in full), or None.

    A close name in the same section first (``controller.delay_margn``), else a key of that
    name anywhere (``sim.delay_margin`` -> ``controller.delay_margin``).
    """
    root = Config if root is None else root
    name = str(loc[-1])
    parent = _model_at(root, loc[:-1])
    prefix = "".join(f"{p}." for p in loc[:-1])
    import difflib  # only on the error path

    if parent is not None:
        close = difflib.get_close_matches(name, list(parent.model_fields), n=1, cutoff=0.6)
        if close:
            return prefix + close[0]
    everywhere = _all_keys(root)
    by_leaf: dict[str, list[str]] = {}
    for key in everywhere:
        by_leaf.setdefault(key.rsplit(".", 1)[-1], []).append(key)
    close = difflib.get_close_matches(name, list(by_leaf), n=1, cutoff=0.75)
    if close:
        return min(by_leaf[close[0]], key=lambda k: (k.count("."), k))
    return None


def _format_error(
    err: ValidationError, prefix: str = "", *, root: type[BaseModel] | None = None, source: Any = None
) -> str:
    """One line for the first problem: the dotted key, what is wrong, the value given.

    ``source(loc)`` may name where the key came from (a TOML file); it is put first.
    """
    e = err.errors()[0]
    loc = tuple(e["loc"])
    msg = e["msg"]
    inp = e.get("input")
    blamed = (e.get("ctx") or {}).get("error")
    if isinstance(blamed, _KeyError):
        loc = (*loc, blamed.field)
        msg = str(blamed)
    elif msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    dotted = ".".join(str(p) for p in loc)
    key = f"{prefix}{dotted}" if dotted else prefix.rstrip(".") or "config"
    where = source(loc) if source is not None else None
    if e["type"] == "extra_forbidden":
        kind = "key"
        if isinstance(inp, dict):
            kind = "table" if where else "section"
        msg = f"unknown {kind}"
        guess = did_you_mean(loc, root)
        if guess is not None:
            msg += f" (did you mean {prefix}{guess}?)"
    shown = ""
    if e["type"] not in ("extra_forbidden", "missing") and not isinstance(inp, dict):
        shown = f" (got {_clip(repr(inp))})"
    more = len(err.errors()) - 1
    tail = f"; and {more} more problem{'s' if more > 1 else ''}" if more else ""
    return f"{where + ': ' if where else ''}{key}: {msg}{shown}{tail}"


def _clip(text: str, limit: int = 120) -> str:
    """A value as shown in a one-line message: cut, with its length, when long."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def build_config(data: dict[str, Any], *, source: Any = None) -> Config:
    """Validate a nested dict into a :class:`Config`; raise :class:`ConfigError` on any problem."""
    try:
        cfg = Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_error(err, source=source)) from None
    return cfg


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``section.key=value``; the value is read as TOML (numbers, booleans, arrays), else a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE")
    key, raw = text.split("=", 1)
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ConfigError(f"--set {text!r}: empty key")
    raw = raw.strip()
    import tomllib

    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except RecursionError:
        raise ConfigError(f"--set {_clip(text)}: nested too deeply") from None
    if raw == "null":
        value = None
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with each ``a.b.c=value`` applied; unknown keys fail in validation."""
    out: dict[str, Any] = json.loads(json.dumps(data, default=str))
    for text in overrides:
        parts, value = parse_override(text)
        node = out
        for i, p in enumerate(parts[:-1]):
            nxt = node.get(p)
            if nxt is None:
                nxt = {}
                node[p] = nxt
            elif not isinstance(nxt, dict):
                raise ConfigError(f"{'.'.join(parts[: i + 1])}: is a value, not a section")
            node = nxt
        node[parts[-1]] = value
    return out


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a TOML config (or the defaults when ``path`` is None) and apply ``--set`` overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        import tomllib

        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ConfigError(f"{p}: not valid TOML: {err}") from None
        except RecursionError:
            raise ConfigError(f"{p}: not valid TOML: nested too deeply") from None
        base = p.parent
        for ch in ("forward", "feedback"):
            d = data.get("network", {}).get(ch, {}).get("delay", {})
            if isinstance(d, dict) and isinstance(d.get("path"), str):
                tp = Path(d["path"])
                if not tp.is_absolute():
                    d["path"] = str(base / tp)
        for ch in ("forward", "feedback"):
            d = data.get("testbed", {}).get(ch, {}).get("delay", {})
            if isinstance(d, dict) and isinstance(d.get("path"), str) and not Path(d["path"]).is_absolute():
                d["path"] = str(base / d["path"])
        ur = data.get("plant", {}).get("ur", {})
        cal = ur.get("calibration") if isinstance(ur, dict) else None
        if isinstance(cal, str) and not Path(cal).is_absolute():
            ur["calibration"] = str(base / cal)
    from_file = json.loads(json.dumps(data, default=str))
    set_keys = [parse_override(o)[0] for o in overrides or []]

    def source(loc: tuple[Any, ...]) -> str | None:
        """The file, when the blamed key is in it and no --set replaced it."""
        if path is None or not loc:
            return None
        for keys in set_keys:
            n = min(len(keys), len(loc))
            if list(loc[:n]) == keys[:n]:
                return None
        node: Any = from_file
        for part in loc:
            if not isinstance(node, dict) or part not in node:
                return None
            node = node[part]
        return str(path)

    if overrides:
        data = apply_overrides(data, overrides)
    return build_config(data, source=source)


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """A plain, TOML-ready dict of the resolved config (None values left out)."""

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items() if x is not None}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    out: dict[str, Any] = clean(cfg.model_dump(mode="json"))
    return out


def config_to_toml(cfg: Config) -> str:
    import tomli_w

    return tomli_w.dumps(config_to_dict(cfg))
