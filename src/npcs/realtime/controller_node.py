"""The controller node: answers each valid state packet at once with a control packet.

``datagram -> guard.open -> unit.on_state -> guard.seal -> sendto``, timed from the moment
the datagram is read to the moment its answer has left (the compute time). The reply goes
to the address the state packet came from; that address is trusted only because the
packet's tag verified.

Its log is a memory-mapped ``.npy`` file: a row per valid state packet, written as it is
handled, so the record survives even a ``kill -9`` of this process (the pages stay in the
page cache for the parent to read).
"""

from __future__ import annotations

import contextlib
import gc
import select
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..control.unit import UNIT_COUNTERS, ControlUnit
from ..network.auth import REJECT_REASONS, ControllerGuard, Handshake, PlantGuard, connect
from ..network.wire import MAX_VALUE, Header, Packet, StatePacket, WireError
from ..reference import make_reference
from ..rules import ReferenceWindow
from .clock import now
from .process import StopFlag, SupervisorLink
from .udp import MAX_DATAGRAM, kernel_drops

__all__ = ["ControllerLog", "ControllerNode", "LOG_COLUMNS", "COUNT_SLOTS"]

FloatArray = NDArray[np.float64]

LOG_COLUMNS = ("session", "tick", "t_recv", "t_done", "seq", "nbytes", "rtt_s", "rtt_sample")
"""Leading columns of a log row; ``3 * n_axes`` estimated parameters follow."""
COUNT_SLOTS = (
    "rows",
    "overflow",
    "sessions",
    *UNIT_COUNTERS,
    "hellos",
    "kernel_drops",
    *REJECT_REASONS,
)
DRAIN_BURST = 256
"""Datagrams read in one go before the loop looks at its supervisor and stop flag again."""
RECEIVE_BUDGET = 512
"""Datagrams read per plant tick period at most (64,000/s at T = 8 ms, where an honest plant
sends one); past it the socket rests until the period ends and the kernel drops what
overflows its queue (counted as ``kernel_drops``): a flood costs a bounded share of a core."""
COUNTS_EVERY_S = 0.25
"""How often the refusal and kernel-drop counters are written to the log under load [s]."""


class ControllerLog:
    """Rows of the controller's record, in memory or in a memory-mapped file.

    Parameters
    ----------
    capacity : int
        Rows kept; later ones are counted as overflow.
    n_axes : int
    directory : Path, optional
        Where to map ``controller_log.npy`` and ``controller_counts.npy``; None keeps the
        log in memory.
    """

    def __init__(self, capacity: int, n_axes: int, directory: Path | None = None) -> None:
        self.n_axes = n_axes
        width = len(LOG_COLUMNS) + 3 * n_axes
        self.rows: NDArray[np.float64]
        self.counts: NDArray[np.int64]
        if directory is None:
            self.rows = np.full((capacity, width), np.nan)
            self.counts = np.zeros(len(COUNT_SLOTS), dtype=np.int64)
        else:
            directory.mkdir(parents=True, exist_ok=True)
            self.rows = np.lib.format.open_memmap(
                directory / "controller_log.npy", mode="w+", dtype=np.float64, shape=(capacity, width)
            )
            self.rows[:] = np.nan
            self.counts = np.lib.format.open_memmap(
                directory / "controller_counts.npy", mode="w+", dtype=np.int64, shape=(len(COUNT_SLOTS),)
            )
        self._slot = {name: i for i, name in enumerate(COUNT_SLOTS)}

    def add(self, name: str, n: int = 1) -> None:
        self.counts[self._slot[name]] += n

    def append(self, row: tuple[float, ...], theta: FloatArray) -> None:
        i = int(self.counts[0])
        if i >= self.rows.shape[0]:
            self.counts[1] += 1
            return
        w = len(LOG_COLUMNS)
        r = self.rows[i]
        r[:w] = row
        r[w:] = theta.reshape(-1)
        self.counts[0] = i + 1  # the row is complete before it is counted

    @staticmethod
    def read(directory: Path) -> tuple[FloatArray, dict[str, int]] | None:
        """The rows written so far and the counters, from a log directory (None if absent)."""
        lp, cp = directory / "controller_log.npy", directory / "controller_counts.npy"
        if not (lp.is_file() and cp.is_file()):
            return None
        counts = np.load(cp)
        rows = np.load(lp, mmap_mode="r")
        n = int(counts[0])
        return np.array(rows[:n]), {name: int(counts[i]) for i, name in enumerate(COUNT_SLOTS)}

    def snapshot(self) -> tuple[FloatArray, dict[str, int]]:
        n = int(self.counts[0])
        return np.array(self.rows[:n]), {name: int(self.counts[i]) for i, name in enumerate(COUNT_SLOTS)}


