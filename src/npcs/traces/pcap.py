"""A packet capture (pcap or pcapng, read with dpkt) of UDP datagrams as a trace.

A datagram whose payload is seen twice, on its way out and again later (at a relay's output,
at the far end of a link captured on both sides, on loopback through npcs's relay or link
emulator), gives a probe: the first sighting's time is its send time, the second's minus the
first's its one-way delay. A datagram of the same direction seen only once was lost. The
direction is the first hop, ``source -> destination``; where a capture holds several
directions with such pairs, ``flow`` picks one by the first hop's destination port.
"""

from __future__ import annotations

import hashlib
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..capture import UnsupportedLink, network_layer, open_reader
from .model import Trace, TraceFormatError

__all__ = ["read_pcap", "udp_datagrams", "Direction"]


def _addr(ip: bytes) -> str:
    return socket.inet_ntop(socket.AF_INET6 if len(ip) == 16 else socket.AF_INET, ip)


def udp_datagrams(path: str | Path) -> list[tuple[float, str, int, str, int, bytes]]:
    """``(time, src, sport, dst, dport, payload)`` of every UDP datagram in a capture."""
    try:
        import dpkt
    except ImportError:  # pragma: no cover - dpkt comes with [traces] and [test]
        raise TraceFormatError("reading a pcap needs dpkt (pip install 'npcs[traces]')") from None

    p = Path(path)
    out = []
    try:
        f = p.open("rb")
    except OSError as err:
        raise TraceFormatError(f"{p}: {err.strerror or err}") from None
    with f:
        try:
            reader: Any = open_reader(f)
        except (ValueError, dpkt.dpkt.NeedData, dpkt.dpkt.UnpackError) as err:
            raise TraceFormatError(f"{p}: not a pcap or pcapng capture ({err})") from None
        link = reader.datalink()
        for ts, buf in reader:
            try:
                ip = network_layer(link, buf)
            except UnsupportedLink as err:
                raise TraceFormatError(str(err)) from None
            except (dpkt.dpkt.UnpackError, IndexError, ValueError):
                continue
            if ip is None or not isinstance(ip.data, dpkt.udp.UDP):
                continue
            udp = ip.data
            out.append(
                (float(ts), _addr(ip.src), int(udp.sport), _addr(ip.dst), int(udp.dport), bytes(udp.data))
            )
    return out


@dataclass
class Direction:
    """The probes of one first hop ``src -> dst``."""

    src: str
    dst: str
    send: list[float] = field(default_factory=list)
    delay: list[float] = field(default_factory=list)
    lost: list[bool] = field(default_factory=list)

    @property
    def matched(self) -> int:
        return sum(not x for x in self.lost)


def read_pcap(path: str | Path, *, flow: int | None = None) -> Trace:
    """The trace of one direction of a capture (``flow``: the first hop's destination port)."""
    p = Path(path)
    first: dict[bytes, tuple[float, str]] = {}
    seen_twice: dict[bytes, float] = {}
    hops: dict[str, Direction] = {}
    order: list[bytes] = []
    for ts, src, sport, dst, dport, payload in udp_datagrams(p):
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        if digest in first:
            if digest not in seen_twice and ts >= first[digest][0]:
                seen_twice[digest] = ts
            continue
        key = f"{src}:{sport} -> {dst}:{dport}"
        hops.setdefault(key, Direction(f"{src}:{sport}", f"{dst}:{dport}"))
        first[digest] = (ts, key)
        order.append(digest)
    for digest in order:
        ts, key = first[digest]
        d = hops[key]
        d.send.append(ts)
        t2 = seen_twice.get(digest)
        d.delay.append(float("nan") if t2 is None else t2 - ts)
        d.lost.append(t2 is None)
    probes = {k: d for k, d in hops.items() if d.matched > 0}
    if not probes:
        raise TraceFormatError(
            f"{p}: no UDP datagram is seen twice (capture where packets pass a relay or both ends)"
        )
    if flow is not None:
        chosen = [d for d in probes.values() if d.dst.rsplit(":", 1)[1] == str(flow)]
        if not chosen:
            raise TraceFormatError(f"{p}: no direction to port {flow}; there are {_listing(probes)}")
        if len(chosen) > 1:
            raise TraceFormatError(
                f"{p}: several directions to port {flow}: {_listing(dict(zip(map(str, chosen), chosen, strict=True)))}"
            )
        d = chosen[0]
    elif len(probes) == 1:
        d = next(iter(probes.values()))
    else:
        raise TraceFormatError(
            f"{p}: several directions ({_listing(probes)}); choose one with --flow PORT (the first hop's destination port)"
        )
    return Trace.from_probes(d.send, d.delay, d.lost, f"{p} ({d.src} -> {d.dst})")


def _listing(probes: dict[str, Direction]) -> str:
    return "; ".join(
        f"{d.src} -> {d.dst}: {len(d.lost)} datagrams, {d.matched} seen again" for d in probes.values()
    )
