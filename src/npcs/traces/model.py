"""A trace in memory, and its CSV form (the one :class:`~npcs.network.delay.TraceDelay` reads)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..errors import UsageError

__all__ = ["Trace", "TraceFormatError", "read_trace", "write_trace"]

FloatArray = NDArray[np.float64]


class TraceFormatError(UsageError):
    """A measurement file that cannot be read as a trace; the message is one line."""


@dataclass(frozen=True)
class Trace:
    """Probes in send order: send time [s, from the first probe], one-way delay [s] (NaN when
    lost), lost flag.

    Parameters
    ----------
    send_time_s : ndarray, shape (n,)
    delay_s : ndarray, shape (n,)
    lost : ndarray of bool, shape (n,)
    source : str
        Where it came from (for messages).
    """

    send_time_s: FloatArray
    delay_s: FloatArray
    lost: NDArray[np.bool_]
    source: str = "trace"

    def __post_init__(self) -> None:
        n = self.send_time_s.shape[0]
        if self.delay_s.shape != (n,) or self.lost.shape != (n,):
            raise TraceFormatError(f"{self.source}: columns of different lengths")

    @classmethod
    def from_probes(cls, send: list[float], delay: list[float], lost: list[bool], source: str) -> Trace:
        """Sort probes by send time (dropping exact duplicates of a send time), start at 0."""
        if not send:
            raise TraceFormatError(f"{source}: no probes found")
        t = np.asarray(send, dtype=float)
        d = np.asarray(delay, dtype=float)
        lo = np.asarray(lost, dtype=bool)
        order = np.argsort(t, kind="stable")
        t, d, lo = t[order], d[order], lo[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        t, d, lo = t[keep], d[keep], lo[keep]
        d = np.where(lo, np.nan, d)
        if np.any(~lo & ~np.isfinite(d)):
            raise TraceFormatError(f"{source}: a received probe without a delay")
        if np.any(d[~lo] < -1e-3):
            raise TraceFormatError(
                f"{source}: negative one-way delays (to {d[~lo].min() * 1e3:.3f} ms): the two clocks are not synchronised"
            )
        d = np.where(lo, np.nan, np.maximum(d, 0.0))
        return cls(t - t[0], d, lo, source)

    def __len__(self) -> int:
        return int(self.send_time_s.shape[0])


def write_trace(trace: Trace, path: str | Path) -> Path:
    """Write ``send_time_s,delay_s,lost`` (lost rows with an empty delay), atomically."""
    from ..sim.store import atomic_write_text

    lines = ["send_time_s,delay_s,lost"]
    for t, d, lo in zip(trace.send_time_s, trace.delay_s, trace.lost, strict=True):
        lines.append(f"{t:.9f},{'' if lo or not math.isfinite(d) else f'{d:.9f}'},{int(bool(lo))}")
    p = Path(path)
    atomic_write_text(p, "\n".join(lines) + "\n")
    return p


def read_trace(path: str | Path) -> Trace:
    """Read a trace CSV (the format :class:`~npcs.network.delay.TraceDelay` reads)."""
    from ..network.delay import TraceDelay, TraceError

    try:
        td = TraceDelay.from_csv(path)
    except TraceError as err:
        raise TraceFormatError(str(err)) from None
    delay = np.full(td.row_times.shape, np.nan)
    delay[~td.lost] = td.delays
    return Trace(td.row_times.copy(), delay, td.lost.copy(), str(path))
