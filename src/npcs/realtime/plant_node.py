"""The plant node: the simulated arm ticking on the wall clock, its compensator and watchdog.

Every tick ``k``, at its absolute deadline, in the offline runner's order:

1. sample the sensor and send the state packet (measured state, the previous velocity and
   input, and which control packet is in use and when it arrived);
2. take into the delay compensator every control packet that passed the checks since the
   last tick (between ticks the node serves its socket, so arrival times are exact and the
   checks cost nothing at the tick);
3. apply the compensator's input over the tick.

The compensator brakes when no valid packet has come for ``realtime.watchdog_s`` past the
end of the newest sequence: that is the watchdog, and it releases as soon as a valid packet
arrives. Every received datagram goes through a :class:`~npcs.network.auth.PlantGuard`
(length, version, authentication, direction, session, replay, finiteness) and then the
plant's own checks (number of axes, answering a state that was sent); a failure is counted
by reason and the packet is dropped before it reaches the compensator.

The ideal twin runs here, on the same parameter schedule and noise samples, as offline.
"""

from __future__ import annotations

import gc
import select
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..control.compensator import DelayCompensator
from ..control.unit import ideal_law
from ..loop import PlantTick, TickOutcome
from ..network.auth import ControllerGuard, PlantGuard, connect
from ..network.wire import (
    ControlPacket,
    Header,
    HelloPacket,
    Packet,
    WireError,
)
from ..plants import make_plants
from ..rules import ReferenceWindow
from .clock import TickClock, now
from .process import StopFlag, SupervisorLink
from .udp import MAX_DATAGRAM, Address, kernel_drops

__all__ = ["PlantRecord", "PlantNode", "brake_episodes"]

FloatArray = NDArray[np.float64]

STATUS_EVERY_S = 0.25
TICK_DRAIN_LIMIT = 64
"""At most this many datagrams are read at the tick itself; the rest wait for the idle time."""
TICK_DRAIN_S = 0.0005
"""And for at most this long [s], whatever arrives: a flood costs the tick no more."""
RECEIVE_BUDGET = 512
"""Datagrams read between two ticks at most (64,000/s at T = 8 ms, far above the one control
packet a tick of an honest controller); past it the socket rests until the next tick and
the kernel drops what overflows its queue (counted as ``kernel_drops``)."""


@dataclass
class PlantRecord:
    """What a plant run produced, in plain arrays (one row per tick unless noted).

    Times are on CLOCK_MONOTONIC [s]; ``epoch`` is the deadline of tick 0.
    """

    epoch: float
    session: int
    n_axes: int
    ticks_run: int
    diverged: bool
    stopped_early: bool
    lateness: FloatArray  # tick start - deadline [s]
    work: FloatArray  # time spent in the tick's own work [s]
    t_state: FloatArray  # when the state packet left [s]
    x: FloatArray  # (n, n_axes, 2) true state
    xi: FloatArray  # (n, n_axes, 2) ideal twin
    y: FloatArray  # (n, n_axes, 2) measured
    r: FloatArray  # (n, n_axes) reference position
    u: FloatArray  # (n, n_axes) applied input
    ui: FloatArray  # (n, n_axes) ideal input
    theta: FloatArray  # (n, n_axes, 3) true parameters
    in_use_answer: FloatArray  # answer tick of the packet in use, -1 none
    in_use_seq: FloatArray  # sequence number of the packet in use, -1 none
    braking: NDArray[np.bool_]
    clamped: NDArray[np.bool_]
    arrivals: FloatArray  # (m, 4): seq, arrival time [s], tick offered, accepted (0/1)
    counts: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    plant_counters: dict[str, int] = field(default_factory=dict)
    """Counters the plant model itself keeps (e.g. the arm's refused commands), as offline."""

    def to_arrays(self) -> dict[str, Any]:
        import json

        meta = {
            "epoch": self.epoch,
            "session": str(self.session),
            "n_axes": self.n_axes,
            "ticks_run": self.ticks_run,
            "diverged": self.diverged,
            "stopped_early": self.stopped_early,
            "counts": self.counts,
            "rejected": self.rejected,
            "plant_counters": self.plant_counters,
        }
        arrays: dict[str, Any] = {"meta": np.array(json.dumps(meta))}
        for name in (
            "lateness", "work", "t_state", "x", "xi", "y", "r", "u", "ui", "theta",
            "in_use_answer", "in_use_seq", "braking", "clamped", "arrivals",
        ):  # fmt: skip
            arrays[name] = getattr(self, name)
        return arrays

    @classmethod
    def from_arrays(cls, arrays: Any) -> PlantRecord:
        import json

        meta = json.loads(str(arrays["meta"]))
        kw = {name: np.asarray(arrays[name]) for name in arrays.files if name != "meta"}
        return cls(
            epoch=float(meta["epoch"]),
            session=int(meta["session"]),
            n_axes=int(meta["n_axes"]),
            ticks_run=int(meta["ticks_run"]),
            diverged=bool(meta["diverged"]),
            stopped_early=bool(meta["stopped_early"]),
            counts={k: int(v) for k, v in meta["counts"].items()},
            rejected={k: int(v) for k, v in meta["rejected"].items()},
            plant_counters={k: int(v) for k, v in meta.get("plant_counters", {}).items()},
            **kw,
        )


