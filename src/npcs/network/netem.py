"""Delays and losses as Linux's netem draws them (tc-netem(8)), pure: a Generator in, samples out.

**Delay** ``delay MEAN [JITTER [CORRELATION]] [distribution NAME]``. Each packet draws a
uniform ``u`` in [0, 1), correlated with the previous packet's as netem correlates it,
``u_k = (1 - c) v_k + c u_{k-1}`` with ``v_k`` fresh (so a high correlation also narrows the
spread, as in netem); the delay is ``mean + jitter * T(u)``, never below zero, with

- ``uniform`` (netem's draw without a table): ``T(u) = 2 u - 1``, within ``mean +- jitter``;
- ``normal``: the standard normal quantile;
- ``pareto``: netem's table, a Pareto of shape 3 moved to mean 0 and scaled by 4/3,
  ``T(u) = 4/3 ((1 - u)^(-1/3) - 1.5)``;
- ``paretonormal``: netem's table, a quarter normal and three quarters Pareto at the same
  quantile, ``T(u) = (Phi^-1(u) + 3 P(u)) / 4``;
- ``table``: an empirical distribution from a file: a netem ``.dist`` table (values in units
  of 1/8192), or delay samples (one per line, or an npcs trace CSV's received delays) made
  into standardised quantiles (mean 0, standard deviation 1), as netem's maketable does.

netem's tables hold 16-bit values in units of 1/8192, so ``T`` stays within [-4, 4); so does
it here. Without ``distribution`` the kernel draws uniformly (tc-netem(8)'s text says normal,
but it loads no table unless one is named); so does :func:`parse_netem_delay`.

**Loss** ``loss gemodel p [r [1-h [1-k]]]``: the Gilbert-Elliott model with netem's four
parameters, ``p`` good to bad, ``r`` bad to good (default ``1 - p``), ``1-h`` the loss
probability in the bad state (default 1), ``1-k`` in the good state (default 0). A packet's
loss is drawn in the state it finds, after the transition is drawn, as the kernel does; the
chain starts in the good state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .delay import DelayFunction
from .loss import LossModel

__all__ = [
    "DISTRIBUTIONS",
    "NetemDelaySpec",
    "NetemError",
    "parse_netem_delay",
    "parse_time",
    "parse_percent",
    "correlated_uniforms",
    "quantile",
    "load_table",
    "sample_delays",
    "GEModel",
    "sample_gemodel",
    "TABLE_LIMIT",
    "NetemDelay",
    "GEModelLoss",
]

FloatArray = NDArray[np.float64]

from ..netem_syntax import (  # noqa: E402  (the syntax lives below the config)
    DISTRIBUTIONS,
    TABLE_LIMIT,
    NetemDelaySpec,
    NetemError,
    parse_netem_delay,
    parse_percent,
    parse_time,
)

# --------------------------------------------------------------------------- sampling


def correlated_uniforms(
    rng: np.random.Generator, n: int, correlation: float, last: float | None = None
) -> FloatArray:
    """``n`` uniforms with netem's correlation ``u_k = (1 - c) v_k + c u_{k-1}``.

    ``last`` is the previous draw (None: a fresh uniform, as netem starts).
    """
    c = float(correlation)
    if c == 0.0:
        return rng.random(n)
    u_prev = rng.random() if last is None else float(last)
    v = rng.random(n)
    from scipy.signal import lfilter

    out, _ = lfilter([1.0 - c], [1.0, -c], v, zi=[c * u_prev])
    return np.asarray(out, dtype=float)


def _pareto(u: FloatArray) -> FloatArray:
    return (4.0 / 3.0) * ((1.0 - u) ** (-1.0 / 3.0) - 1.5)


def quantile(distribution: str, u: FloatArray, table: FloatArray | None = None) -> FloatArray:
    """``T(u)`` of a distribution: the standardised value for uniforms ``u``, within netem's range."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, np.nextafter(1.0, 0.0))
    if distribution == "uniform":
        return 2.0 * u - 1.0
    if distribution == "normal":
        from scipy.special import ndtri

        t = ndtri(np.clip(u, 1e-12, 1.0 - 1e-12))
    elif distribution == "pareto":
        t = _pareto(u)
    elif distribution == "paretonormal":
        from scipy.special import ndtri

        t = (ndtri(np.clip(u, 1e-12, 1.0 - 1e-12)) + 3.0 * np.minimum(_pareto(u), TABLE_LIMIT)) / 4.0
    elif distribution == "table":
        if table is None or table.size == 0:
            raise NetemError("distribution table needs its table")
        t = table[np.minimum((u * table.size).astype(np.int64), table.size - 1)]
    else:
        raise NetemError(f"unknown distribution {distribution!r} (one of {', '.join(DISTRIBUTIONS)})")
    return np.clip(t, -TABLE_LIMIT, TABLE_LIMIT)


