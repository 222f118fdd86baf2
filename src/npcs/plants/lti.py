"""A linear plant behind the plant interface (``plant.kind = "lti"``; :mod:`npcs.lti`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..lti import LtiModel
from ..model import NOMINAL_THETA
from ..reference import Reference, make_reference
from ..seeding import stream
from .axis import CHUNK_TICKS
from .base import Plant

__all__ = ["LtiNoise", "LtiPlant", "make_lti_plants"]

FloatArray = NDArray[np.float64]


class LtiNoise:
    """The sensor noise by tick (one value per output), made chunk by chunk from the run's
    seed and read in order; a run's networked and ideal plants share it."""

    def __init__(self, cfg: Config, p: int, chunk: int = CHUNK_TICKS) -> None:
        self.std = np.asarray(cfg.plant.noise_std, dtype=float)
        self._rng = stream(cfg.sim.seed, "noise")
        self.p, self.chunk = p, chunk
        self.base = self.end = 0
        self.values = np.zeros((0, p))

    def at(self, k: int) -> FloatArray:
        if not self.base <= k < self.end:
            if k != self.end:
                raise ValueError(f"lti noise is read in order: asked for tick {k} after {self.end}")
            self.values = self._rng.standard_normal((self.chunk, self.p)) * self.std
            self.base, self.end = k, k + self.chunk
        return np.asarray(self.values[k - self.base])


class LtiPlant(Plant):
    """``x+ = Phi x + Gamma u`` (the exact step of ``x' = A x + B u``), measured as ``C x + n``,
    in the per-axis layout of :mod:`npcs.lti` (``rows`` rows)."""

    def __init__(self, model: LtiModel, noise: LtiNoise, initial_state: FloatArray) -> None:
        self.model = model
        self.noise = noise
        self.time_step = model.dt
        self.n_axes = model.rows
        self.x = np.array(initial_state, dtype=float)
        self.applied = np.zeros(model.rows)
        self._theta = np.tile(np.array(NOMINAL_THETA), (model.rows, 1))

    def _rows(self, y: FloatArray) -> FloatArray:
        out = np.zeros((self.n_axes, 2))
        out[: self.model.p, 0] = y
        return out

    @property
    def state(self) -> FloatArray:
        out = self._rows(self.model.c @ self.x)
        out[: self.model.n, 1] = self.x
        return out

    def measure(self, k: int) -> FloatArray:
        return self._rows(self.model.c @ self.x + self.noise.at(k))

    def step(self, k: int, u: FloatArray) -> None:
        self.applied = np.array(u, dtype=float)
        self.x = self.model.phi @ self.x + self.model.gamma @ self.applied[: self.model.m]

    def theta_at(self, k: int) -> FloatArray:
        return self._theta


def make_lti_plants(cfg: Config) -> tuple[Plant, Plant, Reference]:
    """The networked plant, its ideal twin (the same noise samples) and the reference."""
    lti = cfg.plant.lti
    model = LtiModel.from_config(lti, cfg.sim.time_step_s)
    noise = LtiNoise(cfg, model.p)
    x0 = np.zeros(model.n) if lti.initial_state is None else np.array(lti.initial_state, dtype=float)
    return LtiPlant(model, noise, x0), LtiPlant(model, noise, x0), make_reference(cfg)