class PlantNode:
    """The plant's side of the loop, bound to a socket.

    Parameters
    ----------
    cfg : Config
    sock : socket.socket
        Non-blocking UDP socket the plant sends from and receives on.
    controller : tuple
        Where state packets go (the controller, or the relay in front of it).
    key : bytes or None
        Pre-shared HMAC key; None for an insecure link.
    session : int
        This run's session id.
    cipher : {"hmac", "aead"}
        Protocol version 2 or 3 (see :mod:`npcs.network.auth`).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        sock: socket.socket,
        controller: Address,
        key: bytes | None,
        session: int,
        cipher: str = "hmac",
    ) -> None:
        self.cfg = cfg
        self.sock = sock
        self.controller = controller
        self.session = session
        self.guard = PlantGuard(
            key,
            session=session,
            window=cfg.realtime.replay_window,
            max_rate_hz=2.0 / cfg.sim.time_step_s,  # the controller answers at most every state
            cipher=cipher,
        )
        self._buf = bytearray(MAX_DATAGRAM)
        self._view = memoryview(self._buf)
        self.n_ticks = cfg.n_ticks
        self.plant, self.ideal, reference = make_plants(cfg, self.n_ticks)
        self.n_axes = self.plant.n_axes
        ctl = cfg.controller
        dt = cfg.sim.time_step_s
        self.ref = ReferenceWindow(reference, dt, max(4096, 4 * (ctl.horizon + ctl.delay_margin)))
        self.comp = DelayCompensator.from_config(cfg, self.n_axes, brake_timeout_s=cfg.realtime.watchdog_s)
        self._inbox: list[tuple[ControlPacket, int, float]] = []
        self._last_sent = -1
        self._arrivals = np.full((2 * self.n_ticks + 1024, 4), np.nan)
        self._n_arrivals = 0
        self.counts: dict[str, int] = {
            "state_packets_sent": 0,
            "send_errors": 0,
            "control_packets_valid": 0,
            "arrival_log_overflow": 0,
            "status_dropped": 0,
            "kernel_drops": 0,
        }

    def warm_up(self) -> None:
        """Run the plant model, the compensator and the codec once on throwaway copies, so
        lazy initialisation and kernel compilation happen before tick 0, not in it; then
        freeze what is allocated so far out of the garbage collector's way. A real robot is
        never a throwaway: its simulated twin stands in for it."""
        cfg = self.cfg
        if cfg.plant.kind == "ur5_rtde":
            cfg = cfg.model_copy(update={"plant": cfg.plant.model_copy(update={"kind": "ur5"})})
        plant, ideal, _ = make_plants(cfg, 4)
        comp = DelayCompensator.from_config(
            self.cfg, self.n_axes, brake_timeout_s=self.cfg.realtime.watchdog_s
        )
        u = np.zeros(self.n_axes)
        for k in range(2):
            for p in (plant, ideal):
                y = p.measure(k)
                p.theta_at(k)
                _ = p.state
                p.step(k, comp.input_for(k, y[:, 1]) if p is plant else u)
        probe = PlantGuard(self.guard.key, session=1, cipher=self.guard.cipher)
        peer = ControllerGuard(self.guard.key, cipher=self.guard.cipher)
        connect(probe, peer, samples=np.zeros((self.n_axes, 4)))
        probe.open(peer.seal(ControlPacket(0, 0, np.zeros((self.n_axes, 2)))), 0.0)
        self._receive(1)  # the receive path, on whatever (nothing valid) waits before tick 0
        gc.collect()
        gc.freeze()

    # ------------------------------------------------------------------ receiving

    def _check(self, header: Header, pkt: Packet) -> str | None:
        """The plant's own checks on a control packet, before its number is recorded."""
        assert isinstance(pkt, ControlPacket)
        if pkt.values.shape[0] != self.n_axes:
            return "axes"
        if pkt.answer_tick > self._last_sent:
            return "future"
        return None

    def _accept(self, data: bytes | memoryview, t_arr: float) -> None:
        """Run every check on one datagram; a valid control packet goes to the inbox."""
        try:
            header, pkt = self.guard.open(data, t_arr, check=self._check)
        except WireError:
            return
        if isinstance(pkt, HelloPacket):
            return  # the guard took it: the state packets now echo its epoch
        self.counts["control_packets_valid"] += 1
        self._inbox.append((pkt, header.seq, t_arr))

    def _receive(self, limit: int, until: float | None = None) -> int:
        """Read and check at most ``limit`` datagrams, and none after ``until``; how many were read."""
        sock, buf, view = self.sock, self._buf, self._view
        for i in range(limit):
            try:
                n = sock.recv_into(buf)
            except (BlockingIOError, InterruptedError):
                return i
            except ConnectionRefusedError:
                continue
            self._accept(view[:n], now())
            if until is not None and now() >= until:
                return i + 1
        return limit

    # ------------------------------------------------------------------ the run

    def run(
        self,
        epoch: float,
        *,
        stop: StopFlag,
        link: SupervisorLink | None = None,
        on_status: Callable[[dict[str, Any]], None] | None = None,
    ) -> PlantRecord:
        """Tick from ``epoch`` until the configured duration, a stop request or divergence."""
        cfg = self.cfg
        run = _Run(self.n_ticks, self.n_axes, cfg.sim.time_step_s, cfg.realtime.late_tick_s)
        tick = PlantTick(
            self.plant,
            self.ideal,
            self.comp,
            self.ref,
            ideal_law(cfg, self.ref, self.n_axes),
            cfg.sim.divergence_m,
        )
        clock = TickClock(epoch, cfg.sim.time_step_s, spin_s=cfg.realtime.spin_s)
        rfds: list[Any] = [self.sock] if link is None else [self.sock, link]
        resting = [r for r in rfds if r is not self.sock]
        status_every = max(1, round(STATUS_EVERY_S / cfg.sim.time_step_s))

        def idle(timeout: float) -> None:
            ready, _, _ = select.select(rfds if run.budget > 0 else resting, [], [], timeout)
            for r in ready:
                if r is self.sock:
                    run.budget -= self._receive(run.budget, until=run.wake_until)
                elif link is not None:
                    for cmd in link.commands():
                        if cmd == "stop":
                            stop.request()
                    if link.eof:
                        rfds.remove(link)
                        resting.clear()

        gc.disable()
        try:
            for k in range(self.n_ticks):
                if stop:
                    break
                run.wake_until = clock.deadline(k) - cfg.realtime.spin_s
                run.budget = RECEIVE_BUDGET
                run.started(k, clock.wait(k, idle))
                t0 = now()
                if self._tick(k, tick, run):
                    break
                run.work[k] = now() - t0
                if k % status_every == 0 and (link is not None or on_status is not None):
                    self._status(k, run, link, on_status)
        finally:
            gc.enable()
        return self._record(epoch, run, stop, link)

    def _tick(self, k: int, tick: PlantTick, run: _Run) -> bool:
        """One tick: send the state, take what arrived, apply; True when the run diverged."""
        data = self.guard.seal(tick.sample(k))
        try:
            self.sock.sendto(data, self.controller)
            self.counts["state_packets_sent"] += 1
        except OSError:
            self.counts["send_errors"] += 1
        run.t_state[k] = now()
        self._last_sent = k
        # every valid control packet that came by now
        self._receive(TICK_DRAIN_LIMIT, until=now() + TICK_DRAIN_S)
        if self._inbox:
            for pkt, seq, t_arr in self._inbox:
                ok = tick.offer(pkt, k)
                if ok:
                    if run.in_use < 0:  # the loop closes: later brake trips are the watchdog's
                        run.trips_before_loop = self.comp.brake_trips
                    run.in_use = seq
                self._log_arrival(seq, t_arr, k, ok)
            self._inbox.clear()
        out = tick.apply(k)
        run.store(k, out, self.comp)
        run.ticks_run = k + 1
        run.diverged = out.diverged
        return out.diverged

    def _status(
        self,
        k: int,
        run: _Run,
        link: SupervisorLink | None,
        on_status: Callable[[dict[str, Any]], None] | None,
    ) -> None:
        comp = self.comp
        status = {
            "t": round(k * run.dt, 3),
            "tick": k,
            "ticks": run.n,
            "late": run.late,
            "missed": run.missed,
            "late_max_ms": round(run.recent_max * 1e3, 3),
            "braking": bool(comp.braking),
            "brake_trips": comp.brake_trips,
            "watchdog_trips": comp.brake_trips - run.trips_before_loop if run.trips_before_loop >= 0 else 0,
            "rejected": self.guard.rejected_total,
            "accepted": comp.accepted,
        }
        run.recent_max = 0.0
        if link is not None:
            link.status(status)
        if on_status is not None:
            on_status(status)

    def _record(self, epoch: float, run: _Run, stop: StopFlag, link: SupervisorLink | None) -> PlantRecord:
        comp, guard, sock = self.comp, self.guard, self.sock
        if link is not None:
            self.counts["status_dropped"] = link.dropped
        self.counts["kernel_drops"] = kernel_drops(sock)
        self.counts["epochs_adopted"] = guard.epochs_adopted
        self.counts.update(
            {
                "late_ticks": run.late,
                "missed_ticks": run.missed,
                **comp.counts(),
                "control_packets_accepted": comp.accepted,
            }
        )
        plant_counters = {k: int(v) for k, v in self.plant.counters().items()}
        plant_counters.update({"ideal_" + k: int(v) for k, v in self.ideal.counters().items()})
        m = run.ticks_run
        return PlantRecord(
            epoch=epoch,
            session=self.session,
            n_axes=self.n_axes,
            ticks_run=m,
            diverged=run.diverged,
            stopped_early=bool(stop) and not run.diverged and m < run.n,
            **run.arrays(m),
            arrivals=self._arrivals[: self._n_arrivals].copy(),
            counts=dict(self.counts),
            rejected=dict(guard.rejected),
            plant_counters=plant_counters,
        )

    def _log_arrival(self, seq: int, t_arr: float, tick: int, accepted: bool) -> None:
        i = self._n_arrivals
        if i >= self._arrivals.shape[0]:
            self.counts["arrival_log_overflow"] += 1
            return
        self._arrivals[i] = (seq, t_arr, tick, 1.0 if accepted else 0.0)
        self._n_arrivals = i + 1


