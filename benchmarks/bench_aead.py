"""Protocol versions 2 (HMAC-SHA256) and 3 (ChaCha20-Poly1305): time to seal and open a packet.

For the loop's two packets (a state packet and a control packet of one axis, M = 16) it
times ``seal`` at the sender plus ``open`` at the receiver (every check included: the
header, the tag, the codec, the replay window), in CPU time, as the median of ``--repeat``
batches with the spread, and prints the AEAD's against HMAC's measured in the same run
(the baseline), with each datagram's size.

Usage::

    python benchmarks/bench_aead.py
    python benchmarks/bench_aead.py --n 20000 --repeat 15 --json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import numpy as np

from npcs.network.auth import ControllerGuard, PlantGuard, connect
from npcs.network.wire import ControlPacket, StatePacket


def _pair(cipher: str) -> tuple[PlantGuard, ControllerGuard]:
    key = bytes(range(32))
    plant = PlantGuard(key, session=0xA11CE, cipher=cipher, window=1 << 16)
    ctrl = ControllerGuard(key, cipher=cipher, window=1 << 16)
    connect(plant, ctrl)
    return plant, ctrl


def time_one(cipher: str, kind: str, n: int) -> tuple[float, int]:
    """CPU seconds per seal + open, and the datagram's size [bytes]."""
    plant, ctrl = _pair(cipher)
    samples = np.random.default_rng(0).standard_normal((1, 4))
    values = np.random.default_rng(1).standard_normal((1, 16))
    t0 = time.process_time()
    if kind == "state":
        for k in range(n):
            d = plant.seal(StatePacket(k + 2, samples))
            ctrl.open(d)
    else:
        cp = ControlPacket(1, 1, values)
        for _ in range(n):
            d = ctrl.seal(cp)
            plant.open(d)
    return (time.process_time() - t0) / n, len(d)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000, help="packets per batch")
    ap.add_argument("--repeat", type=int, default=9, help="batches per figure")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows: list[dict[str, Any]] = []
    for kind in ("state", "control"):
        figs: dict[str, list[float]] = {"hmac": [], "aead": []}
        size: dict[str, int] = {}
        time_one("hmac", kind, 500)  # warm both paths
        time_one("aead", kind, 500)
        for _ in range(args.repeat):
            for cipher in ("hmac", "aead"):  # interleaved: the same machine state for both
                t, size[cipher] = time_one(cipher, kind, args.n)
                figs[cipher].append(t)
        h, a = np.array(figs["hmac"]), np.array(figs["aead"])
        rows.append(
            {
                "packet": kind,
                "hmac_us": float(np.median(h) * 1e6),
                "hmac_iqr_us": [float(np.percentile(h, 25) * 1e6), float(np.percentile(h, 75) * 1e6)],
                "aead_us": float(np.median(a) * 1e6),
                "aead_iqr_us": [float(np.percentile(a, 25) * 1e6), float(np.percentile(a, 75) * 1e6)],
                "ratio": float(np.median(a / h)),
                "hmac_bytes": size["hmac"],
                "aead_bytes": size["aead"],
            }
        )
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"seal + open per packet, CPU time, median (IQR) of {args.repeat} batches of {args.n}")
    print(
        f"{'packet':<9}{'HMAC us':>10}{'(IQR)':>16}{'AEAD us':>10}{'(IQR)':>16}{'AEAD/HMAC':>11}{'bytes':>12}"
    )
    for r in rows:
        hi, ai = r["hmac_iqr_us"], r["aead_iqr_us"]
        print(
            f"{r['packet']:<9}{r['hmac_us']:>10.2f}{f'({hi[0]:.2f}-{hi[1]:.2f})':>16}{r['aead_us']:>10.2f}"
            f"{f'({ai[0]:.2f}-{ai[1]:.2f})':>16}{r['ratio']:>11.3f}{str(r['hmac_bytes']) + '/' + str(r['aead_bytes']):>12}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
