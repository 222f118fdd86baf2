"""Benchmark: the controllers of issue 11 on the delay-free axis, and the MPC's solve time.

    python benchmarks/bench_mpc.py [--seeds N] [--duration S] [--quick]

Three parts, each on the paper's scenario (theta drifting as model.theta_schedule('paper'),
the 0.1 m 0.2 Hz sine, sensor noise 1e-3 m / 1e-3 m/s, T = 8 ms, 60 s, errors over
t >= 5 s), locally without a network, the RLS estimator (forgetting 0.98) feeding theta:

1. RMS error of the true position to the reference for the paper's LQR (u = -K (y - r),
   the ideal loop of DESIGN.md), the servo law (feedforward + LQI), servo + Kalman, MPC and
   MPC + Kalman. Baseline: the paper's LQR, same seeds (paired noise). Median and
   interquartile range over the seeds.
2. An acceleration limit the reference needs more than: plant.accel_limit = 0.25 m/s^2.
   To follow the sine the drifting plant needs (r'' - theta2 r' - theta3) / theta1, up to
   0.38 m/s^2, and more than 0.25 during 14 % of the evaluated time. Ticks the plant clamps
   and the RMS error to the reference: LQR, servo (clamped at the controller, anti-windup)
   and MPC (the limit in the QP).
3. MPC solve time at H = 100 inside those loops: p50 / p99 / max of the CPU time of the
   thread per solve (update, solve, rollout, checks), and its wall time. Target p99 <= 2 ms.
   Baseline, timed in the same run: the paper's predictor + LQR plan over the same horizon
   (npcs.rules.plan, compiled), per state packet.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from npcs.config import load_config
from npcs.control.estimator import RLSEstimator
from npcs.control.kalman import DEFAULT_ACCEL_STD, KalmanFilter
from npcs.control.lqr import axis_lqr_gain
from npcs.control.mpc import AxisMPC
from npcs.control.tracking import (
    DEFAULT_Q_INTEGRAL,
    design_servo,
    feedforward_fast,
    integrator_update_fast,
    servo_law_fast,
)
from npcs.plants import make_plants
from npcs.reference import ReferenceTable, SineReference

CONTROLLERS = ("lqr", "servo", "servo+kalman", "mpc", "mpc+kalman")


@dataclass
class Run:
    ref_rms_m: float
    ref_max_m: float
    clamped_ticks: int
    solve_cpu_s: list[float] = field(default_factory=list)
    solve_wall_s: list[float] = field(default_factory=list)
    mpc_failures: int = 0


def closed_loop(
    controller: str,
    seed: int,
    *,
    duration_s: float = 60.0,
    accel_limit: float = 5.0,
    q_integral: float = DEFAULT_Q_INTEGRAL,
    accel_std: float = DEFAULT_ACCEL_STD,
    estimator_input: str = "filtered",
    horizon: int = 100,
) -> Run:
    """One delay-free run of ``controller`` on the paper's axis; errors over t >= 5 s."""
    cfg = load_config(
        overrides=[
            f"sim.seed={seed}",
            f"sim.duration_s={duration_s}",
            "plant.noise_std=[0.001, 0.001]",
            f"plant.accel_limit_mps2={accel_limit}",
        ]
    )
    dt = cfg.sim.time_step_s
    n = cfg.n_ticks
    plant, _, reference = make_plants(cfg)
    ref = ReferenceTable(reference, dt, n + horizon + 2).table
    est = RLSEstimator(1, forgetting_factor=0.98, time_step=dt)
    kalman = "kalman" in controller
    kf = KalmanFilter(1, time_step=dt, noise_std=(1e-3, 1e-3), accel_std=accel_std, accel_limit=accel_limit)
    k_lqr = axis_lqr_gain((1.0, 0.5), 0.1)
    servo = design_servo(q_integral=q_integral, dt=dt)
    mpc = (
        AxisMPC(horizon=horizon, dt=dt, accel_limit=accel_limit, time_budget_s=None)
        if "mpc" in controller
        else None
    )
    z = 0.0
    u_prev = np.zeros(1)
    y2_prev = 0.0
    x_est_prev = 0.0
    err = np.empty(n)
    clamped = 0
    run = Run(0.0, 0.0, 0)
    u_ref = np.empty(horizon)
    for k in range(n):
        y = plant.measure(k)
        theta = est.theta
        if kalman:
            kf.observe(k, y, u_prev, theta)
            x = kf.x[0].copy()
        else:
            x = y[0].copy()
        if estimator_input == "filtered" and kalman:
            samples = np.array([[x[0], x[1], x_est_prev, u_prev[0]]])
        else:
            samples = np.array([[y[0, 0], y[0, 1], y2_prev, u_prev[0]]])
        if k >= 1:
            est.observe(k, samples)
        x_est_prev = x[1]
        y2_prev = y[0, 1]
        th = est.theta[0]
        r = ref[0, k]
        if controller == "lqr":
            u = -(k_lqr[0] * (x[0] - r[0]) + k_lqr[1] * (x[1] - r[1]))
        elif controller.startswith("servo"):
            u = servo_law_fast(x, z, r[0], r[1], r[2], th, servo.gain, accel_limit)
            z = integrator_update_fast(z, x, u, r[0], servo.gain, accel_limit, dt)
        else:
            assert mpc is not None
            for j in range(horizon):
                rj = ref[0, k + j]
                u_ref[j] = feedforward_fast(rj[1], rj[2], th)
            c0, w0 = time.thread_time(), time.perf_counter()
            res = mpc.solve(x, ref[0, k : k + horizon + 1], th, u_ref=u_ref, tick=k)
            run.solve_cpu_s.append(time.thread_time() - c0)
            run.solve_wall_s.append(time.perf_counter() - w0)
            run.mpc_failures += 0 if res.ok else 1
            u = float(res.u[0])
        if abs(u) > accel_limit:
            clamped += 1
            u = float(np.clip(u, -accel_limit, accel_limit))
        u_prev = np.array([u])
        plant.step(k, u_prev)
        err[k] = plant.state[0, 0] - ref[0, k + 1, 0]  # true position after the tick
    sel = (np.arange(n) + 1) * dt >= cfg.sim.eval_start_s
    run.ref_rms_m = float(np.sqrt(np.mean(err[sel] ** 2)))
    run.ref_max_m = float(np.max(np.abs(err[sel])))
    run.clamped_ticks = clamped
    return run


