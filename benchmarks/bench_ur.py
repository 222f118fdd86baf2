"""Benchmark: 60 s of the UR5 arm offline with the networked controller.

    python benchmarks/bench_ur.py [--repeat N] [--duration S] [--rev REV] [--speed-only]

Times ``npcs simulate --set plant.kind=ur5`` (the default scenario: 250 ms mean RTT, the
paper's parameter changes, noise, every feature on) in a child process after a warm-up run,
and prints the process CPU time (``time.process_time``: what a shared machine's load does
not inflate) and the wall time of each run, their medians with the spread (min - max), and
the ratio of simulated to CPU time ("x faster than real time"); then the cost of one arm tick
timed alone, and how much of a run the two arms' ticks take (twice the ticks times that cost)
against the rest (engine, network, controller).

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


def child(duration_s: float, repeat: int) -> None:
    """Print, as JSON, the CPU and wall times of ``repeat`` runs and the cost of one arm tick."""
    import npcs

    _arm_run(6.0)  # warm-up: loads (or, on a first run, compiles) the kernels
    runs = [_arm_run(duration_s)[:2] for _ in range(repeat)]
    print(json.dumps({"src": str(Path(npcs.__file__).parent), "runs": runs, "tick_s": tick_cost()}))


# --------------------------------------------------------------------------- the parent


def extract_revision(rev: str, into: Path) -> Path:
    """``src/`` of git revision ``rev`` under ``into``, with this tree's compiled rules when
    the revision's rule sources are the same; returns the ``src`` directory."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "src"], capture_output=True, check=False)
    if tar.returncode != 0:
        sys.exit(f"bench_ur: git archive {rev}: {tar.stderr.decode().strip().splitlines()[-1]}")
    with tarfile.open(fileobj=BytesIO(tar.stdout)) as t:
        # the archive is this repository's own; the "data" filter where Python has it (3.11.4+)
        if hasattr(tarfile, "data_filter"):
            t.extractall(into, filter="data")
        else:
            t.extractall(into)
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


def report(label: str, runs: list[list[float]], tick_s: float, d: float) -> float:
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
    arms = 2 * round(d / 0.008) * tick_s
    print(
        f"  one arm tick {tick_s * 1e6:.1f} us CPU (the check and the servo's MuJoCo steps, timed alone);"
        f" the two arms' ticks {arms:.3f} s of the run's {c:.3f} s ({arms / c:.0%}), the rest"
        f" (engine, network, controller) {c - arms:.3f} s"
    )
    return c


def tick_cost(n: int = 2000) -> float:
    """CPU time of one arm tick (the limit check and the servo over its MuJoCo steps) [s]:
    the compiled step called from a compiled loop, as the compiled engine calls it (no Python
    in between), on smooth commands along the path."""
    from numba import njit

    from npcs import load_config
    from npcs.plants.kernels import arm_step
    from npcs.plants.ur import make_ur_plants

    @njit(cache=False)
    def loop(ip, par, cmds, th, qpos, qvel, bias, ctrl, xpos, xmat, st, counts, tl):  # type: ignore[no-untyped-def]
        for k in range(cmds.shape[0]):
            arm_step(ip, par, cmds[k], th[k], qpos, qvel, bias, ctrl, xpos, xmat, st, counts, tl)

    arm, _, _ = make_ur_plants(load_config(None, ["plant.kind=ur5"]), n + 1)
    u = np.array([0.05, -0.03, 0.04])
    cmds = np.ascontiguousarray([u * np.cos(0.01 * k) for k in range(n)])
    qpos, qvel, bias, ctrl, xpos, xmat = arm._views
    args = (
        arm._ip,
        arm._par,
        cmds,
        arm.shared.theta,
        qpos,
        qvel,
        bias,
        ctrl,
        xpos,
        xmat,
        arm._st,
        arm._counts,
    )
    loop(*args[:2], cmds[:1], *args[3:], arm.shared.torque_limit)  # compiles the loop
    t0 = time.process_time()
    loop(*args, arm.shared.torque_limit)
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
        ours: dict = {"runs": [], "tick_s": []}
        theirs: dict = {"runs": [], "tick_s": []}
        for _ in range(args.repeat):
            for src, acc in ((None, ours), (old_src, theirs)) if old_src else ((None, ours),):
                r = measure(src, d, 1)
                acc["runs"] += r["runs"]
                acc["tick_s"].append(r["tick_s"])
    c_new = report("this tree", ours["runs"], statistics.median(ours["tick_s"]), d)
    if old_src is not None:
        report(f"revision {args.rev}", theirs["runs"], statistics.median(theirs["tick_s"]), d)
        pairs = [a[0] / b[0] for a, b in zip(ours["runs"], theirs["runs"], strict=True)]
        r = statistics.median(pairs)
        print(
            f"  CPU time, this tree against {args.rev}, run by run: median {r:.3f} "
            f"(range {min(pairs):.3f}-{max(pairs):.3f}; {1 / r:.1f} x less)"
        )
    print(
        f"  target: at least 100 x faster than real time on CPU time: {'met' if d / c_new >= 100 else 'missed'}"
    )
    if not args.speed_only:
        accuracy(d)
    print(f"load average after: {loadavg()}")


if __name__ == "__main__":
    from _host import host_steal_report

    with host_steal_report():
        main()
