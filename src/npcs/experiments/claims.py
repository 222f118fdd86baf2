"""The paper's claims, checked against a results table.

Each claim gets the numbers that bear on it, the criterion used and a verdict. Effects are
judged on paired comparisons (same seed) by the rule of :mod:`npcs.experiments.stats`: in the
full form a bootstrap 95 % interval of the median must exclude the threshold in the claimed
direction, in the quick form every seed must agree; otherwise the verdict is
``inconclusive``. The criteria are fixed here, stated in the report next to the verdicts, and
not tuned to the outcome.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..config import Config
from ..control.lqr import axis_lqr_gain, delay_margin_s, frozen_delay_margin_s
from ..model import theta_schedule
from .stats import (
    INCONCLUSIVE,
    MISSING,
    NOT,
    NOT_SUPPORTED,
    PARTLY,
    REPRODUCED,
    Summary,
    column,
    combine,
    group,
    one_sided,
    paired,
    summarise,
)

__all__ = [
    "Claim",
    "Margins",
    "Summary",
    "beyond_findings",
    "evaluate_claims",
    "group",
    "margins_of",
    "realtime_claims",
    "summarise",
]

_PARAMS = ("theta1 (gain)", "theta2 (viscous)", "theta3 (bias)")


@dataclass
class Claim:
    key: str
    paper: str
    criterion: str
    verdict: str
    evidence: str
    numbers: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Margins:
    """Analytic delay margins of the loop without predictor (continuous time, round trip)."""

    nominal_s: float
    """With the nominal parameters theta = (1, 0, 0)."""
    frozen_s: float
    """The smallest over the parameter schedule's values, each taken as if frozen."""


def margins_of(cfg: Config) -> Margins:
    gain = axis_lqr_gain(cfg.controller.axis_q, cfg.controller.axis_r)
    t = np.arange(0.0, cfg.sim.duration_s, cfg.sim.time_step_s)
    return Margins(delay_margin_s(gain), frozen_delay_margin_s(gain, theta_schedule(cfg.plant.variation, t)))


def _runs(rows: Sequence[dict[str, Any]], experiment: str) -> list[dict[str, Any]]:
    return [r for v in group(rows, experiment).values() for r in v]


def _unstable(runs: Sequence[dict[str, Any]]) -> int:
    return sum(bool(r.get("unstable", r.get("diverged"))) for r in runs)


def _estimator(rows: Sequence[dict[str, Any]]) -> Claim:
    paper = "The estimator tracks the changing parameters with reasonable accuracy; its estimates are closer to the actual values than the constant approximations."
    crit = "per parameter, the paired ratio (same seed) of the RMS error of theta_hat (t >= eval start) to that of the nominal constants (1, 0, 0) lies below 1; reproduced if so for all three"
    runs = _runs(rows, "estimator")
    if not runs:
        return Claim("estimator", paper, crit, MISSING, "")
    parts, verdicts = [], []
    nums: dict[str, Any] = {}
    for i, name in enumerate(_PARAMS):
        est = summarise(column(runs, f"theta_rms_error_{i}"))
        nom = summarise(column(runs, f"theta_nominal_rms_error_{i}"))
        test = one_sided(
            [
                r[f"theta_rms_error_{i}"] / r[f"theta_nominal_rms_error_{i}"]
                for r in runs
                if r.get(f"theta_rms_error_{i}") is not None
                and (r.get(f"theta_nominal_rms_error_{i}") or 0) > 0
            ],
            threshold=1.0,
            claimed="below",
        )
        verdicts.append(test.verdict)
        nums[name] = {"rms_error": est.median, "nominal_rms_error": nom.median, "ratio": test.median}
        parts.append(
            f"{name}: RMS error {est.text()} against {nom.median:.3g} for the constants, ratio {test.text('.3f', '×')} — {test.verdict}"
        )
    return Claim("estimator", paper, crit, combine(verdicts), "; ".join(parts), nums)


