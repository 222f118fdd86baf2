"""What a trace says: delay distribution, loss, reordering, jitter."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .model import Trace

__all__ = ["TraceStats", "trace_stats", "format_stats"]


@dataclass(frozen=True)
class TraceStats:
    """Summary of a trace; delays in seconds, rates as fractions.

    ``reordered`` counts received probes that arrived before one sent earlier (RFC 4737's
    reordered packets: an arrival behind the highest send time already seen); ``jitter_s`` is
    the mean absolute difference of consecutive received delays (RFC 3393's IPDV, as a
    magnitude); ``loss_bursts`` counts runs of consecutive lost probes.
    """

    probes: int
    received: int
    lost: int
    loss_rate: float
    loss_bursts: int
    mean_burst: float | None
    duration_s: float
    mean_s: float | None
    std_s: float | None
    min_s: float | None
    p50_s: float | None
    p90_s: float | None
    p99_s: float | None
    max_s: float | None
    jitter_s: float | None
    reordered: int
    reordered_rate: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def trace_stats(trace: Trace) -> TraceStats:
    got = ~trace.lost
    d = trace.delay_s[got]
    t = trace.send_time_s[got]
    n, k = len(trace), int(got.sum())
    lost = n - k
    runs = np.diff(np.concatenate([[0], trace.lost.astype(np.int8), [0]]))
    bursts = int((runs == 1).sum())

    def q(p: float) -> float | None:
        return float(np.percentile(d, p)) if k else None

    arrival = t + d
    reordered = 0
    if k > 1:
        latest = np.maximum.accumulate(arrival)
        reordered = int((arrival[1:] < latest[:-1]).sum())
    return TraceStats(
        probes=n,
        received=k,
        lost=lost,
        loss_rate=lost / n if n else 0.0,
        loss_bursts=bursts,
        mean_burst=lost / bursts if bursts else None,
        duration_s=float(trace.send_time_s[-1] - trace.send_time_s[0]) if n else 0.0,
        mean_s=float(d.mean()) if k else None,
        std_s=float(d.std()) if k else None,
        min_s=float(d.min()) if k else None,
        p50_s=q(50),
        p90_s=q(90),
        p99_s=q(99),
        max_s=float(d.max()) if k else None,
        jitter_s=float(np.abs(np.diff(d)).mean()) if k > 1 else None,
        reordered=reordered,
        reordered_rate=reordered / k if k else 0.0,
    )


def format_stats(s: TraceStats, source: str) -> str:
    def ms(v: float | None) -> str:
        return "n/a" if v is None else f"{v * 1e3:.3f} ms"

    burst = "" if s.mean_burst is None else f", {s.loss_bursts} bursts of {s.mean_burst:.2f} on average"
    return "\n".join(
        [
            f"trace                    {source}",
            f"probes                   {s.probes} over {s.duration_s:.3f} s, {s.received} received",
            f"loss                     {s.lost} ({s.loss_rate * 100:.2f} %){burst}",
            f"delay mean / std         {ms(s.mean_s)} / {ms(s.std_s)}",
            f"delay min / p50 / p90    {ms(s.min_s)} / {ms(s.p50_s)} / {ms(s.p90_s)}",
            f"delay p99 / max          {ms(s.p99_s)} / {ms(s.max_s)}",
            f"jitter (mean |IPDV|)     {ms(s.jitter_s)}",
            f"reordered                {s.reordered} ({s.reordered_rate * 100:.2f} % of received)",
        ]
    )
