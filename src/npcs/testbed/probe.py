"""One-way delay probes across the bottleneck: timestamped UDP datagrams A -> B and B -> A.

All namespaces share one clock, so a one-way delay is simply the receiver's kernel arrival
time (``SO_TIMESTAMPNS``) minus the sender's time just before ``sendto``. One process holds
a socket in A and one in B (opened inside each namespace), sends on a fixed schedule from
both, and records every arrival. The emulator recognises the probes (UDP to
:data:`~npcs.testbed.emulator.PROBE_PORT`) and records, per sequence number, the delay-function
value, the queueing and the serialisation it applied; :func:`summarise` joins both to give the
added delay against the configured one and the part no model accounts for.

Run as ``python -m npcs.testbed.probe --a-netns NS --b-netns NS --duration S --rate HZ --out FILE``.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import socket
import struct
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .emulator import PROBE_PORT, distribution
from .linux import in_netns

__all__ = ["run_probes", "summarise", "PROBE_HEADER"]

PROBE_HEADER = struct.Struct("!QqB")
"""seq u64, send time i64 [ns, CLOCK_REALTIME], direction u8 (0 feedback A->B, 1 forward B->A)."""
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TS = struct.Struct("@qq")
A_ADDR = "10.70.1.2"
B_ADDR = "10.70.3.2"


def _socket(netns: str, addr: str) -> socket.socket:
    with in_netns(netns):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind((addr, PROBE_PORT))
    s.setblocking(False)
    return s


def _recv(s: socket.socket, out: list[list[tuple[int, int, int]]]) -> None:
    while True:
        try:
            data, anc, _, _ = s.recvmsg(2048, 64)
        except (BlockingIOError, InterruptedError):
            return
        if len(data) < PROBE_HEADER.size:
            continue
        seq, t_send, direction = PROBE_HEADER.unpack_from(data)
        t_recv = time.time_ns()
        for level, kind, cdata in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= _TS.size:
                sec, nsec = _TS.unpack_from(cdata)
                t_recv = sec * 1_000_000_000 + nsec
        if direction in (0, 1):
            out[direction].append((seq, t_send, t_recv))


def run_probes(
    a_netns: str,
    b_netns: str,
    *,
    duration_s: float,
    rate_hz: float = 200.0,
    size: int = 64,
    drain_s: float = 1.0,
) -> dict[str, Any]:
    """Send probes both ways for ``duration_s`` at ``rate_hz`` each way; wait ``drain_s`` more.

    Returns, per direction (``feedback`` A -> B, ``forward`` B -> A), the arrays ``seq``,
    ``t_send_ns``, ``t_recv_ns`` of the probes that arrived and the count ``sent``.
    """
    if size < PROBE_HEADER.size:
        raise ValueError(f"probe size must be >= {PROBE_HEADER.size} bytes, got {size}")
    sa = _socket(a_netns, A_ADDR)
    sb = _socket(b_netns, B_ADDR)
    got: list[list[tuple[int, int, int]]] = [[], []]
    pad = b"\0" * (size - PROBE_HEADER.size)
    period = 1.0 / rate_hz
    sent = [0, 0]
    try:
        t0 = time.monotonic()
        end = t0 + duration_s
        k = 0
        while True:
            # the two directions alternate, half a period apart
            direction = k % 2
            due = t0 + (k // 2) * period + direction * period / 2
            if due >= end:
                break
            while True:
                now = time.monotonic()
                if now >= due:
                    break
                r, _, _ = select.select([sa, sb], [], [], due - now)
                for s in r:
                    _recv(s, got)
            src, dst = (sa, (B_ADDR, PROBE_PORT)) if direction == 0 else (sb, (A_ADDR, PROBE_PORT))
            seq = sent[direction]
            src.sendto(PROBE_HEADER.pack(seq, time.time_ns(), direction) + pad, dst)
            sent[direction] += 1
            k += 1
        stop = time.monotonic() + drain_s
        while True:
            now = time.monotonic()
            if now >= stop or (len(got[0]) >= sent[0] and len(got[1]) >= sent[1]):
                break
            r, _, _ = select.select([sa, sb], [], [], stop - now)
            for s in r:
                _recv(s, got)
    finally:
        sa.close()
        sb.close()
    out: dict[str, Any] = {"rate_hz": rate_hz, "size": size, "duration_s": duration_s}
    for direction, name in enumerate(("feedback", "forward")):
        rows = sorted(got[direction])
        out[name] = {
            "sent": sent[direction],
            "seq": [r[0] for r in rows],
            "t_send_ns": [r[1] for r in rows],
            "t_recv_ns": [r[2] for r in rows],
        }
    return out


def summarise(
    probes: dict[str, Any], emulator_stats: dict[str, Any] | None = None, *, skip_s: float = 0.0
) -> dict[str, Any]:
    """One-way delay statistics per direction [s].

    Parameters
    ----------
    probes : dict
        A :func:`run_probes` result.
    emulator_stats : dict, optional
        The emulator's ``stats`` answer with ``records``, from the same window. With it, each
        probe's delay-function value ``d`` and its queueing ``w`` and serialisation ``s`` at the
        bottleneck are known, and the result has ``added_s`` (one-way minus ``d``: everything
        the testbed adds to the configured delay) and ``unmodelled_s`` (one-way minus
        ``d + w + s``: what neither the delay function nor the queue explains, i.e. the
        emulator's timing error plus the kernel's forwarding through five hops). That part
        split in two, probe by probe: ``hold_error_s``, the emulator's hold on its own clock
        (release minus read) less ``d + w + s``, and ``path_s``, the one-way delay less that
        hold (the hosts' and the kernel's way to and from the emulator).
    skip_s : float
        Leave out probes sent in the first ``skip_s`` seconds (warm-up).
    """
    out: dict[str, Any] = {}
    for name in ("feedback", "forward"):
        p = probes[name]
        seq = np.asarray(p["seq"], dtype=np.int64)
        ts = np.asarray(p["t_send_ns"], dtype=np.int64)
        tr = np.asarray(p["t_recv_ns"], dtype=np.int64)
        keep = np.ones(seq.size, dtype=bool)
        if skip_s > 0 and ts.size:
            keep = ts >= ts.min() + int(skip_s * 1e9)
        one_way = (tr - ts)[keep] / 1e9
        d: dict[str, Any] = {
            "sent": int(p["sent"]),
            "received": int(seq.size),
            "lost": int(p["sent"]) - int(seq.size),
            "one_way_s": distribution(one_way),
        }
        if emulator_stats is not None:
            rec = emulator_stats["directions"][name].get("probe_records")
            if rec is not None:
                cols = rec["columns"]
                rows = np.asarray(rec["rows"], dtype=float).reshape(-1, len(cols))
                by_seq = {int(r[0]): r for r in rows}
                i_delay, i_wait, i_ser = (
                    cols.index("delay_s"),
                    cols.index("wait_s"),
                    cols.index("serialisation_s"),
                )
                i_read, i_release = cols.index("t_read"), cols.index("t_release")
                added, unmodelled, hold_error, path = [], [], [], []
                for s, ow in zip(seq[keep].tolist(), one_way.tolist(), strict=True):
                    r = by_seq.get(int(s))
                    if r is None:
                        continue
                    modelled = r[i_delay] + r[i_wait] + r[i_ser]
                    hold = r[i_release] - r[i_read]  # one clock (the emulator's): no offset
                    added.append(ow - r[i_delay])
                    unmodelled.append(ow - modelled)
                    hold_error.append(hold - modelled)
                    path.append(ow - hold)
                d["added_s"] = distribution(np.asarray(added))
                d["unmodelled_s"] = distribution(np.asarray(unmodelled))
                d["hold_error_s"] = distribution(np.asarray(hold_error))
                d["path_s"] = distribution(np.asarray(path))
                d["matched"] = len(added)
        out[name] = d
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m npcs.testbed.probe", description=__doc__.split("\n")[0])
    ap.add_argument("--a-netns", required=True)
    ap.add_argument("--b-netns", required=True)
    ap.add_argument("--duration", type=float, required=True, help="seconds of sending")
    ap.add_argument("--rate", type=float, default=200.0, help="probes per second each way")
    ap.add_argument("--size", type=int, default=64, help="UDP payload bytes")
    ap.add_argument("--drain", type=float, default=1.0, help="seconds to wait for the last probes")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if not (args.duration > 0 and args.rate > 0 and math.isfinite(args.duration)):
        ap.error("duration and rate must be > 0")
    res = run_probes(
        args.a_netns,
        args.b_netns,
        duration_s=args.duration,
        rate_hz=args.rate,
        size=args.size,
        drain_s=args.drain,
    )
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(res))
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