def load_table(path: str | Path) -> FloatArray:
    """The standardised quantiles of a table file, sorted.

    A netem ``.dist`` file (integers; ``#`` comments) is read as values in units of 1/8192.
    Otherwise the numbers are delay samples (one per line, or the ``delay_s`` column of an npcs
    trace CSV, its lost rows left out), standardised to mean 0 and standard deviation 1.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise NetemError(f"{p}: cannot read: {getattr(err, 'strerror', None) or err}") from None
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if lines and "," in lines[0]:
        from .delay import TraceDelay, TraceError

        try:
            samples = TraceDelay.from_csv(p).delays
        except TraceError as err:
            raise NetemError(str(err)) from None
        return _standardise(samples, p)
    try:
        values = np.array([float(w) for ln in lines for w in ln.split()])
    except ValueError:
        raise NetemError(f"{p}: not a table of numbers") from None
    if values.size < 2:
        raise NetemError(f"{p}: a table needs at least two values")
    if np.all(values == np.round(values)) and np.abs(values).max() > TABLE_LIMIT:
        return np.sort(values / 8192.0)  # netem's .dist: already standardised, scaled by 8192
    return _standardise(values, p)


def _standardise(samples: FloatArray, source: Path) -> FloatArray:
    if samples.size < 2 or not np.all(np.isfinite(samples)):
        raise NetemError(f"{source}: needs at least two finite samples")
    std = float(samples.std())
    if std == 0.0:
        raise NetemError(f"{source}: the samples do not vary (a constant delay needs no table)")
    return np.sort((samples - samples.mean()) / std)


def sample_delays(
    spec: NetemDelaySpec,
    rng: np.random.Generator,
    n: int,
    *,
    table: FloatArray | None = None,
    last_u: float | None = None,
) -> tuple[FloatArray, float | None]:
    """``n`` consecutive packets' delays [s] and the last uniform (to continue the sequence)."""
    if spec.jitter_s == 0.0:
        return np.full(n, max(spec.mean_s, 0.0)), last_u
    u = correlated_uniforms(rng, n, spec.correlation, last_u)
    t = quantile(spec.distribution, u, table)
    return np.maximum(spec.mean_s + spec.jitter_s * t, 0.0), float(u[-1]) if n else last_u


@dataclass(frozen=True)
class GEModel:
    """netem's ``gemodel p r 1-h 1-k``: transitions ``p`` (good to bad) and ``r`` (bad to good),
    loss probabilities ``one_minus_h`` (bad) and ``one_minus_k`` (good)."""

    p: float
    r: float
    one_minus_h: float = 1.0
    one_minus_k: float = 0.0

    @property
    def loss_rate(self) -> float:
        """The stationary loss probability ``pi_B (1-h) + pi_G (1-k)``."""
        if self.p + self.r == 0.0:
            return self.one_minus_k
        bad = self.p / (self.p + self.r)
        return bad * self.one_minus_h + (1.0 - bad) * self.one_minus_k


def sample_gemodel(
    model: GEModel, rng: np.random.Generator, n: int, bad: bool = False
) -> tuple[NDArray[np.bool_], bool]:
    """``n`` consecutive packets' losses and the state after them (``bad``)."""
    draws = rng.random((n, 2))
    lost = np.empty(n, dtype=bool)
    p, r, lb, lg = model.p, model.r, model.one_minus_h, model.one_minus_k
    for i in range(n):
        move, loss = draws[i]
        if bad:
            lost[i] = loss < lb
            bad = not move < r
        else:
            lost[i] = loss < lg
            bad = move < p
    return lost, bad


def check_probability(value: float, name: str) -> float:
    if not (0.0 <= value <= 1.0 and math.isfinite(value)):
        raise NetemError(f"{name} must be within 0 .. 1 (got {value})")
    return value


# --------------------------------------------------------------------------- the channel's adaptors

_BLOCK = 4096


class NetemDelay(DelayFunction):
    """A channel's netem delay: one draw per delivered packet, in send order, in blocks of
    4096 (the channel rule takes them one by one; ``at(t)`` ignores ``t``: netem's delay
    depends on the packet sequence, not on time)."""

    def __init__(self, spec: NetemDelaySpec, rng: np.random.Generator) -> None:
        self.spec = spec
        self._rng = rng
        self._table = (
            load_table(spec.table_path) if spec.distribution == "table" and spec.table_path else None
        )
        if spec.distribution == "table" and self._table is None:
            raise NetemError("distribution table needs a file")
        self._last: float | None = None
        # the first block now, not in a real-time loop's first packet (the first draw imports scipy)
        self._first: FloatArray | None = self._draw()

    def _draw(self) -> FloatArray:
        d, self._last = sample_delays(self.spec, self._rng, _BLOCK, table=self._table, last_u=self._last)
        return d

    def block(self) -> FloatArray:
        """The next 4096 packets' delays [s] (the channel rule asks as it runs out)."""
        if self._first is not None:
            d, self._first = self._first, None
            return d
        return self._draw()

    def channel_kwargs(self) -> dict[str, Any]:
        from ..rules import DELAY_KINDS

        return {"delay_kind": DELAY_KINDS["drawn"], "delay_source": self.block}

    @property
    def mean_s(self) -> float:
        return self.spec.mean_s


class GEModelLoss(LossModel):
    """A channel's netem ``gemodel`` loss, drawn in blocks of 4096 packets."""

    def __init__(self, model: GEModel, rng: np.random.Generator) -> None:
        self.model = model
        self.rate = model.loss_rate
        self._rng = rng
        self._bad = False

    def block(self) -> NDArray[np.bool_]:
        """The next 4096 packets' losses."""
        lost, self._bad = sample_gemodel(self.model, self._rng, _BLOCK, self._bad)
        return lost

    def channel_kwargs(self) -> dict[str, Any]:
        from ..rules import LOSS_KINDS

        return {"loss_kind": LOSS_KINDS["drawn"], "loss_source": self.block}