def _plan_baseline_s(n: int) -> np.ndarray:
    """CPU time of the paper's plan per state packet: predictor + LQR over H = 100 ticks."""
    from npcs.rules import plan as plan_fast

    ref = ReferenceTable(SineReference(0.1, 0.2), 0.008, 300).table
    y = np.array([[0.01, 0.02, 0.0, 0.0]])
    theta = np.array([[0.9, -0.2, 0.05]])
    gain = axis_lqr_gain((1.0, 0.5), 0.1)
    planned = np.zeros((1, 100))
    out = np.empty((1, 100))
    args = (y, theta, gain, 0.008, True, True, True, False, 0, 31, 0, planned, ref, out)
    plan_fast(*args)
    t = np.empty(n)
    for i in range(n):
        c0 = time.thread_time()
        plan_fast(*args)
        t[i] = time.thread_time() - c0
    return t


def _med_iqr(v: list[float], scale: float = 1e3) -> str:
    q1, q2, q3 = np.percentile(np.asarray(v) * scale, [25, 50, 75])
    return f"{q2:8.3f}  [{q1:.3f}, {q3:.3f}]"


def _sweep(seeds: list[int], fn: Callable[[int], Run]) -> list[Run]:
    return [fn(s) for s in seeds]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0 .. N-1 (default 10)")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per run (default 60)")
    ap.add_argument("--q-integral", type=float, default=DEFAULT_Q_INTEGRAL)
    ap.add_argument("--accel-std", type=float, default=DEFAULT_ACCEL_STD)
    ap.add_argument("--estimator-input", choices=("filtered", "raw"), default="filtered")
    ap.add_argument("--only", choices=CONTROLLERS, action="append", help="run only these controllers")
    ap.add_argument("--skip-limited", action="store_true", help="skip part 2")
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    kw = {
        "duration_s": args.duration,
        "q_integral": args.q_integral,
        "accel_std": args.accel_std,
        "estimator_input": args.estimator_input,
    }
    closed_loop("mpc+kalman", 0, duration_s=6.0)  # warm-up: compile the kernels, load OSQP

    print(
        f"1. delay-free paper scenario, {args.duration:g} s, {len(seeds)} seeds; RMS error to the "
        "reference over t >= 5 s [mm], median [IQR]"
    )
    print(
        f"   q_integral={args.q_integral:g}  accel_std={args.accel_std:g}  estimator on {args.estimator_input} state"
    )
    results: dict[str, list[Run]] = {}
    for c in args.only or CONTROLLERS:
        results[c] = _sweep(seeds, lambda s, c=c: closed_loop(c, s, **kw))  # type: ignore[misc]
    base = results.get("lqr")
    for c, runs in results.items():
        ratio = ""
        if base is not None:
            rr = [a.ref_rms_m / b.ref_rms_m for a, b in zip(runs, base, strict=True)]
            ratio = f"   / lqr (paired) median {statistics.median(rr):.4f}"
        print(
            f"   {c:13s} rms {_med_iqr([r.ref_rms_m for r in runs])}   "
            f"max {_med_iqr([r.ref_max_m for r in runs])}{ratio}"
        )
    mpc_runs = results.get("mpc", [])

    if not args.skip_limited:
        lim = 0.25
        print(
            f"\n2. accel_limit = {lim} m/s^2 (following the sine needs up to 0.38): clamped ticks, "
            "RMS / max error [mm], median [IQR]"
        )
        kwl = {**kw, "accel_limit": lim}
        for c in ("lqr", "servo", "mpc"):
            runs = _sweep(seeds, lambda s, c=c: closed_loop(c, s, **kwl))  # type: ignore[misc]
            clamps = [r.clamped_ticks for r in runs]
            fails = sum(r.mpc_failures for r in runs)
            print(
                f"   {c:6s} clamped ticks median {statistics.median(clamps):7.0f} (max {max(clamps)})   "
                f"rms {_med_iqr([r.ref_rms_m for r in runs])}   max {_med_iqr([r.ref_max_m for r in runs])}"
                + (f"   mpc failures {fails}" if c == "mpc" else "")
            )
            if c == "mpc":
                mpc_runs = mpc_runs + runs

    if mpc_runs:
        cpu = np.concatenate([r.solve_cpu_s for r in mpc_runs]) * 1e3
        wall = np.concatenate([r.solve_wall_s for r in mpc_runs]) * 1e3
        print(f"\n3. MPC solve time, H = 100, {cpu.size} solves [ms]  (target p99 <= 2 ms)")
        for name, v in (("CPU ", cpu), ("wall", wall)):
            p50, p99 = np.percentile(v, [50, 99])
            print(f"   {name} p50 {p50:.3f}  p99 {p99:.3f}  max {v.max():.3f}")
        print(f"   failed solves (braking sent): {sum(r.mpc_failures for r in mpc_runs)}")
        base = _plan_baseline_s(2000) * 1e3
        print(
            f"   baseline: predictor + LQR plan over H = 100 (npcs.rules.plan) CPU p50 {np.median(base):.4f} ms; "
            f"MPC p50 / baseline p50 = {np.median(cpu) / np.median(base):.0f}"
        )


if __name__ == "__main__":
    main()
