"""What the analysis takes from a config's network: RTT distributions and loss chains.

* **RTT.** The round trip of the state packet of tick ``m`` and its answer, in plant ticks
  (the tick its answer becomes usable minus ``m``), sampled from the config's own channels
  over the run: constant delays give one value, the sum of sines, a trace or netem's draws a
  histogram. The analysis treats successive round trips as independent draws from it (exact
  for constant and for netem's uncorrelated draws; for the sines, which change slowly, an
  approximation).
* **The controller's RTT estimate** is the round trip of the packet the plant reported in
  use, so it has its own distribution (fast packets are more often the newest) and repeats
  while that packet stays in use: a Markov chain fitted to the same samples, independent of
  the current round trip.
* **Overtaken states.** A state packet that arrives after a newer one gets no answer; its
  probability adds to the feedback loss.
* **Loss.** Each channel is a Markov chain of packet states with a loss probability per
  state: none and Bernoulli have one state, Gilbert-Elliott (``gilbert``, ``gemodel``) two.
  The forward chain moves only when a control packet is sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..config import Config, LossConfig

__all__ = ["LossChain", "RttModel", "combine", "loss_chain", "rtt_model"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class LossChain:
    """Packet states: ``transition`` (row: from), and the loss probability in each."""

    transition: FloatArray
    loss: FloatArray

    @property
    def stationary(self) -> FloatArray:
        return _stationary(self.transition)

    @property
    def rate(self) -> float:
        return float(self.stationary @ self.loss)


def _stationary(p: FloatArray) -> FloatArray:
    n = p.shape[0]
    if n == 1:
        return np.ones(1)
    a = np.vstack([p.T - np.eye(n), np.ones((1, n))])
    b = np.zeros(n + 1)
    b[-1] = 1.0
    pi = np.linalg.lstsq(a, b, rcond=None)[0]
    pi = np.clip(pi, 0.0, None)
    return np.asarray(pi / pi.sum())


def loss_chain(cfg: LossConfig) -> LossChain:
    """The chain of one channel's loss config (the conventions of npcs.network.loss/netem)."""
    if cfg.kind == "none" or (cfg.kind in ("bernoulli", "gilbert") and cfg.rate == 0.0):
        return LossChain(np.ones((1, 1)), np.zeros(1))
    if cfg.kind == "bernoulli":
        return LossChain(np.ones((1, 1)), np.array([cfg.rate]))
    if cfg.kind == "gilbert":
        # the state is drawn, then the packet is lost in the bad state
        p_bg = 1.0 / cfg.mean_burst
        p_gb = min(1.0, cfg.rate * p_bg / (1.0 - cfg.rate))
        return LossChain(np.array([[1.0 - p_gb, p_gb], [p_bg, 1.0 - p_bg]]), np.array([0.0, 1.0]))
    # gemodel: the packet's fate is drawn in the current state, then the state moves
    r = 1.0 - cfg.p if cfg.r is None else cfg.r
    return LossChain(
        np.array([[1.0 - cfg.p, cfg.p], [r, 1.0 - r]]), np.array([cfg.one_minus_k, cfg.one_minus_h])
    )


@dataclass(frozen=True)
class RttModel:
    """Distributions over ticks 0, 1, ... of the round trip and of the controller's estimate,
    and the probability that a state packet is overtaken."""

    rtt_pmf: FloatArray
    estimate_pmf: FloatArray
    overtaken: float
    constant: bool
    overtaken_chain: LossChain | None = None
    """States overtaken or not as a two-state chain fitted to the samples (an overtaken state
    is mostly followed by the one that overtook it), None when none is."""
    estimate_chain: tuple[IntArray, FloatArray] | None = None
    """The estimate's values (merged as :meth:`estimates` merges them) and their transition
    matrix fitted to the samples (the packet in use changes only when a newer one arrives,
    so the estimate repeats), None when it is constant."""

    @property
    def mean_rtt_ticks(self) -> float:
        return float(np.arange(self.rtt_pmf.size) @ self.rtt_pmf)

    @property
    def max_rtt(self) -> int:
        return int(np.nonzero(self.rtt_pmf)[0][-1])

    def estimates(self, max_groups: int) -> list[tuple[int, float]]:
        """The estimate's values and probabilities, merged into at most ``max_groups`` bins of
        equal probability (each at its median)."""
        vals = np.nonzero(self.estimate_pmf)[0]
        probs = self.estimate_pmf[vals]
        if vals.size <= max_groups:
            return [(int(v), float(p)) for v, p in zip(vals, probs, strict=True)]
        cdf = np.cumsum(probs)
        edges = np.searchsorted(cdf, np.linspace(0.0, 1.0, max_groups + 1)[1:-1])
        out = []
        for chunk_v, chunk_p in zip(np.split(vals, edges), np.split(probs, edges), strict=True):
            if chunk_v.size == 0:
                continue
            mid = np.searchsorted(np.cumsum(chunk_p), 0.5 * chunk_p.sum())
            out.append((int(chunk_v[min(mid, chunk_v.size - 1)]), float(chunk_p.sum())))
        return out