def _predictor(rows: Sequence[dict[str, Any]], amplitude: float) -> Claim:
    paper = "With the predictor the actual state behaves very close to the delay-free ideal."
    crit = "per seed, the RMS deviation from the ideal, sqrt(RSS), as a fraction of the reference amplitude lies below 10 %"
    runs = _runs(rows, "predictor")
    if not runs or amplitude <= 0:
        return Claim("predictor", paper, crit, MISSING, "")
    rss = summarise(column(runs, "rss"))
    test = one_sided([math.sqrt(v) / amplitude for v in column(runs, "rss")], threshold=0.1, claimed="below")
    ref = summarise(column(runs, "reference_rms_error_m"))
    ideal_ref = summarise(column(runs, "ideal_reference_rms_error_m"))
    ev = (
        f"RSS {rss.text(unit=' m²')}; RMS deviation {math.sqrt(rss.median) * 1000:.2f} mm, "
        f"{test.text('.2%')} of the {amplitude * 1000:.0f} mm amplitude. (To the reference itself the networked "
        f"loop is {ref.median * 1000:.1f} mm RMS off and the ideal {ideal_ref.median * 1000:.1f} mm: the paper's "
        "loop is a regulator, see the controllers beyond the paper.)"
    )
    return Claim("predictor", paper, crit, test.verdict, ev, {"rss": rss.median, "relative_rms": test.median})


def _first_unstable_rtt(rows: Sequence[dict[str, Any]], experiment: str) -> float | None:
    """The smallest mean RTT of the sweep at which most seeds are unstable."""
    g = group(rows, experiment)
    for x in sorted(g):
        if _unstable(g[x]) * 2 > len(g[x]):
            return summarise(column(g[x], "mean_rtt_s")).median
    return None


def _no_predictor(rows: Sequence[dict[str, Any]], margins: Margins) -> Claim:
    paper = "Without the predictor the system does not follow the reference and seems unstable."
    crit = (
        "two readings of the loop without predictor (the paper's, which takes the received state as the current one "
        "with the reference at arrival, and the plain delayed LQR): reproduced if both are unstable (diverged, "
        "non-finite, growing or held in a limit cycle by the clamp) in every seed at the base scenario's RTT; "
        "'not supported by the stated plant' if both are stable in every seed there while that RTT is below the "
        "analytic delay margin of the loop; otherwise partly (one reading unstable) or inconclusive"
    )
    pred = _runs(rows, "predictor")
    readings = {
        "paper's reading": _runs(rows, "no-predictor"),
        "delayed LQR": _runs(rows, "no-predictor-delayed"),
    }
    if not any(readings.values()):
        return Claim("no-predictor", paper, crit, MISSING, "")
    parts = []
    nums: dict[str, Any] = {"nominal_margin_s": margins.nominal_s, "frozen_margin_s": margins.frozen_s}
    all_unstable, all_stable = [], []
    rtt = math.nan
    for name, runs in readings.items():
        if not runs:
            continue
        n_unst = _unstable(runs)
        all_unstable.append(n_unst == len(runs))
        all_stable.append(n_unst == 0)
        rtt = summarise(column(runs, "mean_rtt_s")).median
        ratio = one_sided(paired(runs, pred), threshold=1.0, claimed="above")
        ref = summarise(column(runs, "reference_rms_error_m"))
        nums[name] = {"unstable": n_unst, "n": len(runs), "rss_ratio": ratio.median}
        parts.append(
            f"{name}: unstable in {n_unst}/{len(runs)} seeds at RTT {rtt * 1000:.0f} ms; RSS {ratio.text('.2f', '×')} "
            f"that with the predictor; {ref.median * 1000:.1f} mm RMS from the reference"
        )
    below_margin = math.isfinite(rtt) and rtt < min(margins.nominal_s, margins.frozen_s)
    if all(all_unstable):
        verdict = REPRODUCED
    elif all(all_stable) and below_margin:
        verdict = NOT_SUPPORTED
    elif any(all_unstable):
        verdict = PARTLY
    else:
        verdict = INCONCLUSIVE if not all(all_stable) else NOT
    first = {
        name: _first_unstable_rtt(rows, exp)
        for name, exp in (("paper's reading", "delay-no-predictor"), ("delayed LQR", "delay-delayed-lqr"))
    }
    onset = "; ".join(
        f"{name} unstable in most seeds from RTT {v * 1000:.0f} ms"
        if v is not None
        else f"{name} stable over the whole sweep"
        for name, v in first.items()
    )
    reason = (
        f"the stated plant's loop without predictor has an analytic delay margin of {margins.nominal_s * 1000:.0f} ms "
        f"round trip with the nominal parameters and {margins.frozen_s * 1000:.0f} ms at the schedule's worst frozen "
        f"parameters, longer than the {rtt * 1000:.0f} ms here, so it is stable there as theory says; across the delay "
        f"sweep, {onset}. The plant was not changed to force the claim."
    )
    ev = "; ".join(parts) + (f". Reason: {reason}" if verdict == NOT_SUPPORTED else f". {onset}")
    return Claim("no-predictor", paper, crit, verdict, ev, nums)


