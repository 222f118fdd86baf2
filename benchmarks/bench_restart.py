"""Restart recovery on loopback: standalone ``npcs controller`` and ``npcs plant`` processes.

Controller restart: the plant runs; the controller is killed (SIGKILL) and started again on
its port; the figure is the time from the new controller listening to the plant applying
the first control packet that arrived after the kill (the loop closed again), and, apart,
how long the new process took to start. Plant restart: a controller without ``--session``
serves plant A; A ends, plant B starts; the figure is B's first control packet after its
tick 0 (the controller takes up B's session after ``realtime.session_idle_s`` without A).
Target (issue 13, item 1): the loop closed again within 0.5 s of a restart.

Usage::

    python benchmarks/bench_restart.py              # 5 controller restarts, 3 plant restarts
    python benchmarks/bench_restart.py --repeat 10 --json
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _standalone import plant_record, start_controller, start_plant, stop
from npcs.network.auth import generate_key

TARGET_S = 0.5


def controller_restart(tmp: Path) -> tuple[float, float]:
    """(seconds from the kill to the new controller listening, from listening to the loop closed)."""
    key = generate_key()
    ctrl, port, _ = start_controller(key)
    raw = tmp / "plant"
    plant = start_plant(key, port, raw, duration=6.0)
    try:
        time.sleep(3.0)
        os.kill(ctrl.pid, signal.SIGKILL)
        ctrl.wait()
        t_kill = time.monotonic()
        ctrl2, _, t_ready = start_controller(key, port=port)
        plant.communicate(timeout=60)
        stop(ctrl2)
    finally:
        stop(plant)
        stop(ctrl)
    rec = plant_record(raw)
    arr = rec.arrivals
    fresh = arr[(arr[:, 1] > t_kill) & (arr[:, 3] == 1)]
    if fresh.size == 0:
        return t_ready - t_kill, float("inf")
    t_closed = rec.epoch + fresh[:, 2].min() * 0.008
    return t_ready - t_kill, float(t_closed - t_ready)


def plant_restart(tmp: Path, idle_s: float) -> float:
    """Plant B's first control packet after its tick 0 [s]."""
    key = generate_key()
    ctrl, port, _ = start_controller(key, args=("--set", f"realtime.session_idle_s={idle_s}"))
    try:
        a = start_plant(key, port, tmp / "a", duration=2.0)
        a.communicate(timeout=60)
        b = start_plant(key, port, tmp / "b", duration=3.0)
        out, _ = b.communicate(timeout=60)
    finally:
        stop(ctrl)
    first = json.loads(out)["first_control_s"]
    return float("inf") if first is None else float(first)


def _fmt(v: np.ndarray) -> str:
    return f"median {np.median(v):.3f} s (range {v.min():.3f}-{v.max():.3f})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--plant-repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    starts, closes, plants = [], [], []
    with tempfile.TemporaryDirectory(prefix="npcs-bench-restart-") as d:
        for i in range(args.repeat):
            s, c = controller_restart(Path(d) / f"c{i}")
            starts.append(s)
            closes.append(c)
        for i in range(args.plant_repeat):
            plants.append(plant_restart(Path(d) / f"p{i}", 1.0))
    s_a, c_a, p_a = np.array(starts), np.array(closes), np.array(plants)
    if args.json:
        print(
            json.dumps(
                {
                    "controller_start_s": starts,
                    "controller_recovery_s": closes,
                    "plant_first_control_s": plants,
                }
            )
        )
        return 0
    print(f"controller restarts ({args.repeat}), SIGKILL then started again on its port:")
    print(f"  new process listening after the kill   {_fmt(s_a)}")
    print(f"  loop closed after it listened          {_fmt(c_a)}   target <= {TARGET_S} s")
    print(f"plant restarts ({args.plant_repeat}), controller without --session, session_idle_s 1 s:")
    print(f"  new plant's first control packet       {_fmt(p_a)} after its tick 0")
    ok = bool(np.all(c_a <= TARGET_S))
    print(f"target {'met' if ok else 'NOT met'} in every controller restart")
    return 0


if __name__ == "__main__":
    sys.exit(main())
