"""The object engine: the offline discrete-event run of any plant, one Python tick at a time.

Time is simulated; the order of events is fixed by ``(time, priority, sequence number)``.
At every tick ``k`` (time ``k T``) the plant

1. samples its sensor and sends a state packet into the feedback channel (priority 0);
2. every packet arrival due at or before that time is handled (priority 1): a state packet
   reaching the controller is answered at once, and the control packet enters the forward
   channel; a control packet reaching the plant waits in its inbox;
3. the plant takes the packets from its inbox into the delay compensator and holds the
   compensator's input over the tick (priority 2).

So a zero-delay network gives exactly the local loop. Packets travel as the bytes the
real-time nodes send (the wire codec, with the tag's length counted). Every step is a rule of
:mod:`npcs.rules`; the compiled engine runs the same rules in the same order, and the tests
hold the two to the same trace, bit for bit.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from ..config import Config
from ..control.unit import ideal_law
from ..loop import PlantTick, TickOutcome
from ..network.wire import TAG_SIZE, ControlPacket, StatePacket, decode, encode
from ..plants import make_plants
from ..result import RunResult
from ..rules import EventHeap
from .parts import (
    CHUNK_TICKS,
    RunParts,
    TraceRequest,
    build_parts,
    finish_metrics,
    refuse_hardware,
    twin_counters,
)

__all__ = ["simulate_objects"]

_STATE, _CONTROL = 0, 1


class _Flight:
    """The object engine's packets in flight: their bytes, by heap index."""

    def __init__(self) -> None:
        self.payloads: dict[int, bytes] = {}
        self._next = 0

    def put(self, data: bytes) -> int:
        i = self._next
        self._next += 1
        self.payloads[i] = data
        return i

    def take(self, i: int) -> bytes:
        return self.payloads.pop(i)


def _deliver(
    parts: RunParts, heap: EventHeap, flight: _Flight, t: float, inbox: list, tally: list[int]
) -> None:
    """Every arrival due by ``t``: state packets answered, control packets to the inbox."""
    unit, fwd = parts.unit, parts.forward
    while heap.size and heap.top_time() <= t:
        t_ev, kind, idx, t_sent = heap.pop()
        data = flight.take(idx)
        if kind == _STATE:
            tally[0] += 1
            _, spkt = decode(data)
            assert isinstance(spkt, StatePacket)
            cp = unit.on_state(spkt)
            if cp is None:
                continue
            out = encode(cp, seq=unit.packets_sent)
            size = len(out) + TAG_SIZE
            tally[2] += size
            arr = fwd.transmit(t_ev, size)
            if arr is not None:
                heap.push(arr, 1, _CONTROL, flight.put(out), t_ev)
        else:
            tally[1] += 1
            inbox.append((data, t_sent, t_ev))


def simulate_objects(
    cfg: Config, *, trace: TraceRequest | None = None, progress: Callable[[int, int], None] | None = None
) -> RunResult:
    """Run ``cfg`` on the object engine (any plant); deterministic for a given config."""
    refuse_hardware(cfg)
    wall0 = time.perf_counter()
    plant, ideal, reference = make_plants(cfg, cfg.n_ticks)
    parts = build_parts(cfg, reference, plant.n_axes, trace or TraceRequest())
    tick = PlantTick(
        plant, ideal, parts.comp, parts.reference, ideal_law(cfg, parts.reference, plant.n_axes),
        cfg.sim.divergence_m,
    )  # fmt: skip
    try:
        ticks_run, diverged, tally = _run(cfg, parts, tick, progress)
    finally:
        plant.close()
        ideal.close()
    metrics = finish_metrics(
        parts,
        ticks_run=ticks_run,
        diverged=diverged,
        state_delivered=tally[0],
        control_delivered=tally[1],
        control_bytes=tally[2],
        wall_time_s=time.perf_counter() - wall0,
        plant_counters=twin_counters(plant, ideal),
    )
    return RunResult(cfg, metrics, parts.sink.trace())


def _run(
    cfg: Config, parts: RunParts, tick: PlantTick, progress: Callable[[int, int], None] | None
) -> tuple[int, bool, list[int]]:
    """The ticks, in order: (ticks run, diverged, [state delivered, control delivered, control bytes])."""
    dt, n_ticks = cfg.sim.time_step_s, cfg.n_ticks
    unit, fb, acc = parts.unit, parts.feedback, parts.metrics
    heap, flight = EventHeap(1024), _Flight()
    inbox: list[tuple[bytes, float, float]] = []
    tally = [0, 0, 0]
    ncols = acc.ncols
    rows = np.full((CHUNK_TICKS, ncols), np.nan)
    fwd_in_use = math.nan
    diverged = False
    ticks_run = 0
    report_every = max(1, round(1.0 / dt))
    for k in range(n_ticks):
        t = k * dt
        # 1. sample and send the state
        data = encode(tick.sample(k), seq=k)
        arrival = fb.transmit(t, len(data) + TAG_SIZE)
        fb_delay = math.nan
        if arrival is not None:
            fb_delay = arrival - t
            heap.push(arrival, 1, _STATE, flight.put(data), t)
        # 2. everything that arrives by now
        _deliver(parts, heap, flight, t, inbox, tally)
        # 3. apply
        for payload, t_sent, t_arr in inbox:
            _, cpkt = decode(payload)
            assert isinstance(cpkt, ControlPacket)
            if tick.offer(cpkt, k):
                fwd_in_use = t_arr - t_sent
        inbox.clear()
        out = tick.apply(k)
        row = rows[k % CHUNK_TICKS]
        _record(row, t, out, np.asarray(unit.theta))
        row[ncols - 4 :] = (unit.rtt_s, fwd_in_use, fb_delay, tick.comp.in_use_answer)
        acc.add_rows(row[None, :])
        ticks_run = k + 1
        if ticks_run % CHUNK_TICKS == 0:
            parts.sink.add(rows)
        if out.diverged:
            diverged = True
            break
        if progress is not None and k % report_every == 0:
            progress(k, n_ticks)
    parts.sink.add(rows[: ticks_run % CHUNK_TICKS])
    parts.sink.close()
    if progress is not None:
        progress(ticks_run, n_ticks)
    return ticks_run, diverged, tally


def _record(row: np.ndarray, t: float, out: TickOutcome, theta_hat: np.ndarray) -> None:
    """The per-axis part of a trace row (columns of :func:`npcs.metrics.trace_columns`)."""
    n = out.x.shape[0]
    row[0] = t
    per_axis = np.concatenate(
        [out.x, out.xi, out.y, out.r[:, None], out.u[:, None], out.ui[:, None], out.theta, theta_hat], axis=1
    )
    row[1 : 1 + 15 * n] = per_axis.T.reshape(-1)
