"""Flood benchmark: a real-time loopback run while an attacker floods the nodes' ports.

The attacker (a separate process) has no key. It sends well-formed datagrams with the run's
session, epoch and a fresh sequence number in clear (copied from the wire, as anyone on the
path can) and a wrong tag, so each one passes every check that needs no key and costs the
node its MAC: the worst case for a receiver. Targets (issue 13, item 3), against a clean run
of the same config and seed measured in the same invocation:

* missed ticks (a tick started a whole period late) at most 0.5 % of the ticks,
* control RSS at most 1.3 x the clean run's.

Usage::

    python benchmarks/bench_flood.py                 # 20 s runs, 50,000 datagrams/s, 3 repeats
    python benchmarks/bench_flood.py --priority 50   # the nodes at SCHED_FIFO
    python benchmarks/bench_flood.py --duration 10 --rate 20000 --targets none,plant --repeat 1

Figures depend on what else the machine runs (the flood, the two nodes and the relay share
its cores): the load average is printed with each run.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

TARGETS = {"missed_ticks_fraction": 0.005, "rss_ratio": 1.3}


def _loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def flood(ports: list[int], templates: list[bytes], rate: float, duration: float) -> int:
    """Send ``rate`` datagrams/s for ``duration`` s, round robin over ``ports``; how many went."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    burst = 50
    period = burst / rate
    end = time.monotonic() + duration
    sent = 0
    seq = 1 << 62
    from npcs.network.wire import HEADER_SIZE

    off = HEADER_SIZE - 8  # the sequence number ends the header
    bufs = [bytearray(t) for t in templates]
    for b in bufs:
        b[-1] ^= 0x5A  # never the right tag
    dests = [("127.0.0.1", p) for p in ports]
    nxt = time.monotonic()
    while True:
        t = time.monotonic()
        if t >= end:
            break
        if t < nxt:
            time.sleep(nxt - t)
        nxt += period
        for i in range(burst):
            j = (sent + i) % len(dests)
            b = bufs[j % len(bufs)]
            seq += 1
            b[off : off + 8] = seq.to_bytes(8, "big")  # a fresh number: the window cannot refuse it first
            try:  # noqa: SIM105 - the hot loop: a try costs less than a context manager
                sock.sendto(b, dests[j])
            except OSError:
                pass
        sent += burst
    return sent


