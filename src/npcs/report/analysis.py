"""The analysis beside the simulations (``npcs analyze``'s functions, :mod:`npcs.analysis`).

Where it applies: the paper's loop with the model exact and its parameters constant (the
analysis is linear; the simulated plant's parameters drift and the estimator learns them),
constant round trips (the sweep's sum-of-sines delays are correlated in time, outside the
i.i.d. model) and Bernoulli loss. For that loop the report gives

* the exact boundary against a constant RTT, in each controller mode, beside the continuous
  delay margin;
* the delay sweep's analytic line: the expected RSS at a constant RTT equal to each sweep
  point's mean, beside the simulated medians (which include the estimator and the drift);
* a stability map over mean RTT and loss rate, with and without the predictor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config, apply_overrides, build_config, config_to_dict
from ..experiments.stats import column, group, summarise

__all__ = [
    "CAPTION",
    "FIGURE",
    "analysis_rows",
    "PaperAnalysis",
    "analysis_section",
    "draw",
    "from_json",
    "paper_analysis",
    "to_json",
]

EXACT = ("plant.variation=none", "controller.use_estimator=false")
MODES: dict[str, tuple[str, ...]] = {
    "with predictor": (),
    "without predictor, paper's reading": ("controller.use_predictor=false",),
    "without predictor, delayed LQR": (
        "controller.use_predictor=false",
        "controller.without_predictor=delayed_lqr",
    ),
}
MAP_MODES = ("with predictor", "without predictor, paper's reading")
QUICK_MAP = ((0.1, 0.2, 0.3, 0.4, 0.5), (0.0, 0.15, 0.3))
FULL_MAP = ((0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6), (0.0, 0.1, 0.2, 0.3))
FIGURE = "analysis.png"
CAPTION = (
    "Analysis (npcs analyze) of the paper's loop made exact: mean-square stability over constant RTT and "
    "loss, and the delay sweep's analytic line beside the simulated medians"
)


@dataclass
class PaperAnalysis:
    """What the report shows of the analysis."""

    dt: float
    margin_s: float | None
    boundary: dict[str, int | None]
    sweep: list[tuple[float, float, float | None]] = field(default_factory=list)
    """(mean RTT [s], simulated median RSS, expected RSS at that constant RTT)."""
    stability: dict[str, list[tuple[float, float, bool, float]]] = field(default_factory=dict)
    """mode -> (mean RTT [s], loss rate, mean-square stable, expected RSS or inf)."""
    cpu_s: float = 0.0


SWEEPS = ("delay", "delay-long")
"""The experiments whose rows :func:`paper_analysis` reads: the delay sweeps."""
ROW_KEYS = ("experiment", "value", "label", "error", "mean_rtt_s", "rss")
"""What it reads of each of those rows."""


def analysis_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """What :func:`paper_analysis` reads of ``rows``, JSON-ready (for a process of its own)."""

    def plain(v: Any) -> Any:
        return v.item() if hasattr(v, "item") else v

    return [{k: plain(r.get(k)) for k in ROW_KEYS} for r in rows if r["experiment"] in SWEEPS]


def to_json(res: PaperAnalysis) -> dict[str, Any]:
    return asdict(res)


def from_json(d: dict[str, Any]) -> PaperAnalysis:
    """:func:`to_json`'s inverse (JSON keeps every float exactly, infinities included)."""
    return PaperAnalysis(
        d["dt"],
        d["margin_s"],
        dict(d["boundary"]),
        [(a, b, c) for a, b, c in d["sweep"]],
        {k: [(a, b, bool(c), e) for a, b, c, e in v] for k, v in d["stability"].items()},
        d["cpu_s"],
    )


def _with(cfg: Config, overrides: Sequence[str]) -> Config:
    return build_config(apply_overrides(config_to_dict(cfg), list(overrides)))


def _network(rtt_s: float, loss: float) -> list[str]:
    half = 0.5 * rtt_s
    out = [
        f"network.{c}.delay.{k}" for c in ("forward", "feedback") for k in ("kind=constant", f"base_s={half}")
    ]
    for c in ("forward", "feedback"):
        out += (
            [f"network.{c}.loss.kind=bernoulli", f"network.{c}.loss.rate={loss}"]
            if loss > 0
            else [f"network.{c}.loss.kind=none"]
        )
    return out


def _point(cfg: Config, extra: Sequence[str]) -> dict[str, Any] | None:
    from ..analysis import analyze

    try:  # AnalysisUnsupported is a ConfigError: a point beyond the lifted loop's size
        return analyze(_with(cfg, extra), boundary=False)
    except ValueError:
        return None


