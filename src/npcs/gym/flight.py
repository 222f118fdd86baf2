"""Packets in flight on a channel: what was sent, when it arrives, what has arrived by now."""

from __future__ import annotations

import heapq
import math
from typing import Any

from ..network.channel import Channel

__all__ = ["InFlight", "BOUNDARY_S"]

BOUNDARY_S = 1e-9
"""An arrival this close after a step's start counts as at it: ``k * dt + d`` and
``(k + n) * dt`` differ by rounding when ``d = n * dt``."""


class InFlight:
    """One direction of a link: :meth:`send` puts a payload on the channel (or loses it),
    :meth:`arrived` returns, in arrival order, what has arrived by a time.

    Parameters
    ----------
    channel : Channel
        Built with :func:`npcs.network.channel.make_channel`.
    """

    def __init__(self, channel: Channel) -> None:
        self.channel = channel
        self._heap: list[tuple[float, int, int, Any]] = []
        self._n = 0
        self.sent = 0
        self.lost = 0

    def send(self, t_send: float, n_bytes: int, step: int, payload: Any) -> float | None:
        """Transmit ``payload`` sent at ``t_send`` [s] in step ``step``; its arrival time or None."""
        self.sent += 1
        arrival = self.channel.transmit(t_send, n_bytes)
        if arrival is None or not math.isfinite(arrival):
            self.lost += 1
            return None
        heapq.heappush(self._heap, (arrival, self._n, step, payload))
        self._n += 1
        return arrival

    def arrived(self, t: float) -> list[tuple[float, int, Any]]:
        """``(arrival time, send step, payload)`` of everything arrived by ``t`` [s]."""
        out = []
        t = t + BOUNDARY_S
        while self._heap and self._heap[0][0] <= t:
            arrival, _, step, payload = heapq.heappop(self._heap)
            out.append((arrival, step, payload))
        return out

    @property
    def in_flight(self) -> int:
        return len(self._heap)
