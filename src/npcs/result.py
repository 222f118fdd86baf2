"""A finished run and its files: the result every runner returns, the trace and its storage.

A run directory holds ``config.toml`` (the resolved config; ``npcs simulate DIR/config.toml``
reproduces the run), ``metrics.json`` and ``trace.parquet`` (one row per tick, the columns of
:func:`npcs.metrics.trace_columns`). Runners write the trace chunk by chunk through a
:class:`TraceSink`, so a long run needs no memory for it: kept in memory, streamed to Parquet,
decimated, or dropped.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .config import Config, config_to_toml
from .metrics import Metrics

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["RunResult", "TraceSink", "write_run", "read_trace", "json_ready", "atomic_write_text"]

FloatArray = NDArray[np.float64]


@dataclass
class RunResult:
    """A finished run: its metrics, its per-tick trace (column -> array) and its config.

    ``trace`` is empty when the run kept none (it went to a file, or was not asked for).
    """

    config: Config
    metrics: Metrics
    trace: dict[str, FloatArray] = field(repr=False, default_factory=dict)

    def to_pandas(self) -> pd.DataFrame:
        """The trace as a pandas DataFrame indexed by time (see :mod:`npcs.interop`)."""
        from .interop import to_pandas

        return to_pandas(self)

    def to_control(self) -> Any:
        """The run as python-control's ``TimeResponseData`` (see :mod:`npcs.interop`)."""
        from .interop import to_control

        return to_control(self)


def json_ready(obj: Any) -> Any:
    """Replace non-finite floats by None so the output is strict JSON."""
    if isinstance(obj, Metrics):
        return json_ready(obj.as_dict())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.generic):
        return json_ready(obj.item())
    return obj


def atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _arrow_columns(columns: list[str], rows: FloatArray) -> dict[str, Any]:
    import pyarrow as pa

    out: dict[str, Any] = {}
    for i, name in enumerate(columns):
        col = rows[:, i]
        if name == "packet_in_use":
            out[name] = pa.array(np.nan_to_num(col, nan=-1).astype(np.int64))
        else:
            out[name] = pa.array(np.ascontiguousarray(col))
    return out


class TraceSink:
    """Where a runner's trace rows go, chunk by chunk.

    Parameters
    ----------
    columns : list of str
    keep : bool
        Keep the rows in memory (returned by :meth:`trace`).
    path : path, optional
        Also stream them to this Parquet file (written under a temporary name, renamed at
        :meth:`close`).
    every : int
        Keep one row in ``every`` (decimation); 1 keeps all.
    """

    def __init__(
        self, columns: list[str], *, keep: bool = True, path: str | Path | None = None, every: int = 1
    ) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.columns = list(columns)
        self.keep = keep
        self.every = every
        self._chunks: list[FloatArray] = []
        self._seen = 0
        self._path = Path(path) if path is not None else None
        self._tmp = (
            None if self._path is None else self._path.with_name(f".{self._path.name}.tmp{os.getpid()}")
        )
        self._writer: Any = None

    def add(self, rows: FloatArray) -> None:
        n = rows.shape[0]
        if n == 0:
            return
        if self.every > 1:
            rows = rows[(np.arange(self._seen, self._seen + n) % self.every) == 0]
        self._seen += n
        if self.keep:
            self._chunks.append(np.array(rows))
        if self._tmp is not None and rows.shape[0]:
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.table(_arrow_columns(self.columns, rows))
            if self._writer is None:
                self._writer = pq.ParquetWriter(self._tmp, table.schema)
            self._writer.write_table(table)

    def trace(self) -> dict[str, FloatArray]:
        """The kept rows as column -> array (empty when nothing is kept)."""
        if not self.keep:
            return {}
        rows = np.concatenate(self._chunks) if self._chunks else np.zeros((0, len(self.columns)))
        return {name: rows[:, i] for i, name in enumerate(self.columns)}

    def close(self) -> None:
        """Finish the Parquet file (an empty trace gets its schema and no rows)."""
        if self._tmp is None or self._path is None:
            return
        if self._writer is None:
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(
                pa.table(_arrow_columns(self.columns, np.zeros((0, len(self.columns))))), self._tmp
            )
        else:
            self._writer.close()
        os.replace(self._tmp, self._path)
        self._tmp = None


def write_run(result: RunResult, out_dir: str | Path, *, trace: bool = True) -> Path:
    """Write ``config.toml``, ``metrics.json`` and (from ``result.trace``, when ``trace`` and
    the result kept one) ``trace.parquet`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "config.toml", config_to_toml(result.config))
    atomic_write_text(out / "metrics.json", json.dumps(json_ready(result.metrics), indent=2) + "\n")
    if trace and result.trace:
        columns = list(result.trace)
        rows = np.column_stack([np.asarray(result.trace[c], dtype=float) for c in columns])
        sink = TraceSink(columns, keep=False, path=out / "trace.parquet")
        sink.add(rows)
        sink.close()
    return out


def read_trace(path: str | Path) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    return {name: table.column(name).to_numpy() for name in table.column_names}
