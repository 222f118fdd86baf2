"""Figures, page and a summary table for a user's sweep."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ..experiments.claims import summarise
from ..experiments.store import read_table
from .page import Page

__all__ = ["sweep_report"]

_METRICS = (
    ("rss", "RSS [m²]", ".3g"),
    ("max_abs_error_m", "max |e| [m]", ".3g"),
    ("controller_bytes_per_s", "B/s", ".0f"),
)


def _num(v: Any) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)):
        return float(v)
    return None


def sweep_report(out_dir: str | Path) -> str:
    """Write ``sweep.png``, report.md and report.html; return the summary table as text."""
    out = Path(out_dir)
    rows = [r for r in read_table(out) if r["experiment"] == "sweep"]
    meta_path = out / "meta.json"
    keys: list[str] = json.loads(meta_path.read_text())["grid"] if meta_path.is_file() else []
    if not keys and rows:
        keys = str(rows[0]["param"]).split(",")
    points: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        points[tuple(r.get(k) for k in keys)].append(r)
    header = [*keys, "seeds", "failed", "diverged", *(m[1] + " median" for m in _METRICS)]
    table: list[list[str]] = []
    for point, runs in points.items():
        ok = [r for r in runs if not r.get("error")]
        cells = [str(v) for v in point] + [
            str(len(runs)),
            str(len(runs) - len(ok)),
            str(sum(bool(r.get("diverged")) for r in ok)),
        ]
        for key, _, fmt in _METRICS:
            s = summarise([r[key] for r in ok if r.get(key) is not None])
            cells.append("n/a" if s.n == 0 else format(s.median, fmt))
        table.append(cells)

    drawn = _figure(points, keys, out)
    page = Page("npcs sweep")
    page.bullets([f"grid: {', '.join(keys)}", f"{len(rows)} runs, {len(points)} points"])
    page.table(header, table)
    if drawn:
        page.image("sweep.png", f"RSS against {keys[0]} (median, IQR over seeds)")
    failed = [r for r in rows if r.get("error")]
    if failed:
        page.heading("Failed runs")
        page.table(
            ["point", "seed", "error"], [[str(r["label"]), str(r["seed"]), str(r["error"])] for r in failed]
        )
    page.write(out)
    widths = [max(len(h), *(len(r[i]) for r in table)) if table else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in table]
    return "\n".join(lines)


_WORDS = {
    "controller.delay_margin": "delay margin M [values per packet]",
    "controller.horizon": "horizon H [ticks]",
    "controller.forgetting_factor": "forgetting factor λ",
    "controller.use_predictor": "predictor on",
    "controller.use_estimator": "estimator on",
    "controller.use_integrator": "integrator model on",
    "controller.use_old_control": "old-control reuse on",
    "controller.answer_every": "answer every n-th state packet",
    "controller.estimator_baseline_ticks": "estimator regression baseline [ticks]",
    "plant.variation": "parameter schedule",
    "plant.accel_limit_mps2": "acceleration limit [m/s²]",
    "sim.seed": "seed",
}


def key_in_words(key: str) -> str:
    """A config key as a reader would name it (``network.forward.loss.rate`` -> 'forward loss rate')."""
    if key in _WORDS:
        return _WORDS[key]
    parts = key.split(".")
    if parts[0] == "network" and len(parts) >= 3:
        rest = tuple(parts[2:])
        words = _NETWORK_WORDS.get(rest, " ".join(rest).replace("_", " "))
        return f"{parts[1]} {words}"
    return parts[-1].replace("_", " ")


_NETWORK_WORDS = {
    ("delay", "base_s"): "base delay [s]",
    ("delay", "variation_s"): "delay variation [s]",
    ("loss", "rate"): "loss rate",
    ("loss", "mean_burst"): "mean loss burst [packets]",
    ("rate_bps",): "link rate [bit/s]",
    ("queue_bytes",): "queue [bytes]",
}


def _figure(points: dict[tuple[Any, ...], list[dict[str, Any]]], keys: list[str], out: Path) -> bool:
    if not points or not keys:
        return False
    if not any(r.get("rss") is not None and not r.get("error") for runs in points.values() for r in runs):
        return False  # every run failed: nothing to draw (and no log axis without data)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs_numeric = all(_num(p[0]) is not None for p in points)
    series: dict[tuple[Any, ...], list[tuple[Any, list[float]]]] = defaultdict(list)
    for point, runs in points.items():
        vals = [r["rss"] for r in runs if r.get("rss") is not None and not r.get("error")]
        series[point[1:]].append((point[0], vals))
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for rest, pts in series.items():
        pts.sort(key=lambda p: _num(p[0]) if xs_numeric else str(p[0]))  # type: ignore[arg-type, return-value]
        xlab = [p[0] for p in pts]
        xpos: list[float] = (
            [float(_num(x) or 0.0) for x in xlab] if xs_numeric else [float(i) for i in range(len(xlab))]
        )
        s = [summarise(v) for _, v in pts]
        med = np.array([q.median for q in s])
        err = [med - np.array([q.q25 for q in s]), np.array([q.q75 for q in s]) - med]
        label = ", ".join(f"{k}={v}" for k, v in zip(keys[1:], rest, strict=True)) or None
        ax.errorbar(xpos, med, yerr=err, marker="o", capsize=3, label=label)
        if not xs_numeric:
            ax.set_xticks(xpos, [str(x) for x in xlab])
    ax.set_xlabel(key_in_words(keys[0]))
    ax.set_ylabel("RSS [m²] (median, IQR over seeds)")
    others = f", one line per {', '.join(key_in_words(k) for k in keys[1:])}" if len(keys) > 1 else ""
    ax.set_title(f"RSS against {key_in_words(keys[0])}{others}", fontsize=9)
    if all(q > 0 for pts in series.values() for _, v in pts for q in v):
        ax.set_yscale("log")
    if len(series) > 1:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "sweep.png")
    plt.close(fig)
    return True
