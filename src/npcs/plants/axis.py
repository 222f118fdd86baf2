"""The paper's plant: one Cartesian axis with changing parameters and a noisy sensor."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..model import theta_schedule
from ..reference import Reference, make_reference
from ..rules import AxisState, axis_coefficients
from ..seeding import stream
from .base import Plant

__all__ = ["AxisPlant", "AxisTables", "SensorNoise", "make_axis_plants", "CHUNK_TICKS"]

FloatArray = NDArray[np.float64]

CHUNK_TICKS = 4096
"""Ticks of parameters, noise and step coefficients made at a time."""


class SensorNoise:
    """The sensor noise by tick, ``width`` values a tick (``plant.noise_std`` one std each),
    from the run's seed, made chunk by chunk and read in order: the values do not depend on
    the chunk size. A run's networked and ideal plants share it."""

    def __init__(self, cfg: Config, width: int, chunk: int = CHUNK_TICKS) -> None:
        self.std = np.asarray(cfg.plant.noise_std, dtype=float)
        self._rng = stream(cfg.sim.seed, "noise")
        self.width, self.chunk = width, max(int(chunk), 1)
        self.base = self.end = 0
        self.values = np.zeros((0, width))

    def block(self, k0: int, k1: int) -> FloatArray:
        """The noise (k1 - k0, width) of ticks ``k0 .. k1 - 1``; ``k0`` must be where the
        previous chunk ended (or inside the current one)."""
        if not (self.base <= k0 and k1 <= self.end):
            if k0 != self.end:
                raise ValueError(f"the sensor noise is read in order: asked for tick {k0} after {self.end}")
            n = max(k1 - k0, self.chunk)
            self.values = np.ascontiguousarray(self._rng.standard_normal((n, self.width)) * self.std)
            self.base, self.end = k0, k0 + n
        return self.values[k0 - self.base : k1 - self.base]


class AxisTables:
    """What a run's axis plants share, by tick: true parameters (at the middle of each tick),
    sensor noise and the exact step's coefficients, made chunk by chunk from the run's seed.

    The noise stream is read in order, so the values do not depend on the chunk size; ticks
    must be asked for in order (both plants of a tick read the same chunk).
    """

    def __init__(self, cfg: Config, chunk: int = CHUNK_TICKS) -> None:
        self.time_step = cfg.sim.time_step_s
        self.variation = cfg.plant.variation
        self.chunk = max(int(chunk), 1)
        self._noise = SensorNoise(cfg, 2, self.chunk)
        self.base = 0
        self.end = 0
        self.theta = np.zeros((0, 3))
        self.noise = np.zeros((0, 2))
        self.coef = np.zeros((0, 6))

    def block(self, k0: int, k1: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(noise (n, 2), theta (n, 3), coef (n, 6)) for ticks ``k0 .. k1 - 1``; ``k0`` must be
        where the previous block ended (or inside the current one)."""
        if not (self.base <= k0 and k1 <= self.end):
            if k0 != self.end:
                raise ValueError(f"axis tables are read in order: asked for tick {k0} after {self.end}")
            n = max(k1 - k0, self.chunk)
            t_mid = (np.arange(k0, k0 + n) + 0.5) * self.time_step
            self.theta = np.ascontiguousarray(theta_schedule(self.variation, t_mid))
            self.noise = self._noise.block(k0, k0 + n)
            self.coef = np.ascontiguousarray(axis_coefficients(self.theta, self.time_step))
            self.base, self.end = k0, k0 + n
        i, j = k0 - self.base, k1 - self.base
        return self.noise[i:j], self.theta[i:j], self.coef[i:j]


class AxisPlant(Plant):
    """``x1' = x2, x2' = theta1 u + theta2 x2 + theta3``, stepped exactly (ZOH) per tick.

    Parameters
    ----------
    tables : AxisTables
        Parameters, noise and coefficients; a run's networked and ideal plants share them.
    initial_state : (float, float)  [m, m/s]
    """

    n_axes = 1

    def __init__(self, tables: AxisTables, initial_state: tuple[float, float] = (0.0, 0.0)) -> None:
        self.tables = tables
        self.time_step = tables.time_step
        self._x = AxisState(*(float(v) for v in initial_state))
        self.applied = np.zeros(1)

    @property
    def state(self) -> FloatArray:
        return np.array([[self._x.x1, self._x.x2]])

    def _row(self, k: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        noise, theta, coef = self.tables.block(k, k + 1)
        return noise[0], theta[0], coef[0]

    def measure(self, k: int) -> FloatArray:
        n = self._row(k)[0]
        return np.array([[self._x.x1 + n[0], self._x.x2 + n[1]]])

    def step(self, k: int, u: FloatArray) -> None:
        self.applied = np.asarray(u, dtype=float)
        self._x.step(self._row(k)[2], float(self.applied[0]))

    def theta_at(self, k: int) -> FloatArray:
        return self._row(k)[1][None, :]


def make_axis_plants(cfg: Config) -> tuple[Plant, Plant, Reference]:
    """The networked plant, its ideal twin (same schedule, same noise samples) and the reference."""
    tables = AxisTables(cfg)
    return (
        AxisPlant(tables, cfg.plant.initial_state),
        AxisPlant(tables, cfg.plant.initial_state),
        make_reference(cfg),
    )
