"""``npcs testbed up|down|status|run``.

Registered with the main parser by :func:`register` (see ``npcs.cli._extra_commands``). Bad
input, no root, no TUN: one line on stderr and exit status 2. SIGTERM and SIGHUP are turned
into the same clean stop as Ctrl-C, so whatever ``up`` or ``run`` had created when it was
stopped is removed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..clikit import add_config_args
from ..errors import UsageError

__all__ = ["register"]


def register(sub: Any) -> None:
    """Add ``npcs testbed`` and its sub-commands to the ``npcs`` parser's sub-parsers."""
    p = sub.add_parser(
        "testbed",
        help="the paper's six-node network in Linux namespaces (root): up, down, status, run",
        description="The six-node testbed: plant A and cross-traffic host E on router C, controller B "
        "and cross-traffic host F on router D, and the C-D bottleneck emulated in user space on TUN "
        "devices. Needs root, /dev/net/tun and iproute2; cross traffic needs d-itg and iperf3.",
    )
    tsub = p.add_subparsers(dest="testbed_command", metavar="ACTION", parser_class=type(p))
    tsub.required = True

    up = tsub.add_parser("up", help="create the namespaces, links and routes and start the link emulator")
    add_config_args(up)
    _add_name(up)
    up.set_defaults(func=cmd_up)

    down = tsub.add_parser("down", help="remove everything the testbed created (processes, namespaces)")
    _add_name(down)
    down.add_argument("--all", action="store_true", help="every npcs testbed on this machine")
    down.set_defaults(func=cmd_down)

    st = tsub.add_parser("status", help="what exists, and the link emulator's counters")
    _add_name(st)
    st.add_argument("--json", action="store_true", help="print the status as one JSON object")
    st.set_defaults(func=cmd_status)

    run = tsub.add_parser("run", help="run the real-time plant (A) and controller (B) over the testbed")
    add_config_args(run)
    _add_name(run)
    run.add_argument("--duration", type=float, metavar="S", help="run this long (sets sim.duration_s)")
    run.add_argument(
        "--cross-load", type=float, metavar="F", help="cross traffic per direction, fraction of capacity"
    )
    run.add_argument("--warmup", type=float, default=2.5, metavar="S", help="cross traffic before tick 0")
    run.add_argument(
        "--probe-rate", type=float, default=50.0, metavar="HZ", help="delay probes per second each way"
    )
    run.add_argument("--no-offline", action="store_true", help="skip the offline run of the same config")
    run.add_argument("--keep-up", action="store_true", help="leave the testbed up if this run brought it up")
    run.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    run.add_argument("--out", type=Path, help="write config, metrics and the per-tick trace here")
    run.add_argument("--quiet", action="store_true", help="no live status line")
    run.add_argument(
        "--cipher",
        choices=("hmac", "aead"),
        default="hmac",
        help="the nodes' protocol: hmac (version 2, HMAC-SHA256, the default) or aead (version 3, "
        "ChaCha20-Poly1305, payloads encrypted; needs npcs[aead])",
    )
    run.add_argument(
        "--pcap",
        type=Path,
        metavar="FILE",
        help="capture the UDP datagrams at the plant (A) and controller (B) into FILE",
    )
    run.set_defaults(func=cmd_run)


def _add_name(p: argparse.ArgumentParser) -> None:
    from .topology import DEFAULT_NAME

    p.add_argument(
        "--name",
        default=DEFAULT_NAME,
        help=f"testbed instance, the namespaces' prefix (default {DEFAULT_NAME})",
    )


@contextlib.contextmanager
def _stop_signals() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP raise KeyboardInterrupt, so cleanup runs as for Ctrl-C (an
    explicit SIGINT handler: a process started with SIGINT ignored would otherwise ignore it)."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _testbed(args: argparse.Namespace) -> Any:
    from ..config import ConfigError
    from .linux import TestbedUnavailable, check_available
    from .topology import Testbed

    try:
        tb = Testbed(args.name)
        check_available()
        return tb
    except TestbedUnavailable as err:
        raise UsageError(str(err)) from None
    except ConfigError as err:
        raise UsageError(str(err)) from None


