"""netem's delay syntax (tc-netem(8)): ``[delay] TIME [JITTER [CORRELATION]] [distribution NAME]``.

Pure parsing, below the config (which reads ``network.<dir>.delay.netem`` with it) and the
network models (:mod:`npcs.network.netem` samples what it describes).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "DISTRIBUTIONS",
    "TABLE_LIMIT",
    "NetemError",
    "NetemDelaySpec",
    "parse_time",
    "parse_percent",
    "parse_netem_delay",
]

DISTRIBUTIONS = ("uniform", "normal", "pareto", "paretonormal", "table")
TABLE_LIMIT = 32767 / 8192
"""netem's table values are 16-bit in units of 1/8192: within [-4, 4)."""


class NetemError(ValueError):
    """A netem specification that cannot be used; the message is one line."""


@dataclass(frozen=True)
class NetemDelaySpec:
    """``mean_s + jitter_s * T(u)``, ``u`` correlated by ``correlation``, ``T`` by ``distribution``."""

    mean_s: float
    jitter_s: float = 0.0
    correlation: float = 0.0
    distribution: str = "uniform"
    table_path: str | None = None


# --------------------------------------------------------------------------- parsing

_TIME_UNITS = {
    "s": 1.0, "sec": 1.0, "secs": 1.0,
    "ms": 1e-3, "msec": 1e-3, "msecs": 1e-3,
    "us": 1e-6, "usec": 1e-6, "usecs": 1e-6, "µs": 1e-6,
    "ns": 1e-9, "nsec": 1e-9, "nsecs": 1e-9,
}  # fmt: skip
_NUMBER = re.compile(r"^([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)(.*)$")


def parse_time(text: str) -> float:
    """A netem time (``100ms``, ``1.5s``, ``800us``) in seconds; a unit is required."""
    m = _NUMBER.match(text.strip())
    unit = m.group(2).strip().lower() if m else ""
    if m is None or unit not in _TIME_UNITS:
        raise NetemError(f"{text!r} is not a time with a unit (e.g. 100ms, 800us, 1.5s)")
    return float(m.group(1)) * _TIME_UNITS[unit]


def parse_percent(text: str) -> float:
    """A netem percentage (``25%`` or ``25``) as a fraction in [0, 1]."""
    m = _NUMBER.match(text.strip())
    if m is None or m.group(2).strip() not in ("", "%"):
        raise NetemError(f"{text!r} is not a percentage (e.g. 25%)")
    value = float(m.group(1)) / 100.0
    if not 0.0 <= value <= 1.0:
        raise NetemError(f"{text!r} is not within 0 .. 100%")
    return value


def parse_netem_delay(text: str) -> NetemDelaySpec:
    """``[delay] TIME [JITTER [CORRELATION]] [distribution NAME|FILE]`` as tc-netem(8) writes it.

    A ``distribution`` that names no built-in one is a table file (netem's ``.dist`` or samples).
    """
    words = text.split()
    if words and words[0] == "delay":
        words = words[1:]
    dist, path = "uniform", None
    if "distribution" in words:
        i = words.index("distribution")
        if i + 2 != len(words):
            raise NetemError(
                "distribution takes one name (uniform, normal, pareto, paretonormal) or a table file, last"
            )
        name = words[i + 1]
        dist, path = (name, None) if name in DISTRIBUTIONS[:-1] else ("table", name)
        words = words[:i]
    if not 1 <= len(words) <= 3:
        raise NetemError(
            "expected TIME [JITTER [CORRELATION]] [distribution NAME], e.g. '100ms 20ms 25% distribution pareto'"
        )
    mean = parse_time(words[0])
    jitter = parse_time(words[1]) if len(words) > 1 else 0.0
    corr = parse_percent(words[2]) if len(words) > 2 else 0.0
    if dist != "uniform" and jitter == 0.0:
        raise NetemError(f"distribution {dist} needs a jitter (the distribution's scale)")
    return NetemDelaySpec(mean, jitter, corr, dist, path)
