"""Turn a results directory into figures and the report page."""

from __future__ import annotations

import platform
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..experiments.claims import Claim, beyond_findings, evaluate_claims, margins_of, realtime_claims
from ..experiments.stats import FULL_SEEDS, column, group, summarise
from ..experiments.store import read_table
from ..result import read_trace
from . import controllers as _controllers
from .analysis import CAPTION as ANALYSIS_CAPTION
from .analysis import FIGURE as ANALYSIS_FIGURE
from .analysis import analysis_section, paper_analysis
from .analysis import draw as draw_analysis
from .draw import analysis_aside, draw_figures
from .figures import FIGURES, _plt, draw_all
from .page import Page

__all__ = ["build_report", "BASE_CONFIG"]

BASE_CONFIG = "base_config.toml"
"""The plan's base config, kept beside the results so that ``npcs plot`` redraws the same report."""


def _ms(v: float) -> str:
    return f"{v * 1000:.0f} ms"


_EXPERIMENT_PARAM = {
    "delay": ("base delay each way", _ms),
    "delay-long": ("base delay each way", _ms),
    "delay-no-predictor": ("base delay each way", _ms),
    "delay-delayed-lqr": ("base delay each way", _ms),
    "margin": ("delay margin M", lambda v: f"{v:.0f}"),
    "margin-every": ("delay margin M", lambda v: f"{v:.0f}"),
    "margin-bursty": ("delay margin M", lambda v: f"{v:.0f}"),
    "loss": ("loss each way", lambda v: f"{v:.0%}"),
    "lambda": ("forgetting factor λ", lambda v: f"{v:g}"),
    "lambda-long": ("forgetting factor λ", lambda v: f"{v:g}"),
    "gap-delay": ("extra delay each way", _ms),
    "gap-jitter": ("extra jitter each way", _ms),
}
_TABLES = (
    ("predictor", "With the predictor"),
    ("no-predictor", "Without the predictor, the paper's reading"),
    ("no-predictor-delayed", "Without the predictor, the plain delayed LQR"),
    ("delay", "Base delay, with the predictor"),
    ("delay-long", "Longer delays, with the predictor"),
    ("delay-no-predictor", "Base delay without the predictor, the paper's reading"),
    ("delay-delayed-lqr", "Base delay without the predictor, the plain delayed LQR"),
    ("margin", "Delay margin, base scenario"),
    ("margin-every", "Delay margin, a controller answering every 8th state packet"),
    ("margin-bursty", "Delay margin, bursty Gilbert-Elliott loss"),
    ("loss", "Bernoulli loss each way"),
    ("features", "Feature ablations"),
    ("lambda", "Forgetting factor, 1-tick regression"),
    ("lambda-long", "Forgetting factor, 25-tick regression"),
    ("estimators", "Estimator regression baseline"),
    ("gap-delay", "Extra constant delay on the real-time base"),
    ("gap-jitter", "Extra jitter on the real-time base"),
)


def _fmt(v: Any, spec: str = ".3g") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def _experiment_table(rows: Sequence[dict[str, Any]], experiment: str) -> tuple[list[str], list[list[str]]]:
    g = group(rows, experiment)
    name, show = _EXPERIMENT_PARAM.get(experiment, ("configuration", str))
    header = [
        name,
        "seeds",
        "RSS median [m²]",
        "RSS IQR",
        "mean RTT [ms]",
        "to reference [mm RMS]",
        "controller [B/s]",
        "unstable",
    ]
    body = []
    for key in sorted(g) if all(isinstance(k, (int, float)) for k in g) else g:
        runs = g[key]
        rss = summarise(column(runs, "rss"))
        rtt = summarise(column(runs, "mean_rtt_s"))
        ref = summarise(column(runs, "reference_rms_error_m"))
        bw = summarise(column(runs, "controller_bytes_per_s"))
        unst = sum(bool(r.get("unstable")) for r in runs)
        body.append(
            [
                show(key) if isinstance(key, (int, float)) else str(key),
                str(len(runs)),
                _fmt(rss.median),
                f"{_fmt(rss.q25)}–{_fmt(rss.q75)}" if rss.n > 1 else "n/a (one seed)",
                _fmt(rtt.median * 1000, ".0f") if rtt.n else "n/a",
                _fmt(ref.median * 1000, ".1f") if ref.n else "n/a",
                _fmt(bw.median, ".0f"),
                f"{unst}/{len(runs)}",
            ]
        )
    return header, body


