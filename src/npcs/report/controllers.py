"""The report's controllers section: the arm on the path, not only near a loop that misses it.

Experiments 'controllers' (the axis) and 'controllers-arm' (the UR5 circle) of the plan run the
paper's LQR, the LQR with servo tracking, servo + Kalman filter and the MPC on the base
scenario. This module draws the error to the reference over time and tabulates each
controller with its spread over seeds, and checks the targets of docs/controllers.md with
criteria fixed in advance (a target is met when the median over seeds meets it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..experiments.stats import by_seed, column, group, summarise
from .page import Page

__all__ = ["FIGURES", "TARGETS", "draw", "section"]

FIGURES = {
    "controllers.png": "Error of the true position to the reference, each controller on the axis (seed 0); "
    "the lower panel zooms in on the controllers that follow the path",
    "controllers_arm.png": "UR5 circle: 3-D distance of the TCP to the reference, each controller (seed 0)",
}

TARGETS = (
    ("axis", "servo + kalman", "reference_rms_error_m", 2e-3, "axis, servo + kalman: RMS error to the reference <= 2 mm"),
    ("axis", "servo + kalman", "ideal_reference_rms_error_m", 1e-3, "axis, servo + kalman, the ideal loop: <= 1 mm"),
    ("arm", "servo + kalman", "reference_rms_error_m", 3e-3, "UR5 circle, servo + kalman: 3-D RMS error <= 3 mm"),
    ("arm", "servo + kalman", "reference_max_error_m", 10e-3, "UR5 circle, servo + kalman: maximum error <= 10 mm"),
    ("axis", "mpc", "controller_compute_p99_s", 2e-3, "MPC at H = 100: controller time per answered state, p99 <= 2 ms"),
)  # fmt: skip
"""(plant, controller, metric, bound, statement): met when the median over seeds is <= bound."""

_EXPERIMENT = {"axis": "controllers", "arm": "controllers-arm"}


def _mm(s: Any) -> str:
    if s.n == 0:
        return "n/a"
    if s.n == 1:
        return f"{s.median * 1e3:.2f}"
    return f"{s.median * 1e3:.2f} [{s.q25 * 1e3:.2f}, {s.q75 * 1e3:.2f}]"


def _error(tr: dict[str, np.ndarray]) -> np.ndarray:
    """|x1 - r| per tick: the axis's signed error, the arm's 3-D distance [m]."""
    if "x1" in tr:
        return np.asarray(tr["x1"] - tr["r"])
    parts = [np.asarray(tr[f"x1_{a}"] - tr[f"r_{a}"]) for a in "xyz"]
    return np.sqrt(sum(p * p for p in parts))


def draw(
    plt: Any, rows: Sequence[dict[str, Any]], out: Path, load_trace: Callable[[str], dict[str, np.ndarray]]
) -> list[str]:
    """The figures of :data:`FIGURES` the rows allow; the file names drawn."""
    drawn: list[str] = []
    for plant, name in (("axis", "controllers.png"), ("arm", "controllers_arm.png")):
        g = group(rows, _EXPERIMENT[plant])
        traces = []
        for label, runs in g.items():
            run = next((r for r in runs if r.get("has_trace")), None)
            if run is not None:
                traces.append((str(label), load_trace(run["run_id"])))
        if not traces:
            continue
        if plant == "axis":
            fig, (ax, zoom) = plt.subplots(2, 1, figsize=(7.5, 5.2), sharex=True, height_ratios=[1, 1.3])
            for i, (label, tr) in enumerate(traces):
                e = _error(tr) * 1e3
                ax.plot(tr["t"], e, lw=0.8, color=f"C{i}", label=label)
                if not label.startswith("lqr (paper)"):
                    zoom.plot(tr["t"], e, lw=0.8, color=f"C{i}", label=label)
            ax.set_ylabel("x1 - r [mm]")
            ax.legend(loc="upper right", fontsize=8)
            ax.set_title("Error to the reference, the paper's delays, drift and noise")
            zoom.set_ylabel("x1 - r [mm] (zoom)")
            zoom.set_xlabel("time [s]")
            zoom.legend(loc="upper right", fontsize=8)
        else:
            fig, zoom = plt.subplots(figsize=(7.5, 3.6))
            for i, (label, tr) in enumerate(traces):
                zoom.plot(tr["t"], _error(tr) * 1e3, lw=0.8, color=f"C{i}", label=label)
            zoom.set_yscale("log")
            zoom.set_ylabel("|x - r| [mm]")
            zoom.set_xlabel("time [s]")
            zoom.legend(loc="upper right", fontsize=8)
            zoom.set_title("UR5 circle: distance of the TCP to the reference")
        fig.tight_layout()
        fig.savefig(out / name)
        plt.close(fig)
        drawn.append(name)
    return drawn


def _kalman_ratio(g: dict[Any, list[dict[str, Any]]]) -> Any:
    """RSS with the filter over without (servo both), paired by seed."""
    a, b = by_seed(g.get("servo + kalman", [])), by_seed(g.get("lqr servo", []))
    return summarise([a[s] / b[s] for s in sorted(set(a) & set(b)) if b[s] > 0])


def section(page: Page, rows: Sequence[dict[str, Any]]) -> bool:
    """Add the controllers section when the plan ran the experiments; True when it did."""
    groups = {plant: group(rows, exp) for plant, exp in _EXPERIMENT.items()}
    if not any(groups.values()):
        return False
    page.heading("Controllers that follow the path")
    page.para(
        "The paper's loop is a regulator: even the ideal loop sits tens of millimetres off the reference "
        "(no feedforward, and the bias theta3 leaves an offset). The same networked loop with servo tracking "
        "(feedforward through the estimated model, integral action with the LQI gain), a Kalman filter on "
        "the delayed measurements, or a constrained MPC (docs/controllers.md). The ideal runs the same "
        "controller without the network. Medians [IQR] over seeds."
    )
    header = ["plant", "controller", "seeds", "to reference, RMS [mm]", "max [mm]", "ideal to reference [mm]",
              "RSS to ideal [m²]", "clamped ticks", "compute p99 [ms]", "unstable"]  # fmt: skip
    body = []
    for plant, g in groups.items():
        for label, runs in g.items():
            rss = summarise(column(runs, "rss"))
            clamped = summarise(column(runs, "clamped_ticks"))
            p99 = summarise(column(runs, "controller_compute_p99_s"))
            body.append(
                [
                    plant,
                    str(label),
                    str(len(runs)),
                    _mm(summarise(column(runs, "reference_rms_error_m"))),
                    _mm(summarise(column(runs, "reference_max_error_m"))),
                    _mm(summarise(column(runs, "ideal_reference_rms_error_m"))),
                    f"{rss.median:.3g}" if rss.n else "n/a",
                    f"{clamped.median:.0f}" if clamped.n else "n/a",
                    f"{p99.median * 1e3:.3f}" if p99.n else "n/a",
                    f"{sum(bool(r.get('unstable')) for r in runs)}/{len(runs)}",
                ]
            )
    page.table(header, body)
    checks = []
    for plant, label, key, bound, statement in TARGETS:
        s = summarise(column(groups[plant].get(label, []), key))
        if s.n == 0:
            checks.append(
                [statement, "not run", "the plan has no such runs (the quick plan leaves the MPC out)"]
            )
            continue
        unit, scale = ("ms", 1e3) if key.endswith("_s") else ("mm", 1e3)
        spread = f" [{s.q25 * scale:.3f}, {s.q75 * scale:.3f}]" if s.n > 1 else " (one seed)"
        checks.append([statement, "met" if s.median <= bound else "missed",
                       f"median {s.median * scale:.3f}{spread} {unit} over {s.n} seeds"])  # fmt: skip
    ratio = _kalman_ratio(groups["axis"])
    if ratio.n:
        spread = f" [{ratio.q25:.3f}, {ratio.q75:.3f}]" if ratio.n > 1 else " (one seed)"
        checks.append(["axis: the Kalman filter halves the RSS to the ideal (servo with / without, paired)",
                       "met" if ratio.median <= 0.5 else "missed",
                       f"median ratio {ratio.median:.3f}{spread} over {ratio.n} seeds"])  # fmt: skip
    page.heading("Targets", 3)
    page.table(["target (median over seeds)", "verdict", "this run"], checks)
    page.para(
        "The acceleration-limited case and the stability limits at long RTTs and heavy loss are measured by "
        "`python benchmarks/bench_controllers.py` (docs/controllers.md gives its figures)."
    )
    return True
