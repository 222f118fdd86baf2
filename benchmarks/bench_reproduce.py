"""Benchmark: `npcs reproduce` (quick, and full): wall and CPU time, peak memory, 1 -> 2 jobs.

    python benchmarks/bench_reproduce.py [--repeat N] [--full] [--one-job] [--rev REV]

Each run goes into a fresh temporary directory (nothing is resumed) and is timed as a whole
command: process start, worker start-up, the runs, the figures and the report. The compiled
kernels are warm: a first command (one seed, one job, not timed) fills numba's cache. Then
the same quick command is run once more into the directory it just filled ("rerun": every
run is taken from the store, so that is the report alone).

For each command it prints, as medians over ``--repeat`` runs with their min - max:

* wall time, and CPU time of the whole process tree (user + system of the command and every
  process it waited for, from ``wait4``; with the sampled CPU of any process that outlived it);
* peak memory: of the command's own process (its ``VmHWM``), of the largest process of the
  tree (``ru_maxrss`` of ``wait4``, over the command and everything it waited for: workers,
  figure processes), and of the tree as a whole (the sum of every live process's RSS,
  sampled every 20 ms from /proc, Linux).

``--rev REV`` runs the sources of git revision ``REV`` instead of the working tree (extracted
as ``benchmarks/bench_ur.py --rev`` does), for the figures before a change.

Quote CPU times on a shared machine; check ``cat /proc/loadavg`` all the same.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Sample:
    wall_s: float
    cpu_s: float
    parent_mb: float
    largest_mb: float
    tree_mb: float


@dataclass
class TreeSampler:
    """Samples a process and its descendants from /proc until stopped: the sum of their RSS,
    each one's peak (``VmHWM``) and CPU time (``utime + stime``, its own, without children)."""

    root: int
    interval_s: float = 0.02
    tree_mb: float = 0.0
    peak_mb: dict[int, float] = field(default_factory=dict)
    cpu_s: dict[int, float] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)

    @staticmethod
    def _read(pid: int, name: str) -> str:
        try:
            with open(f"/proc/{pid}/{name}") as f:
                return f.read()
        except OSError:
            return ""

    def _tree(self) -> list[int]:
        kids: dict[int, list[int]] = {}
        for name in os.listdir("/proc"):
            if name.isdigit():
                stat = self._read(int(name), "stat")
                if stat:
                    kids.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(name))
        todo, tree = [self.root], []
        while todo:
            pid = todo.pop()
            tree.append(pid)
            todo += kids.get(pid, [])
        return tree

    def _sample(self) -> None:
        total = 0.0
        tick = os.sysconf("SC_CLK_TCK")
        for pid in self._tree():
            status = dict(
                line.split(":", 1) for line in self._read(pid, "status").splitlines() if ":" in line
            )
            if "VmRSS" in status:
                total += int(status["VmRSS"].split()[0]) / 1024
                self.peak_mb[pid] = max(self.peak_mb.get(pid, 0.0), int(status["VmHWM"].split()[0]) / 1024)
            stat = self._read(pid, "stat")
            if stat:
                fields = stat.rsplit(")", 1)[1].split()
                self.cpu_s[pid] = (int(fields[11]) + int(fields[12])) / tick
        self.tree_mb = max(self.tree_mb, total)

    def run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            self._stop.wait(self.interval_s)

    def stop(self) -> None:
        self._stop.set()


def timed(args: list[str], out: Path, src: Path | None = None) -> Sample:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src)
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "npcs", "reproduce", *args, "--out", str(out), "--no-progress"],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
        )
        sampler = TreeSampler(proc.pid)
        thread = threading.Thread(target=sampler.run, daemon=True)
        thread.start()
        # wait4: the command's usage with that of every process it waited for (its workers,
        # its figure processes): CPU times summed, ru_maxrss the largest process's peak
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        sampler.stop()
        thread.join()
        if proc.returncode not in (0, 1):  # 1: a claim or a run failed, still a whole command
            err.seek(0)
            sys.exit(
                f"bench_reproduce: npcs reproduce {' '.join(args)} exited {proc.returncode}: {err.read()[-300:]}"
            )
    cpu = usage.ru_utime + usage.ru_stime
    # processes of the tree nobody waited for (none, unless a worker outlived its parent)
    # are not in wait4's figures: add what the sampler saw of those that outlived the command
    orphans = [pid for pid in sampler.cpu_s if pid != proc.pid and os.path.exists(f"/proc/{pid}")]
    cpu += sum(sampler.cpu_s[pid] for pid in orphans)
    largest = max([usage.ru_maxrss / 1024, *sampler.peak_mb.values()])
    return Sample(wall, cpu, sampler.peak_mb.get(proc.pid, 0.0), largest, sampler.tree_mb)


def spread(xs: list[float], unit: str, fmt: str = ".1f") -> str:
    return f"{statistics.median(xs):{fmt}} {unit} ({min(xs):{fmt}} - {max(xs):{fmt}})"


def report(label: str, samples: list[Sample]) -> None:
    print(f"  {label}")
    print(
        f"    wall {spread([s.wall_s for s in samples], 's')}   CPU (tree) {spread([s.cpu_s for s in samples], 's')}"
    )
    print(
        f"    peak memory: command {spread([s.parent_mb for s in samples], 'MB', '.0f')}, largest process "
        f"{spread([s.largest_mb for s in samples], 'MB', '.0f')}, tree {spread([s.tree_mb for s in samples], 'MB', '.0f')}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description="time npcs reproduce")
    ap.add_argument("--repeat", type=int, default=3, help="timed commands of each kind (default 3)")
    ap.add_argument("--full", action="store_true", help="also the full plan (minutes)")
    ap.add_argument("--one-job", action="store_true", help="also --jobs 1, for the speed-up 1 -> 2 jobs")
    ap.add_argument("--rev", help="time this git revision's sources instead of the working tree")
    ap.add_argument("--skip-full", action="store_true", help=argparse.SUPPRESS)  # the former default
    args = ap.parse_args()
    with open("/proc/loadavg") as f:
        print(f"load average before: {' '.join(f.read().split()[:3])}   ({os.cpu_count()} CPUs)")
    with tempfile.TemporaryDirectory(prefix="bench-reproduce-") as tmp:
        src = None
        if args.rev:
            from bench_ur import extract_revision  # beside this file

            src = extract_revision(args.rev, Path(tmp) / "rev")
            print(f"sources of revision {args.rev}")
        timed(["--quick", "--seeds", "1", "--jobs", "1"], Path(tmp) / "warm", src)  # the kernel cache
        plans = [("quick, 2 jobs", ["--quick", "--jobs", "2"])]
        if args.one_job:
            plans.append(("quick, 1 job", ["--quick", "--jobs", "1"]))
        if args.full:
            plans.append(("full, 2 jobs", ["--jobs", "2"]))
        print("npcs reproduce, the whole command (medians, min - max)")
        for label, plan in plans:
            fresh, rerun = [], []
            for i in range(args.repeat):
                out = Path(tmp) / f"{label.split(',')[0]}{len(plan)}-{i}"
                fresh.append(timed(plan, out, src))
                if plan[0] == "--quick" and plan[-1] == "2":
                    rerun.append(timed(plan, out, src))
            report(f"{label}, fresh directory", fresh)
            if rerun:
                report(f"{label}, rerun into the same directory (the report alone)", rerun)
    with open("/proc/loadavg") as f:
        print(f"load average after: {' '.join(f.read().split()[:3])}")


if __name__ == "__main__":
    from _host import host_steal_report

    with host_steal_report():
        main()
