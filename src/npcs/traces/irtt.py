"""irtt's JSON output (``irtt client -o out.json``; ``.json.gz`` too) as a trace.

Each round trip gives a probe at the client's send time (wall clock) with its one-way delay
``up`` (client to server, irtt's ``delay.send``) or ``down`` (server to client,
``delay.receive``). One-way delays need the two hosts' clocks synchronised (on one host, or
across the namespaces testbed, they are the same clock). irtt's ``lost`` field says ``true_up``
or ``true_down`` when it knows the direction (``received_stats`` on), ``true`` when not: such
a probe counts as lost in either direction. A probe lost on its way up sent nothing down: it
is no probe of the down direction.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

from .model import Trace, TraceFormatError

__all__ = ["read_irtt"]

_LOST = {"up": ("true", "true_up"), "down": ("true", "true_down")}


def read_irtt(path: str | Path, *, direction: str = "up") -> Trace:
    """A trace of one direction (``"up"`` or ``"down"``) of an irtt run."""
    if direction not in _LOST:
        raise TraceFormatError(f"--direction: irtt has 'up' (client to server) and 'down', not {direction!r}")
    p = Path(path)
    try:
        raw = p.read_bytes()
        if raw[:2] == b"\x1f\x8b":
            raw = gzip.decompress(raw)
        data: Any = json.loads(raw.decode("utf-8"))
    except OSError as err:
        raise TraceFormatError(f"{p}: {err.strerror or err}") from None
    except (UnicodeDecodeError, json.JSONDecodeError, EOFError, gzip.BadGzipFile) as err:
        raise TraceFormatError(f"{p}: not irtt's JSON output ({type(err).__name__})") from None
    trips = data.get("round_trips") if isinstance(data, dict) else None
    if not isinstance(trips, list):
        raise TraceFormatError(f"{p}: no 'round_trips' (not irtt's JSON output)")
    key = "send" if direction == "up" else "receive"
    send: list[float] = []
    delay: list[float] = []
    lost: list[bool] = []
    for i, rt in enumerate(trips):
        try:
            t_ns = rt["timestamps"]["client"]["send"]["wall"]
            flag = str(rt.get("lost", "false"))
            if direction == "down" and flag == "true_up":
                continue
            is_lost = flag in _LOST[direction]
            d_ns = None if is_lost else rt["delay"][key]
            send.append(float(t_ns) / 1e9)
            delay.append(float("nan") if d_ns is None else float(d_ns) / 1e9)
            lost.append(is_lost)
        except (KeyError, TypeError, ValueError):
            raise TraceFormatError(f"{p}: round trip {i} lacks its client send time or {key} delay") from None
    return Trace.from_probes(send, delay, lost, str(p))
