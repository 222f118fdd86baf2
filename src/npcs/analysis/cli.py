"""``npcs analyze``: stability and expected cost of a config's loop, one point or a grid.

One point prints the delay margin, the constant-RTT boundary, the spectral radius, mean-square
stability, the expected cost and RSS (``--json``: one object); ``--check`` simulates the same
config at ``--seeds`` seeds and adds the median RSS and the ratio. ``--grid KEY=V1,V2,...``
(repeatable; ``A:B:N`` for N values from A to B) analyses every combination: a table
(``analysis.parquet``) and, for one or two keys, a stability map and a cost map (PNG) in
``--out``. Two shorthand keys: ``rtt_s`` (the mean RTT: both directions' ``delay.base_s``
set to half of it) and ``loss`` (both directions' loss rate; Bernoulli unless a loss kind is
set). Heavy modules load only when the command runs (``npcs --help`` stays light).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import sys
import threading
from pathlib import Path
from typing import Any

from ..clikit import add_config_args, ensure_out_dir, load_args_config, positive_int, split_values
from ..errors import UsageError

__all__ = ["register", "parse_grid", "expand_key"]

SHORTHANDS = ("rtt_s", "loss")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "analyze",
        help="exact stability and expected cost under delay and loss (no simulation)",
        description="Stability (delay margin, constant-RTT boundary, mean-square) and expected cost "
        "and RSS of a config's loop under its delays and losses, without simulating; see docs/analysis.md.",
    )
    add_config_args(p)
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="analyse every value (A:B:N for N values from A to B); repeat for a map. "
        "Shorthands: rtt_s (mean RTT, split evenly), loss (both directions' rate)",
    )
    p.add_argument("--json", action="store_true", help="print JSON (an object; a list for a grid)")
    p.add_argument("--out", type=Path, help="write analysis.json, or for a grid the table and maps, here")
    p.add_argument("--check", action="store_true", help="simulate the same config(s) and compare the RSS")
    p.add_argument(
        "--seeds", type=positive_int, default=20, metavar="N", help="seeds for --check (default 20)"
    )
    p.add_argument(
        "--jobs", type=positive_int, default=1, metavar="N", help="processes for a grid or --check"
    )
    p.set_defaults(func=cmd_analyze)


def parse_grid(specs: list[str]) -> list[tuple[str, list[str]]]:
    """``KEY=V1,V2`` or ``KEY=A:B:N`` items into (key, values as text)."""
    out: list[tuple[str, list[str]]] = []
    for spec in specs:
        key, sep, rest = spec.partition("=")
        key = key.strip()
        if not sep or not key or not rest.strip():
            raise UsageError(f"--grid {spec!r}: expected KEY=V1,V2,... or KEY=A:B:N")
        if any(k == key for k, _ in out):
            raise UsageError(f"--grid {key}: given twice")
        if rest.count(":") == 2 and "," not in rest:
            a, b, n = rest.split(":")
            try:
                lo, hi, count = float(a), float(b), int(n)
            except ValueError:
                raise UsageError(f"--grid {spec!r}: A:B:N needs two numbers and a count") from None
            if count < 1:
                raise UsageError(f"--grid {spec!r}: N must be >= 1")
            vals = [lo + (hi - lo) * i / (count - 1) if count > 1 else lo for i in range(count)]
            out.append((key, [repr(v) for v in vals]))
        else:
            vals_t = split_values(rest, keep_empty=True)
            if any(not v for v in vals_t):
                raise UsageError(f"--grid {spec!r}: an empty value")
            out.append((key, vals_t))
    return out


def expand_key(key: str, value: str, base: Any) -> list[str]:
    """The ``--set`` overrides of one grid value (shorthands expanded)."""
    if key == "rtt_s":
        try:
            half = 0.5 * float(value)
        except ValueError:
            raise UsageError(f"--grid rtt_s: {value!r} is not a number") from None
        # a round trip of exactly d ticks needs a hair less than d T: the plant's tick takes
        # what has arrived by then
        half = max(half - 1e-9, 0.0)
        return [f"network.{c}.delay.base_s={half!r}" for c in ("forward", "feedback")]
    if key == "loss":
        sets = []
        for c in ("forward", "feedback"):
            if getattr(base.network, c).loss.kind == "none":
                sets.append(f"network.{c}.loss.kind=bernoulli")
            sets.append(f"network.{c}.loss.rate={value}")
        return sets
    return [f"{key}={value}"]


def cmd_analyze(args: argparse.Namespace) -> int:
    from ..config import load_config

    base = load_args_config(args)
    ensure_out_dir(args.out)
    grid = parse_grid(args.grid)
    if not grid:
        row = _one(base, args)
        if args.out is not None:
            (args.out / "analysis.json").write_text(json.dumps(_ready(row), indent=2) + "\n")
        if args.json:
            print(json.dumps(_ready(row)))
        else:
            _print(row)
            if args.out is not None:
                print(f"wrote {args.out}/analysis.json")
        return 0
    points = []
    for combo in itertools.product(*[vals for _, vals in grid]):
        sets = list(args.overrides)
        for (key, _), v in zip(grid, combo, strict=True):
            sets += expand_key(key, v, base)
        cfg = load_config(args.config, sets)
        points.append((dict(zip([k for k, _ in grid], combo, strict=True)), cfg))
    # one point first: an unsupported config says so before the grid starts
    from .core import check_supported

    check_supported(points[0][1])
    # the table's and the maps' libraries load while the workers compute (1.3 s that would
    # otherwise wait for the last point)
    preload = threading.Thread(target=_preload, daemon=True) if args.out is not None else None
    rows = _grid(points, args, started=None if preload is None else preload.start)
    if args.out is not None:
        if preload is not None:
            preload.join()
        _write_grid(rows, [k for k, _ in grid], args.out)
    if args.json:
        print(json.dumps([_ready(r) for r in rows]))
    else:
        _print_table(rows, [k for k, _ in grid])
        if args.out is not None:
            print(
                f"wrote {args.out}/analysis.parquet"
                + (", stability_map.png, cost_map.png" if len(grid) <= 2 else "")
            )
    return 0


def _one(cfg: Any, args: argparse.Namespace) -> dict[str, Any]:
    from .core import analyze, simulate_check

    row = analyze(cfg)
    if args.check:
        row.update(simulate_check(cfg, args.seeds, args.jobs))
        row["ratio"] = _ratio(row["expected_rss"], row["simulated_rss_median"])
    return row


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(a) else math.nan


def _point_job(item: tuple[dict[str, str], Any, bool, int]) -> dict[str, Any]:
    from .core import analyze, simulate_check

    values, cfg, check, seeds = item
    # the boundary is the controller's, not the point's: scanned once per controller (_grid)
    row: dict[str, Any] = {**{k: _number(v) for k, v in values.items()}, **analyze(cfg, boundary=False)}
    if check:
        row.update(simulate_check(cfg, seeds, 1))
        row["ratio"] = _ratio(row["expected_rss"], row["simulated_rss_median"])
    return row


def _number(text: str) -> Any:
    try:
        return float(text)
    except ValueError:
        return text


def _grid(
    points: list[tuple[dict[str, str], Any]], args: argparse.Namespace, started: Any = None
) -> list[dict[str, Any]]:
    """The points' rows, in the grid's order. The constant-RTT boundary depends on the plant
    and the controller only: it is scanned once for each distinct one, as a job of its own
    beside the points (each worker scanned it before), and filled into the rows.

    With more than one job the workers are forked from this process where the platform
    forks (Linux): they start with the analysis already imported, where a fresh interpreter
    spends a second on it. ``started`` is called once they run: threads are started only
    then, so that none is forked."""
    from tqdm import tqdm

    from .core import BOUNDARY_SCAN_TICKS, boundary_rtt_ticks, loop_spec

    specs = [loop_spec(cfg) for _, cfg in points]
    distinct = list(dict.fromkeys(specs))
    items = [(v, cfg, bool(args.check), args.seeds) for v, cfg in points]
    with contextlib.ExitStack() as stack:
        bounds_at: list[Any] = []
        results: Any
        if args.jobs > 1 and len(items) > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            ctx = multiprocessing.get_context("fork" if sys.platform == "linux" else "spawn")
            pool = stack.enter_context(ProcessPoolExecutor(args.jobs, mp_context=ctx))
            bounds_at = [pool.submit(boundary_rtt_ticks, s) for s in distinct]  # the workers start here
            results = pool.map(_point_job, items)
        else:
            results = map(_point_job, items)
        if started is not None:
            started()
        bar = stack.enter_context(
            tqdm(total=len(items), desc="npcs analyze", unit="point", disable=None, file=sys.stderr)
        )
        bounds = [f.result() for f in bounds_at] if bounds_at else [boundary_rtt_ticks(s) for s in distinct]
        rows: list[dict[str, Any]] = []
        for row in results:
            rows.append(row)
            bar.update(1)
    found = dict(zip(distinct, bounds, strict=True))
    for row, spec in zip(rows, specs, strict=True):
        row["boundary_rtt_ticks"] = found[spec]
        row["boundary_scan_ticks"] = BOUNDARY_SCAN_TICKS
    return rows


def _ready(row: dict[str, Any]) -> dict[str, Any]:
    """JSON-ready: numpy scalars to Python, non-finite floats to None."""
    out: dict[str, Any] = {}
    for k, v in row.items():
        if hasattr(v, "item"):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out


def _fmt(v: Any, spec: str = ".4g") -> str:
    if v is None:
        return "none"
    if isinstance(v, float):
        return "inf" if math.isinf(v) else format(v, spec)
    return str(v)


def _print(row: dict[str, Any]) -> None:
    scan = row.get("boundary_scan_ticks")
    bound = row["boundary_rtt_ticks"]
    lines = [
        (
            f"delay margin (continuous)   {_fmt(row['delay_margin_s'])} s  (phase margin {_fmt(row['phase_margin_deg'], '.2f')} deg at {_fmt(row['crossover_rad_s'])} rad/s)"
            if row["delay_margin_s"] is not None
            else "delay margin (continuous)   none: several inputs (no single loop), or the loop gain never reaches 1"
        ),
        "first unstable constant RTT "
        + (f"{bound} ticks" if bound is not None else f"none up to {scan} ticks"),
        f"spectral radius at {row['rtt_ticks']} ticks {_fmt(row['spectral_radius'], '.6f')}",
        f"mean RTT                    {_fmt(row['mean_rtt_s'])} s",
        f"mean-square stable          {'yes' if row['ms_stable'] else 'NO'}",
        f"expected cost per tick      {_fmt(row['expected_cost'])}",
        f"expected RSS                {_fmt(row['expected_rss'])} m^2",
    ]
    if "simulated_rss_median" in row:
        lines.append(
            f"simulated RSS (median of {row['simulated_seeds']}) {_fmt(row['simulated_rss_median'])} m^2"
            f"   ratio {_fmt(row['ratio'], '.3f')}"
        )
    lines.append(f"method: {row['method']}")
    print("\n".join(lines))


def _print_table(rows: list[dict[str, Any]], keys: list[str]) -> None:
    cols = [*keys, "ms_stable", "spectral_radius", "expected_rss"]
    if rows and "ratio" in rows[0]:
        cols += ["simulated_rss_median", "ratio"]
    print("  ".join(f"{c:>14}" for c in cols))
    for r in rows:
        print("  ".join(f"{_fmt(r.get(c)):>14}" for c in cols))


def _preload() -> None:
    """Import what :func:`_write_grid` needs (a failure here is left to it to report)."""
    with contextlib.suppress(Exception):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot
        import pyarrow.parquet  # noqa: F401


def _write_grid(rows: list[dict[str, Any]], keys: list[str], out: Path) -> None:
    """``analysis.parquet`` (one row per point, a column per key any row has) and the maps.
    Written with pyarrow alone: pandas would add 0.4 s of imports to every map."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    ready = [_ready(r) for r in rows]
    columns = {k: [r.get(k) for r in ready] for k in dict.fromkeys(k for r in ready for k in r)}
    pq.write_table(pa.table(columns), out / "analysis.parquet")
    if len(keys) <= 2:
        from .maps import draw_maps

        draw_maps(columns, keys, out)
