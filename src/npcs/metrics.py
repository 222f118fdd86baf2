"""Metrics of a run, defined once: RSS against the ideal, tracking, RTT, counts, stability.

Every runner (the offline engines, the real-time nodes, the testbed) feeds its per-tick trace
rows to the compiled accumulator (:class:`npcs.rules.MetricsCore`) and its counters to
:func:`build_metrics`, which returns a :class:`Metrics`: a typed record of every key of
``npcs simulate --json``, readable as a mapping (``m["rss"]``) for JSON and tables.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "AXIS_NAMES",
    "PER_AXIS",
    "SHARED",
    "COUNT_KEYS",
    "TIMING_KEYS",
    "Metrics",
    "trace_columns",
    "build_metrics",
    "metrics_from_trace",
    "instability",
    "GROWTH_WINDOWS",
    "GROWTH_FACTOR",
    "GROWTH_FIT_R2",
    "GROWTH_FLOOR_M",
    "SATURATED_FRACTION",
    "SATURATED_SWITCHES",
]

FloatArray = NDArray[np.float64]

AXIS_NAMES = ("x", "y", "z", "a", "b", "c")
PER_AXIS = (
    "x1", "x2", "x1_ideal", "x2_ideal", "y1", "y2", "r", "u", "u_ideal",
    "theta1", "theta2", "theta3", "theta_hat1", "theta_hat2", "theta_hat3",
)  # fmt: skip
SHARED = ("rtt_estimate", "forward_delay", "feedback_delay", "packet_in_use")

COUNT_KEYS = (
    "state_packets_sent",
    "state_packets_delivered",
    "control_packets_sent",
    "control_packets_delivered",
    "control_bytes",
    "stale_packets",
    "old_states",
    "hold_ticks",
    "early_ticks",
    "empty_ticks",
    "brake_ticks",
    "brake_trips",
    "clamped_ticks",
    "horizon_overruns",
    "unanswered_states",
    "nonfinite_plans",
    "nonfinite_inputs",
    "mpc_infeasible",
    "mpc_overruns",
)
"""The counters every runner reports (None where a runner cannot know one)."""

TIMING_KEYS = ("wall_time_s", "controller_compute_p50_s", "controller_compute_p99_s")
"""Metrics measured on the machine's clock: the only ones a run with the same config and seed
does not repeat."""

GROWTH_WINDOWS = 8
"""The evaluation interval is cut into this many equal windows for the growth test."""
GROWTH_FACTOR = 10.0
"""Growing: a straight line fitted to the logarithm of the windows' RMS error to the ideal
(an exponential) rises by at least this factor over the evaluation interval, ..."""
GROWTH_FIT_R2 = 0.9
"""... and explains at least this share of the log RMS's variance (a steady exponential, as
an unstable linear mode grows, not a burst of loss late in the run), ..."""
GROWTH_FLOOR_M = 1e-6
"""...and the last window's RMS error is at least this [m] (far above rounding, far below
any tracking error that matters), so a perfect loop's rounding noise is never 'growing'."""
SATURATED_FRACTION = 0.05
"""Saturated oscillation: in the last quarter of the evaluation interval the networked
plant's input sits at the acceleration limit in at least this fraction of the ticks, ..."""
SATURATED_SWITCHES = 4
"""... switching between the two limits at least this many times, while the ideal loop's
input sits there in at most a fifth as many ticks (so a reference that simply asks for more
than the limit, which saturates the ideal as well, is not an instability)."""


def trace_columns(n_axes: int) -> list[str]:
    """Column names of the per-tick trace; with several axes, per-axis columns get ``_x`` etc."""
    if n_axes == 1:
        return ["t", *PER_AXIS, *SHARED]
    return ["t", *(f"{q}_{AXIS_NAMES[i]}" for q in PER_AXIS for i in range(n_axes)), *SHARED]


def _finite(v: float | None) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