def paper_analysis(base: Config, rows: Sequence[dict[str, Any]], *, full: bool) -> PaperAnalysis | None:
    """The analysis of ``base``'s loop made exact (None where the base config is outside what
    the analysis covers: the arm, another controller)."""
    import time

    from ..analysis import analyze, boundary_rtt_ticks
    from ..analysis.core import loop_spec

    t0 = time.process_time()
    try:
        exact = _with(base, [*EXACT, *_network(0.25, 0.0)])
        first = analyze(exact, boundary=False)
    except ValueError:  # the arm, another controller: outside the analysis
        return None
    dt = base.sim.time_step_s
    boundary = {mode: boundary_rtt_ticks(loop_spec(_with(exact, o))) for mode, o in MODES.items()}
    out = PaperAnalysis(dt, first["delay_margin_s"], boundary)
    sweep = {k: v for name in SWEEPS for k, v in group(rows, name).items()}
    for _value, runs in sorted(sweep.items()):
        rtts_seen = column(runs, "mean_rtt_s")
        rss = column(runs, "rss")
        if not rtts_seen or not rss:
            continue
        mean_rtt = float(np.median(rtts_seen))
        got = _point(exact, _network(mean_rtt, 0.0))
        out.sweep.append((mean_rtt, summarise(rss).median, None if got is None else got["expected_rss"]))
    rtts, losses = FULL_MAP if full else QUICK_MAP
    for mode in MAP_MODES:
        pts: list[tuple[float, float, bool, float]] = []
        for rtt in rtts:
            for loss in losses:
                got = _point(exact, [*MODES[mode], *_network(rtt, loss)])
                if got is not None:
                    pts.append((rtt, loss, bool(got["ms_stable"]), float(got["expected_rss"])))
        out.stability[mode] = pts
    out.cpu_s = time.process_time() - t0
    return out


def draw(plt: Any, res: PaperAnalysis, out: Path) -> str:
    """The figure: the stability map (left) and the delay sweep with its analytic line (right)."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 5.0))
    for (mode, pts), marker, shift in zip(res.stability.items(), ("o", "s"), (-0.006, 0.006), strict=False):
        for stable, colour, word in ((True, "C2", "stable"), (False, "C3", "not stable")):
            sel = [(r, q) for r, q, s, _ in pts if s == stable]
            if sel:
                x, y = zip(*sel, strict=True)
                left.scatter(
                    np.array(x) + shift, y, marker=marker, s=40, facecolors=colour if stable else "none",
                    edgecolors=colour, label=f"{mode}: {word}",
                )  # fmt: skip
    right_edge = max((r for pts in res.stability.values() for r, *_ in pts), default=1.0)
    for (mode, ticks), style in zip(res.boundary.items(), (":", "--", "-."), strict=False):
        if ticks is None or mode not in res.stability:
            continue
        at = ticks * res.dt
        if at <= right_edge * 1.1:
            left.axvline(
                at, color="0.4", lw=0.9, ls=style, label=f"{mode}: first unstable {at * 1000:.0f} ms"
            )
        else:
            left.plot([], [], " ", label=f"{mode}: first unstable {at * 1000:.0f} ms (off the map)")
    left.set_xlim(0.0, right_edge * 1.12)
    left.set_xlabel("constant RTT [s]")
    left.set_ylabel("loss rate each way (Bernoulli)")
    left.set_title(
        "Mean-square stability (exact model, constant θ)\nlines: first unstable constant RTT without loss"
    )
    left.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2)
    if res.sweep:
        xs = [s[0] for s in res.sweep]
        right.plot(
            xs,
            [s[1] for s in res.sweep],
            "o-",
            color="C0",
            label="simulated median (paper's plant, sines delay)",
        )
        pred = [(s[0], s[2]) for s in res.sweep if s[2] is not None and math.isfinite(s[2])]
        if pred:
            px, py = zip(*pred, strict=True)
            right.plot(px, py, "--", color="C1", label="analysis (exact model, constant θ, constant RTT)")
        right.set_yscale("log")
    right.set_xlabel("mean RTT [s]")
    right.set_ylabel("RSS [m²]")
    right.set_title("Delay sweep and analytic line (with predictor)")
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / FIGURE)
    plt.close(fig)
    return FIGURE


def analysis_section(page: Any, res: PaperAnalysis) -> None:
    """The report's section: the boundaries, the sweep's table and what the analysis covers."""
    page.heading("Analysis beside the simulations")
    margin = "n/a" if res.margin_s is None else f"{res.margin_s * 1000:.1f} ms"
    page.para(
        "npcs analyze on the paper's loop with the model exact and its parameters constant "
        "(plant.variation = none, controller.use_estimator = false), constant round trips and Bernoulli loss: "
        "the lifted linear loop of docs/analysis.md, no simulation. The simulated sweep keeps the paper's "
        "drifting plant, its estimator and the sum-of-sines delay, so the two differ by what the analysis leaves "
        f"out. Continuous loop's delay margin (no predictor): {margin}. Analysis CPU time: {res.cpu_s:.1f} s."
    )
    page.table(
        ["controller", "first unstable constant RTT"],
        [
            [mode, "none up to the scan's end" if t is None else f"{t} ticks = {t * res.dt * 1000:.0f} ms"]
            for mode, t in res.boundary.items()
        ],
    )
    if res.sweep:
        body = []
        for rtt, sim, pred in res.sweep:
            ratio = "" if pred is None or not math.isfinite(pred) or sim <= 0 else f"×{sim / pred:.3g}"
            body.append(
                [f"{rtt * 1000:.0f} ms", f"{sim:.3g}", "n/a" if pred is None else f"{pred:.3g}", ratio]
            )
        page.table(
            ["mean RTT", "simulated median RSS [m²]", "analysis RSS [m²]", "simulated / analysis"], body
        )
    for mode, pts in res.stability.items():
        unstable = sorted({r for r, _q, s, _ in pts if not s})
        stable = sorted({r for r, _q, s, _ in pts if s})
        page.para(
            f"{mode}: mean-square stable at {len([p for p in pts if p[2]])} of {len(pts)} map points"
            + (f"; stable up to {max(stable) * 1000:.0f} ms" if stable else "")
            + (f", unstable from {min(unstable) * 1000:.0f} ms" if unstable else "")
            + " (constant RTT, loss 0 to 30 % each way)."
        )