def _delay(rows: Sequence[dict[str, Any]], experiment: str = "delay") -> Claim:
    paper = "The error increases with increasing delay, quite drastically at higher delays."
    crit = (
        "every step of the base delay raises the RSS (paired ratio of consecutive steps above 1), and the rise over the "
        "last step exceeds that over the first (paired difference of the two rises above 0); reproduced if all hold"
    )
    g = group(rows, experiment)
    if len(g) < 3:
        return Claim(experiment, paper, crit, MISSING, "")
    xs = sorted(g)
    meds = [summarise(column(g[x], "rss")).median for x in xs]
    rtts = [summarise(column(g[x], "mean_rtt_s")).median for x in xs]
    steps = [one_sided(paired(g[b], g[a]), threshold=1.0, claimed="above") for a, b in itertools.pairwise(xs)]
    rise = {x: {int(r["seed"]): float(r["rss"]) for r in g[x] if r.get("rss") is not None} for x in xs}
    seeds = set.intersection(*(set(v) for v in rise.values()))
    steep_vals = [
        (rise[xs[-1]][s] - rise[xs[-2]][s]) - (rise[xs[1]][s] - rise[xs[0]][s]) for s in sorted(seeds)
    ]
    steep = one_sided(steep_vals, threshold=0.0, claimed="above")
    unst = [_unstable(g[x]) for x in xs]
    pts = ", ".join(
        f"{x * 1000:.0f} ms (RTT {r * 1000:.0f} ms): {m:.3g}" + (f" [{u} unstable]" if u else "")
        for x, r, m, u in zip(xs, rtts, meds, unst, strict=True)
    )
    rising = combine([t.verdict for t in steps])
    ev = (
        f"median RSS by base delay each way — {pts}; each step raises it: {rising} "
        f"(step ratios {', '.join(f'×{t.median:.2f} [{t.verdict}]' for t in steps)}); last rise minus first "
        f"{steep.text('.3g')} — {steep.verdict}"
    )
    verdict = combine([*(t.verdict for t in steps), steep.verdict])
    return Claim(experiment, paper, crit, verdict, ev, {"delay_s": xs, "rss": meds})


def _bandwidth(rows: Sequence[dict[str, Any]], experiment: str = "margin", key: str = "bandwidth") -> Claim:
    paper = "The bandwidth grows linearly with the delay margin."
    crit = "a straight line fits the median outgoing bandwidth against M with R² > 0.999 (the bandwidth does not vary over seeds without loss)"
    g = group(rows, experiment)
    if len(g) < 3:
        return Claim(key, paper, crit, MISSING, "")
    xs = np.array(sorted(g), dtype=float)
    ys = np.array([summarise(column(g[x], "controller_bytes_per_s")).median for x in xs])
    slope, icpt = np.polyfit(xs, ys, 1)
    pred = slope * xs + icpt
    r2 = 1 - float(np.sum((ys - pred) ** 2)) / float(np.sum((ys - ys.mean()) ** 2))
    verdict = REPRODUCED if r2 > 0.999 else NOT
    ev = f"bandwidth = {slope:.1f} B/s per value + {icpt:.0f} B/s, R² = {r2:.6f} (M = {int(xs[0])}: {ys[0]:.0f} B/s, M = {int(xs[-1])}: {ys[-1]:.0f} B/s)"
    return Claim(key, paper, crit, verdict, ev, {"slope": float(slope), "intercept": float(icpt), "r2": r2})


