"""The ``npcs`` command line.

Bad input (a config value, a command-line option, a missing file) ends with one line naming
what is wrong on stderr and exit status 2; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

from .errors import UsageError

__all__ = ["main", "UsageError", "ensure_out_dir"]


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
    from .config import ConfigError, load_config

    overrides = list(args.overrides)
    duration = getattr(args, "duration", None)
    if duration is not None:
        overrides.append(f"sim.duration_s={duration!r}")
    config = args.config
    if config is not None and not config.exists():
        try:
            number = float(str(config))
        except ValueError:
            pass
        else:  # `npcs simulate 10`: a duration meant, a config file read
            raise ConfigError(
                f"config file not found: {config} (for a {number:g} s run: --duration {config})"
            )
    return load_config(config, overrides)


def ensure_out_dir(path: Path | None, option: str = "--out") -> None:
    """Make the output directory now, so a run never ends unable to write what it computed."""
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".npcs-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise UsageError(f"{option} {path}: cannot write there: {err.strerror or err}") from None


def _count(delivered: Any, sent: Any) -> str:
    """Packets in words: 'N/M delivered', or what one end alone knows."""
    if delivered is None and sent is None:
        return "not counted"
    if delivered is None:
        return f"{sent} sent (the receiver counts the deliveries)"
    if sent is None:
        return f"{delivered} received (the sender counts what it sent)"
    return f"{delivered}/{sent} delivered"


def _print_summary(metrics: Mapping[str, Any], stream: Any = None) -> None:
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
        f"state packets              {_count(metrics.get('state_packets_delivered'), metrics.get('state_packets_sent'))}",
        f"control packets            {_count(metrics.get('control_packets_delivered'), metrics.get('control_packets_sent'))}",
        f"controller bandwidth       {f(metrics.get('controller_bytes_per_s'), '.0f')} B/s",
        f"simulated / wall time      {f(metrics.get('sim_time_s'), '.2f')} s / {f(metrics.get('wall_time_s'), '.3f')} s",
    ]
    print("\n".join(lines), file=stream or sys.stdout)


def cmd_simulate(args: argparse.Namespace) -> int:
    from .result import json_ready, write_run
    from .sim.offline import simulate

    cfg = _load(args)
    ensure_out_dir(args.out)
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
    p.add_argument("--duration", type=float, metavar="S", help="simulate this long (sets sim.duration_s)")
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

    for mod in (
        "npcs.experiments.cli",
        "npcs.realtime.cli",
        "npcs.testbed.cli",
        "npcs.traces.cli",
        "npcs.export",
        "npcs.wireshark.cli",
    ):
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
        code = int(args.func(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        if not _stdout_closed():
            print(f"npcs {args.command}: error: Broken pipe", file=sys.stderr)
            return 2
        # `npcs simulate | head -1`: the reader has what it wanted; exit as a tool killed by
        # SIGPIPE does, without a message (and without Python's at its final flush)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + 13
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


def _stdout_closed() -> bool:
    """Whether standard output is a pipe whose reader has gone."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poll.poll(0))
    except (OSError, ValueError):
        return False


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
