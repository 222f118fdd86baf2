"""The control unit at the controller node: state packet in, control packet out.

``on_state`` reads like the block diagram: measure the RTT from the plant's report, feed the
estimator, place the window around the predicted arrival tick, run the predictor and the LQR
over the horizon, remember what was sent, and hand back the packet.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ..config import ControllerConfig
from ..model import NOMINAL_THETA
from ..network.wire import ControlPacket, StatePacket
from ..reference import ReferenceTable
from .estimator import RLSEstimator
from .lqr import axis_lqr_gain
from .predictor import plan_fast, plan_plain

__all__ = ["ControlUnit"]

FloatArray = NDArray[np.float64]


class ControlUnit:
    """Networked predictive controller for ``n_axes`` independent axes sharing one RTT.

    Parameters
    ----------
    cfg : ControllerConfig
    time_step : float
        Plant sample time T [s].
    reference : ReferenceTable
        The reference by tick; grown on demand.
    """

    def __init__(self, cfg: ControllerConfig, *, time_step: float, reference: ReferenceTable) -> None:
        self.cfg = cfg
        self.dt = float(time_step)
        self.reference = reference
        self.n_axes = reference.table.shape[0]
        self.gain = np.ascontiguousarray(axis_lqr_gain(cfg.q, cfg.r), dtype=float)
        self.horizon = cfg.horizon
        self.margin = cfg.delay_margin
        self._plan = plan_fast if cfg.numerics == "fast" else plan_plain
        self.estimator: RLSEstimator | None = None
        if cfg.use_estimator:
            self.estimator = RLSEstimator(
                self.n_axes,
                forgetting_factor=cfg.forgetting_factor,
                p0=cfg.estimator_p0,
                fast=cfg.numerics == "fast",
                time_step=self.dt,
                baseline_ticks=cfg.estimator_baseline_ticks,
            )
            self.theta = self.estimator.theta
        else:
            self.theta = np.tile(np.asarray(NOMINAL_THETA, dtype=float), (self.n_axes, 1))
        # RTT in ticks, from the plant's reports
        self.rtt_ticks = cfg.initial_rtt_s / self.dt
        self.rtt_samples: list[int] = []
        self._alpha = cfg.rtt_smoothing
        self._newest_answer_seen = -1
        self._newest_state = -1
        # timeline of the inputs the plant is expected to apply (what was already sent)
        self._buf_len = max(4 * (self.horizon + self.margin), 1024)
        self._buf = np.zeros((self.n_axes, self._buf_len))
        self._base = 0
        self._plan_end = 0
        self._plan_last = np.zeros(self.n_axes)
        self._out = np.empty((self.n_axes, self.margin))
        # counters
        self.packets_sent = 0
        self.old_states = 0
        self.unanswered_states = 0
        self.horizon_overruns = 0
        self.nonfinite_plans = 0
        self._fresh_states = 0

    @property
    def rtt_s(self) -> float:
        return self.rtt_ticks * self.dt

    def on_state(self, packet: StatePacket) -> ControlPacket | None:
        """React to a state packet; None when it is older than one already answered."""
        m = packet.tick
        samples = packet.samples
        # 1. RTT: the plant reports the newest packet it holds and the tick it arrived
        ans = packet.in_use_answer
        if ans > self._newest_answer_seen and packet.in_use_arrival >= ans:
            self._newest_answer_seen = ans
            sample = packet.in_use_arrival - ans
            self.rtt_samples.append(sample)
            if len(self.rtt_samples) == 1:
                self.rtt_ticks = float(sample)
            else:
                self.rtt_ticks += self._alpha * (sample - self.rtt_ticks)
        # 2. estimator: every packet carries one regression sample per axis
        if self.estimator is not None:
            self.estimator.observe(m, samples)
        if m <= self._newest_state:
            self.old_states += 1
            return None
        self._newest_state = m
        self._fresh_states += 1
        if (self._fresh_states - 1) % self.cfg.answer_every != 0:
            self.unanswered_states += 1
            return None
        # 3. the window, centred on the predicted arrival tick, inside the horizon
        width = self.margin
        half = width // 2
        a = m + math.floor(self.rtt_ticks + 0.5)
        a_max = m + self.horizon - width + half
        if a > a_max:
            a = a_max
            self.horizon_overruns += 1
        s = a - half if a - half > m else m
        # 4. predictor + LQR over the horizon
        planned = self._planned(m, a)
        ref = self.reference.ensure(s + width)
        out = self._out
        cfg = self.cfg
        self._plan(
            samples,
            self.theta,
            self.gain,
            self.dt,
            cfg.use_integrator,
            cfg.use_predictor,
            cfg.use_old_control,
            cfg.without_predictor == "delayed_lqr",
            m,
            a,
            s,
            planned,
            ref,
            out,
        )
        if not np.isfinite(out).all():
            # a broken model (say, an estimator gone non-finite) never reaches the plant
            self.nonfinite_plans += 1
            return None
        self._remember(a, s, out)
        self.packets_sent += 1
        return ControlPacket(m, s, out.copy())

    # ------------------------------------------------------------------ planned inputs

    def _planned(self, m: int, a: int) -> FloatArray:
        """Inputs already sent for ticks m .. a-1 (the last value held past the newest window)."""
        need = max(a, self._plan_end, m + self.horizon) - self._base
        if need > self._buf_len:
            keep = (
                self._buf[:, m - self._base : self._plan_end - self._base].copy()
                if self._plan_end > m
                else None
            )
            self._buf[:] = 0.0
            if keep is not None:
                self._buf[:, : keep.shape[1]] = keep
            self._base = m
        if self._plan_end < a:
            lo = max(self._plan_end, m) - self._base
            self._buf[:, lo : a - self._base] = self._plan_last[:, None]
        return self._buf[:, m - self._base : a - self._base]

    def _remember(self, a: int, s: int, out: FloatArray) -> None:
        end = s + out.shape[1]
        self._buf[:, a - self._base : end - self._base] = out[:, a - s :]
        self._plan_end = end
        self._plan_last = out[:, -1].copy()
