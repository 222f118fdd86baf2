"""The delay compensator at the plant: picks, tick by tick, the input to apply.

It keeps the newest control packet, newest by the state it answers, so a late, reordered
packet never replaces a newer one, and applies that packet's value for the current tick.
Before the newest packet's window starts it falls back to the packet it replaced; past the
window's end it holds the last value (the paper) or, with a brake timeout, holds it for that
long and then brakes to rest with local velocity damping. Every input is clamped to the
acceleration limit, and a non-finite one is never applied: the plant brakes instead.

The rule is compiled once (:class:`npcs.rules.CompensatorCore`, ``compensator.pxi``); every
runner drives it, through this class or directly.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..network.wire import ControlPacket
from ..rules import CompensatorCore

__all__ = ["COMPENSATOR_COUNTERS", "DelayCompensator"]

COMPENSATOR_COUNTERS = {
    "stale_packets": "stale",
    "hold_ticks": "hold_ticks",
    "early_ticks": "early_ticks",
    "empty_ticks": "empty_ticks",
    "brake_ticks": "brake_ticks",
    "brake_trips": "brake_trips",
    "clamped_ticks": "clamps",
    "nonfinite_inputs": "nonfinite_inputs",
}
"""The compensator's event counters: metric name -> attribute."""

FloatArray = NDArray[np.float64]


class DelayCompensator(CompensatorCore):
    """Buffer of the newest control packet and the rule that turns it into inputs.

    Parameters
    ----------
    n_axes : int
    accel_limit : float
        |u| bound [m/s^2]; larger values are clamped and counted.
    brake_timeout_ticks : int or None
        Ticks past the end of the newest window after which the plant brakes; None holds
        the last value forever (the paper).
    brake_gain : float
        Braking applies ``u = -brake_gain * v`` [1/s], within the limit.
    """

    @classmethod
    def from_config(
        cls, cfg: Config, n_axes: int, *, brake_timeout_s: float | None = None
    ) -> DelayCompensator:
        """The compensator of a run (``brake_timeout_s`` overrides the config's, as the
        real-time watchdog does)."""
        timeout = cfg.compensator.brake_timeout_s if brake_timeout_s is None else brake_timeout_s
        return cls(
            n_axes,
            accel_limit=cfg.plant.accel_limit_mps2,
            brake_timeout_ticks=None if timeout is None else math.ceil(timeout / cfg.sim.time_step_s),
            brake_gain=cfg.compensator.brake_gain_per_s,
        )

    def counts(self) -> dict[str, int]:
        """The compensator's event counters (:data:`COMPENSATOR_COUNTERS`), by metric name."""
        return {name: int(getattr(self, attr)) for name, attr in COMPENSATOR_COUNTERS.items()}

    def receive(self, packet: ControlPacket, tick: int) -> bool:
        """Offer a packet that became available at ``tick``; False if it is not newer."""
        return bool(self.offer(packet.answer_tick, packet.start_tick, packet.values, tick))

    def input_for(self, tick: int, velocity: FloatArray | None = None) -> FloatArray:
        """The input to hold over tick ``tick`` (n_axes,) [m/s^2]; ``velocity`` [m/s] is
        needed only for braking."""
        return np.asarray(self.apply(tick, velocity))
