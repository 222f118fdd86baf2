"""The control unit at the controller node: state packet in, control packet out.

``on_state`` reads like the block diagram: measure the RTT from the plant's report, filter the
measurement (optional Kalman filter), feed the estimator, place the window around the
predicted arrival tick, run the predictor and the law (the paper's LQR or the servo) over the
horizon, or the MPC planner, remember what was sent, and hand back the packet. The rule is
compiled once (:class:`npcs.rules.ControllerCore`, ``controller.pxi``); this class builds it
from the config and gives it packets. :func:`ideal_law` builds the same controller for the
ideal loop, without the network.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ..config import Config, ConfigError, ControllerConfig
from ..network.wire import ControlPacket, StatePacket
from ..rules import ControllerCore, IdealLaw, ReferenceWindow
from .lqr import axis_lqr_gain
from .lti import LtiDesign, LtiPlanner, lti_design

__all__ = ["UNIT_COUNTERS", "ControlUnit", "ideal_law", "law_gain", "run_gain"]

UNIT_COUNTERS = (
    "horizon_overruns",
    "old_states",
    "unanswered_states",
    "nonfinite_plans",
    "mpc_infeasible",
    "mpc_overruns",
)
"""The control unit's event counters, by their metric names (attributes of the unit)."""

FloatArray = NDArray[np.float64]


def law_gain(cfg: ControllerConfig, time_step: float, lti: LtiDesign | None = None) -> FloatArray:
    """The law's gain: the paper's LQR (k1, k2), the servo's LQI (k1, k2, k3), or an lti
    plant's K (m, n)."""
    if lti is not None:
        gain = lti.gain
    elif cfg.tracking == "servo":
        from .tracking import servo_gain

        gain = servo_gain(cfg.axis_q, cfg.q_integral, cfg.axis_r, time_step)
    else:
        gain = axis_lqr_gain(cfg.axis_q, cfg.axis_r)
    gain = np.ascontiguousarray(gain, dtype=float)
    if not np.isfinite(gain).all():
        raise ConfigError(
            f"controller.q = {list(cfg.q)}, controller.r = {cfg.r}: the LQR has no finite solution for these weights"
        )
    return gain


def run_gain(cfg: Config) -> FloatArray:
    """The law's gain of a run's config (:func:`law_gain`; an lti plant's K)."""
    return law_gain(cfg.controller, cfg.sim.time_step_s, lti_design(cfg))


