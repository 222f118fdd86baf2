"""Benchmark: 60 s of the UR5 arm offline with the networked controller.

    python benchmarks/bench_ur.py [--repeat N] [--duration S] [--rev REV] [--speed-only]

Times ``npcs simulate --set plant.kind=ur5`` (the default scenario: 250 ms mean RTT, the
paper's parameter changes, noise, every feature on) in a child process after a warm-up run,
and prints the process CPU time (``time.process_time``: what a shared machine's load does
not inflate) and the wall time of each run, their medians with the spread (min - max), and
the ratio of simulated to CPU time ("x faster than real time"); then how that CPU time
splits between the two arms (``URArm.step``, ``measure``, ``state``) and the rest of the
run (engine, network, controller), and the cost of one arm tick.

``--rev REV`` times the sources of git revision ``REV`` the same way, alternating with the
working tree's run by run, for a before/after on the same load (the revision's ``src/`` is
extracted to a temporary directory; the compiled rules are taken from this tree when their
sources are the same, else built there, about a minute). Unless ``--speed-only``, it then prints
the arm's tracking error against its ideal (RSS and max, in 3-D and per axis), the axis
plant's RSS on the same seed, and the accuracy of the on-site inverse kinematics
(commanded against realised TCP acceleration, and the orientation hold) along the path.
Quote CPU times; check ``cat /proc/loadavg`` all the same.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def loadavg() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:  # pragma: no cover - not Linux
        return "n/a"


# --------------------------------------------------------------------------- the child


def _arm_run(duration_s: float) -> tuple[float, float, dict]:
    from npcs import load_config, simulate

    cfg = load_config(None, ["plant.kind=ur5", f"sim.duration_s={duration_s}"])
    c0, w0 = time.process_time(), time.perf_counter()
    r = simulate(cfg)
    return time.process_time() - c0, time.perf_counter() - w0, r.metrics.as_dict()


def _plant_share(duration_s: float) -> tuple[float, float]:
    """CPU time of one run, and of it the arms' own (step, measure, state, theta_at)."""
    from npcs.plants import ur

    spent = [0.0]
    saved: dict[str, Any] = {name: vars(ur.URArm)[name] for name in ("step", "measure", "theta_at", "state")}

    def timer(f: Any) -> Any:
        def timed(self: Any, *args: Any) -> Any:
            t = time.process_time()
            try:
                return f(self, *args)
            finally:
                spent[0] += time.process_time() - t

        return timed

    for name, f in saved.items():
        setattr(ur.URArm, name, property(timer(f.fget)) if isinstance(f, property) else timer(f))
    try:
        cpu, _, _ = _arm_run(duration_s)
    finally:
        for name, f in saved.items():
            setattr(ur.URArm, name, f)
    return cpu, spent[0]


def child(duration_s: float, repeat: int) -> None:
    """Print, as JSON, the CPU and wall times of ``repeat`` runs and the arms' share of one."""
    import npcs

    _arm_run(6.0)  # warm-up: loads (or, on a first run, compiles) the kernels
    runs = [_arm_run(duration_s)[:2] for _ in range(repeat)]
    cpu, plant = _plant_share(duration_s)
    print(json.dumps({"src": str(Path(npcs.__file__).parent), "runs": runs, "split": [cpu, plant]}))


# --------------------------------------------------------------------------- the parent


