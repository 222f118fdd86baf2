"""Benchmark: the cost of ``npcs analyze``, as CPU time, and its agreement with simulation.

    python benchmarks/bench_analyze.py [--repeat N] [--jobs J] [--size S] [--no-check] [--rev REV]

1. One point: the paper's loop with the predictor and the exact model, a constant 248 ms RTT
   (31 ticks), Bernoulli loss of 25 % each way (``analyze`` without the boundary scan, which
   is cached per controller). Process CPU (``time.process_time``, BLAS on one thread).
   Target: <= 50 ms. The same for Gilbert-Elliott loss and for netem's uniform jitter.
2. A map of ``--size`` x ``--size`` points (default 20 x 20: mean RTT 50-400 ms x loss 0-30 %)
   through ``npcs analyze --grid ... --jobs J`` as a whole process: its wall time and the CPU
   of the process tree. Target: <= 10 s with 2 jobs on 2 cores. With ``--rev REV`` the map
   of git revision ``REV``'s sources too (extracted as ``benchmarks/bench_ur.py --rev``
   does), alternating with this tree's run by run, and the ratio of each pair's wall time.
3. Unless ``--no-check``: predicted RSS against the median of 20 simulated 60 s runs at the
   targets' points (constant RTT with Bernoulli loss, with Gilbert-Elliott loss, i.i.d.
   delays), with the ratio (target: within 10 %), for the paper's axis and for the DC motor
   of ``examples/dc_motor.toml`` (an lti plant; ``--motor-only``: just those).

Medians over ``--repeat`` runs, with their range (min - max).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

EXACT = ["plant.variation=none", "controller.use_estimator=false"]


def constant_rtt(ticks: int, dt: float = 0.008) -> list[str]:
    half = 0.5 * ticks * dt - 1e-7
    return [
        f"network.{c}.delay.{k}" for c in ("forward", "feedback") for k in ("kind=constant", f"base_s={half}")
    ]


def both(section: str, **kv: object) -> list[str]:
    return [f"network.{c}.{section}.{k}={v}" for c in ("forward", "feedback") for k, v in kv.items()]


POINTS = {
    "constant 31 ticks, Bernoulli 25 %": [*constant_rtt(31), *both("loss", kind="bernoulli", rate=0.25)],
    "constant 31 ticks, Gilbert-Elliott 10 %, bursts of 4": [
        *constant_rtt(31),
        *both("loss", kind="gilbert", rate=0.1, mean_burst=4),
    ],
    "uniform jitter +-20 ms each way (i.i.d.), no loss": both("delay", kind="uniform", jitter_s=0.02),
    "uniform jitter +-20 ms forward only, Bernoulli 10 %": [
        "network.forward.delay.kind=uniform",
        "network.forward.delay.jitter_s=0.02",
        "network.feedback.delay.kind=constant",
        *both("loss", kind="bernoulli", rate=0.1),
    ],
}


MOTOR = str(Path(__file__).resolve().parent.parent / "examples" / "dc_motor.toml")
"""The three-state DC motor (an lti plant) checked at the same points."""
MOTOR_POINTS = [k for k in POINTS if not k.startswith("uniform jitter +-20 ms forward")]


def spread(xs: list[float], unit: str = "ms", scale: float = 1e3) -> str:
    return f"{statistics.median(xs) * scale:.1f} {unit} ({min(xs) * scale:.1f} - {max(xs) * scale:.1f})"


def bench_point(sets: list[str], repeat: int) -> list[float]:
    from npcs import load_config
    from npcs.analysis import analyze

    cfg = load_config(None, [*EXACT, *sets])
    analyze(cfg, boundary=False)  # imports, the gain cache
    out = []
    for _ in range(repeat):
        t0 = time.process_time()
        analyze(cfg, boundary=False)
        out.append(time.process_time() - t0)
    return out


def bench_map(size: int, jobs: int, repeat: int, src: Path | None = None) -> tuple[list[float], list[float]]:
    """Wall and tree CPU of the map, ``repeat`` times (``src``: another revision's sources)."""
    env = None if src is None else {**os.environ, "PYTHONPATH": str(src)}
    walls, cpus = [], []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [
                sys.executable, "-m", "npcs", "analyze",
                *(f"--set={s}" for s in [*EXACT, *constant_rtt(31)]),
                "--grid", f"rtt_s=0.05:0.4:{size}", "--grid", f"loss=0:0.3:{size}",
                "--jobs", str(jobs), "--out", tmp,
            ]  # fmt: skip
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env)
            walls.append(time.perf_counter() - t0)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpus.append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    return walls, cpus


