"""Command-line pieces every command shares: the parser, config arguments, output directories,
the run summary. Below every runner, so that runners' commands and the top-level ``npcs``
use the same ones (``npcs.cli`` composes them)."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NoReturn

from .errors import UsageError

__all__ = [
    "Parser",
    "add_config_args",
    "load_args_config",
    "ensure_out_dir",
    "count_words",
    "positive_int",
    "split_values",
    "print_summary",
]


class Parser(argparse.ArgumentParser):
    """argparse that ends a bad command line with one line and exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def positive_int(text: str) -> int:
    """An argparse type: a whole number >= 1 (seeds, jobs, repeats)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def split_values(raw: str, *, keep_empty: bool = False) -> list[str]:
    """A grid's values: split on commas outside brackets, so ``[0,0],[1e-3,1e-2]`` gives two values."""
    out, depth, cur = [], 0, ""
    for ch in raw:
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        depth += ch in "[{"
        depth -= ch in "]}"
        cur += ch
    out.append(cur)
    return [p.strip() for p in out if keep_empty or p.strip()]


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", type=Path, help="TOML config file (defaults if omitted)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set controller.delay_margin=8 (repeatable)",
    )


def load_args_config(args: argparse.Namespace) -> Any:
    """The config of ``config`` and ``--set`` (and ``--duration`` where a command has it)."""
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


def count_words(delivered: Any, sent: Any) -> str:
    """Packets in words: 'N/M delivered', or what one end alone knows."""
    if delivered is None and sent is None:
        return "not counted"
    if delivered is None:
        return f"{sent} sent (the receiver counts the deliveries)"
    if sent is None:
        return f"{delivered} received (the sender counts what it sent)"
    return f"{delivered}/{sent} delivered"


def print_summary(metrics: Mapping[str, Any], stream: Any = None) -> None:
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
        f"state packets              {count_words(metrics.get('state_packets_delivered'), metrics.get('state_packets_sent'))}",
        f"control packets            {count_words(metrics.get('control_packets_delivered'), metrics.get('control_packets_sent'))}",
        f"controller bandwidth       {f(metrics.get('controller_bytes_per_s'), '.0f')} B/s",
        f"simulated / wall time      {f(metrics.get('sim_time_s'), '.2f')} s / {f(metrics.get('wall_time_s'), '.3f')} s",
    ]

    print("\n".join(lines), file=stream if stream is not None else sys.stdout)