def cmd_up(args: argparse.Namespace) -> int:
    from ..config import load_config

    cfg = load_config(args.config, args.overrides)
    tb = _testbed(args)
    if tb.is_up():
        tb.client().request({"cmd": "configure", "config": _cfg_dict(cfg)})
        print(f"npcs testbed: {tb.name} is up; link emulator reconfigured")
        return 0
    with _stop_signals():
        tb.up(cfg)
    emu = tb.emulator()
    print(
        f"npcs testbed: {tb.name} up: namespaces {', '.join(tb.ns(n) for n in 'ABCDEF')}; "
        f"link emulator pid {emu.pid if emu else '?'}"
    )
    return 0


def _cfg_dict(cfg: Any) -> dict[str, Any]:
    from ..config import config_to_dict

    return config_to_dict(cfg)


def _all_names() -> list[str]:
    from .linux import netns_list
    from .topology import STATE_ROOT

    names = {m.group(1) for n in netns_list() if (m := re.match(r"^(npcs-[a-z0-9-]+)-[A-F]$", n))}
    if STATE_ROOT.is_dir():
        names |= {p.name for p in STATE_ROOT.iterdir() if p.is_dir() and p.name.startswith("npcs-")}
    return sorted(names)


def cmd_down(args: argparse.Namespace) -> int:
    from .topology import Testbed

    _testbed(args)
    names = _all_names() if args.all else [args.name]
    for name in names:
        removed = Testbed(name).down()
        print(
            f"npcs testbed: {name} down: {len(removed['namespaces'])} namespace(s) and "
            f"{len(removed['processes'])} process(es) removed"
        )
    if not names:
        print("npcs testbed: nothing to remove")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    tb = _testbed(args)
    st = tb.status()
    if args.json:
        print(json.dumps(st))
        return 0 if st["up"] else 1
    ns = st["namespaces"]
    print(f"testbed {st['name']}: {'UP' if st['up'] else 'DOWN'}")
    print("namespaces  " + "  ".join(f"{n}:{'yes' if v else 'no'}" for n, v in ns.items()))
    for p in st["processes"]:
        print(f"process     {p['role']:<16} pid {p['pid']:<8} {'running' if p['alive'] else 'gone'}")
    emu = st["emulator"]
    if isinstance(emu, dict) and "directions" in emu:
        print(
            f"emulator    {emu['priority']}, up {emu['uptime_s']:.1f} s, {emu['in_flight']} packets in flight"
        )
        for name, d in emu["directions"].items():
            n_in = sum(d[c]["packets_in"] for c in ("loop", "probe", "cross_tcp", "cross_udp", "other"))
            n_out = sum(d[c]["packets_out"] for c in ("loop", "probe", "cross_tcp", "cross_udp", "other"))
            drops = sum(d[c]["queue_drops"] for c in ("loop", "probe", "cross_tcp", "cross_udp", "other"))
            lost = sum(d[c]["lost"] for c in ("loop", "probe", "cross_tcp", "cross_udp", "other"))
            late = d["lateness_s"]["p99"]
            print(
                f"  {name:<9} in {n_in} out {n_out} lost {lost} queue drops {drops}  "
                f"{d['throughput_bps'] / 1e6:.2f} Mbit/s over {d['window_s']:.1f} s  "
                f"release lateness p99 {'n/a' if late is None else f'{late * 1e3:.3f} ms'}"
            )
    elif isinstance(emu, dict):
        print(f"emulator    not answering: {emu.get('error')}")
    return 0 if st["up"] else 1


def _print_run(m: dict[str, Any]) -> None:
    try:
        from ..realtime.cli import _print_realtime_summary
    except ImportError:  # pragma: no cover - the real-time summary moved
        from ..clikit import print_summary as _print_realtime_summary

    _print_realtime_summary(m)
    tb = m["testbed"]

    def ms(v: Any) -> str:
        return "n/a" if v is None else f"{v * 1e3:.3f}"

    for name in ("forward", "feedback"):
        d = tb["directions"][name]
        bd = d["bottleneck_delay_s"]
        conf = tb["configured"][name]
        pr = (tb["probes"] or {}).get(name)
        probe = f"; probes {ms(pr['one_way_s']['mean'])} / {ms(pr['one_way_s']['p99'])} ms" if pr else ""
        print(
            f"testbed {name:<9} configured {conf['delay_kind']} {ms(conf['delay_base_s'])} ms; bottleneck mean/p99 "
            f"{ms(bd['mean'])} / {ms(bd['p99'])} ms{probe}; loop lost {d['loop_lost']} dropped {d['loop_queue_drops']}"
        )
        print(
            f"  cross traffic {d['cross_bps'] / 1e6:.2f} Mbit/s (TCP {d['cross_tcp_bps'] / 1e6:.2f}, "
            f"UDP on/off {d['cross_udp_bps'] / 1e6:.2f}) of {tb['cross']['offered_bps'] / 1e6:.2f} offered"
        )
    if m.get("offline_rss") is not None:
        ratio = m.get("rss_ratio")
        print(
            f"offline RSS (same config) {m['offline_rss']:.4g} m^2; real time / offline "
            f"{'n/a' if ratio is None else f'{ratio:.2f}'}"
        )


