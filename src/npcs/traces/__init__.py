"""Measured one-way delay traces: import them from measurement tools, summarise them.

A trace is what ``network.<dir>.delay.kind = "trace"`` reads: one row per probe, its send
time, its one-way delay and whether it was lost (``send_time_s,delay_s,lost``). Importers read
irtt's JSON (:mod:`.irtt`), a packet capture of UDP datagrams seen on their way out and on
arrival (:mod:`.pcap`, with dpkt) and D-ITG's decoded log (:mod:`.ditg`); :mod:`.stats`
summarises a trace (mean, percentiles, loss, reordering). ``npcs trace import`` and ``npcs
trace stats`` are the command line; see docs/traces.md.
"""

from __future__ import annotations

from .model import Trace, TraceFormatError, read_trace, write_trace
from .stats import TraceStats, trace_stats

__all__ = ["Trace", "TraceFormatError", "read_trace", "write_trace", "TraceStats", "trace_stats"]