def _realtime_table(rows: Sequence[dict[str, Any]], experiment: str) -> tuple[list[str], list[list[str]]]:
    g = group(rows, experiment)
    header = [
        "value",
        "RSS real time",
        "RSS offline",
        "ratio",
        "mean RTT [ms]",
        "controller [B/s]",
        "tick lateness p99 [ms]",
        "cross traffic [Mbit/s]",
    ]
    body = []
    for key in sorted(g):
        runs = g[key]

        def med(k: str, runs: list[dict[str, Any]] = runs) -> float:
            return summarise(column(runs, k)).median

        body.append(
            [
                _EXPERIMENT_PARAM.get(experiment.replace("rt-", ""), ("", str))[1](key),
                _fmt(med("rss")),
                _fmt(med("offline_rss")),
                _fmt(med("rss_ratio"), ".2f"),
                _fmt(med("mean_rtt_s") * 1000, ".0f"),
                _fmt(med("controller_bytes_per_s"), ".0f"),
                _fmt(med("tick_lateness_p99_s") * 1000, ".3f"),
                _fmt((med("cross_forward_bps") + med("cross_feedback_bps")) / 2e6, ".1f"),
            ]
        )
    return header, body


def _method(cfg: Config) -> list[str]:
    c, p, net = cfg.controller, cfg.plant, cfg.network.forward
    from ..control.lqr import axis_lqr_gain

    k = axis_lqr_gain(c.axis_q, c.axis_r)
    return [
        f"Plant: one Cartesian axis, x1' = x2, x2' = theta1 u + theta2 x2 + theta3, T = {cfg.sim.time_step_s * 1000:g} ms; "
        f"theta follows the '{p.variation}' schedule (docs/design.md); Gaussian sensor noise, std "
        f"{p.noise_std[0] * 1000:g} mm and {p.noise_std[1] * 1000:g} mm/s; acceleration clamp {p.accel_limit_mps2:g} m/s².",
        f"Reference: {cfg.reference.amplitude_m:g} m, {cfg.reference.frequency_hz:g} Hz sine; LQR Q = diag{tuple(c.q)}, "
        f"R = {c.r:g}, K = [{k[0]:.4f}, {k[1]:.4f}]; horizon {c.horizon}, delay margin M = {c.delay_margin}.",
        f"Estimator: RLS with one forgetting factor λ = {c.forgetting_factor:g} on the {c.estimator_baseline_ticks}-tick regression "
        "(the lambda and estimators experiments vary both).",
        f"Network: per direction d(t) = a0 + sum of {net.delay.n_freqs} sines (f0 = {net.delay.base_freq_hz:g} Hz), "
        f"a0 = {net.delay.base_s * 1000:g} ms, d = {net.delay.variation_s * 1000:g} ms unless varied; the delay experiment "
        "keeps the variation at 0.8 × the base delay; Bernoulli loss when varied.",
        "RSS: mean over t >= 5 s of (x1_ideal - x1)², true positions; the ideal is the same plant, schedule and noise "
        "samples under local control without delay. Unstable: diverged, non-finite, a growing error to the ideal, or a "
        "limit cycle held by the clamp (npcs.metrics.instability).",
        "Bandwidth: the controller's outgoing bytes per second, counted from the encoded packets including their "
        "32-byte authentication tag.",
        f"Verdicts: paired comparisons (same seed, so the same noise and network); with at least {FULL_SEEDS} seeds a "
        "bootstrap 95 % interval of the median decides, with fewer every seed must agree; otherwise 'inconclusive'.",
    ]