_MARGIN_SCENARIOS = {
    "margin": "the base scenario (every state packet answered)",
    "margin-every": "a controller that answers every 8th state packet",
    "margin-bursty": "bursty loss (Gilbert-Elliott, 20 % each way in bursts of 10)",
    "rt-margin": "real time over the testbed",
}


def _margin(rows: Sequence[dict[str, Any]], experiment: str = "margin") -> Claim:
    scenario = _MARGIN_SCENARIOS.get(experiment, experiment)
    paper = f"Performance increases with the delay margin, with quickly diminishing returns — {scenario}."
    crit = (
        "the RSS at M = 1 exceeds that at the largest M (paired ratio above 1), and the gain from M = 1 to the middle "
        "of the range exceeds the gain beyond it (paired difference of the two gains above 0); reproduced if both hold"
    )
    g = group(rows, experiment)
    if len(g) < 3:
        return Claim(experiment, paper, crit, MISSING, "")
    xs = sorted(g)
    meds = [summarise(column(g[x], "rss")).median for x in xs]
    mid = len(xs) // 2
    improves = one_sided(paired(g[xs[0]], g[xs[-1]]), threshold=1.0, claimed="above")
    r = {
        x: {int(q["seed"]): float(q["rss"]) for q in g[x] if q.get("rss") is not None}
        for x in (xs[0], xs[mid], xs[-1])
    }
    seeds = set(r[xs[0]]) & set(r[xs[mid]]) & set(r[xs[-1]])
    dim = one_sided(
        [(r[xs[0]][s] - r[xs[mid]][s]) - (r[xs[mid]][s] - r[xs[-1]][s]) for s in sorted(seeds)],
        threshold=0.0,
        claimed="above",
    )
    unst = sum(_unstable(g[x]) for x in xs)
    pts = ", ".join(f"M={int(x)}: {m:.3g}" for x, m in zip(xs, meds, strict=True))
    ev = (
        f"median RSS {pts}; RSS(M={int(xs[0])}) / RSS(M={int(xs[-1])}) {improves.text('.3f', '×')} — {improves.verdict}; "
        f"gain M={int(xs[0])}→{int(xs[mid])} minus gain M={int(xs[mid])}→{int(xs[-1])}: {dim.text('.3g')} — {dim.verdict}"
        + (f"; {unst} unstable runs" if unst else "")
    )
    return Claim(
        experiment, paper, crit, combine([improves.verdict, dim.verdict]), ev, {"margin": xs, "rss": meds}
    )


def _loss(rows: Sequence[dict[str, Any]], experiment: str = "loss") -> Claim:
    paper = "The system is robust against packet loss up to 25 % each way (56.25 % of round trips); RSS changes little."
    crit = "no unstable run at any loss rate up to 25 %, and the paired ratio of RSS at 25 % to RSS at 0 % below 2; not reproduced if a run is unstable"
    g = group(rows, experiment)
    if 0.0 not in g:
        return Claim(experiment, paper, crit, MISSING, "")
    xs = sorted(g)
    meds = {x: summarise(column(g[x], "rss")).median for x in xs}
    upto = [x for x in xs if x <= 0.25 + 1e-9]
    unst = {x: _unstable(g[x]) for x in xs}
    top = max(upto)
    ratio = one_sided(paired(g[top], g[0.0]), threshold=2.0, claimed="below")
    stable = all(unst[x] == 0 for x in upto)
    verdict = ratio.verdict if stable else NOT
    pts = ", ".join(f"{x:.0%}: {meds[x]:.3g}" + (f" [{unst[x]} unstable]" if unst[x] else "") for x in xs)
    ev = f"median RSS by loss each way — {pts}; RSS at {top:.0%} / at 0 %: {ratio.text('.2f', '×')}"
    return Claim(
        experiment,
        paper,
        crit,
        verdict,
        ev,
        {"loss": xs, "rss": [meds[x] for x in xs], "ratio_25": ratio.median},
    )


