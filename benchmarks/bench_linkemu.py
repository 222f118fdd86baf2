"""Accuracy of the link emulator: added one-way delay across the C-D bottleneck (root only).

Brings up a private testbed (``npcs-bench``), and for each case (configured delay, cross load,
emulator spin window) sends timestamped UDP probes A -> B and B -> A while the cross traffic
runs, then reports per direction:

* ``added``: one-way delay minus the configured delay ``d(t)`` of that packet (target: mean
  within 0.3 ms, p99 within 1.5 ms). With cross traffic this includes the queueing behind it
  that the emulated 25 Mbit/s link really imposes;
* ``unmodelled``: one-way delay minus ``d(t)``, the queueing and the serialisation the
  emulator computed for the packet, i.e. its timing error plus the kernel's five forwarding
  hops;
* the emulator's release lateness, its CPU use, and the cross-traffic throughput.

Usage: ``python benchmarks/bench_linkemu.py [--duration S] [--json FILE] [--quick]``.
Take the figures when ``/proc/loadavg`` is low; the script prints it before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from npcs.config import config_to_dict, load_config
from npcs.testbed.cross import CrossTraffic
from npcs.testbed.linux import TestbedUnavailable, check_available
from npcs.testbed.probe import run_probes, summarise
from npcs.testbed.topology import Testbed


def _cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text()
    parts = f[f.rindex(")") + 2 :].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


def measure(
    tb: Testbed, overrides: list[str], *, duration_s: float, rate_hz: float, warmup_s: float
) -> dict[str, Any]:
    cfg = load_config(None, overrides)
    client = tb.client()
    client.request({"cmd": "configure", "config": config_to_dict(cfg)})
    emu = tb.emulator()
    assert emu is not None
    with CrossTraffic(
        tb, cfg.testbed, duration_s=duration_s + warmup_s + 1.5, log_dir=tb.state_dir / "bench-cross"
    ) as ct:
        if ct.active:
            time.sleep(warmup_s)
        client.request({"cmd": "reset"})
        cpu0, t0 = _cpu_s(emu.pid), time.monotonic()
        probes = run_probes(tb.ns("A"), tb.ns("B"), duration_s=duration_s, rate_hz=rate_hz, drain_s=0.6)
        cpu = (_cpu_s(emu.pid) - cpu0) / (time.monotonic() - t0)
        stats = client.request({"cmd": "stats", "records": True}, timeout_s=10.0)
    s = summarise(probes, stats)
    out: dict[str, Any] = {"overrides": overrides, "emulator_cpu_fraction": cpu, "directions": {}}
    for name in ("feedback", "forward"):
        d = stats["directions"][name]
        out["directions"][name] = {
            "probes_sent": s[name]["sent"],
            "probes_lost": s[name]["lost"],
            "added_s": s[name]["added_s"],
            "unmodelled_s": s[name]["unmodelled_s"],
            "lateness_s": d["lateness_s"],
            "cross_tcp_bps": d["cross_tcp"]["throughput_bps"],
            "cross_udp_bps": d["cross_udp"]["throughput_bps"],
            "packets": sum(d[c]["packets_out"] for c in ("loop", "probe", "cross_tcp", "cross_udp", "other")),
        }
    return out


def _ms(v: float | None) -> str:
    return "   n/a" if v is None else f"{v * 1e3:6.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of probes per case")
    ap.add_argument("--rate", type=float, default=200.0, help="probes per second each way")
    ap.add_argument("--warmup", type=float, default=3.0, help="cross traffic before the probes [s]")
    ap.add_argument("--quick", action="store_true", help="the two main cases only")
    ap.add_argument("--json", type=Path, help="write all results here")
    args = ap.parse_args()
    try:
        check_available()
    except TestbedUnavailable as err:
        print(f"bench_linkemu: {err}", file=sys.stderr)
        return 2
    cases: list[tuple[str, list[str]]] = [
        ("125 ms, no cross traffic", ["testbed.cross.load=0"]),
        ("125 ms, cross 0.4", ["testbed.cross.load=0.4"]),
    ]
    if not args.quick:
        cases += [
            ("125 ms, cross 0.7", ["testbed.cross.load=0.7"]),
            (
                "sines 125+-100 ms, cross 0.4",
                [
                    "testbed.cross.load=0.4",
                    "testbed.forward.delay.kind=sines",
                    "testbed.feedback.delay.kind=sines",
                ],
            ),
            ("125 ms, cross 0.4, spin 0", ["testbed.cross.load=0.4", "testbed.spin_s=0"]),
            ("125 ms, cross 0.4, spin 0.1 ms", ["testbed.cross.load=0.4", "testbed.spin_s=0.0001"]),
            ("125 ms, cross 0.4, nice -20", ["testbed.cross.load=0.4", "testbed.priority=nice"]),
        ]
    tb = Testbed("npcs-bench")
    print("loadavg before:", Path("/proc/loadavg").read_text().strip())
    results = []
    try:
        for label, ov in cases:
            if "testbed.priority=nice" in ov:
                # the scheduling class is set at start-up: restart the emulator for this case
                tb.start_emulator(load_config(None, ov))
            elif tb.emulator() is None or not tb.is_up():
                tb.up(load_config(None, ov))
            r = measure(tb, ov, duration_s=args.duration, rate_hz=args.rate, warmup_s=args.warmup)
            r["label"] = label
            results.append(r)
            print(f"\n{label}   (emulator CPU {100 * r['emulator_cpu_fraction']:.0f} % of a core)")
            print(
                "  direction  added mean/p99/max [ms]   unmodelled mean/p99 [ms]  lateness p99 [ms]  cross TCP/UDP [Mbit/s]"
            )
            for name, d in r["directions"].items():
                a, u, la = d["added_s"], d["unmodelled_s"], d["lateness_s"]
                print(
                    f"  {name:<9} {_ms(a['mean'])} {_ms(a['p99'])} {_ms(a['max'])}      "
                    f"{_ms(u['mean'])} {_ms(u['p99'])}         {_ms(la['p99'])}       "
                    f"{d['cross_tcp_bps'] / 1e6:5.2f} / {d['cross_udp_bps'] / 1e6:5.2f}   lost {d['probes_lost']}"
                )
            if "testbed.priority=nice" in ov:
                tb.start_emulator(load_config(None, []))
    finally:
        tb.down()
    print("\nloadavg after:", Path("/proc/loadavg").read_text().strip())
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    from _host import host_steal_report

    with host_steal_report():
        code = main()
    sys.exit(code)