def check(seeds: int, jobs: int, motor_only: bool = False) -> None:
    from npcs import load_config
    from npcs.analysis import analyze, simulate_check

    print(f"\npredicted RSS against the median of {seeds} simulated 60 s runs (interquartile range)")
    cases = [] if motor_only else [(name, None, [*EXACT, *sets]) for name, sets in POINTS.items()]
    cases += [(f"DC motor (lti), {name}", MOTOR, POINTS[name]) for name in MOTOR_POINTS]
    for name, path, sets in cases:
        cfg = load_config(path, sets)
        r = analyze(cfg, boundary=False)
        c = simulate_check(cfg, seeds, jobs=jobs)
        ratio = r["expected_rss"] / c["simulated_rss_median"]
        print(
            f"  {name:55s} predicted {r['expected_rss']:.3e}  simulated {c['simulated_rss_median']:.3e} "
            f"({c['simulated_rss_p25']:.2e} - {c['simulated_rss_p75']:.2e})  ratio {ratio:.3f}"
            f"  {'ok' if abs(ratio - 1) <= 0.1 else 'MISSED'}",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--size", type=int, default=20)
    ap.add_argument("--no-check", action="store_true")
    ap.add_argument("--check-only", action="store_true", help="only part 3")
    ap.add_argument("--motor-only", action="store_true", help="part 3 for the DC motor only")
    ap.add_argument("--rev", help="also time the map of this git revision, alternating run by run")
    args = ap.parse_args()
    if args.check_only or args.motor_only:
        check(20, args.jobs, args.motor_only)
        return
    print("one point, CPU per analysis (median, range)")
    for name, sets in POINTS.items():
        cpu = bench_point(sets, args.repeat)
        target = "  target <= 50 ms: " + ("met" if statistics.median(cpu) <= 0.05 else "MISSED")
        print(f"  {name:55s} {spread(cpu)}" + (target if name.startswith("constant 31 ticks, B") else ""))
    rounds = max(1, args.repeat // 3)
    with tempfile.TemporaryDirectory() as tmp:
        old_src = None
        if args.rev:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from bench_ur import extract_revision

            old_src = extract_revision(args.rev, Path(tmp))
        walls, cpus, old_walls, old_cpus = [], [], [], []
        for _ in range(rounds):  # interleaved: the pairs share the machine's load
            w, c = bench_map(args.size, args.jobs, 1)
            walls += w
            cpus += c
            if old_src is not None:
                w, c = bench_map(args.size, args.jobs, 1, old_src)
                old_walls += w
                old_cpus += c
    verdict = "met" if statistics.median(walls) <= 10.0 else "MISSED"
    print(
        f"\n{args.size} x {args.size} map, --jobs {args.jobs}: wall {spread(walls, 's', 1.0)}, "
        f"CPU (tree) {spread(cpus, 's', 1.0)}  target <= 10 s: {verdict}"
    )
    if old_walls:
        ratio = [a / b for a, b in zip(walls, old_walls, strict=True)]
        print(
            f"  revision {args.rev}: wall {spread(old_walls, 's', 1.0)}, CPU (tree) {spread(old_cpus, 's', 1.0)}; "
            f"wall ratio this tree / {args.rev}: median {statistics.median(ratio):.3f} ({min(ratio):.3f} - {max(ratio):.3f})"
        )
    if not args.no_check:
        check(20, args.jobs)


if __name__ == "__main__":
    from _host import host_steal_report

    with host_steal_report():
        main()
