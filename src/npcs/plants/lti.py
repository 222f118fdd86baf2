"""A linear plant behind the plant interface (``plant.kind = "lti"``; :mod:`npcs.lti`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..lti import LtiModel
from ..model import NOMINAL_THETA
from ..reference import Reference, make_reference
from .axis import SensorNoise
from .base import Plant

__all__ = ["LtiPlant", "make_lti_plants"]

FloatArray = NDArray[np.float64]


class LtiPlant(Plant):
    """``x+ = Phi x + Gamma u`` (the exact step of ``x' = A x + B u``), measured as ``C x + n``,
    in the per-axis layout of :mod:`npcs.lti` (``rows`` rows)."""

    def __init__(self, model: LtiModel, noise: SensorNoise, initial_state: FloatArray) -> None:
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
        return self._rows(self.model.c @ self.x + self.noise.block(k, k + 1)[0])

    def step(self, k: int, u: FloatArray) -> None:
        self.applied = np.array(u, dtype=float)
        self.x = self.model.phi @ self.x + self.model.gamma @ self.applied[: self.model.m]

    def theta_at(self, k: int) -> FloatArray:
        return self._theta


def make_lti_plants(cfg: Config) -> tuple[Plant, Plant, Reference]:
    """The networked plant, its ideal twin (the same noise samples) and the reference."""
    lti = cfg.plant.lti
    model = LtiModel.from_config(lti, cfg.sim.time_step_s)
    noise = SensorNoise(cfg, model.p)
    x0 = np.zeros(model.n) if lti.initial_state is None else np.array(lti.initial_state, dtype=float)
    return LtiPlant(model, noise, x0), LtiPlant(model, noise, x0), make_reference(cfg)
