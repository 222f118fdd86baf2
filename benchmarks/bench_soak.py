"""Soak benchmark: the memory of every process of a long ``npcs realtime`` run.

Starts ``npcs realtime`` (the supervisor with its channel relay, the plant and the
controller processes) for ``--minutes``, samples each process's resident set (VmRSS) every
second, and prints, per process, its RSS once warmed up (``--settle`` seconds in), at the
end, the growth between the two and the growth's slope. Target (issue 13, item 10): every
process within 2 MB over a 10-minute run. The baseline is each process's own RSS after
warm-up, measured in the same run.

Usage::

    python benchmarks/bench_soak.py                # 10 minutes
    python benchmarks/bench_soak.py --minutes 2 --json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

TARGET_BYTES = 2 * 1024 * 1024


def rss_bytes(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None


def children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def name_of(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return str(pid)
    words = [w.decode(errors="replace") for w in cmd]
    for role in ("plant", "controller"):
        if role in words:
            return role
    return "supervisor"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--settle", type=float, default=30.0, help="seconds after tick 0 taken as warm-up")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    duration = args.minutes * 60.0
    env = {k: v for k, v in os.environ.items() if k != "NPCS_KEY"}
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "npcs.realtime",
            "realtime",
            "--quiet",
            "--json",
            "--duration",
            f"{duration:g}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    samples: dict[str, list[tuple[float, int]]] = {}
    t0: float | None = None
    try:
        while p.poll() is None:
            kids = children(p.pid)
            if t0 is None and len(kids) >= 2:
                t0 = time.monotonic() + 2.0  # both nodes started; tick 0 follows their warm-up
            if t0 is not None:
                t = time.monotonic() - t0
                for pid in (p.pid, *kids):
                    r = rss_bytes(pid)
                    if r is not None:
                        samples.setdefault(name_of(pid), []).append((t, r))
            time.sleep(1.0)
        out, err = p.communicate()
    finally:
        if p.poll() is None:
            p.terminate()
            p.wait()
    if p.returncode != 0:
        print(f"npcs realtime failed ({p.returncode}): {err.strip().splitlines()[-1:]}", file=sys.stderr)
        return 1
    import numpy as np

    rows = []
    for name, pts in sorted(samples.items()):
        t = np.array([a for a, _ in pts])
        r = np.array([b for _, b in pts], dtype=float)
        warm = t >= args.settle
        if warm.sum() < 2:
            continue
        tw, rw = t[warm], r[warm]
        end = tw < tw.max() - 2.0  # the last seconds are the run's end: records are read and merged
        tw, rw = tw[end], rw[end]
        slope = float(np.polyfit(tw, rw, 1)[0]) if tw.size > 2 else 0.0
        rows.append(
            {
                "process": name,
                "rss_settled_mb": rw[0] / 2**20,
                "rss_end_mb": rw[-1] / 2**20,
                "rss_max_mb": rw.max() / 2**20,
                "growth_mb": (rw.max() - rw[0]) / 2**20,
                "slope_kb_s": slope / 1024,
                "within_target": bool(rw.max() - rw[0] <= TARGET_BYTES),
            }
        )
    m = json.loads(out)
    if args.json:
        print(json.dumps({"rows": rows, "missed_ticks": m.get("missed_ticks"), "rss": m.get("rss")}))
        return 0
    print(f"npcs realtime soak, {args.minutes:g} min; RSS from {args.settle:g} s after tick 0 to the end")
    print(
        f"{'process':<12}{'settled MB':>11}{'end MB':>9}{'max MB':>9}{'growth MB':>11}{'slope kB/s':>12}  target"
    )
    for r in rows:
        print(
            f"{r['process']:<12}{r['rss_settled_mb']:>11.2f}{r['rss_end_mb']:>9.2f}{r['rss_max_mb']:>9.2f}"
            f"{r['growth_mb']:>11.3f}{r['slope_kb_s']:>12.3f}  {'ok' if r['within_target'] else 'OVER'} (2 MB)"
        )
    print(
        f"run: {m.get('ticks_run', 'n/a')} ticks, missed {m.get('missed_ticks')}, control RSS {m.get('rss'):.4g}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
