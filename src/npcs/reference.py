"""Reference trajectories, evaluated on plant ticks.

A reference gives, for every axis, a position, its derivative as the velocity reference and
its second derivative as the acceleration reference: the paper's controller applies
``u = -K (x - r)`` and reads the first two; the servo and MPC controllers feed the
acceleration forward through the model (control/tracking.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from .config import Config

__all__ = [
    "make_reference",
    "Reference",
    "SineReference",
    "ReferenceTable",
    "CircleReference",
    "LineSineReference",
    "plane_basis",
]

FloatArray = NDArray[np.float64]


class Reference:
    """Base class: ``at(t)`` gives an array of shape (n_axes, len(t), 3) [m, m/s, m/s^2]:
    position, velocity and acceleration."""

    n_axes: int = 1

    def at(self, t: ArrayLike) -> FloatArray:  # pragma: no cover - interface
        raise NotImplementedError


class SineReference(Reference):
    """``r(t) = A sin(2 pi f t)`` with velocity ``A 2 pi f cos(2 pi f t)`` and acceleration
    ``-A (2 pi f)^2 sin(2 pi f t)`` on one axis (or on several, row ``i`` scaled by
    ``scale[i]``: an lti plant's outputs, :mod:`npcs.lti`)."""

    def __init__(self, amplitude_m: float, frequency_hz: float, scale: ArrayLike = (1.0,)) -> None:
        self.amplitude = float(amplitude_m)
        self.omega = 2.0 * np.pi * float(frequency_hz)
        self.scale = np.asarray(scale, dtype=float).ravel()
        self.n_axes = int(self.scale.size)

    def at(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=float)
        out = np.empty((1, t.size, 3))
        s = np.sin(self.omega * t)
        out[0, :, 0] = self.amplitude * s
        out[0, :, 1] = self.amplitude * self.omega * np.cos(self.omega * t)
        out[0, :, 2] = -self.amplitude * self.omega * self.omega * s
        if self.n_axes == 1 and self.scale[0] == 1.0:
            return out
        return np.ascontiguousarray(self.scale[:, None, None] * out)


def plane_basis(normal: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """An orthonormal frame ``(e1, e2, n)`` of the plane with normal ``normal``.

    ``e1`` is horizontal (perpendicular to z and to the normal; x when the plane is
    horizontal), ``e2 = n x e1``, so ``(e1, e2, n)`` is right-handed.
    """
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    e1 = np.cross([0.0, 0.0, 1.0], n)
    if np.linalg.norm(e1) < 1e-9:
        e1 = np.array([1.0, 0.0, 0.0])
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return e1, e2, n


class CircleReference(Reference):
    """A circle in 3-D: ``r(t) = c + R (cos(w t) e1 + sin(w t) e2)``, velocity and acceleration
    its derivatives.

    It starts at ``c + R e1`` moving along ``e2``; ``(e1, e2)`` from :func:`plane_basis`.

    Parameters
    ----------
    centre : array_like, shape (3,)  [m]
    normal : array_like, shape (3,)
        Normal of the circle's plane (any length).
    radius : float  [m]
    frequency_hz : float
        Turns per second.
    """

    def __init__(self, centre: ArrayLike, normal: ArrayLike, radius: float, frequency_hz: float) -> None:
        self.centre = np.asarray(centre, dtype=float)
        self.e1, self.e2, self.normal = plane_basis(normal)
        self.radius = float(radius)
        self.omega = 2.0 * np.pi * float(frequency_hz)
        self.n_axes = 3

    def at(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=float).ravel()
        c, s = np.cos(self.omega * t), np.sin(self.omega * t)
        out = np.empty((3, t.size, 3))
        rw = self.radius * self.omega
        radial = self.e1[:, None] * c + self.e2[:, None] * s
        out[:, :, 0] = self.centre[:, None] + self.radius * radial
        out[:, :, 1] = rw * (self.e2[:, None] * c - self.e1[:, None] * s)
        out[:, :, 2] = -rw * self.omega * radial
        return out


class LineSineReference(Reference):
    """The paper's sine along a line in 3-D: ``r(t) = c + A sin(w t) e``.

    Parameters
    ----------
    centre : array_like, shape (3,)  [m]
    direction : array_like, shape (3,)
        Direction of the line (any length).
    amplitude_m : float  [m]
    frequency_hz : float
    """

    def __init__(
        self, centre: ArrayLike, direction: ArrayLike, amplitude_m: float, frequency_hz: float
    ) -> None:
        self.centre = np.asarray(centre, dtype=float)
        d = np.asarray(direction, dtype=float)
        self.direction = d / np.linalg.norm(d)
        self.amplitude = float(amplitude_m)
        self.omega = 2.0 * np.pi * float(frequency_hz)
        self.n_axes = 3

    def at(self, t: ArrayLike) -> FloatArray:
        t = np.asarray(t, dtype=float).ravel()
        out = np.empty((3, t.size, 3))
        s = self.amplitude * self.direction[:, None] * np.sin(self.omega * t)
        out[:, :, 0] = self.centre[:, None] + s
        out[:, :, 1] = self.amplitude * self.omega * self.direction[:, None] * np.cos(self.omega * t)
        out[:, :, 2] = -self.omega * self.omega * s
        return out


class ReferenceTable:
    """A reference sampled on ticks ``0, 1, ...``, grown on demand.

    ``table`` has shape (n_axes, n_ticks, 3) [m, m/s, m/s^2] and is C-contiguous so the compiled kernels
    can index it directly.
    """

    def __init__(self, reference: Reference, time_step: float, n_ticks: int) -> None:
        self.reference = reference
        self.time_step = float(time_step)
        self.table = np.ascontiguousarray(reference.at(np.arange(max(n_ticks, 1)) * time_step))

    @property
    def n_ticks(self) -> int:
        return int(self.table.shape[1])

    def ensure(self, tick: int) -> FloatArray:
        """Make ticks up to ``tick`` available and return the table."""
        if tick >= self.n_ticks:
            n = max(tick + 1, 2 * self.n_ticks)
            self.table = np.ascontiguousarray(self.reference.at(np.arange(n) * self.time_step))
        return self.table


def make_reference(cfg: Config) -> Reference:
    """The reference of a run's config: the sine on one axis for the axis plant; for a 3-D
    plant (the arm) the circle, or the sine along the plane's ``e1``."""
    rc = cfg.reference
    if cfg.plant.kind == "axis":
        return SineReference(rc.amplitude_m, rc.frequency_hz)
    if cfg.plant.kind == "lti":
        from .lti import LtiModel

        model = LtiModel.from_config(cfg.plant.lti, cfg.sim.time_step_s)
        scale = np.zeros(model.rows)
        scale[: model.p] = model.output_ref
        return SineReference(rc.amplitude_m, rc.frequency_hz, scale)
    circle = CircleReference(rc.centre_m, rc.normal, rc.amplitude_m, rc.frequency_hz)
    if rc.kind == "sine":
        return LineSineReference(rc.centre_m, circle.e1, rc.amplitude_m, rc.frequency_hz)
    return circle
