"""The offline runner: ``simulate(cfg)``, on the compiled engine where it applies.

Two engines drive the same rules (:mod:`npcs.rules`): the compiled loop of the axis plant and
of the simulated arm (:mod:`npcs.sim.compiled`) and the object engine of any plant
(:mod:`npcs.sim.objects`); the
tests hold them to the same trace, bit for bit. ``sim.engine`` picks one ('auto': compiled
where it applies). The offline runner is not paced: it refuses plants that drive hardware.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ..config import Config, ConfigError
from ..result import RunResult
from .compiled import compiled_supported, simulate_compiled
from .objects import simulate_objects
from .parts import TraceRequest, refuse_hardware

__all__ = ["RunResult", "TraceRequest", "simulate"]


def simulate(
    cfg: Config,
    *,
    progress: Callable[[int, int], None] | None = None,
    trace: bool = True,
    trace_path: str | Path | None = None,
    trace_every: int = 1,
) -> RunResult:
    """Run ``cfg`` offline; deterministic for a given config (seed included).

    Parameters
    ----------
    progress : callable(done_ticks, total_ticks), optional
        Called as the run advances.
    trace : bool
        Keep the per-tick trace in the result (``result.trace``); False keeps none, so a run of
        any length needs no memory for it.
    trace_path : path, optional
        Also stream the trace to this Parquet file as the run goes.
    trace_every : int
        Keep (and write) one tick in ``trace_every``.
    """
    refuse_hardware(cfg)
    request = TraceRequest(keep=trace, path=trace_path, every=trace_every)
    engine = cfg.sim.engine
    if engine != "objects" and compiled_supported(cfg):
        return simulate_compiled(cfg, trace=request, progress=progress)
    if engine == "compiled":
        raise ConfigError(f"sim.engine: 'compiled' does not cover plant.kind {cfg.plant.kind!r}")
    return simulate_objects(cfg, trace=request, progress=progress)