def _features(rows: Sequence[dict[str, Any]]) -> Claim:
    paper = "Each of useIntegrator, useOldControl and useEstimator improves performance."
    crit = "per feature, the paired RSS ratio (feature off / all on, same seed) lies above 1; reproduced if so for all three"
    g = group(rows, "features")
    if "all on" not in g:
        return Claim("features", paper, crit, MISSING, "")
    parts, verdicts = [], []
    nums: dict[str, Any] = {}
    for label in ("no integrator", "no old control", "no estimator"):
        test = one_sided(paired(g.get(label, []), g["all on"]), threshold=1.0, claimed="above")
        verdicts.append(test.verdict)
        nums[label] = {"ratio": test.median, "ci": [test.ci_low, test.ci_high], "verdict": test.verdict}
        parts.append(f"{label}: RSS {test.text('.3f', '×')} — {test.verdict}")
    return Claim("features", paper, crit, combine(verdicts), "; ".join(parts), nums)


def evaluate_claims(rows: Sequence[dict[str, Any]], base: Config | None = None) -> list[Claim]:
    """Every claim of the paper's offline experiments, in report order (``base``: the plan's
    base config, for the amplitude and the analytic margins; the defaults if None)."""
    cfg = base if base is not None else Config()
    margins = margins_of(cfg)
    return [
        _estimator(rows),
        _predictor(rows, cfg.reference.amplitude_m),
        _no_predictor(rows, margins),
        _delay(rows),
        _bandwidth(rows),
        _margin(rows),
        _margin(rows, "margin-every"),
        _margin(rows, "margin-bursty"),
        _loss(rows),
        _features(rows),
    ]


# --------------------------------------------------------------------------- beyond the paper


def _lambda_finding(rows: Sequence[dict[str, Any]], shared: float) -> Claim | None:
    g = group(rows, "lambda")
    if len(g) < 3:
        return None
    lams = sorted(g)
    best: dict[str, float] = {}
    parts = []
    for i, name in enumerate(_PARAMS):
        errs = [summarise(column(g[lam], f"theta_rms_error_{i}")).median for lam in lams]
        best[name] = lams[int(np.nanargmin(errs))]
        parts.append(f"{name} best at λ {best[name]:g} (RMS error {min(errs):.3g})")
    rss = [summarise(column(g[lam], "rss")).median for lam in lams]
    best_rss = lams[int(np.nanargmin(rss))]
    near = min(best.values()) <= shared <= max(best.values())
    at_shared = g.get(shared)
    cost = one_sided(paired(at_shared, g[best_rss]), threshold=1.0, claimed="above") if at_shared else None
    parts.append(f"RSS best at λ {best_rss:g} ({min(rss):.3g})")
    if cost is not None and best_rss != shared:
        parts.append(f"at the shared λ {shared:g} RSS is {cost.text('.3f', '×')} that at its best")
    long_g = group(rows, "lambda-long")
    if long_g:
        lr = [summarise(column(long_g[lam], "rss")).median for lam in sorted(long_g)]
        parts.append(
            f"with the 25-tick regression RSS is best at λ {sorted(long_g)[int(np.nanargmin(lr))]:g} ({min(lr):.3g})"
        )
    return Claim(
        "lambda",
        f"The paper tunes one shared forgetting factor near the parameters' own optimal ones (here λ = {shared:g}).",
        "the shared λ lies between the smallest and the largest of the per-parameter best λ (each the λ of least median RMS error)",
        REPRODUCED if near else NOT,
        "; ".join(parts),
        {"best": best, "best_rss": best_rss},
    )


def _estimators_finding(rows: Sequence[dict[str, Any]]) -> Claim | None:
    g = group(rows, "estimators")
    if len(g) < 2:
        return None
    pairs = (
        ("1 tick (paper)", "25 ticks", "at the default noise"),
        (
            "1 tick, 1 cm/s velocity noise",
            "25 ticks, 1 cm/s velocity noise",
            "with tenfold velocity noise (1 cm/s)",
        ),
    )
    parts, verdicts = [], []
    for one, many, where in pairs:
        if one not in g or many not in g:
            continue
        test = one_sided(paired(g[one], g[many]), threshold=1.0, claimed="above")
        verdicts.append(test.verdict)
        parts.append(
            f"{where}: RSS {summarise(column(g[one], 'rss')).median:.3g} (1 tick) against "
            f"{summarise(column(g[many], 'rss')).median:.3g} (25 ticks), ratio {test.text('.2f', '×')} — {test.verdict}"
        )
    return Claim(
        "long-baseline estimator",
        "Beyond the paper: regressing over 25 ticks instead of one cancels the sensor noise shared by the regressor and the target (errors in variables), which matters when the velocity is noisy.",
        "per noise level, the paired ratio RSS(1 tick) / RSS(25 ticks) lies above 1",
        combine(verdicts),
        "; ".join(parts),
    )