class _Run:
    """One run's record as it is written, tick by tick, and its timing counters."""

    def __init__(self, n: int, na: int, dt: float, late_threshold: float) -> None:
        self.n, self.dt, self.late_threshold = n, dt, late_threshold
        self.lateness = np.full(n, np.nan)
        self.work = np.full(n, np.nan)
        self.t_state = np.full(n, np.nan)
        self.x = np.full((n, na, 2), np.nan)
        self.xi = np.full((n, na, 2), np.nan)
        self.y = np.full((n, na, 2), np.nan)
        self.r = np.full((n, na), np.nan)
        self.u = np.full((n, na), np.nan)
        self.ui = np.full((n, na), np.nan)
        self.theta = np.full((n, na, 3), np.nan)
        self.in_use_answer = np.full(n, -1.0)
        self.in_use_seq = np.full(n, -1.0)
        self.braking = np.zeros(n, dtype=bool)
        self.clamped = np.zeros(n, dtype=bool)
        self.in_use = -1
        self.trips_before_loop = -1
        self.diverged = False
        self.ticks_run = 0
        self.late = 0
        self.missed = 0
        self.recent_max = 0.0
        self.wake_until = 0.0
        self.budget = RECEIVE_BUDGET

    def started(self, k: int, lateness: float) -> None:
        self.lateness[k] = lateness
        if lateness > self.late_threshold:
            self.late += 1
        if lateness >= self.dt:
            self.missed += 1
        if lateness > self.recent_max:
            self.recent_max = lateness

    def store(self, k: int, out: TickOutcome, comp: DelayCompensator) -> None:
        self.x[k] = out.x
        self.xi[k] = out.xi
        self.y[k] = out.y
        self.r[k] = out.r
        self.u[k] = out.u
        self.ui[k] = out.ui
        self.theta[k] = out.theta
        self.in_use_answer[k] = comp.in_use_answer
        self.in_use_seq[k] = self.in_use
        self.braking[k] = comp.braking
        self.clamped[k] = comp.clamped

    def arrays(self, m: int) -> dict[str, Any]:
        names = ("lateness", "work", "t_state", "x", "xi", "y", "r", "u", "ui", "theta")
        out: dict[str, Any] = {name: getattr(self, name)[:m] for name in names}
        for name in ("in_use_answer", "in_use_seq", "braking", "clamped"):
            out[name] = getattr(self, name)[:m]
        return out


def brake_episodes(braking: NDArray[np.bool_], dt: float) -> list[tuple[float, float | None]]:
    """Start and end times [s] of each stretch of braking ticks (end None if still braking)."""
    b = np.asarray(braking, dtype=bool)
    if b.size == 0:
        return []
    d = np.diff(np.concatenate([[False], b, [False]]).astype(np.int8))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    out: list[tuple[float, float | None]] = []
    for s, e in zip(starts, ends, strict=True):
        out.append((float(s * dt), None if e >= b.size else float(e * dt)))
    return out
