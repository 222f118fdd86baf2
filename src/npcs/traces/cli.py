"""``npcs trace import`` and ``npcs trace stats``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

__all__ = ["register"]


def register(sub: Any) -> None:
    p = sub.add_parser("trace", help="measured delay traces: import from irtt, a pcap or D-ITG; statistics")
    tsub = p.add_subparsers(dest="trace_command", metavar="SUBCOMMAND")
    tsub.required = True

    imp = tsub.add_parser("import", help="turn a measurement into a trace CSV (send_time_s,delay_s,lost)")
    imp.add_argument(
        "file", type=Path, help="the measurement: irtt's JSON, a pcap/pcapng, or D-ITG's decoded log"
    )
    imp.add_argument(
        "--from", dest="source", required=True, choices=("irtt", "pcap", "ditg"), help="its format"
    )
    imp.add_argument("--out", type=Path, required=True, help="the trace CSV to write")
    imp.add_argument(
        "--direction", choices=("up", "down"), default="up", help="irtt: client to server (up) or back (down)"
    )
    imp.add_argument(
        "--flow", type=int, metavar="N", help="pcap: the first hop's destination port; ditg: the flow number"
    )
    imp.add_argument("--json", action="store_true", help="print the trace's statistics as JSON")
    imp.set_defaults(func=cmd_import)

    st = tsub.add_parser("stats", help="mean, percentiles, loss and reordering of a trace CSV")
    st.add_argument("trace", type=Path, help="a trace CSV")
    st.add_argument("--json", action="store_true", help="print the statistics as one JSON object")
    st.set_defaults(func=cmd_stats)


def _print(stats: Any, source: str, as_json: bool) -> None:
    from ..result import json_ready
    from .stats import format_stats

    if as_json:
        print(json.dumps(json_ready(stats.to_dict())))
    else:
        print(format_stats(stats, source))


def cmd_import(args: argparse.Namespace) -> int:
    from ..clikit import ensure_out_dir
    from ..errors import UsageError
    from .model import write_trace
    from .stats import trace_stats

    if args.source != "irtt" and args.direction != "up":
        raise UsageError("--direction is irtt's; a pcap's or D-ITG's direction is chosen with --flow")
    if args.source == "irtt" and args.flow is not None:
        raise UsageError("--flow is for pcap and ditg; irtt's direction is chosen with --direction")
    ensure_out_dir(args.out.parent if str(args.out.parent) else Path("."))
    if args.source == "irtt":
        from .irtt import read_irtt

        trace = read_irtt(args.file, direction=args.direction)
    elif args.source == "pcap":
        from .pcap import read_pcap

        trace = read_pcap(args.file, flow=args.flow)
    else:
        from .ditg import read_ditg

        trace = read_ditg(args.file, flow=args.flow)
    write_trace(trace, args.out)
    _print(trace_stats(trace), trace.source, args.json)
    if not args.json:
        print(f"wrote {args.out} ({len(trace)} probes)")
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from .model import read_trace
    from .stats import trace_stats

    trace = read_trace(args.trace)
    _print(trace_stats(trace), str(args.trace), args.json)
    return 0
