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
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .clikit import Parser, add_config_args, ensure_out_dir, load_args_config, positive_int, print_summary
from .errors import UsageError

# the command line uses no pydantic plugins: skip their entry-point scan (a library user's
# process is left alone; this is set only when the ``npcs`` command runs)
os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")
# a run's matrices are 2 x 2 to 12 x 12: BLAS worker threads only spin (they cost a run twice
# its own CPU); one thread unless the user asks for more. Both are set before numpy and
# pydantic load: the modules above load neither (tests/test_layers.py holds them to it)
for _blas in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_blas, "1")

__all__ = ["main", "UsageError", "ensure_out_dir"]


def cmd_simulate(args: argparse.Namespace) -> int:
    from .result import json_ready, write_run
    from .sim.offline import simulate

    cfg = load_args_config(args)
    ensure_out_dir(args.out)
    # the trace goes straight to its file, chunk by chunk: memory does not grow with the run
    trace_path = None if args.out is None else Path(args.out) / "trace.parquet"
    result = simulate(cfg, trace=False, trace_path=trace_path, trace_every=args.trace_every)
    if args.out is not None:
        write_run(result, args.out, trace=False)
    if args.json:
        print(json.dumps(json_ready(result.metrics)))
    else:
        print_summary(result.metrics)
        if args.out is not None:
            print(f"wrote {args.out}/config.toml, metrics.json, trace.parquet")
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``npcs`` parser; with ``command``, only that sub-command's module is loaded."""
    from . import __version__

    parser = Parser(
        prog="npcs",
        description="Networked predictive control of robot arms: simulate, run in real time, reproduce the paper.",
    )
    parser.add_argument("--version", action="version", version=f"npcs {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True

    p = sub.add_parser("simulate", help="run one offline discrete-event simulation")
    add_config_args(p)
    p.add_argument("--duration", type=float, metavar="S", help="simulate this long (sets sim.duration_s)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--out", type=Path, help="write config, metrics and the per-tick trace here")
    p.add_argument(
        "--trace-every",
        type=positive_int,
        default=1,
        metavar="N",
        help="write one tick in N of the trace (default 1)",
    )
    p.set_defaults(func=cmd_simulate)

    for register in _registers(command):
        register(sub)
    return parser


COMMANDS: dict[str, str] = {
    "reproduce": "npcs.report.cli",
    "sweep": "npcs.report.cli",
    "plot": "npcs.report.cli",
    "realtime": "npcs.realtime.cli",
    "plant": "npcs.realtime.cli",
    "controller": "npcs.realtime.cli",
    "keygen": "npcs.realtime.cli",
    "testbed": "npcs.testbed.cli",
    "trace": "npcs.traces.cli",
    "export": "npcs.export",
    "wireshark": "npcs.wireshark.cli",
    "analyze": "npcs.analysis.cli",
}
"""Every sub-command beside ``simulate`` and the module that defines it (``register(sub)``)."""


def _registers(command: str | None) -> list[Callable[[Any], None]]:
    """The ``register`` functions to call: only the named command's module when there is one
    (so ``npcs simulate`` imports nothing else), every one for help or an unknown word."""
    import importlib

    wanted = (
        [COMMANDS[command]] if command in COMMANDS else ([] if command == "simulate" else COMMANDS.values())
    )
    out: list[Callable[[Any], None]] = []
    for mod in dict.fromkeys(wanted):
        out.append(importlib.import_module(mod).register)
    return out


def _command_word(argv: Sequence[str]) -> str | None:
    """The sub-command named on the command line (the first word that is not an option)."""
    for a in argv:
        if not a.startswith("-"):
            return a
    return None


def main(argv: Sequence[str] | None = None) -> int:
    from .config import ConfigError
    from .network.delay import TraceError

    words = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_word(words))
    args = parser.parse_args(words)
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