def build_report(
    out_dir: str | Path,
    *,
    title: str = "npcs: the paper's experiments reproduced",
    command: str | None = None,
    meta: dict[str, str] | None = None,
    base: Config | None = None,
    jobs: int = 2,
    isolate: bool = True,
) -> tuple[list[Claim], list[str]]:
    """Draw the figures and write report.md / report.html from ``out_dir/results.parquet``.

    ``base`` is the plan's base config; when None it is read from ``base_config.toml`` in
    ``out_dir`` if there is one, else the defaults. The arm's figures are drawn in processes
    of their own, beside the others when ``jobs`` >= 2 (:mod:`npcs.report.draw`), or with
    ``isolate=False`` in this one (the same figures). Returns the claims and the figures drawn.
    """
    out = Path(out_dir)
    if base is None:
        from ..config import load_config

        path = out / BASE_CONFIG
        base = load_config(path) if path.is_file() else Config()
    rows = read_table(out)
    failed = [r for r in rows if r.get("error")]

    def load(rid: str) -> dict[str, np.ndarray]:
        return read_trace(out / "traces" / f"{rid}.parquet")

    full = (meta or {}).get("form") == "full"
    # the analysis beside the figures, in a process of its own (on one job: after them, here)
    aside = analysis_aside(base, rows, full=full) if isolate and jobs >= 2 else None
    if isolate:
        drawn = draw_figures(rows, out, load, base, jobs=jobs)
    else:
        drawn = draw_all(
            rows, out, load, margins=margins_of(base), forgetting_factor=base.controller.forgetting_factor
        )
        drawn += _controllers.draw(_plt(), rows, out, load)
    claims = evaluate_claims(rows, base)

    page = Page(title)
    info = [
        f"generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')} on Python {platform.python_version()}"
    ]
    if command:
        info.append(f"command: `{command}`")
    for k, v in (meta or {}).items():
        info.append(f"{k}: {v}")
    info.append(
        f"{len(rows)} table rows, {len({r['run_id'] for r in rows})} distinct runs, {len(failed)} failed"
    )
    page.bullets(info)
    page.para(
        "Each claim of the paper is checked against this run with a criterion fixed in advance "
        "(npcs.experiments.claims). Effects are judged on paired comparisons (same seed): with at least "
        f"{FULL_SEEDS} seeds a claim is reproduced only when the bootstrap 95 % interval of the median excludes "
        "the threshold in the claimed direction, with fewer only when every seed agrees; an effect inside the "
        "spread is inconclusive. A claim that does not hold is reported as such; the experiments are not tuned "
        "to make it hold."
    )
    page.heading("Claims")
    page.table(
        ["#", "the paper says", "verdict", "this run"],
        [[str(i + 1), c.paper, c.verdict, c.evidence or "not run"] for i, c in enumerate(claims)],
    )
    page.heading("Criteria", 3)
    page.bullets([f"{c.key}: {c.criterion}" for c in claims])
    beyond = beyond_findings(rows, base)
    if beyond:
        page.heading("Beyond the paper")
        page.table(["finding", "verdict", "this run"], [[c.paper, c.verdict, c.evidence] for c in beyond])
        page.bullets([f"{c.key}: {c.criterion}" for c in beyond])
    _controllers.section(page, rows)
    analysed = aside.result() if aside is not None else paper_analysis(base, rows, full=full)
    if analysed is not None:
        analysis_section(page, analysed)
        drawn.append(draw_analysis(_plt(), analysed, out))
    rt = realtime_claims(rows)
    if rt:
        page.heading("Real time over the testbed")
        page.para(
            "The same plant and controller as separate processes over UDP, through the six-node "
            "namespaces testbed: a 25 Mbit/s C-D bottleneck with a user-space link emulator and "
            "D-ITG / iperf3 cross traffic between E and F. Each run is compared with the offline "
            "run of the same config and seed (the bottleneck's delay and loss as its channels)."
        )
        page.table(["the paper says", "verdict", "this run"], [[c.paper, c.verdict, c.evidence] for c in rt])
        page.bullets([f"{c.key}: {c.criterion}" for c in rt])
        for exp in ("rt-delay", "rt-margin", "rt-loss"):
            if group(rows, exp):
                page.heading(exp, 3)
                header, body = _realtime_table(rows, exp)
                page.table(header, body)
    page.heading("Figures")
    for file in drawn:
        page.image(
            file,
            FIGURES.get(
                file, _controllers.FIGURES.get(file, ANALYSIS_CAPTION if file == ANALYSIS_FIGURE else file)
            ),
        )
    page.heading("Tables")
    for exp, heading in _TABLES:
        if group(rows, exp):
            page.heading(heading, 3)
            header, body = _experiment_table(rows, exp)
            page.table(header, body)
    if failed:
        page.heading("Failed runs")
        page.table(
            ["experiment", "value", "seed", "error"],
            [[r["experiment"], str(r["label"]), str(r["seed"]), str(r["error"])] for r in failed],
        )
    page.heading("Method")
    page.bullets(_method(base))
    page.write(out)
    return claims, drawn
