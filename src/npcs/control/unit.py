"""The control unit at the controller node: state packet in, control packet out.

``on_state`` reads like the block diagram: measure the RTT from the plant's report, feed the
estimator, place the window around the predicted arrival tick, run the predictor and the LQR
over the horizon, remember what was sent, and hand back the packet. The rule is compiled once
(:class:`npcs.rules.ControllerCore`, ``controller.pxi``); this class gives it packets.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..config import ConfigError, ControllerConfig
from ..network.wire import ControlPacket, StatePacket
from ..rules import ControllerCore, ReferenceWindow
from .lqr import axis_lqr_gain

__all__ = ["ControlUnit"]

FloatArray = NDArray[np.float64]


class ControlUnit(ControllerCore):
    """Networked predictive controller for ``n_axes`` independent axes sharing one RTT.

    Parameters
    ----------
    cfg : ControllerConfig
    time_step : float
        Plant sample time T [s].
    reference : ReferenceWindow
        The reference by tick, moved on demand.
    """

    def __init__(self, cfg: ControllerConfig, *, time_step: float, reference: ReferenceWindow) -> None:
        n_axes = int(np.asarray(reference.at_ticks(0, 1)).shape[0])
        gain = np.ascontiguousarray(axis_lqr_gain(cfg.q, cfg.r), dtype=float)
        if not np.isfinite(gain).all():
            raise ConfigError(
                f"controller.q = {list(cfg.q)}, controller.r = {cfg.r:g}: the LQR has no finite solution for these weights"
            )
        super().__init__(
            n_axes,
            time_step=time_step,
            gain=gain,
            horizon=cfg.horizon,
            delay_margin=cfg.delay_margin,
            use_predictor=cfg.use_predictor,
            use_integrator=cfg.use_integrator,
            use_old_control=cfg.use_old_control,
            delayed_lqr=cfg.without_predictor == "delayed_lqr",
            use_estimator=cfg.use_estimator,
            answer_every=cfg.answer_every,
            forgetting_factor=cfg.forgetting_factor,
            estimator_p0=cfg.estimator_p0,
            baseline_ticks=cfg.estimator_baseline_ticks,
            initial_rtt_s=cfg.initial_rtt_s,
            rtt_smoothing=cfg.rtt_smoothing,
        )
        self.cfg = cfg
        self.reference = reference
        self.gain = gain
        self.margin = cfg.delay_margin

    def on_state(self, packet: StatePacket) -> ControlPacket | None:
        """React to a state packet; None when it gets no answer (older than one already
        answered, left out by ``answer_every``, or a non-finite plan)."""
        if not self.step(
            packet.tick, packet.samples, packet.in_use_answer, packet.in_use_arrival, self.reference
        ):
            return None
        return ControlPacket(packet.tick, int(self.s), np.array(self.out))
