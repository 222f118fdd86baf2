"""The bottleneck's model, clock-free: admission (loss, drop-tail queue, serialisation, delay)
and the release heap.

The link emulator (:mod:`npcs.testbed.emulator`) timestamps each packet as it reads it, asks
:meth:`LinkDirection.admit` when it is due at the far side, and keeps it in a
:class:`ReleaseHeap` until then. Nothing here reads a clock or touches a socket; the rules are
the offline channel's own (:class:`npcs.rules.ChannelCore`, compiled once):

* a lost packet takes no room in the queue;
* the link sends one packet at a time at ``rate_bps``; the queue holds the bytes not yet sent
  (the packet being sent included) and a packet that does not fit is dropped (drop-tail);
* the packet arrives ``d(t)`` after its last bit left, with ``d`` evaluated at the time ``t``
  it entered the link.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from typing import Generic, TypeVar

from ..network.channel import Channel
from ..network.delay import DelayFunction
from ..network.loss import LossModel, NoLoss

__all__ = [
    "Admission",
    "LinkDirection",
    "ReleaseHeap",
    "serialisation_s",
    "backlog_bytes",
    "select_timeout",
]

T = TypeVar("T")


def serialisation_s(n_bytes: int, rate_bps: float) -> float:
    """Time to put ``n_bytes`` on a link of ``rate_bps`` [s]."""
    return n_bytes * 8.0 / rate_bps


def backlog_bytes(t: float, busy_until: float, rate_bps: float) -> float:
    """Bytes still waiting for (or in) the link at time ``t`` [s] when it is busy until ``busy_until``."""
    return (busy_until - t) * rate_bps / 8.0 if busy_until > t else 0.0


def select_timeout(now: float, next_due: float | None, spin_s: float, idle_s: float) -> float:
    """How long the emulator may block in ``select`` [s].

    Until ``spin_s`` before the next release; zero (poll, i.e. spin) inside that window; at most
    ``idle_s`` when nothing is waiting, so a stop request is noticed.
    """
    if next_due is None:
        return idle_s
    wait = next_due - now - spin_s
    if wait <= 0.0:
        return 0.0
    return wait if wait < idle_s else idle_s


@dataclass(frozen=True, slots=True)
class Admission:
    """Where an admitted packet's time goes [s]."""

    due_s: float
    """When it must leave the far end of the link."""
    wait_s: float
    """Queueing behind earlier packets."""
    serialisation_s: float
    delay_s: float
    """The delay function's value at entry."""


class LinkDirection:
    """One direction of the bottleneck: the channel rule (:class:`npcs.rules.ChannelCore`)
    with a link rate, a drop-tail queue, the delay's origin and, optionally, kept order.

    Parameters
    ----------
    rate_bps : float
        Capacity [bit/s].
    queue_bytes : int
        Drop-tail bound on the bytes waiting for the link, the one being sent included [bytes].
    delay : DelayFunction
        Added one-way delay ``d(t)``, ``t`` in seconds since ``origin_s``.
    loss : LossModel, optional
        Consulted once per packet that is subject to loss.
    origin_s : float
        Clock reading that is ``t = 0`` of the delay function [s].
    keep_order : bool
        Never release a packet before one admitted earlier (a FIFO link even when ``d`` falls).
    """

    def __init__(
        self,
        *,
        rate_bps: float,
        queue_bytes: int,
        delay: DelayFunction,
        loss: LossModel | None = None,
        origin_s: float = 0.0,
        keep_order: bool = False,
    ) -> None:
        if not (rate_bps > 0 and math.isfinite(rate_bps)):
            raise ValueError(f"rate_bps must be finite and > 0, got {rate_bps}")
        if queue_bytes <= 0:
            raise ValueError(f"queue_bytes must be > 0, got {queue_bytes}")
        self.rate_bps = float(rate_bps)
        self.queue_bytes = int(queue_bytes)
        self.delay = delay
        self.loss = loss if loss is not None else NoLoss()
        self.origin_s = float(origin_s)
        self.keep_order = keep_order
        self.channel = Channel(
            delay,
            self.loss,
            rate_bps=self.rate_bps,
            queue_bytes=self.queue_bytes,
            keep_order=keep_order,
            origin=origin_s,
        )

    @property
    def busy_until(self) -> float:
        return float(self.channel.busy_until)

    @property
    def lost(self) -> int:
        return int(self.channel.lost)

    @property
    def queue_drops(self) -> int:
        return int(self.channel.queue_drops)

    @property
    def admitted(self) -> int:
        ch = self.channel
        return int(ch.sent - ch.lost - ch.queue_drops)

    def backlog_bytes(self, t: float) -> float:
        """Bytes queued at time ``t`` [s]."""
        return backlog_bytes(t, self.busy_until, self.rate_bps)

    def admit(self, t: float, n_bytes: int, *, lossy: bool = True) -> Admission | None:
        """Enter a packet of ``n_bytes`` read at ``t`` [s]; None when it is lost or dropped.

        ``lossy=False`` exempts it from the loss model (but not from the queue).
        """
        ch = self.channel
        due = ch.transmit(t, float(n_bytes), lossy)
        if due is None:
            return None
        return Admission(due, ch.wait_s, ch.ser_s, ch.delay_s)


class ReleaseHeap(Generic[T]):
    """Packets waiting for their release time, earliest first; ties in admission order."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, T]] = []
        self._seq = itertools.count()

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, due: float, item: T) -> None:
        heapq.heappush(self._heap, (due, next(self._seq), item))

    def next_due(self) -> float | None:
        """The earliest release time, or None when empty [s]."""
        return self._heap[0][0] if self._heap else None

    def pop_due(self, now: float) -> list[tuple[float, T]]:
        """Remove and return, in release order, every ``(due, item)`` with ``due <= now``."""
        out: list[tuple[float, T]] = []
        h = self._heap
        while h and h[0][0] <= now:
            due, _, item = heapq.heappop(h)
            out.append((due, item))
        return out

    def pop(self) -> tuple[float, T]:
        """Remove and return the earliest ``(due, item)``."""
        due, _, item = heapq.heappop(self._heap)
        return due, item
