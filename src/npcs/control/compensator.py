"""The delay compensator at the plant: picks, tick by tick, the input to apply.

It keeps the newest control packet, newest by the state it answers, so a late, reordered
packet never replaces a newer one, and applies that packet's value for the current tick.
Before the newest packet's window starts it falls back to the packet it replaced; past the
window's end it holds the last value (the paper) or, with a brake timeout, holds it for that
long and then brakes to rest with local velocity damping. Every input is clamped to the
acceleration limit, and a non-finite one is never applied: the plant brakes instead.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..network.wire import ControlPacket

__all__ = ["DelayCompensator"]

FloatArray = NDArray[np.float64]


class DelayCompensator:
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

    def __init__(
        self,
        n_axes: int = 1,
        *,
        accel_limit: float = np.inf,
        brake_timeout_ticks: int | None = None,
        brake_gain: float = 5.0,
    ) -> None:
        self.n_axes = n_axes
        self.accel_limit = float(accel_limit)
        self.brake_timeout_ticks = brake_timeout_ticks
        self.brake_gain = float(brake_gain)
        self.newest: ControlPacket | None = None
        self.newest_arrival = -1
        self.previous: ControlPacket | None = None
        self.braking = False
        self.clamped = False
        # counters
        self.accepted = 0
        self.stale = 0
        self.empty_ticks = 0
        self.hold_ticks = 0
        self.early_ticks = 0
        self.brake_ticks = 0
        self.brake_trips = 0
        self.clamps = 0
        self.nonfinite_inputs = 0
        self.last_brake_tick = -1

    @property
    def in_use_answer(self) -> int:
        return self.newest.answer_tick if self.newest is not None else -1

    @property
    def in_use_arrival(self) -> int:
        return self.newest_arrival if self.newest is not None else -1

    def receive(self, packet: ControlPacket, tick: int) -> bool:
        """Offer a packet that became available at ``tick``; False if it is not newer."""
        if packet.values.shape[0] != self.n_axes:
            self.stale += 1
            return False
        if self.newest is not None and packet.answer_tick <= self.newest.answer_tick:
            self.stale += 1
            return False
        self.previous = self.newest
        self.newest = packet
        self.newest_arrival = tick
        self.accepted += 1
        return True

    def input_for(self, tick: int, velocity: FloatArray | None = None) -> FloatArray:
        """The input to hold over tick ``tick``.

        Parameters
        ----------
        tick : int
        velocity : ndarray, shape (n_axes,), optional
            Measured velocity [m/s], needed only for braking.

        Returns
        -------
        ndarray, shape (n_axes,)  [m/s^2]
        """
        pkt = self.newest
        was_braking = self.braking
        self.braking = False
        if pkt is None:
            self.empty_ticks += 1
            u = np.zeros(self.n_axes)
            if self.brake_timeout_ticks is not None and tick > self.brake_timeout_ticks:
                u = self._brake(velocity)
        else:
            idx = tick - pkt.start_tick
            n = pkt.values.shape[1]
            if idx < 0:
                self.early_ticks += 1
                prev = self.previous
                if prev is not None and tick >= prev.start_tick:
                    j = min(tick - prev.start_tick, prev.values.shape[1] - 1)
                    u = prev.values[:, j].copy()
                else:
                    u = pkt.values[:, 0].copy()
            elif idx < n:
                u = pkt.values[:, idx].copy()
            else:
                self.hold_ticks += 1
                if self.brake_timeout_ticks is not None and idx - n >= self.brake_timeout_ticks:
                    u = self._brake(velocity)
                else:
                    u = pkt.values[:, n - 1].copy()
        if not np.isfinite(u).all():
            # never applied: the plant brakes instead (or holds still without a velocity)
            self.nonfinite_inputs += 1
            u = self._brake(velocity)
            if not np.isfinite(u).all():
                u = np.zeros(self.n_axes)
        if self.braking:
            self.brake_ticks += 1
            self.last_brake_tick = tick
            if not was_braking:
                self.brake_trips += 1
        lim = self.accel_limit
        self.clamped = bool((np.abs(u) > lim).any())
        if self.clamped:
            self.clamps += 1
            u = np.clip(u, -lim, lim)
        return u

    def _brake(self, velocity: FloatArray | None) -> FloatArray:
        self.braking = True
        if velocity is None:
            return np.zeros(self.n_axes)
        return -self.brake_gain * np.asarray(velocity, dtype=float)
