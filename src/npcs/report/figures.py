"""The report's figures, drawn from a results table and the kept traces (matplotlib, Agg).

Sweeps show the median over seeds with its interquartile range and every seed as a dot;
runs the ``unstable`` metric flags are crossed out in red. Effects (the feature ablations,
the gap experiments) are shown as paired ratios (same seed) with the bootstrap 95 % interval
of their median, on a linear axis.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..experiments.stats import column, group, one_sided, paired, summarise

__all__ = ["draw_all", "draw_plots", "draw_arm", "FIGURES"]

FIGURES: dict[str, str] = {
    "estimator.png": "Parameter tracking of the estimator (offline)",
    "predictor.png": "Position against the ideal with the predictor, first 15 s (offline)",
    "no_predictor.png": "Position against the ideal without the predictor, both readings, first 15 s (offline)",
    "delay.png": "RSS against average delay, with and without the predictor, beside the analytic delay margins",
    "bandwidth.png": "Outgoing bandwidth of the controller against the delay margin",
    "margin.png": "RSS against the delay margin in three scenarios",
    "loss.png": "RSS against packet loss (each way)",
    "features.png": "Feature ablations: paired RSS ratio with each feature switched off",
    "lambda.png": "Beyond the paper: parameter errors and RSS against the forgetting factor",
    "estimators.png": "Beyond the paper: the estimator's regression baseline at two velocity noise levels",
    "gap.png": "Beyond the paper: what extra delay or jitter doubles the RSS",
    "arm_paths.png": "The UR5 arm (MuJoCo, paper's estimator): TCP paths in 3-D, actual, ideal and reference",
    "arm_paths_long.png": "The UR5 arm with the 25-tick estimator: TCP paths in 3-D",
    "arm.png": "The UR5 arm following its path (offscreen rendering, paper's estimator), last turn",
    "rt_delay.png": "Real time over the testbed: RSS against the bottleneck's base delay, beside offline",
    "rt_bandwidth.png": "Real time over the testbed: measured outgoing bandwidth against the delay margin",
    "rt_margin.png": "Real time over the testbed: RSS against the delay margin, beside offline",
    "rt_loss.png": "Real time over the testbed: RSS against loss at the bottleneck, beside offline",
}

_ARM_TURN_S = 5.0
"""arm.png draws the last 5 s of the paths: one turn of the default 0.2 Hz circle."""
POSITION_WINDOW_S = 15.0
"""predictor.png and no_predictor.png show the same first seconds."""


def _lambda_axis(ax: Any, lams: Sequence[float]) -> None:
    """Forgetting factors placed by their memory 1/(1 - lambda) on a log axis, labelled by lambda."""
    ax.set_xscale("log")
    ax.set_xticks([_memory(v) for v in lams], [f"{v:g}" for v in lams], fontsize=7)
    ax.minorticks_off()


def _memory(lam: float) -> float:
    return 1.0 / (1.0 - lam) if lam < 1.0 else 1e6


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3, "font.size": 9})
    return plt


def _trace_of(
    rows: Sequence[dict[str, Any]], experiment: str, load: Callable[[str], dict[str, np.ndarray]]
) -> dict[str, np.ndarray] | None:
    for r in rows:
        if r["experiment"] == experiment and r.get("has_trace"):
            return load(r["run_id"])
    return None


def _errorbar(
    ax: Any,
    rows_by_x: dict[Any, list[dict[str, Any]]],
    key: str,
    *,
    xkey: str | None = None,
    label: str | None = None,
    color: str | None = None,
) -> None:
    """Median and IQR over seeds against x (or the median of ``xkey``); seeds as dots,
    unstable runs as red crosses."""
    xs = sorted(rows_by_x)
    med, lo, hi, xv = [], [], [], []
    for x in xs:
        s = summarise(column(rows_by_x[x], key))
        med.append(s.median)
        lo.append(s.median - s.q25)
        hi.append(s.q75 - s.median)
        xv.append(x if xkey is None else summarise(column(rows_by_x[x], xkey)).median)
    line = ax.errorbar(xv, med, yerr=[lo, hi], marker="o", capsize=3, label=label, color=color, zorder=3)
    c = line[0].get_color()
    crossed = any(h.get_label() == "unstable run" for h in ax.get_lines())
    for x, xp in zip(xs, xv, strict=True):
        runs = rows_by_x[x]
        vals = [(r.get(key), bool(r.get("unstable"))) for r in runs if r.get(key) is not None]
        ok = [v for v, u in vals if not u]
        bad = [v for v, u in vals if u]
        ax.plot([xp] * len(ok), ok, ".", color=c, alpha=0.35, ms=3, zorder=2)
        if bad:
            ax.plot(
                [xp] * len(bad),
                bad,
                "x",
                color="red",
                ms=5,
                zorder=4,
                label=None if crossed else "unstable run",
            )
            crossed = True


def _position_figure(
    plt: Any, traces: list[tuple[str, dict[str, np.ndarray]]], path: Path, title: str
) -> None:
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7.5, 4.8), sharex=True, height_ratios=[3, 1.4])
    t = traces[0][1]["t"]
    sel = t <= POSITION_WINDOW_S
    first = traces[0][1]
    ax.plot(t[sel], first["r"][sel], color="0.6", lw=1, ls="--", label="reference r")
    ax.plot(t[sel], first["x1_ideal"][sel], color="C2", lw=1.4, label="ideal (local, no delay)")
    for i, (label, tr) in enumerate(traces):
        ts = tr["t"] <= POSITION_WINDOW_S
        ax.plot(tr["t"][ts], tr["x1"][ts], color=f"C{i}", lw=1.0, label=label)
        ax2.plot(tr["t"][ts], (tr["x1"] - tr["x1_ideal"])[ts] * 1000, color=f"C{i}", lw=0.8, label=label)
    ax.set_ylabel("position x1 [m]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    ax2.set_ylabel("x1 - ideal [mm]")
    ax2.set_xlabel("time [s]")
    ax2.set_xlim(0, POSITION_WINDOW_S)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _save(plt: Any, fig: Any, out: Path, name: str, drawn: list[str]) -> None:
    fig.tight_layout()
    fig.savefig(out / name)
    plt.close(fig)
    drawn.append(name)


def _estimator_figure(plt: Any, tr: dict[str, np.ndarray], out: Path, drawn: list[str]) -> None:
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 6), sharex=True)
    names = ("theta1: gain", "theta2: viscous term [1/s]", "theta3: bias [m/s²]")
    for i, ax in enumerate(axes):
        ax.plot(tr["t"], tr[f"theta{i + 1}"], color="k", lw=1.2, label="true")
        ax.plot(tr["t"], tr[f"theta_hat{i + 1}"], color="C3", lw=0.8, label="estimate")
        ax.set_ylabel(names[i], fontsize=8)
    axes[0].legend(loc="lower left", fontsize=8)
    axes[0].set_title("Parameter tracking of the RLS estimator (seed 0)")
    axes[-1].set_xlabel("time [s]")
    _save(plt, fig, out, "estimator.png", drawn)


def _delay_figure(
    plt: Any, rows: Sequence[dict[str, Any]], out: Path, drawn: list[str], margins: Any
) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    _errorbar(
        ax,
        {**group(rows, "delay"), **group(rows, "delay-long")},
        "rss",
        xkey="mean_rtt_s",
        label="with predictor",
    )
    for exp, label in (
        ("delay-no-predictor", "without predictor, paper's reading"),
        ("delay-delayed-lqr", "without predictor, delayed LQR"),
    ):
        g = group(rows, exp)
        if g:
            _errorbar(ax, g, "rss", xkey="mean_rtt_s", label=label)
    if margins is not None:
        ax.axvline(
            margins.nominal_s,
            color="0.3",
            ls=":",
            lw=1.2,
            label=f"delay margin, nominal θ: {margins.nominal_s * 1000:.0f} ms",
        )
        ax.axvline(
            margins.frozen_s,
            color="0.3",
            ls="-.",
            lw=1,
            label=f"delay margin, schedule's worst θ: {margins.frozen_s * 1000:.0f} ms",
        )
    ax.set_yscale("log")
    ax.set_xlabel("measured mean RTT [s]  (variation 0.8 × base delay each way)")
    ax.set_ylabel("RSS [m²]")
    ax.set_title("RSS against average delay (median, IQR; dots: seeds)")
    ax.legend(fontsize=7)
    _save(plt, fig, out, "delay.png", drawn)


def _margin_figures(plt: Any, rows: Sequence[dict[str, Any]], out: Path, drawn: list[str]) -> None:
    g = group(rows, "margin")
    if not g:
        return
    fig, ax = plt.subplots(figsize=(6, 3.8))
    xs = np.array(sorted(g), dtype=float)
    ys = np.array([summarise(column(g[x], "controller_bytes_per_s")).median for x in xs])
    slope, icpt = np.polyfit(xs, ys, 1)
    ax.plot(xs, ys, "o", color="C0", ms=6, label="measured (median over seeds)", zorder=2)
    ax.plot(
        xs,
        slope * xs + icpt,
        "--",
        color="C3",
        lw=1.2,
        zorder=3,
        label=f"fit: {slope:.0f} B/s per value + {icpt:.0f} B/s",
    )
    ax.legend(fontsize=8)
    ax.set_xlabel("delay margin M [control values per packet]")
    ax.set_ylabel("controller outgoing [B/s]")
    ax.set_title("Bandwidth against delay margin")
    _save(plt, fig, out, "bandwidth.png", drawn)

    fig, ax = plt.subplots(figsize=(6.5, 4.0))
    for exp, label in (
        ("margin", "base scenario"),
        ("margin-every", "controller answers every 8th state packet"),
        ("margin-bursty", "bursty loss (Gilbert-Elliott 20 %, bursts of 10)"),
    ):
        gm = group(rows, exp)
        if gm:
            _errorbar(ax, gm, "rss", label=label)
    ax.set_yscale("log")
    ax.set_xscale("log", base=2)
    ax.set_xticks(list(xs), [f"{int(v)}" for v in xs])
    ax.minorticks_off()
    ax.set_xlabel("delay margin M [control values per packet]")
    ax.set_ylabel("RSS [m²]")
    ax.set_title("RSS against delay margin (median, IQR; dots: seeds)")
    ax.legend(fontsize=7)
    _save(plt, fig, out, "margin.png", drawn)


def _loss_figure(plt: Any, g: dict[Any, list[dict[str, Any]]], out: Path, drawn: list[str]) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.8))
    _errorbar(ax, {100 * k: v for k, v in g.items()}, "rss", label="median over seeds")
    ax.axvline(
        25, color="0.4", ls=":", lw=1.2, label="25 % each way: the paper's range (56 % of round trips)"
    )
    ax.set_yscale("log")
    ax.set_xlabel("packet loss each way [%]")
    ax.set_ylabel("RSS [m²]")
    ax.set_title("RSS against packet loss (median, IQR; dots: seeds)")
    ax.legend(fontsize=7)
    _save(plt, fig, out, "loss.png", drawn)


def _ratio_panels(
    plt: Any, items: list[tuple[str, list[float]]], ylabel: str, title: str, threshold: float = 1.0
) -> Any:
    """Paired ratios, one linear panel each (from 0, so no effect looks bigger than it is): the
    median with its bootstrap 95 % interval and its value written out, seeds as dots."""
    fig, axes = plt.subplots(1, len(items), figsize=(2.2 * len(items) + 1.2, 3.6), squeeze=False)
    for ax, (label, ratios) in zip(axes[0], items, strict=True):
        t = one_sided(ratios, threshold=threshold, claimed="above")
        ax.axhline(threshold, color="0.3", lw=1, ls="--")
        if t.values:
            ax.errorbar(
                0,
                t.median,
                yerr=[[t.median - t.ci_low], [t.ci_high - t.median]],
                fmt="o",
                color="C0",
                capsize=6,
                ms=7,
            )
            ax.plot(np.linspace(-0.15, 0.15, len(ratios)), ratios, ".", color="0.5", ms=3)
            ax.annotate(
                f"×{t.median:.3g}",
                (0, t.median),
                xytext=(10, 0),
                textcoords="offset points",
                va="center",
                fontsize=8,
            )
            ax.set_ylim(0, max(max(ratios), t.ci_high, threshold) * 1.15)
        ax.set_xlim(-0.5, 0.8)
        ax.set_xticks([0], [label], fontsize=8)
    axes[0][0].set_ylabel(ylabel)
    fig.suptitle(title)
    return fig


def _features_figure(plt: Any, g: dict[Any, list[dict[str, Any]]], out: Path, drawn: list[str]) -> None:
    labels = [k for k in ("no integrator", "no old control", "no estimator", "all off") if k in g]
    fig = _ratio_panels(
        plt,
        [(lab, paired(g[lab], g["all on"])) for lab in labels],
        "RSS with the feature off / all on (same seed)",
        "Feature ablations (median ratio, 95 % interval; dots: seeds; dashed: no effect)",
    )
    _save(plt, fig, out, "features.png", drawn)


def _lambda_figure(
    plt: Any, rows: Sequence[dict[str, Any]], out: Path, drawn: list[str], shared: float
) -> None:
    g = group(rows, "lambda")
    if len(g) < 2:
        return
    lams = sorted(g)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    names = ("theta1 (gain)", "theta2 (viscous) [1/s]", "theta3 (bias) [m/s²]")
    for i, name in enumerate(names):
        med = np.array([summarise(column(g[lam], f"theta_rms_error_{i}")).median for lam in lams])
        rel = med / np.nanmin(med)
        mem = [_memory(v) for v in lams]
        (line,) = ax.plot(mem, rel, "o-", label=name)
        b = int(np.nanargmin(med))
        ax.plot(mem[b], rel[b], "*", ms=14, color=line.get_color(), zorder=4)
    ax.axvline(_memory(shared), color="0.3", ls="--", lw=1, label=f"shared λ = {shared:g}")
    _lambda_axis(ax, lams)
    ax.set_yscale("log")
    ax.set_xlabel("forgetting factor λ (placed by its memory 1/(1-λ) ticks)")
    ax.set_ylabel("RMS error / its smallest over λ")
    ax.set_title("Each parameter's own best λ (stars)")
    ax.legend(fontsize=7)
    for exp, label in (("lambda", "1-tick regression (paper)"), ("lambda-long", "25-tick regression")):
        gl = group(rows, exp)
        if gl:
            _errorbar(ax2, {_memory(k): v for k, v in gl.items()}, "rss", label=label)
    ax2.axvline(_memory(shared), color="0.3", ls="--", lw=1)
    _lambda_axis(ax2, lams)
    ax2.set_yscale("log")
    ax2.set_xlabel("forgetting factor λ")
    ax2.set_ylabel("RSS [m²]")
    ax2.set_title("RSS against λ (median, IQR)")
    ax2.legend(fontsize=7)
    _save(plt, fig, out, "lambda.png", drawn)


def _estimators_figure(plt: Any, g: dict[Any, list[dict[str, Any]]], out: Path, drawn: list[str]) -> None:
    labels = list(g)
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for i, lab in enumerate(labels):
        s = summarise(column(g[lab], "rss"))
        ax.errorbar(
            i, s.median, yerr=[[s.median - s.q25], [s.q75 - s.median]], fmt="o", color="C0", capsize=5, ms=7
        )
        vals = column(g[lab], "rss")
        ax.plot(np.full(len(vals), i) + np.linspace(-0.12, 0.12, len(vals)), vals, ".", color="0.5", ms=3)
    ax.set_xticks(range(len(labels)), [lab.replace(", ", ",\n") for lab in labels], fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("RSS [m²]")
    ax.set_title("Estimator regression baseline (median, IQR; dots: seeds)")
    _save(plt, fig, out, "estimators.png", drawn)


def _gap_figure(plt: Any, rows: Sequence[dict[str, Any]], out: Path, drawn: list[str]) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    any_drawn = False
    for exp, label in (
        ("gap-delay", "extra constant delay each way"),
        ("gap-jitter", "extra jitter each way (sum of sines)"),
    ):
        g = group(rows, exp)
        if 0.0 not in g:
            continue
        xs = sorted(g)
        tests = [one_sided(paired(g[x], g[0.0]), threshold=2.0, claimed="above") for x in xs]
        med = np.array([t.median for t in tests])
        lo = med - np.array([t.ci_low for t in tests])
        hi = np.array([t.ci_high for t in tests]) - med
        ax.errorbar(np.array(xs) * 1000, med, yerr=[lo, hi], marker="o", capsize=3, label=label)
        any_drawn = True
    if not any_drawn:
        plt.close(fig)
        return
    ax.axhline(2.0, color="0.3", ls="--", lw=1, label="twice the offline RSS (the paper's real time)")
    ax.set_yscale("log")
    ax.set_xlabel("added to the offline base (constant 125 ms each way) [ms]")
    ax.set_ylabel("RSS / RSS with nothing added (same seed)")
    ax.set_title("What would double the RSS (median ratio, 95 % interval)")
    ax.legend(fontsize=7)
    _save(plt, fig, out, "gap.png", drawn)


def draw_all(
    rows: Sequence[dict[str, Any]],
    out_dir: str | Path,
    load_trace: Callable[[str], dict[str, np.ndarray]],
    *,
    margins: Any = None,
    forgetting_factor: float = 0.98,
) -> list[str]:
    """Draw every figure the rows allow into ``out_dir``; returns the file names drawn.

    ``margins`` (:class:`npcs.experiments.claims.Margins`) adds the analytic delay margins to
    the delay figure; ``forgetting_factor`` is the shared λ marked in the λ figure. The same
    as :func:`draw_plots` followed by :func:`draw_arm`.
    """
    drawn = draw_plots(rows, out_dir, load_trace, margins=margins, forgetting_factor=forgetting_factor)
    return drawn + draw_arm(rows, out_dir, load_trace)


def draw_plots(
    rows: Sequence[dict[str, Any]],
    out_dir: str | Path,
    load_trace: Callable[[str], dict[str, np.ndarray]],
    *,
    margins: Any = None,
    forgetting_factor: float = 0.98,
) -> list[str]:
    """The figures of the axis experiments and the real-time runs (all but the arm's)."""
    plt = _plt()
    out = Path(out_dir)
    drawn: list[str] = []
    tr = _trace_of(rows, "estimator", load_trace)
    if tr is not None:
        _estimator_figure(plt, tr, out, drawn)
    tr = _trace_of(rows, "predictor", load_trace)
    if tr is not None:
        _position_figure(
            plt, [("networked, with predictor", tr)], out / "predictor.png", "With the predictor (seed 0)"
        )
        drawn.append("predictor.png")
    readings = [
        (label, t)
        for label, t in (
            ("without predictor, paper's reading", _trace_of(rows, "no-predictor", load_trace)),
            ("without predictor, delayed LQR", _trace_of(rows, "no-predictor-delayed", load_trace)),
        )
        if t is not None
    ]
    if readings:
        _position_figure(plt, readings, out / "no_predictor.png", "Without the predictor (seed 0)")
        drawn.append("no_predictor.png")
    if group(rows, "delay"):
        _delay_figure(plt, rows, out, drawn, margins)
    _margin_figures(plt, rows, out, drawn)
    g = group(rows, "loss")
    if g:
        _loss_figure(plt, g, out, drawn)
    g = group(rows, "features")
    if "all on" in g:
        _features_figure(plt, g, out, drawn)
    _lambda_figure(plt, rows, out, drawn, forgetting_factor)
    g = group(rows, "estimators")
    if g:
        _estimators_figure(plt, g, out, drawn)
    _gap_figure(plt, rows, out, drawn)
    drawn += _realtime_figures(plt, rows, out)
    return drawn


def draw_arm(
    rows: Sequence[dict[str, Any]],
    out_dir: str | Path,
    load_trace: Callable[[str], dict[str, np.ndarray]],
    *,
    render: Callable[..., Any] | None = None,
) -> list[str]:
    """The arm's figures: its TCP paths in 3-D and the offscreen rendering.

    ``render`` stands for :func:`npcs.report.robot.render_arm` (same arguments), to render
    elsewhere (:mod:`npcs.report.draw` renders in a process of its own).
    """
    arm_traces = [r for r in rows if r["experiment"] == "arm" and r.get("has_trace")]
    if not arm_traces:
        return []
    _plt()  # the report's style, as for every figure
    from .robot import plot_paths_3d, render_arm

    render = render_arm if render is None else render

    out = Path(out_dir)
    drawn: list[str] = []
    for r in arm_traces:
        tr = load_trace(r["run_id"])
        paper = r["label"].startswith("1 tick")
        name = "arm_paths.png" if paper else "arm_paths_long.png"
        plot_paths_3d(
            tr, out / name, start_s=5.0, title=f"UR5 arm, {r['label']} estimator (seed {r['seed']})"
        )
        drawn.append(name)
        if paper:
            f = float(_ARM_TURN_S)
            render(tr, out / "arm.png", tail_s=f)
            drawn.append("arm.png")
    return drawn


def _realtime_figures(plt: Any, rows: Sequence[dict[str, Any]], out: Path) -> list[str]:
    drawn: list[str] = []
    specs = (
        ("rt-delay", "rt_delay.png", "bottleneck base delay each way [ms]", 1000.0, "rss"),
        ("rt-margin", "rt_margin.png", "delay margin M", 1.0, "rss"),
        ("rt-loss", "rt_loss.png", "loss at the bottleneck each way [%]", 100.0, "rss"),
        ("rt-margin", "rt_bandwidth.png", "delay margin M", 1.0, "controller_bytes_per_s"),
    )
    for exp, name, xlabel, scale, key in specs:
        g = group(rows, exp)
        if not g:
            continue
        gs = {k * scale: v for k, v in g.items()}
        fig, ax = plt.subplots(figsize=(6, 3.8))
        _errorbar(ax, gs, key, label="real time over the testbed")
        if key == "rss":
            _errorbar(ax, gs, "offline_rss", label="offline, same config and seed")
            ax.set_yscale("log")
            ax.set_ylabel("RSS [m²]")
        else:
            ax.set_ylabel("controller outgoing [B/s] (measured)")
        ax.set_xlabel(xlabel)
        ax.legend(fontsize=8)
        ax.set_title(FIGURES[name].split(": ", 1)[-1])
        _save(plt, fig, out, name, drawn)
    return drawn
