"""The offline discrete-event runner.

Time is simulated; the order of events is fixed by ``(time, priority, sequence number)``.
At every tick ``k`` (time ``k T``) the plant

1. samples its sensor and sends a state packet into the feedback channel (priority 0);
2. every packet arrival due at or before that time is handled (priority 1): a state packet
   reaching the controller is answered at once, and the control packet enters the forward
   channel; a control packet reaching the plant waits in its inbox;
3. the plant takes the packets from its inbox into the delay compensator and holds the
   compensator's input over the tick (priority 2).

So a zero-delay network gives exactly the local loop. The ideal twin runs alongside on the
same parameter schedule and the same noise samples with ``u = -K (y - r)`` and no network.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import Config, ConfigError
from ..control.compensator import DelayCompensator
from ..control.unit import ControlUnit
from ..network.channel import make_channels
from ..network.wire import (
    FLAG_BRAKING,
    FLAG_CLAMPED,
    TAG_SIZE,
    ControlPacket,
    StatePacket,
    decode,
    encode,
)
from ..plants import make_plants
from ..reference import ReferenceTable
from .metrics import compute_metrics, trace_columns

__all__ = ["RunResult", "simulate", "make_compensator"]

FloatArray = NDArray[np.float64]

_STATE_ARRIVAL = 0
_CONTROL_ARRIVAL = 1


@dataclass
class RunResult:
    """A finished run: its metrics, its per-tick trace (column -> array) and its config."""

    config: Config
    metrics: dict[str, Any]
    trace: dict[str, FloatArray] = field(repr=False)


def make_compensator(cfg: Config, n_axes: int, *, brake_timeout_s: float | None = None) -> DelayCompensator:
    timeout = cfg.compensator.brake_timeout_s if brake_timeout_s is None else brake_timeout_s
    return DelayCompensator(
        n_axes,
        accel_limit=cfg.plant.accel_limit_mps2,
        brake_timeout_ticks=None if timeout is None else math.ceil(timeout / cfg.sim.time_step_s),
        brake_gain=cfg.compensator.brake_gain_per_s,
    )


def simulate(cfg: Config, *, progress: Callable[[int, int], None] | None = None) -> RunResult:
    """Run ``cfg`` offline; deterministic for a given config (seed included).

    Parameters
    ----------
    progress : callable(done_ticks, total_ticks), optional
        Called about every simulated second.
    """
    engine = cfg.sim.engine
    if engine != "objects":
        from .fast import fast_supported, simulate_fast

        if fast_supported(cfg):
            return simulate_fast(cfg)
        if engine == "compiled":
            raise ConfigError(f"sim.engine: 'compiled' does not cover plant.kind {cfg.plant.kind!r}")
    wall0 = time.perf_counter()
    dt = cfg.sim.time_step_s
    n_ticks = cfg.n_ticks
    plant, ideal, reference = make_plants(cfg, n_ticks)
    n_axes = plant.n_axes
    ctl = cfg.controller
    ref_table = ReferenceTable(reference, dt, n_ticks + ctl.horizon + ctl.delay_margin + 2)
    unit = ControlUnit(ctl, time_step=dt, reference=ref_table)
    comp = make_compensator(cfg, n_axes)
    fwd, fb = make_channels(cfg)
    gain = unit.gain
    limit = cfg.plant.accel_limit_mps2
    ref = ref_table.table
    columns = trace_columns(n_axes)
    rows = np.full((n_ticks, len(columns)), np.nan)
    heap: list[tuple[float, int, int, int, bytes, float]] = []
    counter = itertools.count()
    inbox: list[tuple[bytes, float, float]] = []
    y2_prev = np.zeros(n_axes)
    u_prev = np.zeros(n_axes)
    control_bytes = 0
    fwd_delay_in_use = math.nan
    state_delivered = 0
    control_delivered = 0
    diverged = False
    divergence = cfg.sim.divergence_m
    ticks_run = 0
    report_every = max(1, round(1.0 / dt))
    push = heapq.heappush
    pop = heapq.heappop
    flags = 0

    for k in range(n_ticks):
        t = k * dt
        # 1. sample and send the state
        y = plant.measure(k)
        samples = np.empty((n_axes, 4))
        samples[:, 0:2] = y
        samples[:, 2] = y2_prev
        samples[:, 3] = u_prev
        sp = StatePacket(k, samples, comp.in_use_answer, comp.in_use_arrival, flags)
        data = encode(sp, seq=k)
        arrival = fb.transmit(t, len(data) + TAG_SIZE)
        fb_delay = math.nan
        if arrival is not None:
            fb_delay = arrival - t
            push(heap, (arrival, 1, next(counter), _STATE_ARRIVAL, data, t))
        # 2. everything that arrives by now
        while heap and heap[0][0] <= t:
            t_ev, _, _, kind, payload, t_sent = pop(heap)
            if kind == _STATE_ARRIVAL:
                state_delivered += 1
                _, spkt = decode(payload)
                assert isinstance(spkt, StatePacket)
                cp = unit.on_state(spkt)
                if cp is not None:
                    out = encode(cp, seq=unit.packets_sent)
                    size = len(out) + TAG_SIZE
                    control_bytes += size
                    arr = fwd.transmit(t_ev, size)
                    if arr is not None:
                        push(heap, (arr, 1, next(counter), _CONTROL_ARRIVAL, out, t_ev))
            else:
                control_delivered += 1
                inbox.append((payload, t_sent, t_ev))
        # 3. apply
        if inbox:
            for payload, t_sent, t_arr in inbox:
                _, cpkt = decode(payload)
                assert isinstance(cpkt, ControlPacket)
                if comp.receive(cpkt, k):
                    fwd_delay_in_use = t_arr - t_sent
            inbox.clear()
        u = comp.input_for(k, y[:, 1])
        flags = (FLAG_BRAKING if comp.braking else 0) | (FLAG_CLAMPED if comp.clamped else 0)
        x = plant.state
        xi = ideal.state
        yi = ideal.measure(k)
        ui = -((yi[:, 0] - ref[:, k, 0]) * gain[0] + (yi[:, 1] - ref[:, k, 1]) * gain[1])
        np.clip(ui, -limit, limit, out=ui)
        _record(
            rows[k],
            t,
            x,
            xi,
            y,
            ref[:, k, 0],
            u,
            ui,
            plant.theta_at(k),
            unit,
            fb_delay,
            fwd_delay_in_use,
            comp.in_use_answer,
        )
        plant.step(k, u)
        ideal.step(k, ui)
        y2_prev = y[:, 1].copy()
        # a plant with limits may apply its brake instead of u; it reports what it applied
        u_prev = plant.applied
        if plant.braking:
            flags |= FLAG_BRAKING
        ticks_run = k + 1
        if not np.abs(x[:, 0] - xi[:, 0]).max() <= divergence:  # NaN counts as diverged
            diverged = True
            break
        if progress is not None and k % report_every == 0:
            progress(k, n_ticks)
    if progress is not None:
        progress(ticks_run, n_ticks)

    trace = {name: rows[:ticks_run, i] for i, name in enumerate(columns)}
    counts = {
        "state_packets_sent": fb.sent,
        "state_packets_delivered": state_delivered,
        "control_packets_sent": fwd.sent,
        "control_packets_delivered": control_delivered,
        "control_bytes": control_bytes,
        "stale_packets": comp.stale,
        "old_states": unit.old_states,
        "hold_ticks": comp.hold_ticks,
        "early_ticks": comp.early_ticks,
        "empty_ticks": comp.empty_ticks,
        "brake_ticks": comp.brake_ticks,
        "brake_trips": comp.brake_trips,
        "clamped_ticks": comp.clamps,
        "horizon_overruns": unit.horizon_overruns,
        "unanswered_states": unit.unanswered_states,
        "nonfinite_plans": unit.nonfinite_plans,
        "nonfinite_inputs": comp.nonfinite_inputs,
    }
    for prefix, p in (("", plant), ("ideal_", ideal)):
        counts.update({prefix + key: v for key, v in p.counters().items()})
    metrics = compute_metrics(
        cfg,
        trace,
        n_axes=n_axes,
        ticks_run=ticks_run,
        diverged=diverged,
        rtt_samples_ticks=unit.rtt_samples,
        lqr_gain=gain,
        counts=counts,
        wall_time_s=time.perf_counter() - wall0,
    )
    return RunResult(cfg, metrics, trace)


def _record(
    row: FloatArray,
    t: float,
    x: FloatArray,
    xi: FloatArray,
    y: FloatArray,
    r: FloatArray,
    u: FloatArray,
    ui: FloatArray,
    theta: FloatArray,
    unit: ControlUnit,
    fb_delay: float,
    fwd_delay: float,
    in_use: int,
) -> None:
    n = x.shape[0]
    row[0] = t
    if n == 1:
        row[1:19] = (
            x[0, 0], x[0, 1], xi[0, 0], xi[0, 1], y[0, 0], y[0, 1], r[0], u[0], ui[0],
            theta[0, 0], theta[0, 1], theta[0, 2],
            unit.theta[0, 0], unit.theta[0, 1], unit.theta[0, 2],
            unit.rtt_s, fwd_delay, fb_delay,
        )  # fmt: skip
        row[19] = in_use
        return
    per_axis = np.concatenate(
        [x, xi, y, r[:, None], u[:, None], ui[:, None], theta, unit.theta], axis=1
    )  # (n, 15)
    row[1 : 1 + 15 * n] = per_axis.T.reshape(-1)
    row[1 + 15 * n : 5 + 15 * n] = (unit.rtt_s, fwd_delay, fb_delay, in_use)