def _no_predictor_sweep(rows: Sequence[dict[str, Any]], margins: Margins) -> Claim | None:
    sweeps = {"paper's reading": "delay-no-predictor", "delayed LQR": "delay-delayed-lqr"}
    if not any(group(rows, e) for e in sweeps.values()):
        return None
    lo, hi = 0.8 * min(margins.nominal_s, margins.frozen_s), 1.25 * max(margins.nominal_s, margins.frozen_s)
    parts, ok = [], []
    for name, exp in sweeps.items():
        g = group(rows, exp)
        if not g:
            continue
        pts = []
        for x in sorted(g):
            rtt = summarise(column(g[x], "mean_rtt_s")).median
            u = _unstable(g[x])
            if rtt < lo:
                ok.append(u == 0)
            elif rtt > hi:
                ok.append(u == len(g[x]))
            pts.append(f"RTT {rtt * 1000:.0f} ms: {u}/{len(g[x])} unstable")
        parts.append(f"{name}: " + ", ".join(pts))
    pred = {**group(rows, "delay"), **group(rows, "delay-long")}
    pred_unst = sum(_unstable(v) for v in pred.values())
    parts.append(
        f"with the predictor {pred_unst} of {sum(len(v) for v in pred.values())} runs were unstable over the same delays"
    )
    return Claim(
        "no-predictor across delay",
        f"Beyond the paper: the loop without predictor is stable below its analytic delay margin ({margins.nominal_s * 1000:.0f} ms nominal, {margins.frozen_s * 1000:.0f} ms at the schedule's worst frozen parameters) and unstable well above it, in both readings; the predictor keeps the loop stable.",
        "every seed stable at mean RTTs below 0.8 × the smaller margin, every seed unstable above 1.25 × the larger; reproduced if so at every swept RTT outside that band",
        (REPRODUCED if all(ok) else NOT) if ok else INCONCLUSIVE,
        "; ".join(parts),
    )


def _gap_finding(rows: Sequence[dict[str, Any]]) -> Claim | None:
    parts, found = [], {}
    for exp, what in (
        ("gap-delay", "extra delay each way"),
        ("gap-jitter", "extra jitter (sum-of-sines variation) each way"),
    ):
        g = group(rows, exp)
        if 0.0 not in g or len(g) < 2:
            continue
        xs = sorted(g)
        ratios = [one_sided(paired(g[x], g[0.0]), threshold=2.0, claimed="above") for x in xs]
        meds = [t.median for t in ratios]
        cross = None
        for (x0, m0), (x1, m1) in itertools.pairwise(zip(xs, meds, strict=True)):
            if m0 < 2.0 <= m1:
                cross = x0 + (2.0 - m0) * (x1 - x0) / (m1 - m0)
                break
        found[exp] = cross
        pts = ", ".join(f"{x * 1000:.0f} ms: ×{m:.2f}" for x, m in zip(xs, meds, strict=True))
        parts.append(
            f"{what} — RSS relative to none: {pts}; "
            + (
                f"doubles at about {cross * 1000:.0f} ms"
                if cross is not None
                else f"does not double up to {xs[-1] * 1000:.0f} ms"
            )
        )
    if not parts:
        return None
    rt = [r for r in rows if str(r["experiment"]).startswith("rt-") and r.get("error") is None]
    rt_ratio = summarise(column(rt, "rss_ratio"))
    if rt_ratio.n:
        parts.append(
            f"the testbed's measured real-time / offline ratio in this store: {rt_ratio.text('.3f')}"
        )
    else:
        parts.append(
            "no real-time runs in this store (npcs reproduce --realtime adds the testbed's measured ratio)"
        )
    return Claim(
        "what doubles RSS",
        "Beyond the paper: the paper's real-time RSS was about twice its offline one. What a real-time path would have to add to the offline base (constant 125 ms each way, as the paper's real-time runs) to double the RSS.",
        "the paired median ratio to the run with nothing added, interpolated to 2 (informational; no verdict)",
        "measured",
        "; ".join(parts),
        {k: v for k, v in found.items()},
    )