@dataclass(frozen=True)
class Metrics(Mapping[str, Any]):
    """Every metric of a run. Keys as in ``npcs simulate --json``; None where not defined
    (no tick in the evaluation interval, a count a runner cannot know)."""

    rss: float | None
    """Mean over t >= eval start of the squared position distance to the ideal [m^2]."""
    diverged: bool
    unstable: bool
    unstable_reason: str | None
    max_abs_error_m: float | None
    lqr_gain: list[float]
    mean_rtt_s: float | None
    p95_rtt_s: float | None
    rtt_samples: int
    mean_forward_delay_s: float | None
    mean_feedback_delay_s: float | None
    state_packets_sent: int | None
    state_packets_delivered: int | None
    control_packets_sent: int | None
    control_packets_delivered: int | None
    control_bytes: int | None
    stale_packets: int | None
    old_states: int | None
    hold_ticks: int | None
    early_ticks: int | None
    empty_ticks: int | None
    brake_ticks: int | None
    brake_trips: int | None
    clamped_ticks: int | None
    horizon_overruns: int | None
    unanswered_states: int | None
    nonfinite_plans: int | None
    nonfinite_inputs: int | None
    mpc_infeasible: int | None
    """MPC solves that failed (infeasible, unbounded, iteration cap, limits broken) and sent the
    braking sequence; 0 for the LQR."""
    mpc_overruns: int | None
    """MPC solves past controller.mpc.time_budget_s that sent the braking sequence."""
    controller_bytes_per_s: float | None
    theta_rms_error: list[float | None]
    theta_nominal_rms_error: list[float | None]
    n_axes: int
    sim_time_s: float
    wall_time_s: float
    rss_axes: list[float | None] | None
    max_abs_error_axes_m: list[float | None] | None
    rms_error_m: float | None
    reference_rms_error_m: float | None
    """RMS over t >= eval start of the distance of the true position to the reference [m]."""
    ideal_reference_rms_error_m: float | None
    reference_max_error_m: float | None
    """Its maximum over the same ticks [m]."""
    ideal_reference_max_error_m: float | None
    controller_compute_p50_s: float | None
    """Median time the controller took per answered state packet [s] (wall clock; offline the
    control unit's own time, on a real-time controller from receipt to send). Not repeatable."""
    controller_compute_p99_s: float | None
    plant_counters: dict[str, int] = field(default_factory=dict)
    """Counts the plant keeps itself (the arm's refused commands, ...), with ``ideal_`` twins."""
    extra: dict[str, Any] = field(default_factory=dict)
    """What a runner adds (real-time timing, rejections, the testbed's link figures)."""

    # ------------------------------------------------------------------ the mapping view

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name in ("plant_counters", "extra"):
                continue
            out[f.name] = getattr(self, f.name)
        out.update(self.plant_counters)
        out.update(self.extra)
        return out

    def __getitem__(self, key: str) -> Any:
        return self.as_dict()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.as_dict())

    def __len__(self) -> int:
        return len(self.as_dict())

    def with_extra(self, **extra: Any) -> Metrics:
        """A copy with more (or replaced) runner keys; a core key may be overridden too."""
        core = {f.name for f in fields(self)}
        over = {k: v for k, v in extra.items() if k in core}
        rest = {k: v for k, v in extra.items() if k not in core}
        import dataclasses

        return dataclasses.replace(self, **over, extra={**self.extra, **rest})


def _growth(sums: dict[str, Any]) -> float | None:
    """The fitted growth factor of the error when it counts as growing (see GROWTH_*)."""
    n = np.asarray(sums["win_n"], dtype=float)
    if (n == 0).any():
        return None
    rms = np.sqrt(np.asarray(sums["win_sq"]) / n)
    if rms[-1] < GROWTH_FLOOR_M or not (rms > 0).all():
        return None
    centre = np.asarray(sums["win_t"]) / n
    y = np.log(rms)
    slope, icpt = np.polyfit(centre, y, 1)
    resid = y - (slope * centre + icpt)
    total = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / total if total > 0 else 0.0
    span = float(sums["win_t"][-1] / n[-1] - sums["win_t"][0] / n[0]) * GROWTH_WINDOWS / (GROWTH_WINDOWS - 1)
    factor = float(np.exp(slope * span))
    return factor if factor >= GROWTH_FACTOR and r2 >= GROWTH_FIT_R2 else None


def instability(sums: dict[str, Any], *, diverged: bool, nonfinite: int) -> str | None:
    """Why the run counts as unstable, or None.

    Unstable means any of: it diverged (|x1 - x1_ideal| past ``sim.divergence_m``); a state or
    an input went non-finite (``nonfinite`` counts the plans and inputs the controller and the
    compensator refused as non-finite); the error to the ideal grew (see :data:`GROWTH_FACTOR`);
    or the loop is held in a limit cycle by the acceleration clamp (see
    :data:`SATURATED_FRACTION`). The last two catch unstable loops that stay below the
    divergence bound over the run's duration.
    """
    if diverged:
        return "diverged"
    if nonfinite or sums["nonfinite"]:
        return "non-finite"
    if sums["n_eval"] < 4 * GROWTH_WINDOWS or sums["n_eval"] < sums["n_eval_planned"]:
        return None
    if _growth(sums) is not None:
        return "growing"
    tail = sums["tail_n"]
    for at, ideal_at, switches in zip(
        sums["tail_at"], sums["tail_ideal_at"], sums["tail_switches"], strict=True
    ):
        frac = at / tail if tail else 0.0
        frac_ideal = ideal_at / tail if tail else 0.0
        if frac >= SATURATED_FRACTION and switches >= SATURATED_SWITCHES and frac_ideal <= frac / 5:
            return "saturated oscillation"
    return None