class ControlUnit(ControllerCore):
    """Networked predictive controller for ``n_axes`` independent axes sharing one RTT.

    Parameters
    ----------
    cfg : ControllerConfig
    time_step : float
        Plant sample time T [s].
    reference : ReferenceWindow
        The reference by tick, moved on demand.
    accel_limit : float
        The plant's acceleration limit [m/s^2]: the servo's clamp and anti-windup, the MPC's
        input bound, the clamp of sent inputs the filter predicts through.
    noise_std : (float, float)
        The sensor's noise [m, m/s], the filter's default.
    immediate : bool
        Answer as if the state arrived at once (the ideal loop: no RTT, every state answered).
    mpc_limits : (velocity limits, position limits), one per axis, optional
        The MPC's state limits; default ``controller.mpc``'s on every axis.
    lti : LtiDesign, optional
        An lti plant's model and law: the plan is :class:`~npcs.control.lti.LtiPlanner`'s.
    """

    def __init__(
        self,
        cfg: ControllerConfig,
        *,
        time_step: float,
        reference: ReferenceWindow,
        accel_limit: float = math.inf,
        noise_std: tuple[float, float] = (1e-3, 1e-3),
        immediate: bool = False,
        mpc_limits: tuple[list[float], list[tuple[float, float]]] | None = None,
        lti: LtiDesign | None = None,
    ) -> None:
        n_axes = int(np.asarray(reference.at_ticks(0, 1)).shape[0])
        gain = law_gain(cfg, time_step, lti)
        planner: object = None
        if lti is not None:
            planner = LtiPlanner(lti, reference, cfg)
        elif cfg.kind == "mpc":
            if not math.isfinite(accel_limit):
                raise ConfigError("controller.kind = 'mpc' needs a finite plant.accel_limit_mps2")
            try:
                from .mpc import MPCPlanner

                vel, pos = mpc_limits or (
                    [cfg.mpc.velocity_limit] * n_axes,
                    [cfg.mpc.position_limits] * n_axes,
                )
                planner = MPCPlanner(
                    n_axes, reference, horizon=cfg.horizon, dt=time_step, q=cfg.axis_q, r=cfg.axis_r,
                    accel_limit=accel_limit, settings=cfg.mpc, velocity_limits=vel, position_limits=pos,
                )  # fmt: skip
            except ImportError:
                raise ConfigError("controller.kind = 'mpc' needs OSQP: pip install 'npcs[mpc]'") from None
        kf = cfg.kalman
        super().__init__(
            n_axes,
            time_step=time_step,
            gain=gain if lti is None else np.zeros(2),  # the lti planner holds its own K
            horizon=cfg.horizon,
            delay_margin=cfg.delay_margin,
            use_predictor=cfg.use_predictor,
            use_integrator=cfg.use_integrator,
            use_old_control=cfg.use_old_control,
            delayed_lqr=cfg.without_predictor == "delayed_lqr",
            use_estimator=cfg.use_estimator,
            answer_every=1 if immediate else cfg.answer_every,
            forgetting_factor=cfg.forgetting_factor,
            estimator_p0=cfg.estimator_p0,
            baseline_ticks=cfg.estimator_baseline_ticks,
            initial_rtt_s=0.0 if immediate else cfg.initial_rtt_s,
            rtt_smoothing=cfg.rtt_smoothing,
            servo=cfg.tracking == "servo",
            accel_limit=accel_limit,
            kalman=cfg.state_filter == "kalman",
            kalman_accel_std=kf.accel_std,
            kalman_noise_std=tuple(noise_std[:2] if kf.noise_std is None else kf.noise_std),
            planner=planner,
        )
        self.cfg = cfg
        self.reference = reference
        self.gain = gain
        self.margin = cfg.delay_margin

    @classmethod
    def from_config(cls, cfg: Config, *, reference: ReferenceWindow, immediate: bool = False) -> ControlUnit:
        """The control unit of a run's config (its plant's limit and noise; on the arm the MPC's
        limits default to its workspace box and, per axis, its TCP speed over sqrt 3)."""
        return cls(
            cfg.controller,
            time_step=cfg.sim.time_step_s,
            reference=reference,
            accel_limit=cfg.plant.accel_limit_mps2,
            noise_std=(cfg.plant.noise_std[0], cfg.plant.noise_std[1]),
            immediate=immediate,
            mpc_limits=_arm_limits(cfg) if cfg.controller.kind == "mpc" else None,
            lti=lti_design(cfg),
        )

    @property
    def mpc_infeasible(self) -> int:
        """MPC solves that failed and sent the braking sequence (0 for the LQR)."""
        return 0 if self.planner is None else int(self.planner.failures)

    @property
    def mpc_overruns(self) -> int:
        """MPC solves past the time budget that sent the braking sequence (0 for the LQR)."""
        return 0 if self.planner is None else int(self.planner.overruns)

    def counts(self) -> dict[str, int]:
        """The unit's event counters (:data:`UNIT_COUNTERS`), by their metric names."""
        return {name: int(getattr(self, name)) for name in UNIT_COUNTERS}

    def on_state(self, packet: StatePacket) -> ControlPacket | None:
        """React to a state packet; None when it gets no answer (older than one already
        answered, left out by ``answer_every``, or a non-finite plan)."""
        if not self.step(
            packet.tick, packet.samples, packet.in_use_answer, packet.in_use_arrival, self.reference
        ):
            return None
        return ControlPacket(packet.tick, int(self.s), np.array(self.out))


def _arm_limits(cfg: Config) -> tuple[list[float], list[tuple[float, float]]] | None:
    """The arm's limits for the MPC, per Cartesian axis, where controller.mpc leaves them open."""
    if cfg.plant.kind in ("axis", "lti"):
        return None
    m, ur = cfg.controller.mpc, cfg.plant.ur
    speed = ur.tcp_speed_mps / math.sqrt(3.0)  # the box inside the TCP's speed ball
    vel = [m.velocity_limit if m.velocity_limit_mps is not None else speed] * 3
    box = list(zip(ur.workspace_lower_m, ur.workspace_upper_m, strict=True))
    pos = [m.position_limits if m.position_limits_m is not None else (lo, hi) for lo, hi in box]
    return vel, pos


def paper_law(cfg: ControllerConfig) -> bool:
    """The ideal loop runs the paper's law itself (``u = -K (y - r)``, clamped)."""
    return cfg.kind == "lqr" and cfg.tracking == "paper" and cfg.state_filter == "none"


def ideal_law(cfg: Config, reference: ReferenceWindow, n_axes: int) -> IdealLaw:
    """The ideal loop's controller: the same kind, tracking and filter as the networked one,
    answering every state of the ideal twin at once (the paper's law needs no unit)."""
    limit = cfg.plant.accel_limit_mps2
    if paper_law(cfg.controller) and cfg.plant.kind != "lti":
        return IdealLaw(n_axes, axis_lqr_gain(cfg.controller.axis_q, cfg.controller.axis_r), limit)
    unit = ControlUnit.from_config(cfg, reference=reference, immediate=True)
    return IdealLaw(n_axes, np.zeros(2), limit, unit)  # the unit's own law: the paper's gain is unused