def _arm_finding(rows: Sequence[dict[str, Any]], amplitude: float) -> Claim | None:
    g = group(rows, "arm")
    if not g:
        return None
    parts, nums = [], {}
    for lab, runs in g.items():
        rss = summarise(column(runs, "rss"))
        rel = math.sqrt(rss.median) / amplitude if rss.n and amplitude > 0 else math.nan
        axes = [summarise(column(runs, f"rss_axes_{i}")).median for i in range(3)]
        ref = summarise(column(runs, "reference_rms_error_m"))
        nums[lab] = {"rss": rss.median, "relative_rms": rel, "rss_axes": axes}
        ax_txt = ", ".join(f"{a}: {v:.3g}" for a, v in zip("xyz", axes, strict=True))
        parts.append(
            f"{lab}: RSS {rss.text(unit=' m²')} (per axis {ax_txt}), RMS 3-D deviation {rel:.1%} of the "
            f"{amplitude * 1000:.0f} mm radius; {ref.median * 1000:.1f} mm RMS from the reference"
        )
    test = one_sided(
        [math.sqrt(v) / amplitude for runs in g.values() for v in column(runs, "rss")],
        threshold=0.1,
        claimed="below",
    )
    return Claim(
        "arm",
        "Beyond the paper's one-axis model: the UR5 in MuJoCo, Cartesian accelerations turned into joint motion on site, tracks a 0.1 m circle through the same network, one NPC per axis.",
        "per run, the RMS 3-D deviation from the arm's ideal below 10 % of the radius",
        test.verdict,
        "; ".join(parts),
        nums,
    )


def beyond_findings(rows: Sequence[dict[str, Any]], base: Config | None = None) -> list[Claim]:
    """What the experiments beyond the paper show, in the same form as the claims."""
    cfg = base if base is not None else Config()
    margins = margins_of(cfg)
    found = [
        _lambda_finding(rows, cfg.controller.forgetting_factor),
        _estimators_finding(rows),
        _no_predictor_sweep(rows, margins),
        _gap_finding(rows),
        _arm_finding(rows, cfg.reference.amplitude_m),
    ]
    return [c for c in found if c is not None]


def realtime_claims(rows: Sequence[dict[str, Any]]) -> list[Claim]:
    """The paper's real-time experiments over the testbed, checked as the offline ones."""
    rt = [r for r in rows if str(r["experiment"]).startswith("rt-")]
    if not rt:
        return []
    out = [
        _delay(rows, "rt-delay"),
        _bandwidth(rows, "rt-margin", "rt-bandwidth"),
        _margin(rows, "rt-margin"),
        _loss(rows, "rt-loss"),
    ]
    ok = [r for r in rt if r.get("error") is None]
    ratio = summarise(column(ok, "rss_ratio"))
    lat = summarise(column(ok, "tick_lateness_p99_s"))
    near_two = ratio.n > 0 and 1.5 <= ratio.median <= 3.0
    if ratio.n:
        ev = f"real time / offline RSS {ratio.text('.3f')}; tick lateness p99 {lat.median * 1000:.3f} ms (median over runs)"
        if ratio.median < 1.5:
            ev += "; real time costs much less here than the paper's factor of two"
    else:
        ev = "no real-time run finished"
    out.append(
        Claim(
            "rt-vs-offline",
            "The real-time RSS was only about twice that of the offline version.",
            "the median ratio of real-time RSS to the offline RSS of the same config and seed lies between 1.5 and 3",
            REPRODUCED if near_two else NOT if ratio.n else MISSING,
            ev,
            {"ratio": ratio.median},
        )
    )
    for c in out[:4]:
        c.paper = "Real time: " + c.paper
    return out