def build_metrics(
    sums: dict[str, Any],
    *,
    n_axes: int,
    time_step: float,
    ticks_run: int,
    diverged: bool,
    counts: Mapping[str, int | None],
    rtt: tuple[int, float, float | None],
    lqr_gain: ArrayLike,
    wall_time_s: float,
    plant_counters: Mapping[str, int] | None = None,
    compute_s: tuple[float | None, float | None] = (None, None),
) -> Metrics:
    """The metrics of a run from its accumulated sums (:meth:`npcs.rules.MetricsCore.sums`).

    Parameters
    ----------
    counts : mapping
        Every key of :data:`COUNT_KEYS` (None where unknown).
    rtt : (n_samples, sum [ticks], 95th percentile [ticks] or None)
        The controller's RTT samples.
    """
    n_eval = sums["n_eval"]
    ev = n_eval > 0
    nt = n_eval * n_axes
    sim_time = ticks_run * time_step
    n_rtt, rtt_sum, p95 = rtt[0], rtt[1], rtt[2]
    reason = instability(
        sums,
        diverged=diverged,
        nonfinite=int(counts.get("nonfinite_plans") or 0) + int(counts.get("nonfinite_inputs") or 0),
    )
    control_bytes = counts.get("control_bytes")
    c: dict[str, Any] = {k: (None if counts.get(k) is None else int(counts[k] or 0)) for k in COUNT_KEYS}
    return Metrics(
        rss=_finite(sums["sq"] / n_eval) if ev else None,
        diverged=bool(diverged),
        unstable=reason is not None,
        unstable_reason=reason,
        max_abs_error_m=_finite(sums["max_err"]) if ev else None,
        lqr_gain=[float(v) for v in np.ravel(lqr_gain)],
        mean_rtt_s=_finite(rtt_sum * time_step / n_rtt) if n_rtt else None,
        p95_rtt_s=_finite(p95 * time_step) if n_rtt and p95 is not None else None,
        rtt_samples=int(n_rtt),
        mean_forward_delay_s=_finite(sums["fwd"] / sums["n_fwd"]) if sums["n_fwd"] else None,
        mean_feedback_delay_s=_finite(sums["fb"] / sums["n_fb"]) if sums["n_fb"] else None,
        **c,
        controller_bytes_per_s=(control_bytes / sim_time if sim_time > 0 else 0.0)
        if control_bytes is not None
        else None,
        theta_rms_error=[_finite(math.sqrt(s / nt)) if ev else None for s in sums["theta_sq"]],
        theta_nominal_rms_error=[_finite(math.sqrt(s / nt)) if ev else None for s in sums["nominal_sq"]],
        n_axes=n_axes,
        sim_time_s=sim_time,
        wall_time_s=wall_time_s,
        rss_axes=[_finite(s / n_eval) for s in sums["sq_axes"]] if ev else None,
        max_abs_error_axes_m=[_finite(v) for v in sums["max_axes"]] if ev else None,
        rms_error_m=_finite(math.sqrt(sums["sq"] / n_eval)) if ev else None,
        reference_rms_error_m=_finite(math.sqrt(sums["ref_sq"] / n_eval)) if ev else None,
        ideal_reference_rms_error_m=_finite(math.sqrt(sums["ideal_ref_sq"] / n_eval)) if ev else None,
        reference_max_error_m=_finite(sums["ref_max"]) if ev else None,
        ideal_reference_max_error_m=_finite(sums["ideal_ref_max"]) if ev else None,
        controller_compute_p50_s=_finite(compute_s[0]) if compute_s[0] is not None else None,
        controller_compute_p99_s=_finite(compute_s[1]) if compute_s[1] is not None else None,
        plant_counters=dict(plant_counters or {}),
    )


def metrics_from_trace(
    trace: Mapping[str, FloatArray],
    *,
    n_axes: int,
    time_step: float,
    eval_start_s: float,
    accel_limit: float,
    ticks_run: int,
    diverged: bool,
    rtt_samples_ticks: Sequence[int],
    lqr_gain: ArrayLike,
    counts: Mapping[str, int | None],
    wall_time_s: float,
    compute_s: tuple[float | None, float | None] = (None, None),
) -> Metrics:
    """The metrics of a recorded trace (a real-time run's, assembled from its nodes' records):
    the same accumulation as the offline engines, row by row. ``counts`` holds the keys of
    :data:`COUNT_KEYS`; any other key is a plant counter."""
    from .model import NOMINAL_THETA
    from .rules import MetricsCore

    columns = trace_columns(n_axes)
    rows = np.column_stack([np.asarray(trace[c], dtype=float) for c in columns]) if ticks_run else None
    acc = MetricsCore(
        n_axes,
        time_step=time_step,
        n_ticks=ticks_run,
        eval_start=eval_start_s,
        accel_limit=accel_limit,
        nominal=NOMINAL_THETA,
    )
    if rows is not None:
        acc.add_rows(rows)
    rtt = np.asarray(rtt_samples_ticks, dtype=float)
    p95 = float(np.percentile(rtt, 95)) if rtt.size else None
    plant = {k: int(v) for k, v in counts.items() if k not in COUNT_KEYS and v is not None}
    return build_metrics(
        acc.sums(),
        n_axes=n_axes,
        time_step=time_step,
        ticks_run=ticks_run,
        diverged=diverged,
        counts={k: counts.get(k) for k in COUNT_KEYS},
        rtt=(int(rtt.size), float(rtt.sum()), p95),
        lqr_gain=lqr_gain,
        wall_time_s=wall_time_s,
        plant_counters=plant,
        compute_s=compute_s,
    )
