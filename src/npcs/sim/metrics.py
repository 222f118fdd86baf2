"""Metrics of a run: RSS against the ideal, bandwidth, RTT statistics, packet counts."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import Config

__all__ = [
    "AXIS_NAMES",
    "PER_AXIS",
    "trace_columns",
    "compute_metrics",
    "rss",
    "axis_metrics",
    "instability",
    "GROWTH_FACTOR",
    "SATURATED_FRACTION",
]

FloatArray = NDArray[np.float64]

AXIS_NAMES = ("x", "y", "z", "a", "b", "c")
PER_AXIS = (
    "x1", "x2", "x1_ideal", "x2_ideal", "y1", "y2", "r", "u", "u_ideal",
    "theta1", "theta2", "theta3", "theta_hat1", "theta_hat2", "theta_hat3",
)  # fmt: skip
SHARED = ("rtt_estimate", "forward_delay", "feedback_delay", "packet_in_use")


def trace_columns(n_axes: int) -> list[str]:
    """Column names of the per-tick trace; with several axes, per-axis columns get ``_x`` etc."""
    if n_axes == 1:
        return ["t", *PER_AXIS, *SHARED]
    return ["t", *(f"{q}_{AXIS_NAMES[i]}" for q in PER_AXIS for i in range(n_axes)), *SHARED]


def _axis_cols(trace: dict[str, FloatArray], name: str, n_axes: int) -> FloatArray:
    if n_axes == 1:
        return trace[name][:, None]
    return np.stack([trace[f"{name}_{AXIS_NAMES[i]}"] for i in range(n_axes)], axis=1)


def rss(trace: dict[str, FloatArray], eval_start_s: float, n_axes: int = 1) -> float:
    """Mean over ticks with ``t >= eval_start_s`` of the squared position error to the ideal
    (summed over axes); NaN when no tick is that late."""
    sel = trace["t"] >= eval_start_s - 1e-12
    if not sel.any():
        return math.nan
    err = _axis_cols(trace, "x1", n_axes)[sel] - _axis_cols(trace, "x1_ideal", n_axes)[sel]
    return float(np.mean(np.sum(err**2, axis=1)))


def axis_metrics(trace: dict[str, FloatArray], eval_start_s: float, n_axes: int = 1) -> dict[str, Any]:
    """Per-axis and spatial tracking metrics over ticks with ``t >= eval_start_s``.

    ``rss_axes`` and ``max_abs_error_axes_m`` are the RSS and the largest position error to
    the ideal per axis; ``rms_error_m`` is the RMS distance to the ideal (3-D for the arm,
    the square root of ``rss``); ``reference_rms_error_m`` and ``ideal_reference_rms_error_m``
    are the RMS distances of the plant and of the ideal to the reference. None when no tick
    is that late.
    """
    sel = trace["t"] >= eval_start_s - 1e-12
    keys = (
        "rss_axes",
        "max_abs_error_axes_m",
        "rms_error_m",
        "reference_rms_error_m",
        "ideal_reference_rms_error_m",
    )
    if not sel.any():
        return dict.fromkeys(keys)
    x = _axis_cols(trace, "x1", n_axes)[sel]
    xi = _axis_cols(trace, "x1_ideal", n_axes)[sel]
    r = _axis_cols(trace, "r", n_axes)[sel]
    err = x - xi

    def rms_dist(d: FloatArray) -> float | None:
        return _finite(float(np.sqrt(np.mean(np.sum(d**2, axis=1)))))

    return {
        "rss_axes": [_finite(float(v)) for v in np.mean(err**2, axis=0)],
        "max_abs_error_axes_m": [_finite(float(v)) for v in np.max(np.abs(err), axis=0)],
        "rms_error_m": rms_dist(err),
        "reference_rms_error_m": rms_dist(x - r),
        "ideal_reference_rms_error_m": rms_dist(xi - r),
    }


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


def instability(
    trace: dict[str, FloatArray],
    *,
    eval_start_s: float,
    accel_limit: float,
    n_axes: int = 1,
    diverged: bool = False,
    nonfinite: int = 0,
) -> str | None:
    """Why the run counts as unstable, or None.

    Unstable means any of: it diverged (|x1 - x1_ideal| past ``sim.divergence_m``); a state or
    an input went non-finite (``nonfinite`` counts the plans and inputs the controller and the
    compensator refused as non-finite); the error to the ideal grew (see
    :data:`GROWTH_FACTOR`); or the loop is held in a limit cycle by the acceleration clamp
    (see :data:`SATURATED_FRACTION`). The last two catch unstable loops that stay below the
    divergence bound over the run's duration.
    """
    if diverged:
        return "diverged"
    x = _axis_cols(trace, "x1", n_axes)
    u = _axis_cols(trace, "u", n_axes)
    if nonfinite or not (np.isfinite(x).all() and np.isfinite(_axis_cols(trace, "x2", n_axes)).all()):
        return "non-finite"
    if not np.isfinite(u).all():
        return "non-finite"
    t = trace["t"]
    sel = t >= eval_start_s - 1e-12
    n = int(sel.sum())
    if n < 4 * GROWTH_WINDOWS:
        return None
    err = np.sqrt(np.sum((x[sel] - _axis_cols(trace, "x1_ideal", n_axes)[sel]) ** 2, axis=1))
    windows = np.array_split(err, GROWTH_WINDOWS)
    rms = np.array([np.sqrt(np.mean(w**2)) for w in windows])
    mid = GROWTH_WINDOWS // 2 - 1
    if rms[-1] >= GROWTH_FLOOR_M and rms[-1] >= GROWTH_FACTOR * rms[mid] and rms[-3] < rms[-2] < rms[-1]:
        return "growing"
    tail = slice(n - n // 4, n)
    lim = accel_limit * (1.0 - 1e-12)
    for ax in range(n_axes):
        ua = u[sel][tail, ax]
        ui = _axis_cols(trace, "u_ideal", n_axes)[sel][tail, ax]
        at_limit = np.abs(ua) >= lim
        frac = float(at_limit.mean())
        frac_ideal = float((np.abs(ui) >= lim).mean())
        signs = np.sign(ua[at_limit])
        switches = int(np.count_nonzero(signs[1:] != signs[:-1]))
        if frac >= SATURATED_FRACTION and switches >= SATURATED_SWITCHES and frac_ideal <= frac / 5:
            return "saturated oscillation"
    return None


def _growth(t: FloatArray, err: FloatArray) -> float | None:
    """The fitted growth factor of the error over the interval when it counts as growing."""
    windows = np.array_split(np.arange(t.size), GROWTH_WINDOWS)
    rms = np.array([np.sqrt(np.mean(err[w] ** 2)) for w in windows])
    if rms[-1] < GROWTH_FLOOR_M or not (rms > 0).all():
        return None
    centre = np.array([t[w].mean() for w in windows])
    y = np.log(rms)
    slope, icpt = np.polyfit(centre, y, 1)
    resid = y - (slope * centre + icpt)
    total = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / total if total > 0 else 0.0
    factor = float(np.exp(slope * (t[-1] - t[0])))
    return factor if factor >= GROWTH_FACTOR and r2 >= GROWTH_FIT_R2 else None


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def compute_metrics(
    cfg: Config,
    trace: dict[str, FloatArray],
    *,
    n_axes: int,
    ticks_run: int,
    diverged: bool,
    rtt_samples_ticks: list[int],
    lqr_gain: FloatArray,
    counts: dict[str, int],
    wall_time_s: float,
) -> dict[str, Any]:
    """The metrics dict of ``npcs simulate --json`` (JSON-ready: NaN becomes None)."""
    dt = cfg.sim.time_step_s
    sim_time = ticks_run * dt
    sel = trace["t"] >= cfg.sim.eval_start_s - 1e-12
    err = _axis_cols(trace, "x1", n_axes) - _axis_cols(trace, "x1_ideal", n_axes)
    abs_err = np.sqrt(np.sum(err**2, axis=1))
    rtt = np.asarray(rtt_samples_ticks, dtype=float) * dt
    theta = (
        _axis_cols(trace, "theta1", n_axes),
        _axis_cols(trace, "theta2", n_axes),
        _axis_cols(trace, "theta3", n_axes),
    )
    theta_hat = (
        _axis_cols(trace, "theta_hat1", n_axes),
        _axis_cols(trace, "theta_hat2", n_axes),
        _axis_cols(trace, "theta_hat3", n_axes),
    )
    theta_err = [
        _finite(float(np.sqrt(np.mean((h[sel] - t[sel]) ** 2)))) if sel.any() else None
        for t, h in zip(theta, theta_hat, strict=True)
    ]
    from ..model import NOMINAL_THETA

    nominal_err = [
        _finite(float(np.sqrt(np.mean((t[sel] - NOMINAL_THETA[i]) ** 2)))) if sel.any() else None
        for i, t in enumerate(theta)
    ]
    fwd = trace["forward_delay"]
    fb = trace["feedback_delay"]
    reason = instability(
        trace,
        eval_start_s=cfg.sim.eval_start_s,
        accel_limit=cfg.plant.accel_limit_mps2,
        n_axes=n_axes,
        diverged=diverged,
        nonfinite=int(counts.get("nonfinite_plans", 0)) + int(counts.get("nonfinite_inputs", 0)),
    )
    m: dict[str, Any] = {
        "rss": _finite(rss(trace, cfg.sim.eval_start_s, n_axes)),
        "diverged": bool(diverged),
        "unstable": reason is not None,
        "unstable_reason": reason,
        "max_abs_error_m": _finite(float(abs_err[sel].max())) if sel.any() else None,
        "lqr_gain": [float(v) for v in np.ravel(lqr_gain)],
        "mean_rtt_s": _finite(float(rtt.mean())) if rtt.size else None,
        "p95_rtt_s": _finite(float(np.percentile(rtt, 95))) if rtt.size else None,
        "rtt_samples": int(rtt.size),
        "mean_forward_delay_s": _finite(float(np.nanmean(fwd))) if np.isfinite(fwd).any() else None,
        "mean_feedback_delay_s": _finite(float(np.nanmean(fb))) if np.isfinite(fb).any() else None,
        **{k: int(v) for k, v in counts.items()},
        "controller_bytes_per_s": counts["control_bytes"] / sim_time if sim_time > 0 else 0.0,
        "theta_rms_error": theta_err,
        "theta_nominal_rms_error": nominal_err,
        "n_axes": n_axes,
        "sim_time_s": sim_time,
        "wall_time_s": wall_time_s,
    }
    m.update(axis_metrics(trace, cfg.sim.eval_start_s, n_axes))
    return m
