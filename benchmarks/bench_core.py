"""Benchmark: the speed of the offline core, as CPU time, against named baselines in the same run.

    python benchmarks/bench_core.py [--repeat N] [--long-hours H]

1. The default 60 s run (``simulate``, trace kept) against python-control simulating the
   delay-free local loop (a discrete ``control.nlsys`` with ``u = -K (x - r)`` run by
   ``control.input_output_response`` over the same 7500 ticks), interleaved, process CPU
   (every thread, BLAS's included). Target: ratio <= 0.2.
2. The compiled loop against a lower bound in C of the same arithmetic
   (``benchmarks/c/lower_bound.c``, gcc -O2 with the rules' flags), fed the same inputs; the
   two RSS must agree (the C is the same computation). Target: ratio <= 2.
3. ``npcs simulate --json`` as a whole process (its CPU, children's rusage). Target <= 0.35 s.
4. A sweep at ``--jobs 1``: the CPU of each run beyond a one-run sweep's. Target <= 15 ms.
5. Memory: a fresh process's peak (VmHWM) for the default run, and for an H-hour run printing
   only its metrics (the trace is not kept) and writing its trace (``--out``, streamed).
   Target: a 10-hour run within 200 MB.

Medians over ``--repeat`` interleaved runs, with their range.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def positive_hours(text: str) -> float:
    """``--long-hours``: a number of hours above zero (a run needs a duration)."""
    try:
        h = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of hours: {text!r}") from None
    if not 0 < h < float("inf"):
        raise argparse.ArgumentTypeError(f"must be above 0 and finite, got {text}")
    return h


def cpu_self() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(fn) -> float:  # type: ignore[no-untyped-def]
    t0 = cpu_self()
    fn()
    return cpu_self() - t0


def python_control_loop(n_ticks: int = 7500, dt: float = 0.008) -> None:
    import control as ct

    from npcs.control.lqr import axis_lqr_gain

    k = axis_lqr_gain((1.0, 0.5), 0.1)
    amp, omega = 0.1, 2 * np.pi * 0.2

    def update(t: float, x: np.ndarray, u: np.ndarray, params: dict) -> np.ndarray:
        r1, r2 = amp * np.sin(omega * t), amp * omega * np.cos(omega * t)
        a = -(k[0] * (x[0] - r1) + k[1] * (x[1] - r2))
        return np.array([x[0] + dt * x[1] + 0.5 * dt * dt * a, x[1] + dt * a])

    sys_ = ct.nlsys(update, None, states=2, inputs=1, outputs=2, dt=dt)
    t = np.arange(n_ticks) * dt
    ct.input_output_response(sys_, t, np.zeros(n_ticks), X0=[0.0, 0.0])


def c_inputs(path: Path) -> float:
    """Write the default run's inputs for the C lower bound; return the engine's own RSS."""
    from npcs import load_config, simulate
    from npcs.control.lqr import axis_lqr_gain
    from npcs.network.channel import make_channels
    from npcs.plants.axis import AxisTables
    from npcs.reference import make_reference

    cfg = load_config()
    ctl, n, dt = cfg.controller, cfg.n_ticks, cfg.sim.time_step_s
    fwd, fb = make_channels(cfg)
    noise, _, coef = AxisTables(cfg, n).block(0, n)
    nref = n + ctl.horizon + ctl.delay_margin + 2
    ref = make_reference(cfg).at(np.arange(nref) * dt)[0, :, :2]
    k = axis_lqr_gain(ctl.q, ctl.r)
    head = [n, ctl.horizon, ctl.delay_margin, fb.delay.omegas.size, dt, k[0], k[1], cfg.plant.accel_limit_mps2,
            ctl.forgetting_factor, ctl.estimator_p0, cfg.sim.eval_start_s, fb.delay.base]  # fmt: skip
    parts = [np.array(head, dtype=float)]
    for ch in (fb, fwd):
        parts += [ch.delay.omegas, ch.delay.phases, ch.delay.amplitudes]
    parts += [noise.ravel(), coef.ravel(), ref.ravel()]
    np.concatenate(parts).astype(np.float64).tofile(path)
    return float(simulate(cfg, trace=False).metrics["rss"])


def compile_c(workdir: Path) -> Path:
    from npcs.rules.build import COMPILE_ARGS

    exe = workdir / "lower_bound"
    subprocess.run(
        ["gcc", *COMPILE_ARGS, "-o", str(exe), str(HERE / "c" / "lower_bound.c"), "-lm"], check=True
    )
    return exe


def engine_kernel_cpu() -> float:
    """CPU of the compiled loop alone (the default run's chunks), tables made beforehand."""
    from npcs import load_config
    from npcs.control.unit import ideal_law
    from npcs.network.wire import control_packet_size, state_packet_size
    from npcs.plants.axis import AxisTables
    from npcs.reference import make_reference
    from npcs.rules import AxisEngine
    from npcs.sim.parts import TraceRequest, build_parts

    cfg = load_config()
    n = cfg.n_ticks
    parts = build_parts(cfg, make_reference(cfg), 1, TraceRequest(keep=False))
    noise, theta, coef = AxisTables(cfg, n).block(0, n)
    eng = AxisEngine(
        parts.unit, parts.comp, parts.forward, parts.feedback, parts.metrics, parts.reference,
        time_step=cfg.sim.time_step_s, accel_limit=cfg.plant.accel_limit_mps2, divergence=cfg.sim.divergence_m,
        ideal=ideal_law(cfg, parts.reference, 1), state_size=state_packet_size(1),
        control_size=control_packet_size(1, cfg.controller.delay_margin),
    )  # fmt: skip
    rows = np.empty((n, parts.metrics.ncols))
    t0 = cpu_self()
    eng.run_chunk(0, n, noise, coef, theta, rows)
    return cpu_self() - t0


def process_cpu(argv: list[str], env: dict[str, str] | None = None) -> float:
    t0 = cpu_children()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    return cpu_children() - t0


def peak_mb(code: str) -> float:
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return int(out.stdout.split()[-1]) / 1024


def fmt(values: list[float], scale: float = 1e3, unit: str = "ms") -> str:
    return f"median {statistics.median(values) * scale:8.2f} {unit} (range {min(values) * scale:.2f}-{max(values) * scale:.2f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument(
        "--long-hours", type=positive_hours, default=10.0, help="hours of the long run's memory check"
    )
    args = ap.parse_args()
    from npcs import load_config, simulate

    cfg = load_config()
    simulate(cfg)  # warm-up: loads the compiled rules
    python_control_loop()

    # 1. simulate() against python-control, interleaved
    ours, base = [], []
    for _ in range(args.repeat):
        ours.append(timed(lambda: simulate(cfg)))
        base.append(timed(python_control_loop))
    ratio = [a / b for a, b in zip(ours, base, strict=True)]
    print("1. default 60 s run (7500 ticks), process CPU")
    print(f"   npcs simulate()             {fmt(ours)}")
    print(f"   python-control, delay-free  {fmt(base)}")
    r = statistics.median(ratio)
    print(
        f"   ratio                       median {r:8.3f}   (range {min(ratio):.3f}-{max(ratio):.3f})   target <= 0.2   {'OK' if r <= 0.2 else 'MISSED'}"
    )

    # 2. the compiled loop against the C lower bound
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        rss_engine = c_inputs(work / "in.bin")
        exe = compile_c(work)
        eng, low, rss_c = [], [], 0.0
        for _ in range(args.repeat):
            eng.append(engine_kernel_cpu())
            out = subprocess.run([str(exe), str(work / "in.bin")], check=True, capture_output=True, text=True)
            rss_c, cpu = (float(v) for v in out.stdout.split())
            low.append(cpu)
    ratio2 = [a / b for a, b in zip(eng, low, strict=True)]
    r2 = statistics.median(ratio2)
    print("2. the compiled loop against a C lower bound of the same arithmetic")
    print(f"   compiled loop (npcs.rules)  {fmt(eng)}")
    print(f"   C lower bound               {fmt(low)}")
    print(
        f"   same RSS                    {rss_engine:.12e} vs {rss_c:.12e} (relative {abs(rss_engine - rss_c) / rss_engine:.1e})"
    )
    print(
        f"   ratio                       median {r2:8.3f}   (range {min(ratio2):.3f}-{max(ratio2):.3f})   target <= 2   {'OK' if r2 <= 2 else 'MISSED'}"
    )

    # 3. npcs simulate --json as a whole process
    npcs_cli = [sys.executable, "-m", "npcs.cli", "simulate", "--json"]
    proc = [process_cpu(npcs_cli) for _ in range(args.repeat)]
    p = statistics.median(proc)
    print("3. `npcs simulate --json`, whole process CPU")
    print(f"   {fmt(proc, 1.0, 's')}   target <= 0.35 s   {'OK' if p <= 0.35 else 'MISSED'}")

    # 4. a sweep at --jobs 1: CPU per run beyond a one-run sweep
    def sweep(seeds: int) -> float:
        out = tempfile.mkdtemp()
        try:
            return process_cpu([sys.executable, "-m", "npcs.cli", "sweep", "--grid", "controller.delay_margin=2,4,8,16,32",
                                "--seeds", str(seeds), "--jobs", "1", "--no-progress", "--out", out])  # fmt: skip
        finally:
            shutil.rmtree(out, ignore_errors=True)

    per = []
    for _ in range(max(3, args.repeat // 2)):
        one, many = sweep(1), sweep(10)
        per.append((many - one) / 45)
    q = statistics.median(per)
    print("4. sweep at --jobs 1, CPU per run (50 runs against 5)")
    print(f"   {fmt(per)}   target <= 15 ms   {'OK' if q <= 0.015 else 'MISSED'}")

    # 5. memory
    status = "print([l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1])"
    default_mb = peak_mb(f"from npcs import load_config, simulate; simulate(load_config()); {status}")
    hours = args.long_hours
    long_cfg = f"load_config(None, ['sim.duration_s={hours * 3600:g}'])"
    t0 = time.perf_counter()
    long_mb = peak_mb(f"from npcs import load_config, simulate; simulate({long_cfg}, trace=False); {status}")
    long_wall = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        streamed_mb = peak_mb(
            "from npcs import load_config, simulate; "
            f"simulate({long_cfg}, trace=False, trace_path={str(Path(d) / 'trace.parquet')!r}); {status}"
        )
        size = (Path(d) / "trace.parquet").stat().st_size / 2**20
    print("5. memory (peak resident set of a fresh process)")
    print(f"   default run                 {default_mb:8.1f} MB")
    print(
        f"   {hours:g}-hour run, metrics only  {long_mb:8.1f} MB   target <= 200   {'OK' if long_mb <= 200 else 'MISSED'}   ({long_wall:.0f} s)"
    )
    print(
        f"   {hours:g}-hour run, trace to file {streamed_mb:8.1f} MB   target <= 200   {'OK' if streamed_mb <= 200 else 'MISSED'}   (trace {size:.0f} MB)"
    )
    if os.environ.get("BENCH_JSON"):
        figures = {
            "ratio_python_control": r,
            "ratio_c": r2,
            "simulate_json_s": p,
            "sweep_per_run_s": q,
            "long_run_mb": long_mb,
            "streamed_mb": streamed_mb,
        }
        json.dump(figures, sys.stdout)  # fmt: skip


if __name__ == "__main__":
    from _host import host_steal_report

    with host_steal_report():
        main()
