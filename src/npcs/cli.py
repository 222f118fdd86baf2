"""The ``npcs`` command line.

Bad input (a config value, a command-line option, a missing file) ends with one line naming
what is wrong on stderr and exit status 2; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from .errors import UsageError

__all__ = ["main", "UsageError"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", type=Path, help="TOML config file (defaults if omitted)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set controller.delay_margin=8 (repeatable)",
    )


def _load(args: argparse.Namespace) -> Any:
    from .config import load_config

    return load_config(args.config, args.overrides)


def _print_summary(metrics: dict[str, Any], stream: Any = sys.stdout) -> None:
    def f(v: Any, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    three_d = (metrics.get("n_axes") or 1) > 1
    state = ""
    if metrics.get("unstable"):
        state = f"   UNSTABLE ({metrics.get('unstable_reason')})"
    lines = [
        (
            f"RSS, 3-D (t >= eval start) {f(metrics.get('rss'), '.4g')} m^2"
            if three_d
            else f"RSS (t >= eval start)      {f(metrics.get('rss'), '.4g')} m^2"
        )
        + state,
        (
            f"max 3-D distance to ideal  {f(metrics.get('max_abs_error_m'), '.4g')} m"
            if three_d
            else f"max |x1 - x1_ideal|        {f(metrics.get('max_abs_error_m'), '.4g')} m"
        ),
        f"RMS error to reference     {f(metrics.get('reference_rms_error_m'), '.4g')} m"
        + (" (3-D)" if three_d else ""),
        f"mean RTT                   {f(metrics.get('mean_rtt_s'), '.4f')} s",
        f"state packets              {metrics.get('state_packets_delivered')}/{metrics.get('state_packets_sent')} delivered",
        f"control packets            {metrics.get('control_packets_delivered')}/{metrics.get('control_packets_sent')} delivered",
        f"controller bandwidth       {f(metrics.get('controller_bytes_per_s'), '.0f')} B/s",
        f"simulated / wall time      {f(metrics.get('sim_time_s'), '.2f')} s / {f(metrics.get('wall_time_s'), '.3f')} s",
    ]
    print("\n".join(lines), file=stream)


def cmd_simulate(args: argparse.Namespace) -> int:
    from .sim.offline import simulate
    from .sim.store import json_ready, write_run

    cfg = _load(args)
    result = simulate(cfg)
    if args.out is not None:
        write_run(result, args.out)
    if args.json:
        print(json.dumps(json_ready(result.metrics)))
    else:
        _print_summary(result.metrics)
        if args.out is not None:
            print(f"wrote {args.out}/config.toml, metrics.json, trace.parquet")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(
        prog="npcs",
        description="Networked predictive control of robot arms: simulate, run in real time, reproduce the paper.",
    )
    parser.add_argument("--version", action="version", version=f"npcs {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("simulate", help="run one offline discrete-event simulation")
    _add_config_args(p)
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--out", type=Path, help="write config, metrics and the per-tick trace here")
    p.set_defaults(func=cmd_simulate)

    for register in _extra_commands():
        register(sub)
    return parser


def _extra_commands() -> list[Callable[[Any], None]]:
    """Sub-commands registered by other modules (experiments, real time, testbed)."""
    regs: list[Callable[[Any], None]] = []
    import importlib

    for mod in ("npcs.experiments.cli", "npcs.realtime.cli", "npcs.testbed.cli"):
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as err:
            # the sub-package is not part of this installation: no such command
            if err.name is not None and (mod == err.name or mod.startswith(err.name + ".")):
                continue
            raise
        regs.append(m.register)
    return regs


def main(argv: Sequence[str] | None = None) -> int:
    from .config import ConfigError
    from .network.delay import TraceError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, TraceError, UsageError) as err:
        print(f"npcs {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        where = f": {err.filename}" if getattr(err, "filename", None) else ""
        print(f"npcs {args.command}: error: {err.strerror or err}{where}", file=sys.stderr)
        return 2
    except MemoryError:
        print(
            f"npcs {args.command}: error: not enough memory for this run (shorten sim.duration_s)",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print(f"npcs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
