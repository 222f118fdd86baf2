"""Running a plan of runs: locally with joblib, or on a Dask cluster, into a result store.

Each run's result is written to the store as soon as it comes back; runs already in the
store are skipped; a run that raises is recorded with its error and the rest go on.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from ..config import build_config, config_to_dict
from .store import ResultStore, RunSpec

__all__ = ["SweepSummary", "execute", "release_workers", "run_one"]

Backend = Literal["loky", "dask"]


def run_one(payload: dict[str, Any]) -> dict[str, Any]:
    """Worker: run one resolved config; never raises (errors come back as records)."""
    from ..sim.offline import simulate

    parent = payload.get("parent")
    if parent is not None:  # a pool's worker: it must not outlive the sweep that started it
        from ..realtime.process import exit_with_parent

        exit_with_parent(int(parent))
    t0 = time.perf_counter()
    runner = payload.get("runner", "offline")
    rec: dict[str, Any] = {"id": payload["id"], "keep_trace": payload["keep_trace"], "runner": runner}
    try:
        cfg = build_config(payload["config"])
        trace = None
        if runner == "testbed":
            from ..testbed.run import run_testbed

            rec["metrics"] = run_testbed(cfg, keep_up=True, name=payload.get("testbed_name", "npcs-tb"))
        else:
            result = simulate(cfg, trace=bool(payload["keep_trace"]))
            rec["metrics"] = result.metrics.as_dict()
            trace = result.trace if payload["keep_trace"] else None
        rec["error"] = None
    except Exception as err:  # recorded, the sweep goes on
        rec["metrics"] = None
        rec["error"] = f"{type(err).__name__}: {err}"
        trace = None
    rec["wall_time_s"] = time.perf_counter() - t0
    return {"record": rec, "trace": trace}


@dataclass
class SweepSummary:
    planned: int
    unique: int
    skipped: int
    ran: int
    failed: int
    wall_time_s: float

    def line(self) -> str:
        return (
            f"{self.planned} runs planned ({self.unique} distinct): {self.skipped} already done, "
            f"{self.ran} ran, {self.failed} failed, in {self.wall_time_s:.1f} s"
        )


def _payloads(specs: Sequence[RunSpec], store: ResultStore) -> tuple[list[dict[str, Any]], int, int]:
    seen: set[str] = set()
    todo: list[dict[str, Any]] = []
    skipped = 0
    for spec in specs:
        rid = spec.id
        if rid in seen:
            continue
        seen.add(rid)
        if rid in store:
            skipped += 1
            continue
        cfg = config_to_dict(spec.config)
        todo.append({"id": rid, "config": cfg, "keep_trace": spec.keep_trace, "runner": spec.runner})
    # the slow runs (an arm in MuJoCo, the object engine) first, so the cheap ones fill in
    # around them instead of leaving one worker busy at the end
    todo.sort(key=lambda p: p["config"].get("plant", {}).get("kind", "axis") == "axis")
    return todo, len(seen), skipped


def _iter_loky(todo: list[dict[str, Any]], jobs: int) -> Iterator[dict[str, Any]]:
    if jobs == 1:
        for p in todo:
            yield run_one(p)
        return
    from joblib import Parallel, delayed

    par = Parallel(n_jobs=jobs, backend="loky", return_as="generator_unordered", batch_size=1)
    me = os.getpid()  # the workers end with this process, however it ends (loky keeps idle ones 5 min)
    yield from par(delayed(run_one)({**p, "parent": me}) for p in todo)


def _iter_dask(todo: list[dict[str, Any]], jobs: int, scheduler: str | None) -> Iterator[dict[str, Any]]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as err:  # pragma: no cover - depends on the environment
        from ..errors import UsageError

        raise UsageError("the dask backend needs dask[distributed]: pip install 'npcs[dask]'") from err
    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="10s")
    else:
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        futures = client.map(run_one, todo, pure=False)
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def release_workers() -> None:
    """End the local worker processes now (loky keeps idle ones for minutes, each holding the
    memory of the runs it ran); a later :func:`execute` starts new ones."""
    from joblib.externals.loky import get_reusable_executor

    get_reusable_executor().shutdown(wait=True)


def execute(
    specs: Sequence[RunSpec],
    store: ResultStore,
    *,
    jobs: int = 1,
    backend: Backend = "loky",
    scheduler: str | None = None,
    progress: bool | None = None,
    desc: str = "runs",
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> SweepSummary:
    """Run every spec not yet in ``store``; write each result as it arrives.

    Parameters
    ----------
    jobs : int
        Worker processes (loky) or local Dask workers.
    backend : {"loky", "dask"}
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``); without it, a local cluster.
    progress : bool or None
        A tqdm bar on stderr; None shows it only on a terminal.
    """
    from tqdm import tqdm

    t0 = time.perf_counter()
    todo, unique, skipped = _payloads(specs, store)
    failed = 0
    if any(p["runner"] == "testbed" for p in todo):
        jobs, backend = 1, "loky"  # one testbed: its runs go one after another, in this process
    if backend == "dask":
        results = _iter_dask(todo, jobs, scheduler)
    else:
        results = _iter_loky(todo, jobs)
    bar = tqdm(total=len(todo), desc=desc, unit="run", disable=None if progress is None else not progress)
    try:
        for res in results:
            store.add(res["record"], res["trace"])
            if res["record"]["error"] is not None:
                failed += 1
            bar.update(1)
            if on_result is not None:
                on_result(res["record"])
    finally:
        bar.close()
        store.sync()
    return SweepSummary(
        len(specs), unique, skipped, len(todo) if todo else 0, failed, time.perf_counter() - t0
    )
