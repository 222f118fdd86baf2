"""A one-way channel: delay function, loss model, and optionally a rate-limited drop-tail queue.

``transmit(t_send, n_bytes)`` returns the arrival time or None when the packet is lost.
Reordering is not modelled separately: it falls out of a delay that falls faster than time
passes between two sends.
"""

from __future__ import annotations

import numpy as np

from ..config import NETEM_KINDS, ChannelConfig, Config, DelayConfig, LossConfig
from ..seeding import stream
from .delay import ConstantDelay, DelayFunction, SumOfSinesDelay, TraceDelay
from .loss import BernoulliLoss, GilbertElliottLoss, LossModel, NoLoss

__all__ = ["Channel", "channel_streams", "make_channel", "make_channels", "make_delay", "make_loss"]


class Channel:
    """Delay + loss (+ serialisation at ``rate_bps`` behind a queue of ``queue_bytes``).

    Parameters
    ----------
    delay : DelayFunction
    loss : LossModel
    rate_bps : float or None
        Capacity [bit/s]; None for none.
    queue_bytes : int or None
        Bytes that may wait for the link; a packet that does not fit is dropped.
    """

    def __init__(
        self,
        delay: DelayFunction,
        loss: LossModel,
        *,
        rate_bps: float | None = None,
        queue_bytes: int | None = None,
    ) -> None:
        self.delay = delay
        self.loss = loss
        self.rate_bps = rate_bps
        self.queue_bytes = queue_bytes
        self._busy_until = 0.0
        self.sent = 0
        self.lost = 0
        self.queue_drops = 0
        self.bytes_sent = 0

    def transmit(self, t_send: float, n_bytes: int) -> float | None:
        self.sent += 1
        self.bytes_sent += n_bytes
        if self.loss.lost() or self.delay.lost_at(t_send):  # the loss model draws for every packet
            self.lost += 1
            return None
        depart = t_send
        if self.rate_bps is not None:
            start = self._busy_until if self._busy_until > t_send else t_send
            if self.queue_bytes is not None:
                backlog = (start - t_send) * self.rate_bps / 8.0
                if backlog + n_bytes > self.queue_bytes:
                    self.queue_drops += 1
                    return None
            depart = start + n_bytes * 8.0 / self.rate_bps
            self._busy_until = depart
        return depart + self.delay.at(t_send)


def make_delay(cfg: DelayConfig, rng: np.random.Generator) -> DelayFunction:
    if cfg.kind == "constant":
        return ConstantDelay(cfg.base_s)
    if cfg.kind == "sines":
        return SumOfSinesDelay(cfg.base_s, cfg.variation_s, cfg.base_freq_hz, cfg.n_freqs, rng)
    if cfg.kind in NETEM_KINDS:
        from .netem import NetemDelay, NetemDelaySpec

        path = None if cfg.path is None else str(cfg.path)
        return NetemDelay(NetemDelaySpec(cfg.base_s, cfg.jitter_s, cfg.correlation, cfg.kind, path), rng)
    assert cfg.path is not None
    return TraceDelay.from_csv(cfg.path)


def make_loss(cfg: LossConfig, rng: np.random.Generator) -> LossModel:
    if cfg.kind == "none" or (cfg.kind != "gemodel" and cfg.rate == 0.0):
        return NoLoss()
    if cfg.kind == "gemodel":
        from .netem import GEModel, GEModelLoss

        r = 1.0 - cfg.p if cfg.r is None else cfg.r
        return GEModelLoss(GEModel(cfg.p, r, cfg.one_minus_h, cfg.one_minus_k), rng)
    if cfg.kind == "bernoulli":
        return BernoulliLoss(cfg.rate, rng)
    return GilbertElliottLoss(cfg.rate, cfg.mean_burst, rng)


def make_channel(
    cfg: ChannelConfig, delay_rng: np.random.Generator, loss_rng: np.random.Generator
) -> Channel:
    return Channel(
        make_delay(cfg.delay, delay_rng),
        make_loss(cfg.loss, loss_rng),
        rate_bps=cfg.rate_bps,
        queue_bytes=cfg.queue_bytes,
    )


def channel_streams(cfg: Config, name: str) -> tuple[np.random.Generator, np.random.Generator]:
    """The delay-phase and loss streams of channel ``name`` ('forward' or 'feedback') of a run."""
    ch: ChannelConfig = getattr(cfg.network, name)
    seed = cfg.sim.seed
    return stream(seed, f"{name}.delay", ch.delay.seed), stream(seed, f"{name}.loss", ch.loss.seed)


def make_channels(cfg: Config) -> tuple[Channel, Channel]:
    """A run's (forward, feedback) channels; every runner builds them the same way, so the same
    seed gives the same delays and the same losses offline and in real time."""
    return (
        make_channel(cfg.network.forward, *channel_streams(cfg, "forward")),
        make_channel(cfg.network.feedback, *channel_streams(cfg, "feedback")),
    )
