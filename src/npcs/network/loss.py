"""Packet loss models: none, Bernoulli, and Gilbert-Elliott bursts.

Each draws from its own ``numpy.random.Generator`` in blocks, so a seed fixes which packets
are lost whatever else the run does. These classes describe a loss model; the draws are the
channel rule's (:class:`npcs.rules.ChannelCore`), which ``lost()`` calls as every engine does.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["LossModel", "NoLoss", "BernoulliLoss", "GilbertElliottLoss"]


class LossModel:
    """``lost()`` answers, packet by packet, whether this one is dropped."""

    rate: float = 0.0
    _core: Any = None

    def channel_kwargs(self) -> dict[str, Any]:
        """The loss's part of a :class:`npcs.rules.ChannelCore`'s parameters."""
        return {}

    def lost(self) -> bool:
        """Draw the next packet's fate (a model of its own: it does not share the draws of a
        channel built from it)."""
        if self._core is None:
            from ..rules import ChannelCore

            self._core = ChannelCore(**self.channel_kwargs())
        return bool(self._core.lost_next())


class NoLoss(LossModel):
    pass


class BernoulliLoss(LossModel):
    """Each packet is lost independently with probability ``rate``."""

    def __init__(self, rate: float, rng: np.random.Generator) -> None:
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"loss rate must be in [0, 1), got {rate}")
        self.rate = float(rate)
        self.rng = rng

    def channel_kwargs(self) -> dict[str, Any]:
        from ..rules import LOSS_KINDS

        return {"loss_kind": LOSS_KINDS["bernoulli"], "rate": self.rate, "rng": self.rng}


class GilbertElliottLoss(LossModel):
    """Two-state Markov loss: every packet in the bad state is lost, none in the good state.

    Parameterised by the long-run ``rate`` (the bad state's stationary probability) and the
    ``mean_burst`` length in packets (the bad state's mean stay): ``p_bg = 1 / mean_burst``
    and ``p_gb = rate p_bg / (1 - rate)``; the chain starts in its stationary distribution.
    """

    def __init__(self, rate: float, mean_burst: float, rng: np.random.Generator) -> None:
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"loss rate must be in [0, 1), got {rate}")
        if mean_burst < 1.0:
            raise ValueError(f"mean burst must be >= 1 packet, got {mean_burst}")
        self.rate = float(rate)
        self.mean_burst = float(mean_burst)
        self.p_bad_to_good = 1.0 / mean_burst
        self.p_good_to_bad = min(1.0, rate * self.p_bad_to_good / (1.0 - rate))
        self.rng = rng

    def channel_kwargs(self) -> dict[str, Any]:
        from ..rules import LOSS_KINDS

        return {
            "loss_kind": LOSS_KINDS["gilbert"],
            "rate": self.rate,
            "mean_burst": self.mean_burst,
            "rng": self.rng,
        }