def _start_captures(args: argparse.Namespace, tb: Any, cfg: Any) -> tuple[list[Any], bool]:
    """With --pcap: the testbed up (so its namespaces exist), tcpdump in A and in B."""
    if args.pcap is None:
        return [], False
    from ..capture import PacketCapture, capture_problem
    from ..clikit import ensure_out_dir

    problem = capture_problem()
    if problem is not None:
        raise UsageError(problem)
    ensure_out_dir(args.pcap.parent if str(args.pcap.parent) else Path("."), option="--pcap")
    brought_up = not tb.is_up()
    if brought_up:
        tb.up(cfg)
    captures = []
    try:
        for host in "AB":
            tmp = args.pcap.with_name(f".{args.pcap.name}.{host}.tmp")
            captures.append(PacketCapture(tmp, interface="any", bpf="udp", netns=tb.ns(host)).start())
    except BaseException:
        for c in captures:
            c.stop()
            c.path.unlink(missing_ok=True)
        if brought_up:
            tb.down()
        raise
    return captures, brought_up


def _finish_captures(captures: list[Any], path: Path | None) -> None:
    if not captures or path is None:
        return
    from ..capture import merge

    for c in captures:
        c.stop()
    try:
        n = merge([c.path for c in captures], path)
    finally:
        for c in captures:
            c.path.unlink(missing_ok=True)
    print(f"npcs testbed: wrote {path} ({n} packets, captured at A and B)", file=sys.stderr)


def cmd_run(args: argparse.Namespace) -> int:
    from ..config import load_config
    from ..result import json_ready, write_run
    from .run import run_testbed_result

    overrides = list(args.overrides)
    if args.duration is not None:
        overrides.append(f"sim.duration_s={args.duration!r}")
    if args.cross_load is not None:
        overrides.append(f"testbed.cross.load={args.cross_load!r}")
    cfg = load_config(args.config, overrides)
    tb = _testbed(args)
    from ..clikit import ensure_out_dir

    ensure_out_dir(args.out)
    live = sys.stderr.isatty() and not args.quiet and not args.json

    def show(s: dict[str, Any]) -> None:
        sys.stderr.write(
            f"\rt {s.get('t', 0):6.2f}/{cfg.sim.duration_s:g} s  late {s.get('late', 0)} "
            f"missed {s.get('missed', 0)}  rejected {s.get('rejected', 0)}\x1b[K"
        )
        sys.stderr.flush()

    if args.cipher == "aead":
        import importlib.util

        if importlib.util.find_spec("cryptography") is None:
            raise UsageError("--cipher aead needs the cryptography package: pip install 'npcs[aead]'")
    with _stop_signals():
        captures, brought_up = _start_captures(args, tb, cfg)
        try:
            result = run_testbed_result(
                cfg,
                name=tb.name,
                keep_up=args.keep_up or bool(captures),
                warmup_s=args.warmup,
                probe_rate_hz=args.probe_rate,
                compare_offline=not args.no_offline,
                status=show if live else None,
                cipher=args.cipher,
            )
        finally:
            if live:
                sys.stderr.write("\r\x1b[K")
            _finish_captures(captures, args.pcap)
            if brought_up and not args.keep_up:
                tb.down()
    if args.out is not None:
        write_run(result, args.out)
    metrics = json_ready(result.metrics)
    if args.json:
        print(json.dumps(metrics))
    else:
        _print_run(metrics)
        if args.out is not None:
            print(f"wrote {args.out}/config.toml, metrics.json, trace.parquet")
    return 0