class ControllerNode:
    """The controller's side of the loop, bound to a socket.

    Parameters
    ----------
    cfg : Config
    sock : socket.socket
        Non-blocking UDP socket it receives state packets on and answers from.
    key : bytes or None
        Pre-shared HMAC key; None for an insecure link.
    session : int or None
        The run's session id; None takes up the first one that completes the handshake, and
        a new one after ``realtime.session_idle_s`` without a valid packet of the current one.
    log_dir : Path, optional
        Memory-map the log there (see :class:`ControllerLog`).
    capacity : int, optional
        Log rows; default twice the configured run's ticks.
    cipher : {"hmac", "aead"}
        Protocol version 2 or 3 (see :mod:`npcs.network.auth`).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        sock: socket.socket,
        key: bytes | None,
        session: int | None = None,
        log_dir: Path | None = None,
        capacity: int | None = None,
        cipher: str = "hmac",
    ) -> None:
        self.cfg = cfg
        self.sock = sock
        self.dt = cfg.sim.time_step_s
        n_ticks = cfg.n_ticks
        reference = make_reference(cfg)
        ctl = cfg.controller
        self.reference = ReferenceWindow(reference, self.dt, max(4096, 4 * (ctl.horizon + ctl.delay_margin)))
        self.n_axes = int(self.reference.at_ticks(0, 1).shape[0])
        self.fixed_session = session is not None
        window = cfg.realtime.replay_window
        self.guard = ControllerGuard(
            key,
            session=session,
            idle_s=cfg.realtime.session_idle_s,
            window=window,
            max_rate_hz=2.0 / self.dt,  # the plant sends one state packet a tick
            hello_interval_s=self.dt / 2,
            cipher=cipher,
        )
        self.log = ControllerLog(2 * n_ticks + 1024 if capacity is None else capacity, self.n_axes, log_dir)
        self.unit = self._new_unit()
        self._session_index = -1
        self._session_id: int | None = None
        self.initial_theta = self.unit.theta.copy()
        # ticks: within the configured run (the reference is tabulated that far) and no
        # further ahead of the newest than the plant can have ticked since
        self.tick_limit = n_ticks + window
        self._newest_tick = -1
        self._t_newest = 0.0
        self._t_now = 0.0
        self._buf = bytearray(MAX_DATAGRAM)
        self._view = memoryview(self._buf)
        self._counts_due = 0.0

    def _new_unit(self) -> ControlUnit:
        return ControlUnit.from_config(self.cfg, reference=self.reference)

    def _check(self, header: Header, pkt: Packet) -> str | None:
        """The controller's own checks on a state packet, before its number is recorded."""
        assert isinstance(pkt, StatePacket)
        if pkt.n_axes != self.n_axes:
            return "axes"
        if pkt.tick >= self.tick_limit:
            return "range"
        if self._newest_tick >= 0 and header.session == self._session_id:  # a new session starts anywhere
            ahead = self.guard.window_size + 2.0 * (self._t_now - self._t_newest) / self.dt
            if pkt.tick - self._newest_tick > ahead:
                return "too_new"
        return None

    def warm_up(self) -> None:
        """Compile and load the numerical kernels before the first real packet."""
        unit = self._new_unit()
        na = self.n_axes
        for k in range(4):
            samples = np.zeros((na, 4))
            unit.on_state(StatePacket(k, samples, k - 2 if k >= 2 else -1, k if k >= 2 else -1))
        probe = ControllerGuard(self.guard.key, cipher=self.guard.cipher)
        peer = PlantGuard(self.guard.key, session=1, cipher=self.guard.cipher)
        connect(peer, probe, samples=np.zeros((na, 4)))
        peer.open(probe.seal(unit.on_state(StatePacket(9, np.zeros((na, 4)))) or _never()))
        gc.collect()
        gc.freeze()

    def handle(self, data: bytes | memoryview, addr: Any, t_recv: float) -> bool:
        """Check one datagram and answer it; True when a control packet was sent."""
        guard = self.guard
        self._t_now = t_recv
        try:
            _, sp = guard.open(data, t_recv, check=self._check)
        except Handshake as hs:
            hello = guard.hello(hs.session, hs.tick, t_recv)
            if hello is not None:
                self.log.add("hellos")
                with contextlib.suppress(OSError):
                    self.sock.sendto(hello, addr)
            return False
        except WireError:
            self._rejects_dirty = True
            return False
        if guard.adopted and guard.session != self._session_id:
            self._session_id = guard.session
            self._session_index += 1
            self.log.add("sessions")
            if self._session_index > 0:
                self.unit = self._new_unit()
            self._newest_tick = -1
        if sp.tick > self._newest_tick:
            self._newest_tick, self._t_newest = sp.tick, t_recv
        unit = self.unit
        n_rtt = unit.n_rtt
        before = _unit_counts(unit)
        cp = unit.on_state(sp)
        seq = -1.0
        nbytes = 0
        if cp is not None:  # finite (the unit keeps a non-finite plan to itself), within the codec's bound
            np.clip(cp.values, -MAX_VALUE, MAX_VALUE, out=cp.values)  # what the codec takes in
            out = guard.seal(cp)
            seq = float(guard.next_seq - 1)
            try:
                self.sock.sendto(out, addr)
                nbytes = len(out)
            except OSError:
                nbytes = -len(out)
        t_done = now()
        after = _unit_counts(unit)
        for name, b, a in zip(UNIT_COUNTERS, before, after, strict=True):
            if a != b:
                self.log.add(name, a - b)
        rtt_sample = float(unit.last_rtt_sample) if unit.n_rtt != n_rtt else -1.0
        self.log.append(
            (
                float(self._session_index),
                float(sp.tick),
                t_recv,
                t_done,
                seq,
                float(nbytes),
                unit.rtt_s,
                rtt_sample,
            ),
            unit.theta,
        )
        return cp is not None

    _rejects_dirty = False

    def _sync_rejects(self) -> None:
        """Copy the guard's refusal counters into the log (not per datagram: a flood's cost)."""
        base = len(COUNT_SLOTS) - len(REJECT_REASONS)
        for i, reason in enumerate(REJECT_REASONS):
            self.log.counts[base + i] = self.guard.rejected.get(reason, 0)
        self._rejects_dirty = False

    def _sync_counts(self, t: float, *, force: bool = False) -> None:
        if self._rejects_dirty or force:
            self._sync_rejects()
        if force or t >= self._counts_due:
            self._counts_due = t + COUNTS_EVERY_S
            self.log.counts[COUNT_SLOTS.index("kernel_drops")] = kernel_drops(self.sock)

    def serve(
        self,
        *,
        stop: StopFlag,
        link: SupervisorLink | None = None,
        on_idle: Callable[[], None] | None = None,
    ) -> None:
        """Answer state packets until a stop request (signal, ``stop`` line, or parent gone)."""
        sock, buf, view = self.sock, self._buf, self._view
        rfds: list[Any] = [sock] if link is None else [sock, link]
        budget, period_end = RECEIVE_BUDGET, now() + self.dt
        gc.disable()
        try:
            while not stop:
                t = now()
                if t >= period_end:
                    budget, period_end = RECEIVE_BUDGET, t + self.dt
                if budget > 0:
                    ready, _, _ = select.select(rfds, [], [], 0.2)
                else:  # this period's budget is spent: only the supervisor until it ends
                    ready, _, _ = select.select([r for r in rfds if r is not sock], [], [], period_end - t)
                for r in ready:
                    if r is sock:
                        for _ in range(min(DRAIN_BURST, budget)):
                            try:
                                n, addr = sock.recvfrom_into(buf)
                            except (BlockingIOError, InterruptedError):
                                break
                            except ConnectionRefusedError:
                                continue
                            budget -= 1
                            self.handle(view[:n], addr, now())
                    elif link is not None:
                        for cmd in link.commands():
                            if cmd == "stop":
                                stop.request()
                        if link.eof:
                            rfds.remove(link)
                self._sync_counts(now())
                if on_idle is not None:
                    on_idle()
        finally:
            gc.enable()
            self._sync_counts(now(), force=True)

    def summary(self) -> dict[str, Any]:
        """Counters and compute-time percentiles of what was logged."""
        rows, counts = self.log.snapshot()
        return controller_summary(rows, counts)


