"""Which channel features the compiled offline engine does not have (yet).

The object engine runs every channel feature; the compiled engine covers the delay kinds and
loss models it was written for. :func:`needs_objects` says when a config must run on the
object engine, so ``sim.engine = "auto"`` picks it and ``"compiled"`` can refuse.
"""

from __future__ import annotations

from ..config import ChannelConfig, Config

__all__ = ["needs_objects", "channel_needs_objects"]


def channel_needs_objects(ch: ChannelConfig) -> str | None:
    """Why this channel needs the object engine, or None."""
    from ..config import NETEM_KINDS

    if ch.delay.kind in NETEM_KINDS:
        return f"netem's {ch.delay.kind} delay"
    if ch.loss.kind == "gemodel":
        return "netem's gemodel loss"
    if ch.delay.kind == "trace" and ch.delay.path is not None:
        from .delay import TraceDelay, TraceError

        try:
            if TraceDelay.from_csv(ch.delay.path).has_loss:
                return "a delay trace with a lost column"
        except TraceError:
            return None  # the run itself reports the file's problem
    return None


def needs_objects(cfg: Config) -> bool:
    """True when a channel of ``cfg`` uses a feature only the object engine has."""
    return any(channel_needs_objects(ch) is not None for ch in (cfg.network.forward, cfg.network.feedback))
