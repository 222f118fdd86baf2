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
from ..network.wire import TAG_SIZE, ControlPacket, StatePacket, decode, encode
from ..plants import make_plants
from ..result import RunResult
from ..rules import EventHeap, PlantSide, ideal_inputs
from .parts import CHUNK_TICKS, RunParts, TraceRequest, build_parts, finish_metrics, refuse_hardware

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
    dt = cfg.sim.time_step_s
    n_ticks = cfg.n_ticks
    plant, ideal, reference = make_plants(cfg, n_ticks)
    parts = build_parts(cfg, reference, plant.n_axes, trace or TraceRequest())
    na = plant.n_axes
    unit, comp, fb, acc, ref = parts.unit, parts.comp, parts.feedback, parts.metrics, parts.reference
    side = PlantSide(na)
    heap, flight = EventHeap(1024), _Flight()
    inbox: list[tuple[bytes, float, float]] = []
    tally = [0, 0, 0]  # state packets delivered, control packets delivered, control bytes
    ncols = acc.ncols
    rows = np.full((CHUNK_TICKS, ncols), np.nan)
    fwd_in_use = math.nan
    diverged = False
    ticks_run = 0
    report_every = max(1, round(1.0 / dt))
    try:
        for k in range(n_ticks):
            t = k * dt
            # 1. sample and send the state
            y = plant.measure(k)
            sp = StatePacket(k, side.samples(y), comp.in_use_answer, comp.in_use_arrival, side.flags)
            data = encode(sp, seq=k)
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
                if comp.receive(cpkt, k):
                    fwd_in_use = t_arr - t_sent
            inbox.clear()
            u = comp.input_for(k, y[:, 1])
            x, xi = plant.state, ideal.state
            ref_k = ref.at_ticks(k, k + 1)[:, 0, :]
            ui = ideal_inputs(ideal.measure(k), ref_k, unit.gain, cfg.plant.accel_limit_mps2)
            row = rows[k % CHUNK_TICKS]
            _record(row, t, x, xi, y, ref_k[:, 0], u, ui, plant.theta_at(k), np.asarray(unit.theta))
            row[ncols - 4 :] = (unit.rtt_s, fwd_in_use, fb_delay, comp.in_use_answer)
            acc.add_rows(row[None, :])
            plant.step(k, u)
            ideal.step(k, ui)
            # a plant with limits may apply its brake instead of u; it reports what it applied
            side.applied(comp, y, plant.applied, bool(plant.braking))
            ticks_run = k + 1
            if ticks_run % CHUNK_TICKS == 0:
                parts.sink.add(rows)
            if not np.abs(x[:, 0] - xi[:, 0]).max() <= cfg.sim.divergence_m:  # NaN counts as diverged
                diverged = True
                break
            if progress is not None and k % report_every == 0:
                progress(k, n_ticks)
    finally:
        plant.close()
        ideal.close()
    parts.sink.add(rows[: ticks_run % CHUNK_TICKS])
    parts.sink.close()
    if progress is not None:
        progress(ticks_run, n_ticks)
    counters = {key: int(v) for key, v in plant.counters().items()}
    counters.update({"ideal_" + key: int(v) for key, v in ideal.counters().items()})
    metrics = finish_metrics(
        parts,
        ticks_run=ticks_run,
        diverged=diverged,
        state_delivered=tally[0],
        control_delivered=tally[1],
        control_bytes=tally[2],
        wall_time_s=time.perf_counter() - wall0,
        plant_counters=counters,
    )
    return RunResult(cfg, metrics, parts.sink.trace())


def _record(row: np.ndarray, t: float, x: np.ndarray, xi: np.ndarray, y: np.ndarray, r: np.ndarray,
            u: np.ndarray, ui: np.ndarray, theta: np.ndarray, theta_hat: np.ndarray) -> None:  # fmt: skip
    """The per-axis part of a trace row (columns of :func:`npcs.metrics.trace_columns`)."""
    n = x.shape[0]
    row[0] = t
    per_axis = np.concatenate([x, xi, y, r[:, None], u[:, None], ui[:, None], theta, theta_hat], axis=1)
    row[1 : 1 + 15 * n] = per_axis.T.reshape(-1)
