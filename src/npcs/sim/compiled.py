"""The compiled engine: the offline run of the axis plant, or of the simulated arm, in the
compiled loop, chunk by chunk.

It drives the same rules as the object engine (:mod:`npcs.sim.objects`), in the same order,
inside :class:`npcs.rules.AxisEngine` (the axis) or :class:`npcs.rules.ArmEngine` (the arm and
its ideal twin in MuJoCo, each tick the arm's compiled step of :mod:`npcs.plants.kernels`); the
tests hold the two engines to the same trace, bit for bit.
Chunks of :data:`~npcs.sim.parts.CHUNK_TICKS` ticks bound the memory a run needs: parameters,
noise and trace rows exist only for the chunk being run (the trace is kept, streamed to a file
or dropped, as asked).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from ..config import Config
from ..control.unit import ideal_law
from ..network.wire import control_packet_size, state_packet_size
from ..plants.axis import AxisTables
from ..reference import make_reference
from ..result import RunResult
from ..rules import ArmEngine, AxisEngine
from .parts import CHUNK_TICKS, RunParts, TraceRequest, build_parts, finish_metrics, twin_counters

__all__ = ["simulate_compiled", "compiled_supported"]


ARM_KINDS = ("ur5",)
"""The simulated arm's plant kinds: the compiled loop runs them with :class:`npcs.rules.ArmEngine`."""


def compiled_supported(cfg: Config) -> bool:
    """The compiled engine covers the axis plant and the simulated arm; other plants (lti)
    use the object engine."""
    return cfg.plant.kind == "axis" or cfg.plant.kind in ARM_KINDS


def _ring_ticks(cfg: Config) -> int:
    """Ticks a state packet may spend in flight before its slot is reused (its delay bound)."""
    worst = 0.0
    for ch in (cfg.network.forward, cfg.network.feedback):
        d = ch.delay
        if d.kind in ("constant", "sines"):
            worst = max(worst, d.base_s + (1.77 * d.variation_s if d.kind == "sines" else 0.0))
        else:
            worst = max(worst, 600.0)  # traces and drawn delays: ten minutes
    return max(65536, 4 * math.ceil(worst / cfg.sim.time_step_s))


def simulate_compiled(
    cfg: Config, *, trace: TraceRequest | None = None, progress: Callable[[int, int], None] | None = None
) -> RunResult:
    """Run ``cfg`` (the axis plant or the simulated arm) on the compiled engine."""
    if not compiled_supported(cfg):
        raise ValueError(f"the compiled engine does not cover plant.kind = {cfg.plant.kind!r}")
    if cfg.plant.kind in ARM_KINDS:
        return _simulate_arm(cfg, trace or TraceRequest(), progress)
    wall0 = time.perf_counter()
    parts = build_parts(cfg, make_reference(cfg), 1, trace or TraceRequest())
    tables = AxisTables(cfg, CHUNK_TICKS)
    engine = AxisEngine(
        *_loop_parts(parts), **_loop_settings(cfg, parts, 1), initial_state=cfg.plant.initial_state
    )

    def chunk(k0: int, k1: int, rows: np.ndarray) -> int:
        noise, theta, coef = tables.block(k0, k1)
        return int(engine.run_chunk(k0, k1, noise, coef, theta, rows))

    return _drive(cfg, parts, engine, chunk, progress, wall0)


def _loop_parts(parts: RunParts) -> tuple[object, ...]:
    """The rules' objects a compiled loop runs, in its constructor's order."""
    return (parts.unit, parts.comp, parts.forward, parts.feedback, parts.metrics, parts.reference)


def _loop_settings(cfg: Config, parts: RunParts, n_axes: int) -> dict[str, object]:
    """The compiled loop's settings for ``n_axes`` axes (packet sizes, limits, the ideal law)."""
    return {
        "time_step": cfg.sim.time_step_s,
        "accel_limit": cfg.plant.accel_limit_mps2,
        "divergence": cfg.sim.divergence_m,
        "ideal": ideal_law(cfg, parts.reference, n_axes),
        "state_size": state_packet_size(n_axes),
        "control_size": control_packet_size(n_axes, cfg.controller.delay_margin),
        "ring_ticks": _ring_ticks(cfg),
    }


def _drive(
    cfg: Config,
    parts: RunParts,
    engine: AxisEngine,
    chunk: Callable[[int, int, np.ndarray], int],
    progress: Callable[[int, int], None] | None,
    wall0: float,
    counters: Callable[[], dict[str, int]] | None = None,
) -> RunResult:
    """Run the ticks chunk by chunk (``chunk(k0, k1, rows)`` runs ticks k0 .. k1 - 1 into rows
    and returns how many ran), streaming the trace; the run's result (with the plant's
    ``counters()`` read after the run)."""
    n = cfg.n_ticks
    rows = np.empty((CHUNK_TICKS, parts.metrics.ncols))
    for k0 in range(0, n, CHUNK_TICKS):
        ran = chunk(k0, min(n, k0 + CHUNK_TICKS), rows)
        parts.sink.add(rows[:ran])
        if progress is not None:
            progress(k0 + ran, n)
        if engine.diverged:
            break
    parts.sink.close()
    metrics = finish_metrics(
        parts,
        ticks_run=engine.ticks_run,
        diverged=engine.diverged,
        state_delivered=engine.state_delivered,
        control_delivered=engine.control_delivered,
        control_bytes=engine.control_bytes,
        wall_time_s=time.perf_counter() - wall0,
        plant_counters=None if counters is None else counters(),
    )
    return RunResult(cfg, metrics, parts.sink.trace())


def _simulate_arm(cfg: Config, trace: TraceRequest, progress: Callable[[int, int], None] | None) -> RunResult:
    """The simulated arm and its ideal twin (MuJoCo) in the compiled loop."""
    from ..plants import make_plants
    from ..plants.kernels import BRAKING, ST_APPLIED, ST_X, arm_step_entry
    from ..plants.ur import URArm

    wall0 = time.perf_counter()
    plant, ideal, reference = make_plants(cfg, cfg.n_ticks)
    assert isinstance(plant, URArm) and isinstance(ideal, URArm)
    parts = build_parts(cfg, reference, 3, trace)
    shared = plant.shared
    engine = ArmEngine(
        *_loop_parts(parts),
        **_loop_settings(cfg, parts, 3),
        arm=plant.compiled_arrays(),
        twin=ideal.compiled_arrays(),
        noise=shared.noise,
        theta=shared.theta,
        torque_limit=shared.torque_limit,
        step_address=arm_step_entry().address,
        st_x=ST_X,
        st_applied=ST_APPLIED,
        braking=BRAKING,
    )
    try:
        # the arms' counters, read after the run, are the arrays the loop stepped
        return _drive(
            cfg, parts, engine, lambda k0, k1, rows: int(engine.run_arm_chunk(k0, k1, rows)), progress, wall0,
            lambda: twin_counters(plant, ideal),
        )  # fmt: skip
    finally:
        plant.close()
        ideal.close()
