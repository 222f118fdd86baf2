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
ignored on reading, and a repeated id keeps its first record.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config, config_to_dict
from ..result import json_ready

__all__ = ["RunSpec", "ResultStore", "run_id"]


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

    @property
    def id(self) -> str:
        return run_id(self.config, self.keep_trace, self.runner)


class ResultStore:
    """Append-only store of finished runs in ``root``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "traces").mkdir(exist_ok=True)
        self.runs_path = self.root / "runs.jsonl"
        self._records: dict[str, dict[str, Any]] = {}
        self._load()

    def _load(self) -> None:
        if not self.runs_path.exists():
            return
        with self.runs_path.open("rb") as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    continue  # a line cut short by a killed process
                if isinstance(rec, dict) and isinstance(rec.get("id"), str):
                    self._records.setdefault(rec["id"], rec)

    def __contains__(self, rid: str) -> bool:
        rec = self._records.get(rid)
        if rec is None:
            return False
        if rec.get("keep_trace") and rec.get("error") is None:
            return self.trace_path(rid).exists()
        return True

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
            os.fsync(fh.fileno())
        self._records.setdefault(rid, json.loads(line))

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
    pq.write_table(pa.table({k: pa.array(np.asarray(v)) for k, v in trace.items()}), tmp)
    os.replace(tmp, path)


def read_table(root: str | Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    path = Path(root) / "results.parquet"
    if not path.is_file():
        raise FileNotFoundError(2, "no results.parquet (not a results directory?)", str(path))
    rows: list[dict[str, Any]] = pq.read_table(path).to_pylist()
    return rows
