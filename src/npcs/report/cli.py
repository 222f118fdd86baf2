"""``npcs reproduce``, ``npcs sweep`` and ``npcs plot``: experiments run into a store, reports drawn from it.

The commands compose the experiments layer (plans, runner, store) and the report; the
experiments never import the report.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import shlex
import sys
from pathlib import Path
from typing import Any

from ..clikit import add_config_args, ensure_out_dir, positive_int, split_values
from ..config import ConfigError, load_config, parse_override

__all__ = ["register"]


def _add_exec_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--jobs", type=positive_int, default=min(2, os.cpu_count() or 1), help="parallel workers (default: 2)"
    )
    p.add_argument(
        "--backend", choices=("loky", "dask"), default="loky", help="local processes (loky) or Dask"
    )
    p.add_argument(
        "--scheduler", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://host:8786 (with --backend dask)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-retry",
        action="store_true",
        help="keep the failed runs of an earlier invocation (default: run them again)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="run into a directory that holds another plan: its runs are kept and reused, "
        "its table, report and figures replaced by this plan's",
    )


def _check_exec(args: argparse.Namespace) -> None:
    from ..errors import UsageError

    if args.scheduler and args.backend != "dask":
        raise UsageError("--scheduler needs --backend dask")


def _write_meta(out: Path, meta: dict[str, Any]) -> None:
    from ..result import atomic_write_text

    atomic_write_text(out / "meta.json", json.dumps(meta, indent=2) + "\n")


def _read_meta(out: Path) -> dict[str, Any]:
    p = out / "meta.json"
    if not p.is_file():
        return {}
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def cmd_reproduce(args: argparse.Namespace) -> int:
    from ..experiments.paper import FULL, QUICK, paper_plan
    from ..experiments.runner import execute, release_workers
    from .build import build_report

    _check_exec(args)
    scale = QUICK if args.quick else FULL
    if args.seeds is not None:
        scale = dataclasses.replace(scale, seeds=args.seeds, arm_seeds=min(scale.arm_seeds, args.seeds))
    base_cfg = load_config(args.config, args.overrides)  # validates the base before anything runs
    out: Path = args.out
    ensure_out_dir(out)  # before any notice: a bad --out is the one line the user sees
    if args.realtime:
        _check_testbed(base_cfg)  # likewise a testbed that cannot run
    import importlib.util

    arm = importlib.util.find_spec("mujoco") is not None and not args.no_arm
    if not arm and not args.no_arm:
        print(
            "npcs reproduce: the UR5 arm runs need MuJoCo (pip install 'npcs[robot]'); skipping them",
            file=sys.stderr,
        )
    specs = paper_plan(scale, config_path=args.config, overrides=args.overrides, arm=arm)
    rt_specs = []
    if args.realtime:
        from ..experiments.paper import RT_FULL, RT_QUICK, realtime_plan

        rt_specs = realtime_plan(
            RT_QUICK if args.quick else RT_FULL, config_path=args.config, overrides=args.overrides
        )
    form = "quick" if args.quick else "full"
    describe = f"npcs reproduce ({form}, {scale.seeds} seeds" + (", real time)" if rt_specs else ")")
    store = _open_store(out, args, "reproduce", [*specs, *rt_specs], describe)
    print(f"npcs reproduce ({form}): {len(specs)} runs over {scale.seeds} seeds into {out}/", file=sys.stderr)
    summary = execute(
        specs,
        store,
        jobs=args.jobs,
        backend=args.backend,
        scheduler=args.scheduler,
        progress=False if args.no_progress else None,
        desc="reproduce",
    )
    if rt_specs:
        store.write_table(specs)
        print(
            f"npcs reproduce: {len(rt_specs)} real-time runs over the testbed, one after another",
            file=sys.stderr,
        )
        rt_summary = _run_realtime(rt_specs, store, progress=False if args.no_progress else None)
        summary.planned += rt_summary.planned
        summary.unique += rt_summary.unique
        summary.skipped += rt_summary.skipped
        summary.ran += rt_summary.ran
        summary.failed += rt_summary.failed
        summary.wall_time_s += rt_summary.wall_time_s
        specs = [*specs, *rt_specs]
    store.write_table(specs)
    if args.backend == "loky":
        release_workers()  # their memory, before the figures' processes start
    command = (
        "npcs " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["reproduce"] else None
    )
    meta = {
        "kind": "reproduce",
        "form": form,
        "seeds": str(scale.seeds),
        "runs": summary.line(),
    }
    _write_meta(out, {**meta, "command": command})
    from ..config import config_to_toml
    from ..result import atomic_write_text
    from .build import BASE_CONFIG

    atomic_write_text(out / BASE_CONFIG, config_to_toml(base_cfg))
    claims, _ = build_report(out, command=command, meta=meta, base=base_cfg, jobs=args.jobs)
    print(_summary_line(summary, store, specs), file=sys.stderr)
    _print_claims(claims)
    _print_report_paths(out)
    return 1 if summary.failed or store.failed(specs) else 0


def _open_store(out: Path, args: argparse.Namespace, kind: str, specs: list[Any], describe: str) -> Any:
    """The store in ``out`` for this plan: a one-line warning for skipped records, a refusal
    (exit 2) when it holds another plan unless ``--force``."""
    from ..errors import UsageError
    from ..experiments.store import PlanConflict, ResultStore

    try:
        store = ResultStore(out, retry=not args.no_retry)
        replaced = store.claim(kind, specs, describe=describe, force=args.force)
    except PlanConflict as err:
        raise UsageError(str(err)) from None
    warning = store.warning()
    if warning is not None:
        print(f"npcs {kind}: warning: {warning}", file=sys.stderr)
    if replaced:
        print(
            f"npcs {kind}: --force: {out}/ now holds this plan; the earlier plan's runs stay in its store",
            file=sys.stderr,
        )
    return store


def _summary_line(summary: Any, store: Any, specs: list[Any]) -> str:
    line = str(summary.line())
    remaining = store.failed(specs)
    if remaining > summary.failed:
        line += f"; {remaining} failed in all (kept with --no-retry)"
    return line


def _check_testbed(cfg: Any) -> None:
    """One line and exit 2 when this machine cannot run the testbed."""
    import shutil

    from ..errors import UsageError
    from ..testbed.linux import TestbedUnavailable, check_available

    try:
        check_available()
    except TestbedUnavailable as err:
        raise UsageError(f"--realtime: {err}") from None
    if cfg.testbed.cross.load > 0:
        missing = [p for p in ("ITGSend", "ITGRecv", "iperf3") if shutil.which(p) is None]
        if missing:
            raise UsageError(
                f"--realtime: cross traffic needs {', '.join(missing)} (Debian packages d-itg, iperf3),"
                " or --set testbed.cross.load=0"
            )


def _run_realtime(specs: list[Any], store: Any, *, progress: bool | None) -> Any:
    """The testbed runs, one after another; the testbed comes down at the end if it was down."""
    from ..experiments.runner import execute
    from ..testbed.topology import Testbed

    tb = Testbed("npcs-tb")
    was_up = tb.is_up()
    try:
        return execute(specs, store, jobs=1, progress=progress, desc="real time")
    finally:
        if not was_up and tb.is_up():
            tb.down()


def _print_claims(claims: list[Any], width: int = 110) -> None:
    import textwrap

    key_width = max(len(c.key) for c in claims)
    verdict_width = max(len(c.verdict) for c in claims)
    for c in claims:
        evidence = textwrap.shorten(c.evidence, width, placeholder=" …")
        print(f"  {c.key:<{key_width}}  {c.verdict:<{verdict_width}}  {evidence}")


def _print_report_paths(out: Path) -> None:
    print(f"report: {out / 'report.html'}  ({out / 'report.md'}, figures, {out / 'results.parquet'})")


def _parse_grid(items: list[str]) -> list[tuple[str, list[Any]]]:
    grid: list[tuple[str, list[Any]]] = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--grid {item!r}: expected KEY=V1,V2,...")
        key, raw = item.split("=", 1)
        values = []
        for part in split_values(raw):
            _, v = parse_override(f"{key}={part}")
            values.append(v)
        if not values:
            raise ConfigError(f"--grid {item!r}: no values")
        grid.append((key.strip(), values))
    return grid


def _value_text(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return v
    return json.dumps(v)


def cmd_sweep(args: argparse.Namespace) -> int:
    from ..experiments.runner import execute
    from ..experiments.store import RunSpec

    _check_exec(args)
    if not args.grid:
        from ..errors import UsageError

        raise UsageError("give at least one --grid KEY=V1,V2,...")
    grid = _parse_grid(args.grid)
    base = load_config(args.config, args.overrides)
    keys = [k for k, _ in grid]
    specs: list[RunSpec] = []
    for combo in itertools.product(*(vals for _, vals in grid)):
        sets = [f"{k}={_value_text(v)}" for k, v in zip(keys, combo, strict=True)]
        for i in range(args.seeds):
            seed = base.sim.seed + i
            cfg = load_config(args.config, [*args.overrides, *sets, f"sim.seed={seed}"])
            label = ", ".join(f"{k}={_value_text(v)}" for k, v in zip(keys, combo, strict=True))
            value = combo[0] if len(combo) == 1 else label
            cols = {
                k: _value_text(v) if not isinstance(v, (int, float)) or isinstance(v, bool) else v
                for k, v in zip(keys, combo, strict=True)
            }
            specs.append(RunSpec("sweep", ",".join(keys), value, seed, cfg, columns=cols))
    out: Path = args.out
    ensure_out_dir(out)
    describe = f"a sweep of {', '.join(keys)} with {args.seeds} seeds ({len(specs)} runs)"
    store = _open_store(out, args, "sweep", specs, describe)
    print(
        f"npcs sweep: {len(specs)} runs ({len(specs) // args.seeds} points x {args.seeds} seeds) into {out}/",
        file=sys.stderr,
    )
    summary = execute(
        specs, store, jobs=args.jobs, backend=args.backend, scheduler=args.scheduler,
        progress=False if args.no_progress else None, desc="sweep",
    )  # fmt: skip
    store.write_table(specs)
    _write_meta(out, {"kind": "sweep", "grid": keys, "seeds": args.seeds, "runs": summary.line()})
    from .sweep import sweep_report

    table = sweep_report(out)
    print(_summary_line(summary, store, specs), file=sys.stderr)
    print(table)
    _print_report_paths(out)
    return 1 if summary.failed or store.failed(specs) else 0


def cmd_plot(args: argparse.Namespace) -> int:
    from ..errors import UsageError
    from .build import build_report

    out: Path = args.dir
    if not (out / "results.parquet").is_file():
        raise UsageError(f"{out}: no results.parquet here (run npcs reproduce or npcs sweep first)")
    meta = _read_meta(out)
    if meta.get("kind") == "sweep":
        from .sweep import sweep_report

        print(sweep_report(out))
        _print_report_paths(out)
    else:
        shown = {k: str(v) for k, v in meta.items() if k in ("form", "seeds", "runs")}
        claims, drawn = build_report(out, command=meta.get("command"), meta=shown)
        _print_claims(claims)
        print(f"redrew {len(drawn)} figures")
        _print_report_paths(out)
    return 0


def register(sub: Any) -> None:

    p = sub.add_parser("reproduce", help="run the paper's offline experiments and write the report")
    add_config_args(p)
    p.add_argument("--quick", action="store_true", help="fewer seeds and points (< 2 min on 2 cores)")
    p.add_argument("--out", type=Path, default=Path("results"), help="results directory (default: ./results)")
    p.add_argument("--seeds", type=positive_int, help="seeds per point (default: 3 quick, 20 full)")
    p.add_argument("--no-arm", action="store_true", help="leave out the UR5 arm runs")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="also run the paper's real-time experiments over the namespaces testbed (root; minutes)",
    )
    _add_exec_args(p)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("sweep", help="run your own grid of configs over several seeds")
    add_config_args(p)
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a swept key (repeatable: the product is run)",
    )
    p.add_argument("--seeds", type=positive_int, default=3, help="seeds per grid point (default: 3)")
    p.add_argument("--out", type=Path, default=Path("results/sweep"), help="results directory")
    _add_exec_args(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("plot", help="redraw the figures and the report of a results directory")
    p.add_argument("dir", type=Path, help="a directory written by npcs reproduce or npcs sweep")
    p.set_defaults(func=cmd_plot)
