"""Statistics of a results table: summaries over seeds, paired comparisons and their verdicts.

A claim about an effect is judged on paired comparisons: the same seed (so the same noise,
the same network) with and without the change, one value per seed. Its verdict follows a
criterion fixed before the run:

* with at least :data:`FULL_SEEDS` seeds (the full form), a bootstrap 95 % interval of the
  median decides: ``reproduced`` when the interval lies wholly on the claimed side of the
  threshold, ``not reproduced`` when it lies wholly on the other side;
* with fewer (the quick form), every seed must agree: ``reproduced`` when every seed is on the
  claimed side, ``not reproduced`` when every seed is on the other;
* otherwise ``inconclusive``: the effect is inside the spread over seeds.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

__all__ = [
    "FULL_SEEDS",
    "REPRODUCED",
    "PARTLY",
    "NOT",
    "INCONCLUSIVE",
    "NOT_SUPPORTED",
    "MISSING",
    "VERDICTS",
    "Summary",
    "Test",
    "summarise",
    "one_sided",
    "combine",
    "group",
    "column",
    "by_seed",
    "paired",
]

REPRODUCED = "reproduced"
PARTLY = "partly"
NOT = "not reproduced"
INCONCLUSIVE = "inconclusive"
NOT_SUPPORTED = "not supported by the stated plant"
MISSING = "not run"
VERDICTS = (REPRODUCED, PARTLY, NOT, INCONCLUSIVE, NOT_SUPPORTED, MISSING)

FULL_SEEDS = 8
"""From this many paired seeds on, the bootstrap interval decides; below, every seed must agree."""
BOOTSTRAP = 4000
"""Bootstrap resamples for the interval of a median (seeded: the same table, the same interval)."""


def _clean(values: Iterable[float | None]) -> np.ndarray:
    return np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)


def _median_interval(x: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """Bootstrap 95 % percentile interval of the median of ``x``."""
    if x.size < 2:
        return (float(x[0]), float(x[0])) if x.size else (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    boots = np.median(rng.choice(x, size=(BOOTSTRAP, x.size), replace=True), axis=1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(lo), float(hi)


@dataclass
class Summary:
    """Median over seeds with its interquartile range and the bootstrap interval of the median."""

    n: int
    median: float
    q25: float
    q75: float
    ci_low: float
    ci_high: float

    def text(self, fmt: str = ".3g", unit: str = "") -> str:
        if self.n == 0 or not math.isfinite(self.median):
            return "n/a"
        if self.n == 1:
            return f"{self.median:{fmt}}{unit} (n=1)"
        s = f"{self.median:{fmt}}{unit} (IQR {self.q25:{fmt}}–{self.q75:{fmt}}"
        if self.n >= FULL_SEEDS:
            s += f"; 95 % CI of median {self.ci_low:{fmt}}–{self.ci_high:{fmt}}"
        return s + f"; n={self.n})"


def summarise(values: Iterable[float | None], *, seed: int = 0) -> Summary:
    x = _clean(values)
    if x.size == 0:
        return Summary(0, math.nan, math.nan, math.nan, math.nan, math.nan)
    q25, med, q75 = (float(v) for v in np.percentile(x, [25, 50, 75]))
    lo, hi = _median_interval(x, seed)
    return Summary(int(x.size), med, q25, q75, lo, hi)


@dataclass
class Test:
    """A one-sided test of per-seed values against a threshold, and its verdict."""

    values: list[float]
    threshold: float
    claimed: Literal["above", "below"]
    median: float
    ci_low: float
    ci_high: float
    agree: int
    verdict: str

    @property
    def n(self) -> int:
        return len(self.values)

    def text(self, fmt: str = ".3g", prefix: str = "") -> str:
        if not self.values:
            return "n/a"
        s = f"{prefix}{self.median:{fmt}}"
        if self.n >= FULL_SEEDS:
            s += f" (95 % CI {prefix}{self.ci_low:{fmt}}–{prefix}{self.ci_high:{fmt}}"
        else:
            s += f" (range {prefix}{min(self.values):{fmt}}–{prefix}{max(self.values):{fmt}}"
        side = ">" if self.claimed == "above" else "<"
        return s + f"; {side} {self.threshold:g} in {self.agree}/{self.n} seeds)"


def one_sided(
    values: Iterable[float | None], *, threshold: float, claimed: Literal["above", "below"]
) -> Test:
    """Judge whether the per-seed ``values`` lie on the ``claimed`` side of ``threshold``."""
    x = _clean(values)
    if x.size == 0:
        return Test([], threshold, claimed, math.nan, math.nan, math.nan, 0, MISSING)
    med = float(np.median(x))
    lo, hi = _median_interval(x)
    above = x > threshold
    below = x < threshold
    yes, no = (above, below) if claimed == "above" else (below, above)
    agree = int(yes.sum())
    if x.size >= FULL_SEEDS:
        lo_yes = lo > threshold if claimed == "above" else hi < threshold
        lo_no = hi < threshold if claimed == "above" else lo > threshold
        verdict = REPRODUCED if lo_yes else NOT if lo_no else INCONCLUSIVE
    else:
        verdict = REPRODUCED if yes.all() else NOT if no.all() else INCONCLUSIVE
    return Test([float(v) for v in x], threshold, claimed, med, lo, hi, agree, verdict)


def combine(verdicts: Sequence[str]) -> str:
    """One verdict for a claim made of parts: every part reproduced -> reproduced; some ->
    partly; every part not reproduced -> not reproduced; otherwise inconclusive."""
    v = [x for x in verdicts if x != MISSING]
    if not v:
        return MISSING
    if all(x == REPRODUCED for x in v):
        return REPRODUCED
    if any(x == REPRODUCED for x in v):
        return PARTLY
    if all(x == NOT for x in v):
        return NOT
    return INCONCLUSIVE


def group(rows: Sequence[dict[str, Any]], experiment: str) -> dict[Any, list[dict[str, Any]]]:
    """Rows of one experiment by their varied value (numeric value, else label), in plan order."""
    out: dict[Any, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r["experiment"] == experiment and r.get("error") is None:
            key = r["value"] if r.get("value") is not None else r["label"]
            out[key].append(r)
    return dict(out)


def column(rows: Sequence[dict[str, Any]], key: str) -> list[float]:
    """The finite values of ``key`` over ``rows``."""
    return [float(r[key]) for r in rows if r.get(key) is not None and math.isfinite(float(r[key]))]


def by_seed(rows: Sequence[dict[str, Any]], key: str = "rss") -> dict[int, float]:
    return {int(r["seed"]): float(r[key]) for r in rows if r.get(key) is not None}


def paired(
    a: Sequence[dict[str, Any]],
    b: Sequence[dict[str, Any]],
    key: str = "rss",
    *,
    how: Literal["ratio", "difference"] = "ratio",
) -> list[float]:
    """Per seed present in both, ``a / b`` (``b > 0``) or ``a - b`` of ``key``."""
    x, y = by_seed(a, key), by_seed(b, key)
    if how == "ratio":
        return [x[s] / y[s] for s in sorted(x) if s in y and y[s] > 0 and math.isfinite(x[s] / y[s])]
    return [x[s] - y[s] for s in sorted(x) if s in y and math.isfinite(x[s] - y[s])]
