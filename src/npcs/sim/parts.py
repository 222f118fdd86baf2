"""What both offline engines build a run from, and how they finish it: one place for each.

The object engine (:mod:`npcs.sim.objects`) and the compiled engine (:mod:`npcs.sim.compiled`)
are drivers of the same rules (:mod:`npcs.rules`); they get their channels, control unit,
compensator, reference, metric accumulator and trace sink here, and turn their counters into
:class:`~npcs.metrics.Metrics` here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config, ConfigError
from ..control.compensator import DelayCompensator
from ..control.unit import ControlUnit
from ..metrics import Metrics, build_metrics, trace_columns
from ..model import NOMINAL_THETA
from ..network.channel import Channel, make_channels
from ..plants import HARDWARE_KINDS, Plant
from ..reference import Reference
from ..result import TraceSink
from ..rules import MetricsCore, ReferenceWindow

__all__ = ["RunParts", "TraceRequest", "build_parts", "finish_metrics", "refuse_hardware", "CHUNK_TICKS"]

CHUNK_TICKS = 4096
"""Ticks a driver runs, records and flushes at a time."""


@dataclass(frozen=True)
class TraceRequest:
    """What to do with a run's trace: keep it in memory, stream it to a Parquet file, keep one
    row in ``every``."""

    keep: bool = True
    path: str | Path | None = None
    every: int = 1


@dataclass
class RunParts:
    """The rules of one run, built from its config."""

    cfg: Config
    n_axes: int
    reference: ReferenceWindow
    unit: ControlUnit
    comp: DelayCompensator
    forward: Channel
    feedback: Channel
    metrics: MetricsCore
    sink: TraceSink


def refuse_hardware(cfg: Config) -> None:
    """The offline runner is unpaced: it must never drive a real machine."""
    if cfg.plant.kind in HARDWARE_KINDS:
        raise ConfigError(
            f"plant.kind: {cfg.plant.kind!r} drives a real robot, and the offline runner is not paced; "
            "run it with npcs realtime (a dry run: see docs/ur_robot.md)"
        )


def build_parts(cfg: Config, reference: Reference, n_axes: int, trace: TraceRequest) -> RunParts:
    dt = cfg.sim.time_step_s
    ctl = cfg.controller
    window = ReferenceWindow(reference, dt, max(4 * (ctl.horizon + ctl.delay_margin), CHUNK_TICKS))
    unit = ControlUnit.from_config(cfg, reference=window)
    forward, feedback = make_channels(cfg)
    acc = MetricsCore(
        n_axes,
        time_step=dt,
        n_ticks=cfg.n_ticks,
        eval_start=cfg.sim.eval_start_s,
        accel_limit=cfg.plant.accel_limit_mps2,
        nominal=NOMINAL_THETA,
    )
    sink = TraceSink(trace_columns(n_axes), keep=trace.keep, path=trace.path, every=trace.every)
    return RunParts(
        cfg, n_axes, window, unit, DelayCompensator.from_config(cfg, n_axes), forward, feedback, acc, sink
    )


def twin_counters(plant: Plant, ideal: Plant) -> dict[str, int]:
    """The plant's event counters and its ideal twin's (prefixed ``ideal_``), for the metrics."""
    counters = {key: int(v) for key, v in plant.counters().items()}
    counters.update({"ideal_" + key: int(v) for key, v in ideal.counters().items()})
    return counters


def finish_metrics(
    parts: RunParts,
    *,
    ticks_run: int,
    diverged: bool,
    state_delivered: int,
    control_delivered: int,
    control_bytes: int,
    wall_time_s: float,
    plant_counters: dict[str, int] | None = None,
) -> Metrics:
    unit, comp = parts.unit, parts.comp
    counts: dict[str, Any] = {
        "state_packets_sent": parts.feedback.sent,
        "state_packets_delivered": state_delivered,
        "control_packets_sent": parts.forward.sent,
        "control_packets_delivered": control_delivered,
        "control_bytes": control_bytes,
        **comp.counts(),
        **unit.counts(),
    }
    compute = (
        (unit.compute_percentile(50.0), unit.compute_percentile(99.0)) if unit.n_compute else (None, None)
    )
    p95 = unit.rtt_percentile(95.0) if unit.n_rtt else None
    return build_metrics(
        parts.metrics.sums(),
        n_axes=parts.n_axes,
        time_step=parts.cfg.sim.time_step_s,
        ticks_run=ticks_run,
        diverged=diverged,
        counts=counts,
        rtt=(unit.n_rtt, float(unit.rtt_sum), None if p95 is None or math.isnan(p95) else p95),
        lqr_gain=np.asarray(unit.gain),
        wall_time_s=wall_time_s,
        plant_counters=plant_counters,
        compute_s=compute,
    )