def _delays(channel: object, times: FloatArray) -> FloatArray:
    from ..network.netem import NetemDelay

    delay = channel.delay  # type: ignore[attr-defined]
    if isinstance(delay, NetemDelay):
        blocks = []
        total = 0
        while total < times.size:
            b = np.asarray(delay.block(), dtype=float)
            blocks.append(b)
            total += b.size
        return np.concatenate(blocks)[: times.size]
    return np.asarray(delay.at_array(times), dtype=float)


def _arrival_ticks(t: FloatArray, dt: float) -> IntArray:
    """The first tick k with k dt >= t (the plant takes what has arrived by its tick)."""
    k = np.ceil(t / dt).astype(np.int64)
    k = np.where((k - 1) * dt >= t, k - 1, k)
    k = np.where(k * dt < t, k + 1, k)
    return np.asarray(k)


def rtt_model(cfg: Config, *, tail: float = 5e-4, groups: int = 8) -> RttModel:
    """Sample the config's channels (without loss) over its run, from the evaluation start.

    The round trip's upper ``tail`` of probability is folded into the largest kept value, so
    a heavy tail does not make the lifted state huge; the estimate is merged into at most
    ``groups`` values.
    """
    from ..network.channel import make_channels

    dt = cfg.sim.time_step_s
    n = cfg.n_ticks
    forward, feedback = make_channels(cfg)
    t = np.arange(n, dtype=np.float64) * dt
    fb = _delays(feedback, t)
    at_controller = np.asarray(t + fb, dtype=np.float64)
    fw = _delays(forward, at_controller)
    ticks = _arrival_ticks(at_controller + fw, dt)
    m = np.arange(n)
    rtt = ticks - m
    # a state overtaken by a newer one is not answered
    later_min = np.minimum.accumulate(at_controller[::-1])[::-1]
    later_min = np.append(later_min[1:], np.inf)
    overtaken = at_controller > later_min
    # the packet in use at the end of each tick: the newest answer arrived by then
    horizon = int(ticks.max()) + 2
    newest = np.full(horizon, -1, dtype=np.int64)
    ok = ~overtaken
    # which answers make the round trip: thinned at the channels' long-run loss rates (a fixed
    # seed: the analysis is deterministic), for the estimate's distribution only
    through = (1.0 - loss_chain(cfg.network.feedback.loss).rate) * (
        1.0 - loss_chain(cfg.network.forward.loss).rate
    )
    arrived = ok & (np.random.default_rng(12345).random(n) < through)
    np.maximum.at(newest, np.minimum(ticks[arrived], horizon - 1), m[arrived])
    newest = np.maximum.accumulate(newest)
    start = min(math.ceil(cfg.sim.eval_start_s / dt), n - 1)
    window = np.arange(start, n)
    in_use = newest[np.minimum(window - 1, horizon - 1)]
    est = rtt[in_use[in_use >= 0]]
    rtt_w = rtt[window][ok[window]]
    if rtt_w.size == 0 or est.size == 0:
        rtt_w = rtt[ok] if ok.any() else rtt
        est = rtt_w
    constant = bool(np.all(rtt_w == rtt_w[0]) and np.all(est == rtt_w[0]))
    pmf = _fold(np.bincount(rtt_w).astype(float), tail)
    epmf = _fold(np.bincount(est).astype(float), tail)
    ot = overtaken[window]
    model = RttModel(pmf, epmf, float(ot.mean()), constant, _two_state(ot))
    values = np.array([v for v, _ in model.estimates(groups)], dtype=np.int64)
    if values.size < 2:
        return model
    index = np.abs(est[:, None] - values[None, :]).argmin(axis=1)
    counts = np.zeros((values.size, values.size))
    np.add.at(counts, (index[:-1], index[1:]), 1.0)
    counts += 1e-9  # no empty row
    chain = (values, np.asarray(counts / counts.sum(axis=1, keepdims=True)))
    return RttModel(pmf, epmf, model.overtaken, constant, model.overtaken_chain, chain)


def _two_state(flags: NDArray[np.bool_]) -> LossChain | None:
    """A two-state chain (state 1: flagged) with the transition counts of ``flags``."""
    if not flags.any():
        return None
    f = flags.astype(np.int64)
    counts = np.zeros((2, 2))
    np.add.at(counts, (f[:-1], f[1:]), 1.0)
    counts += 0.5  # no empty row
    return LossChain(np.asarray(counts / counts.sum(axis=1, keepdims=True)), np.array([0.0, 1.0]))


def combine(loss: LossChain, overtaken: LossChain | None) -> LossChain:
    """The feedback as the controller sees it: a state is missing when lost or overtaken
    (independent chains, their product)."""
    if overtaken is None:
        return loss
    p = np.asarray(np.kron(loss.transition, overtaken.transition), dtype=np.float64)
    q = np.asarray(1.0 - np.kron(1.0 - loss.loss, 1.0 - overtaken.loss), dtype=np.float64)
    return LossChain(p, q)


def _fold(counts: FloatArray, tail: float) -> FloatArray:
    p = counts / counts.sum()
    cdf = np.cumsum(p)
    last = int(np.searchsorted(cdf, 1.0 - tail))
    last = min(last, p.size - 1)
    out = p[: last + 1].copy()
    out[last] += p[last + 1 :].sum()
    return np.asarray(out)
