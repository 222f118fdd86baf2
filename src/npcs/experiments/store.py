"""The results store of a sweep: one directory, written run by run, safe to resume.

Layout of a store directory::

    runs.jsonl        one JSON line per finished run (appended, flushed and fsynced as each
                      run ends): id, config, metrics or error, wall time
    traces/ID.parquet per-tick traces of the runs that keep them
    results.parquet   the table: one row per planned run (experiment, parameter, value, seed,
                      run id) with every metric; rewritten from runs.jsonl

A run's id is a hash of its resolved config (seed included), whether it keeps its trace and
where it runs (offline or over the real-time testbed),
so the same run planned twice (or in two experiments) is computed once, a resumed sweep skips
what is done, and nothing is lost or duplicated: a line cut short by a killed process is
ignored on reading.

Every record is validated as it is read (an object with a string id, either metrics whose
numbers are numbers or an error message); one that is not is skipped and counted
(:attr:`ResultStore.invalid`, one line each in :meth:`ResultStore.warning`). Of the records
of one id the newest good one wins; a run with only error records counts as failed and is
run again by the next sweep unless the store is opened with ``retry=False``.

A store directory belongs to one plan (a sweep's grid and seeds, or a form of reproduce):
``plan.json`` records it, and :meth:`ResultStore.claim` refuses another plan unless forced.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config, config_to_dict
from ..result import json_ready

__all__ = ["RunSpec", "ResultStore", "PlanConflict", "run_id", "plan_fingerprint", "validate_record"]

NUMERIC_METRICS = frozenset(
    {
        "rss",
        "max_abs_error_m",
        "mean_rtt_s",
        "p95_rtt_s",
        "rtt_samples",
        "mean_forward_delay_s",
        "mean_feedback_delay_s",
        "controller_bytes_per_s",
        "n_axes",
        "sim_time_s",
        "wall_time_s",
    }
)
"""Metrics every run has that must be a number (or null); the report computes with them."""
_NUMERIC_SUFFIXES = ("_s", "_m", "_mps", "_ticks", "_per_s", "_bytes", "_packets", "_m2")
"""And any metric named like a quantity: a string there is not a result."""
REPORT_FILES = ("report.html", "report.md", "sweep.png", "results.parquet")


class PlanConflict(ValueError):
    """A store directory that holds another plan; the message is one line."""


def _is_number(v: Any) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))


def _numbers(v: Any) -> bool:
    return _is_number(v) or (isinstance(v, list) and all(_numbers(x) for x in v))


def validate_record(rec: Any) -> str | None:
    """Why ``rec`` (one parsed line of runs.jsonl) is not a usable record, or None."""
    if not isinstance(rec, dict):
        return "not an object"
    if not isinstance(rec.get("id"), str) or not rec["id"]:
        return "no string id"
    err = rec.get("error")
    if err is not None and not isinstance(err, str):
        return "error is not a string"
    metrics = rec.get("metrics")
    if metrics is None:
        return None if err is not None else "neither metrics nor an error"
    if not isinstance(metrics, dict):
        return "metrics is not an object"
    for key, val in metrics.items():
        if (key in NUMERIC_METRICS or key.endswith(_NUMERIC_SUFFIXES)) and not _numbers(val):
            return f"metric {key} is not a number"
        if isinstance(val, str) and len(val) > 200:
            return f"metric {key} is not a result"
    if "diverged" in metrics and not isinstance(metrics["diverged"], bool):
        return "metric diverged is not a boolean"
    wall = rec.get("wall_time_s")
    if wall is not None and not _is_number(wall):
        return "wall_time_s is not a number"
    return None


def plan_fingerprint(specs: Iterable[RunSpec]) -> str:
    """A hash of a plan: its runs, in order, and where each goes in the table."""
    h = hashlib.sha256()
    for spec in specs:
        h.update(f"{spec.id}|{spec.experiment}|{spec.param}|{spec.value!r}|{spec.seed}\n".encode())
    return h.hexdigest()[:20]


def run_id(cfg: Config, keep_trace: bool, runner: str = "offline") -> str:
    blob = json.dumps(config_to_dict(cfg), sort_keys=True, separators=(",", ":"))
    tail = "" if runner == "offline" else f"|runner={runner}"
    return hashlib.sha256(f"{blob}|trace={keep_trace}{tail}".encode()).hexdigest()[:20]


@dataclass(frozen=True)
class RunSpec:
    """One planned run: where it belongs in the results table and its resolved config."""

    experiment: str
    param: str
    value: Any
    seed: int
    config: Config
    keep_trace: bool = False
    columns: dict[str, Any] = field(default_factory=dict)
    """Extra table columns (a sweep's grid keys and values)."""
    runner: str = "offline"
    """'offline' (the discrete-event simulator) or 'testbed' (real time in the namespaces)."""

    @functools.cached_property
    def id(self) -> str:
        return run_id(self.config, self.keep_trace, self.runner)


SYNC_EVERY_S = 1.0
"""How long a finished run's line may wait for its fsync (a power cut loses at most this)."""


class ResultStore:
    """Append-only store of finished runs in ``root``.

    Parameters
    ----------
    root : path
    retry : bool
        A run whose records are all errors counts as not done (the next sweep runs it
        again); False keeps the failure.
    """

    def __init__(self, root: str | Path, *, retry: bool = True) -> None:
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise NotADirectoryError(20, "not a directory", str(self.root))
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "traces").mkdir(exist_ok=True)
        self.runs_path = self.root / "runs.jsonl"
        self.retry = retry
        self._unsynced_since: float | None = None
        self._records: dict[str, dict[str, Any]] = {}
        self.invalid: list[tuple[int, str]] = []
        """(line number, why) of each record skipped on loading."""
        self._load()

    def _load(self) -> None:
        if not self.runs_path.exists():
            return
        with self.runs_path.open("rb") as fh:
            lines = fh.read().split(b"\n")
        for no, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
                if line.rstrip().endswith(b"}"):
                    self.invalid.append((no, "not JSON"))
                continue  # a line cut short by a killed process is expected, not counted
            why = validate_record(rec)
            if why is not None:
                self.invalid.append((no, why))
                continue
            self._remember(rec)

    def _remember(self, rec: dict[str, Any]) -> None:
        """The newest good record of an id wins; an error record only where none is good."""
        old = self._records.get(rec["id"])
        if old is None or rec.get("error") is None or old.get("error") is not None:
            self._records[rec["id"]] = rec

    def warning(self) -> str | None:
        """One line about the records skipped on loading, or None."""
        if not self.invalid:
            return None
        shown = "; ".join(f"line {n}: {why}" for n, why in self.invalid[:3])
        more = f"; and {len(self.invalid) - 3} more" if len(self.invalid) > 3 else ""
        n = len(self.invalid)
        return f"{self.runs_path}: skipped {n} invalid record{'s' if n > 1 else ''} ({shown}{more})"

    def __contains__(self, rid: str) -> bool:
        rec = self._records.get(rid)
        if rec is None:
            return False
        if rec.get("error") is not None:
            return not self.retry
        if rec.get("keep_trace"):
            return self.trace_path(rid).exists()
        return True

    def failed(self, specs: Iterable[RunSpec]) -> int:
        """How many distinct runs of ``specs`` have only error records."""
        ids = {s.id for s in specs}
        return sum(1 for rid in ids if (rec := self._records.get(rid)) is not None and rec.get("error"))

    def claim(self, kind: str, specs: Iterable[RunSpec], *, describe: str, force: bool = False) -> bool:
        """Make this directory the store of this plan; True when it held another one (forced).

        Raises
        ------
        PlanConflict
            The directory holds another plan and ``force`` is not set.
        """
        path = self.root / "plan.json"
        specs = list(specs)
        fingerprint = plan_fingerprint(specs)
        old: dict[str, Any] | None = None
        if path.is_file():
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
                old = data if isinstance(data, dict) else {}
            except (OSError, ValueError, RecursionError):
                old = {}
        elif len(self._records):  # written before plans were recorded: judged by its runs
            foreign = set(self._records) - {s.id for s in specs}
            old = {} if foreign else None
        elif any((self.root / f).exists() for f in REPORT_FILES):
            old = {}
        replaced = old is not None and old.get("plan") != fingerprint
        if replaced:
            if not force:
                what = old.get("describe", "another plan") if old else "results of another plan"
                raise PlanConflict(
                    f"{self.root} holds {what}; use another --out, or --force to run this plan into "
                    "the same store (its runs are kept and reused) and replace the table and report"
                )
            self._clear_report()
        from ..result import atomic_write_text

        atomic_write_text(
            path,
            json.dumps({"kind": kind, "plan": fingerprint, "describe": describe}, indent=2) + "\n",
        )
        return replaced

    def _clear_report(self) -> None:
        """Remove the table, report and figures of the plan this directory held before (every
        PNG at the store's top level is a figure of its report)."""
        for path in (*(self.root / n for n in (*REPORT_FILES, "meta.json")), *self.root.glob("*.png")):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()

    def __len__(self) -> int:
        return len(self._records)

    def get(self, rid: str) -> dict[str, Any] | None:
        return self._records.get(rid)

    def trace_path(self, rid: str) -> Path:
        return self.root / "traces" / f"{rid}.parquet"

    def add(self, record: dict[str, Any], trace: dict[str, np.ndarray] | None = None) -> None:
        """Persist one finished run (its trace first, then its line) and remember it."""
        rid = record["id"]
        if trace is not None:
            _write_trace(self.trace_path(rid), trace)
        line = json.dumps(json_ready(record), separators=(",", ":")) + "\n"
        # make sure a previous partial line cannot swallow this one
        prefix = b""
        if self.runs_path.exists() and self.runs_path.stat().st_size > 0:
            with self.runs_path.open("rb") as fh:
                fh.seek(-1, os.SEEK_END)
                if fh.read(1) != b"\n":
                    prefix = b"\n"
        with self.runs_path.open("ab") as fh:
            fh.write(prefix + line.encode())
            fh.flush()
            # the line is the kernel's once written (a killed sweep keeps it); on the disk at
            # least every SYNC_EVERY_S and when the sweep ends (sync), against a power cut
            now = time.monotonic()
            if self._unsynced_since is None:
                self._unsynced_since = now
            if now - self._unsynced_since >= SYNC_EVERY_S:
                os.fsync(fh.fileno())
                self._unsynced_since = None
        self._remember(json.loads(line))

    def sync(self) -> None:
        """Put every line written so far on the disk."""
        if self._unsynced_since is None or not self.runs_path.exists():
            return
        fd = os.open(self.runs_path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        self._unsynced_since = None

    def table(self, specs: Iterable[RunSpec]) -> list[dict[str, Any]]:
        """Rows of the results table for ``specs``, in plan order, for the runs that are done."""
        rows: list[dict[str, Any]] = []
        for spec in specs:
            rec = self._records.get(spec.id)
            if rec is None:
                continue
            numeric = isinstance(spec.value, (int, float)) and not isinstance(spec.value, bool)
            row: dict[str, Any] = {
                "experiment": spec.experiment,
                "param": spec.param,
                "value": float(spec.value) if numeric else None,
                "label": str(spec.value),
                "seed": spec.seed,
                "run_id": spec.id,
                "runner": spec.runner,
                **spec.columns,
                "error": rec.get("error"),
                "has_trace": bool(spec.keep_trace and self.trace_path(spec.id).exists()),
            }
            for key, val in (rec.get("metrics") or {}).items():
                if isinstance(val, list):
                    for i, v in enumerate(val):
                        row[f"{key}_{i}"] = v
                else:
                    row[key] = val
            rows.append(row)
        return rows

    def write_table(self, specs: Iterable[RunSpec]) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        rows = self.table(specs)
        path = self.root / "results.parquet"
        tmp = path.with_name(".results.parquet.tmp")
        if rows:
            keys: list[str] = []
            for r in rows:
                keys.extend(k for k in r if k not in keys)
            cols = {k: [_cell(r.get(k)) for r in rows] for k in keys}
            table = pa.table({k: pa.array(v) for k, v in cols.items()})
        else:
            table = pa.table({"experiment": pa.array([], pa.string())})
        pq.write_table(table, tmp)
        os.replace(tmp, path)
        return path


def _cell(v: Any) -> Any:
    if isinstance(v, bool) or v is None or isinstance(v, (int, float, str)):
        return v
    return json.dumps(v)


def _write_trace(path: Path, trace: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    tmp = path.with_name(f".{path.name}.tmp")
    # contiguous columns: arrow takes them as they are (a strided view, a column of the
    # trace's rows, is converted element by element, about a microsecond each)
    pq.write_table(pa.table({k: pa.array(np.ascontiguousarray(v)) for k, v in trace.items()}), tmp)
    os.replace(tmp, path)


def read_table(root: str | Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    path = Path(root) / "results.parquet"
    if not path.is_file():
        raise FileNotFoundError(2, "no results.parquet (not a results directory?)", str(path))
    rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
    return rows
