"""D-ITG's decoded receiver log (``ITGDec recv.log -l decoded.txt``) as a trace.

One line per received packet: ``Flow> F Seq> S Src> A/P Dest> A/P txTime> hh:mm:ss.us
rxTime> hh:mm:ss.us Size> B``. The delay is rxTime - txTime (the sender's and receiver's
clocks: one host, or synchronised hosts). Missing sequence numbers between received ones are
losses, their send times interpolated; losses after the last received packet cannot be seen
in a receiver's log.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .model import Trace, TraceFormatError

__all__ = ["read_ditg"]

_LINE = re.compile(
    r"Flow>\s*(\d+)\s+Seq>\s*(\d+)\s+Src>\s*(\S+)\s+Dest>\s*(\S+)\s+"
    r"txTime>\s*(\d+):(\d+):([\d.]+)\s+rxTime>\s*(\d+):(\d+):([\d.]+)\s+Size>\s*(\d+)"
)
_DAY = 86400.0


def _clock(h: str, m: str, s: str) -> float:
    return int(h) * 3600.0 + int(m) * 60.0 + float(s)


def read_ditg(path: str | Path, *, flow: int | None = None) -> Trace:
    """The packets of one flow (``flow``; the only one when omitted) of a decoded D-ITG log."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise TraceFormatError(f"{p}: {err.strerror or err}") from None
    flows: dict[int, list[tuple[int, float, float]]] = {}
    for m in _LINE.finditer(text):
        f, seq = int(m.group(1)), int(m.group(2))
        sent = _clock(m.group(5), m.group(6), m.group(7))
        got_at = _clock(m.group(8), m.group(9), m.group(10))
        flows.setdefault(f, []).append((seq, sent, got_at))
    if not flows:
        raise TraceFormatError(f"{p}: no packet lines (decode the receiver's log with ITGDec LOG -l FILE)")
    if flow is None:
        if len(flows) > 1:
            listed = ", ".join(f"{f} ({len(v)} packets)" for f, v in sorted(flows.items()))
            raise TraceFormatError(f"{p}: several flows ({listed}); choose one with --flow")
        flow = next(iter(flows))
    if flow not in flows:
        raise TraceFormatError(f"{p}: no flow {flow} (flows: {', '.join(map(str, sorted(flows)))})")
    rows = sorted(set(flows[flow]))
    seqs = np.array([r[0] for r in rows])
    tx = np.array([r[1] for r in rows])
    rx = np.array([r[2] for r in rows])
    tx = tx + _DAY * np.cumsum(np.concatenate([[0], np.diff(tx) < -_DAY / 2]))  # past midnight
    rx = np.where(rx < tx - _DAY / 2, rx + _DAY, rx)
    full = np.arange(seqs[0], seqs[-1] + 1)
    got = np.isin(full, seqs)
    send = np.interp(full, seqs, tx)
    delay = np.full(full.shape, np.nan)
    delay[got] = rx - tx
    return Trace.from_probes(send.tolist(), delay.tolist(), (~got).tolist(), str(p))
