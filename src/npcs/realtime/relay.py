"""The loopback channel relay: the configured forward and feedback channels, in real time.

Two UDP sockets on 127.0.0.1 stand between the nodes: the plant sends its state packets to
the *plant side* and receives control packets from it; the controller receives state packets
from the *controller side* and answers to it. Each datagram is passed through the channel of
its direction exactly as the offline runner does (``Channel.transmit`` with the send time
relative to tick 0 and the datagram's real length), then held until its arrival time and
forwarded, or dropped when the channel loses it. The channels draw from the run's named
random streams, so the delay phases and the loss pattern are the offline run's.

The relay never needs the key: it forwards opaque bytes, and only forwards datagrams coming
from the two node addresses it was connected to (anything else is counted and dropped). For
its statistics it reads the clear-text sequence number in each header, untrusted, so the
delay it applied can be matched to the delay the receiving node measured.
"""

from __future__ import annotations

import heapq
import itertools
import math
import socket
import struct
from collections.abc import Callable
from typing import Any

import numpy as np

from ..config import Config
from ..network.channel import Channel, make_channels
from ..network.wire import HEADER_SIZE
from .clock import now, percentiles
from .udp import Address, drain, open_socket

__all__ = ["LoopbackRelay", "Direction"]


_SEQ = struct.Struct("!Q")


def _seq_of(data: bytes) -> int:
    """The sequence number field of a datagram's header, -1 when it is too short to have one."""
    return int(_SEQ.unpack_from(data, HEADER_SIZE - 8)[0]) if len(data) >= HEADER_SIZE else -1


class Direction:
    """One direction of the relay: its channel, where it forwards to, and what happened.

    Per forwarded datagram it keeps one row (sequence number, applied delay, lateness) in
    an array allocated, and touched, for the whole run at the start: the relay's memory does
    not grow while it runs (rows past ``capacity`` are counted, not kept).
    """

    def __init__(self, name: str, channel: Channel, out: socket.socket, *, capacity: int = 1 << 16) -> None:
        self.name = name
        self.channel = channel
        self.out = out
        self.source: Address | None = None
        self.dest: Address | None = None
        self.received = 0
        self.foreign = 0
        self.forwarded = 0
        self.send_errors = 0
        self.log_overflow = 0
        # header sequence number (-1 unreadable), applied delay [s], forwarding - due time [s]
        self._rows = np.full((max(int(capacity), 1), 3), np.nan)
        self._n = 0

    def record(self, seq: int, applied: float, late: float) -> None:
        i = self._n
        if i >= self._rows.shape[0]:
            self.log_overflow += 1
            return
        row = self._rows[i]
        row[0] = seq
        row[1] = applied
        row[2] = late
        self._n = i + 1

    def packets(self) -> np.ndarray:
        """One row per forwarded datagram: sequence number, applied delay [s], lateness [s]."""
        return self._rows[: self._n].copy()

    def stats(self) -> dict[str, Any]:
        rows = self._rows[: self._n]
        p50, p99, pmax = percentiles(rows[:, 2], (50.0, 99.0, 100.0))
        return {
            "received": self.received,
            "foreign": self.foreign,
            "lost": self.channel.lost,
            "queue_drops": self.channel.queue_drops,
            "forwarded": self.forwarded,
            "send_errors": self.send_errors,
            "log_overflow": self.log_overflow,
            "applied_delay_mean_s": float(rows[:, 1].mean()) if self._n else None,
            "relay_late_p50_s": p50,
            "relay_late_p99_s": p99,
            "relay_late_max_s": pmax,
        }


class LoopbackRelay:
    """Relay between a plant and a controller on the loopback interface.

    Parameters
    ----------
    cfg : Config
        Its ``network`` section gives the channels, ``sim.seed`` their random streams.
    host : str
        Address to bind both sides on.
    tap : callable(direction, datagram, time), optional
        Called with every datagram forwarded (``"forward"`` or ``"feedback"``); for tests.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        host: str = "127.0.0.1",
        tap: Callable[[str, bytes, float], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.plant_side = open_socket(f"{host}:0", option="relay")
        self.controller_side = open_socket(f"{host}:0", option="relay")
        fwd, fb = make_channels(cfg)
        # state packets come in on the plant side and leave from the controller side; one a
        # tick each way (and the handshake's hellos), with room for a plant that runs late
        capacity = 2 * cfg.n_ticks + 1024
        self.feedback = Direction("feedback", fb, self.controller_side, capacity=capacity)
        self.forward = Direction("forward", fwd, self.plant_side, capacity=capacity)
        self._by_socket = {self.plant_side: self.feedback, self.controller_side: self.forward}
        self.tap = tap
        self.epoch = math.nan
        self._heap: list[tuple[float, int, Direction, bytes, float]] = []
        self._count = itertools.count()

    @property
    def plant_side_address(self) -> Address:
        return tuple(self.plant_side.getsockname())

    @property
    def controller_side_address(self) -> Address:
        return tuple(self.controller_side.getsockname())

    def connect(self, *, plant: Address, controller: Address, epoch: float) -> None:
        """Name the two nodes and the time of tick 0 (channel time 0)."""
        self.feedback.source, self.feedback.dest = tuple(plant), tuple(controller)
        self.forward.source, self.forward.dest = tuple(controller), tuple(plant)
        self.epoch = float(epoch)

    def sockets(self) -> list[socket.socket]:
        return [self.plant_side, self.controller_side]

    def next_due(self) -> float:
        """When the next held datagram is due [s], inf when none is held."""
        return self._heap[0][0] if self._heap else math.inf

    def on_readable(self, sock: socket.socket) -> None:
        """Take every datagram waiting on ``sock`` into its channel."""
        d = self._by_socket[sock]
        for data, addr in drain(sock):
            t_in = now()
            src = d.source
            if src is None or tuple(addr[:2]) != tuple(src[:2]):
                d.foreign += 1
                continue
            d.received += 1
            t = max(t_in - self.epoch, 0.0)
            arrival = d.channel.transmit(t, len(data))
            if arrival is None:
                continue
            heapq.heappush(self._heap, (self.epoch + arrival, next(self._count), d, data, t_in))

    def flush(self) -> None:
        """Forward every held datagram that is due."""
        heap = self._heap
        while heap and heap[0][0] <= now():
            due, _, d, data, t_in = heapq.heappop(heap)
            assert d.dest is not None
            try:
                d.out.sendto(data, d.dest)
            except OSError:
                d.send_errors += 1
                continue
            t_out = now()
            d.forwarded += 1
            d.record(_seq_of(data), due - t_in, t_out - due)
            if self.tap is not None:
                self.tap(d.name, data, t_out)

    def stats(self) -> dict[str, Any]:
        return {"forward": self.forward.stats(), "feedback": self.feedback.stats(), "held": len(self._heap)}

    def close(self) -> None:
        for s in self.sockets():
            s.close()
