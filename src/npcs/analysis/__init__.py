"""Exact stability and expected cost of the networked loop under delay and loss.

For the axis plant with constant parameters and the paper's LQR law, the loop is a linear
system whose matrices depend on which packets arrive and when. :mod:`.lifted` writes one plant
tick of it as a matrix on a lifted state (plant, error to the ideal, the controller's timeline
and the compensator's register); :mod:`.mjls` takes the stationary second moments over the
network's randomness (independent draws or the Gilbert-Elliott chains, a Markov jump linear
system); :mod:`.network` reads the RTT distribution and the loss chains from a config;
:func:`npcs.control.lqr.axis_delay_margin` gives the continuous loop's delay margin;
:func:`analyze` puts them together
(``npcs analyze``, docs/analysis.md).
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "AnalysisUnsupported",
    "analyze",
    "boundary_rtt_ticks",
    "check_supported",
    "constant_rtt_radius",
    "simulate_check",
]

_WHERE: dict[str, str] = {}


def __getattr__(name: str) -> Any:
    # loaded on first use: ``npcs analyze``'s parser (npcs.analysis.cli) needs none of them
    if name not in __all__:
        raise AttributeError(f"module 'npcs.analysis' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f".{_WHERE.get(name, 'core')}", __name__), name)