def run_once(cfg: Any, *, target: str | None, rate: float, cipher: str) -> dict[str, Any]:
    from npcs.network.wire import CONTROL, HEADER_SIZE, STATE
    from npcs.realtime import LoopbackRun

    templates: dict[int, bytes] = {}

    def tap(direction: str, data: bytes, _t: float) -> None:
        # the header in clear, read as anyone on the path can (also an older protocol's, for
        # a baseline: then it has no epoch field)
        kind = data[3]
        epoch = int.from_bytes(data[16:24], "big") if HEADER_SIZE == 32 else 1
        if kind in (STATE, CONTROL) and (kind == CONTROL or epoch):
            templates[kind] = data

    proc: dict[str, Any] = {}

    def start(run: LoopbackRun) -> None:
        if target is None:
            return
        want = []
        if target in ("plant", "both"):
            want.append((run.plant_address[1], templates[CONTROL]))
        if target in ("controller", "both"):
            want.append((run.controller_address[1], templates[STATE]))
        arg = json.dumps(
            {
                "ports": [p for p, _ in want],
                "templates": [t.hex() for _, t in want],
                "rate": rate,
                "duration": cfg.sim.duration_s - 1.5,
            }
        )
        proc["p"] = subprocess.Popen(
            [sys.executable, __file__, "--flooder", arg], stdout=subprocess.PIPE, text=True
        )

    kw = {"cipher": cipher} if cipher != "hmac" else {}
    run = LoopbackRun(cfg, tap=tap, schedule=[(1.0, start)], **kw)
    t0 = time.process_time()
    result = run.run()
    cpu = time.process_time() - t0
    sent = 0
    if "p" in proc:
        out, _ = proc["p"].communicate(timeout=60)
        sent = int(out.strip() or 0)
    m = result.metrics
    n = m["ticks_run"] if "ticks_run" in m else round(m["sim_time_s"] / cfg.sim.time_step_s)
    return {
        "target": target or "none",
        "sent": sent,
        "sent_rate": sent / max(cfg.sim.duration_s - 1.5, 1e-9),
        "rss": m["rss"],
        "missed_ticks": m["missed_ticks"],
        "missed_fraction": m["missed_ticks"] / max(n, 1),
        "late_ticks": m["late_ticks"],
        "lateness_p99_ms": (m["tick_lateness_p99_s"] or 0) * 1e3,
        "rejected_plant": sum(m["packets_rejected"]["plant"].values()),
        "rejected_controller": sum(m["packets_rejected"]["controller"].values()),
        "kernel_drops": m.get("kernel_drops") or {},
        "watchdog_trips": m["watchdog_trips"],
        "supervisor_cpu_s": cpu,
        "load": _loadavg(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", type=Path)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=50_000.0, help="flood datagrams per second")
    ap.add_argument(
        "--targets",
        default="none,plant,controller,both",
        help="where the flood goes; 'none' is a second clean run: the ratio's noise floor",
    )
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cipher", choices=("hmac", "aead"), default="hmac")
    ap.add_argument(
        "--priority", type=int, default=0, help="realtime.priority of the nodes (0: normal scheduling)"
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--flooder", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.flooder:
        a = json.loads(args.flooder)
        print(flood(a["ports"], [bytes.fromhex(t) for t in a["templates"]], a["rate"], a["duration"]))
        return 0
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import numpy as np

    from npcs.config import load_config

    cfg = load_config(
        args.config,
        [f"sim.duration_s={args.duration}", "sim.eval_start_s=5", f"realtime.priority={args.priority}"],
    )
    rows: list[dict[str, Any]] = []
    for _ in range(args.repeat):
        clean = run_once(cfg, target=None, rate=0, cipher=args.cipher)
        clean["target"] = "baseline"
        rows.append(clean)
        for target in args.targets.split(","):
            r = run_once(cfg, target=None if target == "none" else target, rate=args.rate, cipher=args.cipher)
            r["rss_ratio"] = r["rss"] / clean["rss"]
            rows.append(r)
    if args.json:
        print(json.dumps(rows))
        return 0
    print(
        f"flood {args.rate:.0f} datagrams/s with a bad tag, {args.duration:g} s runs, cipher {args.cipher}, "
        f"realtime.priority {args.priority}"
    )
    print(
        f"{'target':<11}{'sent/s':>9}{'missed':>8}{'missed %':>10}{'late p99 ms':>13}{'RSS ratio':>11}"
        f"{'rej plant':>11}{'rej ctrl':>10}{'kernel drops p/c':>18}{'trips':>6}  load"
    )
    ok = True
    for r in rows:
        ratio = r.get("rss_ratio", 1.0)
        kd = r["kernel_drops"] or {}
        print(
            f"{r['target']:<11}{r['sent_rate']:>9.0f}{r['missed_ticks']:>8}{100 * r['missed_fraction']:>9.2f}%"
            f"{r['lateness_p99_ms']:>13.3f}{ratio:>11.2f}{r['rejected_plant']:>11}{r['rejected_controller']:>10}"
            f"{str(kd.get('plant')) + '/' + str(kd.get('controller')):>18}{r['watchdog_trips']:>6}  {r['load']}"
        )
    print("per target over the repeats (RSS ratio against the same repeat's baseline run):")
    for target in dict.fromkeys(r["target"] for r in rows if r["target"] != "baseline"):
        sel = [r for r in rows if r["target"] == target]
        ratios = np.array([r["rss_ratio"] for r in sel])
        missed = np.array([r["missed_fraction"] for r in sel])
        met = bool(
            np.median(missed) <= TARGETS["missed_ticks_fraction"]
            and np.median(ratios) <= TARGETS["rss_ratio"]
        )
        if target != "none":
            ok &= met
        print(
            f"  {target:<11} RSS ratio median {np.median(ratios):.2f} (range {ratios.min():.2f}-{ratios.max():.2f}),"
            f" missed median {100 * np.median(missed):.2f} % (max {100 * missed.max():.2f} %)"
            + ("  (no flood: the noise floor)" if target == "none" else f"  {'met' if met else 'NOT met'}")
        )
    print(
        f"targets: missed <= {100 * TARGETS['missed_ticks_fraction']:.1f} %, RSS ratio <= {TARGETS['rss_ratio']}"
        f" (medians) -> {'met' if ok else 'NOT met'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