def _never() -> Any:
    raise RuntimeError("the warm-up's control unit answered nothing")


def _unit_counts(unit: ControlUnit) -> tuple[int, ...]:
    return tuple(int(getattr(unit, name)) for name in UNIT_COUNTERS)


def controller_summary(rows: FloatArray, counts: dict[str, int]) -> dict[str, Any]:
    """What a controller's log says: packets, bytes, compute time and rejections."""
    from .clock import percentiles

    sent = rows[:, 4] >= 0 if rows.size else np.zeros(0, dtype=bool)
    compute = rows[sent, 3] - rows[sent, 2] if rows.size else np.zeros(0)
    p50, p99, pmax = percentiles(compute, (50.0, 99.0, 100.0))
    return {
        "state_packets_valid": int(rows.shape[0]),
        "control_packets_sent": int(sent.sum()),
        "control_bytes": int(np.abs(rows[sent, 5]).sum()) if rows.size else 0,
        "send_errors": int((rows[sent, 5] < 0).sum()) if rows.size else 0,
        "compute_time_p50_s": p50,
        "compute_time_p99_s": p99,
        "compute_time_max_s": pmax,
        "sessions": counts.get("sessions", 0),
        **{name: counts.get(name, 0) for name in UNIT_COUNTERS},
        "log_overflow": counts.get("overflow", 0),
        "hellos_sent": counts.get("hellos", 0),
        "kernel_drops": counts.get("kernel_drops", 0),
        "packets_rejected": {r: counts.get(r, 0) for r in REJECT_REASONS},
    }
