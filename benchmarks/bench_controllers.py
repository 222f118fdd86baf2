"""Benchmark: the controllers of issue 11 against their targets, medians over seeds.

    python benchmarks/bench_controllers.py [--seeds 20] [--stability-seeds 5] [--jobs 2] [--json out.json]

The base scenario is the paper's (sum-of-sines delays of 125 ms +- 100 ms each way, drifting
parameters, sensor noise 1 mm and 1 mm/s, 60 s, errors over t >= 5 s). Criteria, fixed before
the run (a target holds when the median over seeds meets it; the spread is the interquartile
range):

1. axis, servo + kalman: RMS error of the true position to the reference <= 2 mm; its ideal
   (the same controller without the network) <= 1 mm.
2. UR5 circle (0.1 m, 0.2 Hz), servo + kalman: 3-D RMS error to the reference <= 3 mm and
   its maximum <= 10 mm.
3. the paper's LQR with the Kalman filter against without: RSS to the ideal, paired by seed,
   ratio <= 0.5.
4. an acceleration limit the reference needs more than, plant.accel_limit_mps2 = 0.25 (the
   drifting plant needs up to 0.38 m/s^2 to follow the sine): the MPC has zero clamped ticks
   at the plant where the LQR clamps, and a smaller reference error than the LQR's; the
   controller's time per answered state (controller_compute_p99_s) of the MPC at H = 100
   <= 2 ms.
5. stability (the ``unstable`` metric): the best controller (servo + kalman) stable on every
   seed at a mean RTT of 600 ms (sines +- 40 %) and at 50 % Bernoulli loss each way; for each
   controller, the largest RTT and loss of the sweeps at which every seed is stable.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

CONTROLLERS: dict[str, tuple[str, ...]] = {
    "lqr (paper)": (),
    "servo": ("controller.tracking=servo",),
    "servo + kalman": ("controller.tracking=servo", "controller.state_filter=kalman"),
    "mpc": ("controller.kind=mpc",),
    "mpc + kalman": ("controller.kind=mpc", "controller.state_filter=kalman"),
}
BEST = "servo + kalman"
RTTS_S = (0.25, 0.4, 0.6, 0.8, 1.0)
"""Mean RTTs of the stability sweep (each way half, sines of +- 40 %)."""
LOSSES = (0.0, 0.25, 0.5, 0.6, 0.7)
"""Bernoulli loss rates of the stability sweep, each way."""


def _rtt(rtt: float) -> list[str]:
    d = round(rtt / 2, 6)
    v = round(0.4 * d, 6)
    return [
        f"network.{c}.delay.{k}={x}"
        for c in ("forward", "feedback")
        for k, x in (("base_s", d), ("variation_s", v))
    ]


def _loss(p: float) -> list[str]:
    if p == 0:
        return []
    return [
        f"network.{c}.loss.{k}={x}"
        for c in ("forward", "feedback")
        for k, x in (("kind", "bernoulli"), ("rate", p))
    ]


KEYS = (
    "rss",
    "unstable",
    "reference_rms_error_m",
    "reference_max_error_m",
    "ideal_reference_rms_error_m",
    "clamped_ticks",
    "controller_compute_p50_s",
    "controller_compute_p99_s",
    "mpc_infeasible",
    "mpc_overruns",
)


def run(sets: Sequence[str]) -> dict[str, Any]:
    from npcs import load_config, simulate

    t0 = time.process_time()
    m = simulate(load_config(None, list(sets)), trace=False).metrics
    out = {k: m[k] for k in KEYS}
    out["cpu_s"] = time.process_time() - t0
    return out


def median_iqr(v: Sequence[float], scale: float = 1.0) -> tuple[float, float, float]:
    x = sorted(float(a) * scale for a in v)
    q = statistics.quantiles(x, n=4, method="inclusive") if len(x) > 1 else [x[0]] * 3
    return q[1], q[0], q[2]


def fmt(v: Sequence[float], scale: float = 1.0, digits: int = 3) -> str:
    m, lo, hi = median_iqr(v, scale)
    return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def verdict(ok: bool) -> str:
    return "OK" if ok else "MISSED"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--stability-seeds", type=int, default=5)
    ap.add_argument("--arm-seeds", type=int, default=None, help="default: --seeds")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", default=None, help="write every figure here")
    ap.add_argument("--skip", nargs="*", default=[], choices=["arm", "stability", "mpc"])
    args = ap.parse_args(argv)
    seeds = range(args.seeds)
    arm_seeds = range(args.arm_seeds if args.arm_seeds is not None else args.seeds)
    st_seeds = range(args.stability_seeds)
    controllers = {k: v for k, v in CONTROLLERS.items() if not ("mpc" in args.skip and k.startswith("mpc"))}

    jobs: dict[tuple[Any, ...], list[str]] = {}
    for name, sets in controllers.items():
        for s in seeds:
            jobs[("base", name, s)] = [*sets, f"sim.seed={s}"]
            jobs[("limited", name, s)] = [*sets, "plant.accel_limit_mps2=0.25", f"sim.seed={s}"]
    for s in seeds:
        jobs[("base", "lqr + kalman", s)] = ["controller.state_filter=kalman", f"sim.seed={s}"]
    if "arm" not in args.skip:
        for s in arm_seeds:
            jobs[("arm", BEST, s)] = ["plant.kind=ur5", *CONTROLLERS[BEST], f"sim.seed={s}"]
            jobs[("arm", "lqr (paper)", s)] = ["plant.kind=ur5", f"sim.seed={s}"]
    if "stability" not in args.skip:
        for name, sets in controllers.items():
            for s in st_seeds:
                for rtt in RTTS_S:
                    jobs[("rtt", name, rtt, s)] = [*sets, *_rtt(rtt), f"sim.seed={s}"]
                for p in LOSSES:
                    jobs[("loss", name, p, s)] = [*sets, *_loss(p), f"sim.seed={s}"]

    t0 = time.perf_counter()
    results: dict[tuple[Any, ...], dict[str, Any]] = {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = {key: pool.submit(run, sets) for key, sets in jobs.items()}
        for i, (key, fut) in enumerate(futures.items(), 1):
            results[key] = fut.result()
            if sys.stderr.isatty() or i % 25 == 0 or i == len(futures):
                print(f"\r{i}/{len(futures)} runs, {time.perf_counter() - t0:.0f} s", end="", file=sys.stderr)
    print(file=sys.stderr)

    def col(kind: str, name: str, key: str, *extra: Any, over: range = seeds) -> list[Any]:
        return [results[(kind, name, *extra, s)][key] for s in over]

    report: dict[str, Any] = {"seeds": args.seeds, "stability_seeds": args.stability_seeds}
    print(f"npcs controllers, medians [IQR] over {args.seeds} seeds (load {os.getloadavg()[0]:.1f})\n")
    print("base scenario (the paper's delays, drift, noise), axis:")
    print(
        f"  {'controller':16s} {'ref RMS [mm]':>24s} {'ref max [mm]':>24s} {'ideal ref RMS [mm]':>24s}  RSS [m^2]"
    )
    for name in (*controllers, "lqr + kalman"):
        print(
            f"  {name:16s} {fmt(col('base', name, 'reference_rms_error_m'), 1e3):>24s} "
            f"{fmt(col('base', name, 'reference_max_error_m'), 1e3):>24s} "
            f"{fmt(col('base', name, 'ideal_reference_rms_error_m'), 1e3):>24s}  "
            f"{statistics.median(col('base', name, 'rss')):.3g}"
        )
        report[f"base/{name}"] = {k: col("base", name, k) for k in KEYS}

    ref_best = median_iqr(col("base", BEST, "reference_rms_error_m"), 1e3)[0]
    ideal_best = median_iqr(col("base", BEST, "ideal_reference_rms_error_m"), 1e3)[0]
    print("\ntargets")
    print(f"  1. axis {BEST}: ref RMS {ref_best:.3f} mm <= 2 {verdict(ref_best <= 2)}; "
          f"ideal {ideal_best:.3f} mm <= 1 {verdict(ideal_best <= 1)}")  # fmt: skip
    if "arm" not in args.skip:
        a_rms = median_iqr(col("arm", BEST, "reference_rms_error_m", over=arm_seeds), 1e3)
        a_max = median_iqr(col("arm", BEST, "reference_max_error_m", over=arm_seeds), 1e3)
        l_rms = median_iqr(col("arm", "lqr (paper)", "reference_rms_error_m", over=arm_seeds), 1e3)
        print(f"  2. UR5 circle {BEST}: 3-D ref RMS {a_rms[0]:.3f} [{a_rms[1]:.3f}, {a_rms[2]:.3f}] mm <= 3 "
              f"{verdict(a_rms[0] <= 3)}; max {a_max[0]:.3f} [{a_max[1]:.3f}, {a_max[2]:.3f}] mm <= 10 "
              f"{verdict(a_max[0] <= 10)}  (the paper's LQR: RMS {l_rms[0]:.1f} mm; {len(arm_seeds)} seeds)")  # fmt: skip
        report["arm"] = {
            n: {k: col("arm", n, k, over=arm_seeds) for k in KEYS} for n in (BEST, "lqr (paper)")
        }
    ratios = [
        a / b
        for a, b in zip(col("base", "lqr + kalman", "rss"), col("base", "lqr (paper)", "rss"), strict=True)
    ]
    r = median_iqr(ratios)
    print(f"  3. RSS with the Kalman filter / without (paper's LQR, paired): {r[0]:.3f} [{r[1]:.3f}, {r[2]:.3f}] "
          f"<= 0.5 {verdict(r[0] <= 0.5)}")  # fmt: skip
    report["kalman_rss_ratio"] = ratios
    print("  4. plant.accel_limit_mps2 = 0.25 (the reference needs up to 0.38):")
    for name in controllers:
        print(f"     {name:16s} clamped ticks {fmt(col('limited', name, 'clamped_ticks'), 1, 0):>22s}   "
              f"ref RMS {fmt(col('limited', name, 'reference_rms_error_m'), 1e3):>24s} mm")  # fmt: skip
        report[f"limited/{name}"] = {k: col("limited", name, k) for k in KEYS}
    if "mpc" in controllers:
        mpc_clamped = max(col("limited", "mpc", "clamped_ticks"))
        lqr_clamped = min(col("limited", "lqr (paper)", "clamped_ticks"))
        mpc_ref = median_iqr(col("limited", "mpc", "reference_rms_error_m"))[0]
        lqr_ref = median_iqr(col("limited", "lqr (paper)", "reference_rms_error_m"))[0]
        p99 = [
            v
            for name in ("mpc", "mpc + kalman")
            for kind in ("base", "limited")
            for v in col(kind, name, "controller_compute_p99_s")
        ]
        p50 = [
            v
            for name in ("mpc", "mpc + kalman")
            for kind in ("base", "limited")
            for v in col(kind, name, "controller_compute_p50_s")
        ]
        fails = sum(col("base", "mpc", "mpc_infeasible")) + sum(col("limited", "mpc", "mpc_infeasible"))
        print(f"     MPC clamps {mpc_clamped} (max over seeds) where the LQR clamps {lqr_clamped} (min): "
              f"{verdict(mpc_clamped == 0 and lqr_clamped > 0)}; ref error {mpc_ref * 1e3:.2f} < {lqr_ref * 1e3:.2f} mm "
              f"{verdict(mpc_ref < lqr_ref)}")  # fmt: skip
        m99 = median_iqr(p99, 1e3)
        print(f"     MPC (H = 100) controller time per answered state: p50 {median_iqr(p50, 1e3)[0]:.3f} ms, "
              f"p99 {m99[0]:.3f} [{m99[1]:.3f}, {m99[2]:.3f}] ms <= 2 {verdict(m99[0] <= 2)}  "
              f"(median over runs of each run's p99; failed solves {fails})")  # fmt: skip
    if "stability" not in args.skip:
        print(f"  5. stability ({args.stability_seeds} seeds; 'stable' = no seed unstable):")
        print(
            f"     {'controller':16s} "
            + " ".join(f"RTT {x:.2f}" for x in RTTS_S)
            + "   | "
            + " ".join(f"loss {p:.2f}" for p in LOSSES)
        )
        limits: dict[str, dict[str, float | None]] = {}
        for name in controllers:
            rtt_ok = [not any(col("rtt", name, "unstable", x, over=st_seeds)) for x in RTTS_S]
            loss_ok = [not any(col("loss", name, "unstable", p, over=st_seeds)) for p in LOSSES]
            cells = ["   ok   " if ok else " UNSTBL " for ok in rtt_ok] + [
                "   ok    " if ok else " UNSTBL  " for ok in loss_ok
            ]
            print(
                f"     {name:16s} "
                + " ".join(cells[: len(RTTS_S)])
                + "   | "
                + " ".join(cells[len(RTTS_S) :])
            )
            first_bad_rtt = next((i for i, ok in enumerate(rtt_ok) if not ok), len(RTTS_S))
            first_bad_loss = next((i for i, ok in enumerate(loss_ok) if not ok), len(LOSSES))
            limits[name] = {
                "rtt_s": RTTS_S[first_bad_rtt - 1] if first_bad_rtt else None,
                "loss": LOSSES[first_bad_loss - 1] if first_bad_loss else None,
            }
        best_rtt = not any(col("rtt", BEST, "unstable", 0.6, over=st_seeds))
        best_loss = not any(col("loss", BEST, "unstable", 0.5, over=st_seeds))
        print(f"     {BEST} at RTT 600 ms: {verdict(best_rtt)}; at 50 % loss each way: {verdict(best_loss)}")
        for name, lim in limits.items():
            print(f"     {name:16s} stable up to RTT {lim['rtt_s']} s (of the sweep), loss {lim['loss']}")
        report["stability_limits"] = limits
        report["stability"] = {
            f"{k[0]}/{k[1]}/{k[2]}/{k[3]}": v["unstable"]
            for k, v in results.items()
            if k[0] in ("rtt", "loss")
        }
    cpu = sum(v["cpu_s"] for v in results.values())
    print(
        f"\n{len(results)} runs, {cpu:.0f} s CPU, {time.perf_counter() - t0:.0f} s wall on {args.jobs} workers"
    )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