def extract_revision(rev: str, into: Path) -> Path:
    """``src/`` of git revision ``rev`` under ``into``, with this tree's compiled rules when
    the revision's rule sources are the same; returns the ``src`` directory."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "src"], capture_output=True, check=False)
    if tar.returncode != 0:
        sys.exit(f"bench_ur: git archive {rev}: {tar.stderr.decode().strip().splitlines()[-1]}")
    with tarfile.open(fileobj=BytesIO(tar.stdout)) as t:
        t.extractall(into, filter="data")
    spec = importlib.util.spec_from_file_location("npcs_rules_build", ROOT / "src/npcs/rules/build.py")
    assert spec is not None and spec.loader is not None
    rules_build = importlib.util.module_from_spec(spec)  # the rules' build helper: stdlib only
    spec.loader.exec_module(rules_build)
    ours, theirs = ROOT / "src" / "npcs" / "rules", into / "src" / "npcs" / "rules"
    if rules_build.source_hash(ours) == rules_build.source_hash(theirs):
        for f in [*ours.glob("_rules*.so"), *ours.glob("_rules*.pyd"), ours / rules_build.HASH_FILE]:
            shutil.copy2(f, theirs / f.name)
        return into / "src"
    print(f"building the compiled rules of {rev} (about a minute; needs Cython)", file=sys.stderr)
    built = subprocess.run(
        [sys.executable, str(theirs / "build.py")], cwd=theirs, capture_output=True, text=True
    )
    if built.returncode != 0:
        sys.exit(
            f"bench_ur: building the rules of {rev} failed: {(built.stderr.strip().splitlines() or ['?'])[-1]}"
        )
    return into / "src"


def measure(src: Path | None, duration_s: float, repeat: int) -> dict:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src)
    cmd = [sys.executable, __file__, "--child", "--duration", str(duration_s), "--repeat", str(repeat)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        sys.exit(f"bench_ur: the timed child failed: {(out.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def spread(xs: list[float]) -> str:
    return f"median {statistics.median(xs):6.3f} s  (min {min(xs):.3f}, max {max(xs):.3f}, {len(xs)} runs)"


def report(label: str, runs: list[list[float]], split: list[float], d: float) -> float:
    cpu = [r[0] for r in runs]
    wall = [r[1] for r in runs]
    c = statistics.median(cpu)
    print(f"{label}")
    print(f"  CPU time                    {spread(cpu)}")
    print(f"  wall time                   {spread(wall)}")
    print(
        f"  x faster than real time     {d / c:6.1f} x on CPU time (runs from {d / max(cpu):.1f} to "
        f"{d / min(cpu):.1f}), {d / statistics.median(wall):.1f} x on wall time"
    )
    total, plant = split
    print(
        f"  of one run's CPU ({total:.3f} s)   arms {plant:.3f} s ({plant / total:.0%}), "
        f"rest (engine, network, controller) {total - plant:.3f} s"
    )
    return c


def tick_cost(n: int = 2000) -> float:
    """CPU time of one arm tick (the limit check and the servo over its MuJoCo steps) [s]."""
    from npcs import load_config
    from npcs.plants.ur import make_ur_plants

    arm, _, _ = make_ur_plants(load_config(None, ["plant.kind=ur5"]), n + 1)
    u = np.array([0.05, -0.03, 0.04])
    commands = [u * np.cos(0.01 * k) for k in range(n)]
    arm.step(0, commands[0])
    t0 = time.process_time()
    for k in range(n):
        arm.step(k, commands[k])
    return (time.process_time() - t0) / n


def axis_rss(duration_s: float) -> float:
    from npcs import load_config, simulate

    return float(simulate(load_config(None, [f"sim.duration_s={duration_s}"])).metrics["rss"])


def ik_accuracy(overrides: list[str], seconds: float = 10.0) -> tuple[float, float, float, float]:
    """Drive the arm locally along the default circle (u = -K (x - r), no noise) and compare,
    tick by tick, the realised mean TCP acceleration with the commanded one.

    Returns (max and RMS acceleration error [m/s^2], max command [m/s^2], max orientation
    error [rad]).
    """
    from npcs import load_config
    from npcs.control.lqr import axis_lqr_gain
    from npcs.plants.ur import URArm, make_ur_plants

    cfg = load_config(None, ["plant.kind=ur5", "plant.variation=none", "plant.noise_std=[0, 0]", *overrides])
    n = round(seconds / cfg.sim.time_step_s)
    arm, _, ref = make_ur_plants(cfg, n + 1)
    assert isinstance(arm, URArm)
    k_gain = axis_lqr_gain(cfg.controller.q, cfg.controller.r)
    r = ref.at(np.arange(n) * cfg.sim.time_step_s)
    errs, cmds, orient = [], [], 0.0
    for k in range(n):
        x = arm.state
        u = -(k_gain[0] * (x[:, 0] - r[:, k, 0]) + k_gain[1] * (x[:, 1] - r[:, k, 1]))
        arm.step(k, u)
        errs.append((arm.state[:, 1] - x[:, 1]) / arm.time_step - u)
        cmds.append(np.abs(u).max())
        orient = max(orient, arm.orientation_error())
    e = np.abs(np.array(errs))
    return float(e.max()), float(np.sqrt(np.mean(e**2))), float(max(cmds)), orient


def accuracy(d: float) -> None:
    _, _, m = _arm_run(d)
    print("tracking error of the arm against its ideal (t >= 5 s)")
    print(
        f"  RSS, 3-D (sum over axes)    {m['rss']:.4e} m^2   (RMS distance {m['rms_error_m'] * 1e3:.1f} mm)"
    )
    rss_axes = "  ".join(f"{a} {v:.3e}" for a, v in zip("xyz", m["rss_axes"], strict=True))
    max_axes = "  ".join(f"{a} {v * 1e3:.1f}" for a, v in zip("xyz", m["max_abs_error_axes_m"], strict=True))
    print(f"  RSS per axis [m^2]          {rss_axes}")
    print(f"  max |error|, 3-D            {m['max_abs_error_m'] * 1e3:.1f} mm")
    print(f"  max |error| per axis [mm]   {max_axes}")
    print(
        f"  RMS distance to reference   actual {m['reference_rms_error_m'] * 1e3:.1f} mm, "
        f"ideal {m['ideal_reference_rms_error_m'] * 1e3:.1f} mm"
    )
    print(f"  axis plant, same seed       RSS {axis_rss(d):.4e} m^2   (one axis, 0.1 m sine)")
    print(
        f"  plant-side events           refused {m['refused_ticks']}, torque-limited steps "
        f"{m['torque_limited_steps']}, near-singular ticks {m['singular_ticks']}, diverged {m['diverged']}"
    )
    print("on-site inverse kinematics along the circle (10 s, local loop, no noise)")
    for label, over in (("no joint friction", ["plant.ur.joint_damping_nms=0"]), ("default friction", [])):
        emax, erms, umax, orient = ik_accuracy(over)
        print(
            f"  {label:18s}  accel error max {emax:.2e} m/s^2, RMS {erms:.2e} "
            f"(commands up to {umax:.2f} m/s^2); orientation error max {orient:.2e} rad"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[1])
    ap.add_argument("--repeat", type=int, default=5, help="timed runs (default 5)")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    ap.add_argument("--rev", help="also time this git revision (e.g. the commit before a change)")
    ap.add_argument("--speed-only", action="store_true", help="leave out the accuracy figures")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.duration, args.repeat)
        return
    d = args.duration
    print(f"load average before: {loadavg()}   ({os.cpu_count()} CPUs)")
    print(f"UR5 arm, {d:g} s offline with the networked controller ({round(d / 0.008)} ticks, 2 arms)")
    with tempfile.TemporaryDirectory(prefix="bench-ur-") as tmp:
        old_src = extract_revision(args.rev, Path(tmp)) if args.rev else None
        # alternate the two trees run by run, so both see the same load
        ours: dict = {"runs": [], "split": None}
        theirs: dict = {"runs": [], "split": None}
        for _ in range(args.repeat):
            for src, acc in ((None, ours), (old_src, theirs)) if old_src else ((None, ours),):
                r = measure(src, d, 1)
                acc["runs"] += r["runs"]
                acc["split"] = acc["split"] or r["split"]
    c_new = report("this tree", ours["runs"], ours["split"], d)
    if old_src is not None:
        c_old = report(f"revision {args.rev}", theirs["runs"], theirs["split"], d)
        print(f"  CPU time, this tree against {args.rev}: {c_new / c_old:.3f} ({c_old / c_new:.1f} x less)")
    print(
        f"  one arm tick (this tree)    {tick_cost() * 1e6:7.1f} us CPU   (the check and the servo's MuJoCo steps)"
    )
    if not args.speed_only:
        accuracy(d)
    print(f"load average after: {loadavg()}")


if __name__ == "__main__":
    main()
