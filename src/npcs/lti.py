"""Any linear plant: ``x' = A x + B u``, ``y = C x + n``, sampled exactly (``plant.kind = "lti"``).

The plant holds its input over each tick, so its exact model is the zero-order-hold one,
``x+ = Phi x + Gamma u`` with ``[[Phi, Gamma], [0, I]] = expm([[A, B], [0, 0]] T)``. The
reference is on the first output: the state and input that hold ``y1`` at ``r`` are
``Nx r`` and ``Nu r`` (``A Nx + B Nu = 0``, ``C1 Nx = 1``; the least-norm solution when
there are several inputs).

In the runners' per-axis layout an lti plant is ``rows = max(p, m)`` rows (a packet's rows,
the compensator's axes, the trace's ``_x``, ``_y``, ... columns): row ``i`` carries output
``i`` in the first column (position) and state ``i`` in the second (the trace's ``x2``; the
measurement's second column is zero), and input ``i``. Rows past ``m`` carry no input.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["LtiModel", "check_weights", "weight_matrix"]

FloatArray = NDArray[np.float64]


def weight_matrix(value: Any, dim: int, name: str, *, definite: bool) -> FloatArray:
    """``value`` as a ``dim x dim`` weight: ``dim`` numbers (the diagonal) or a square matrix,
    symmetric and positive semi-definite (``definite``: positive definite). Raises
    ``ValueError`` naming ``name`` and what is wrong."""
    arr = np.array(value, dtype=float)
    if arr.ndim == 0 and dim == 1:
        arr = arr.reshape(1)
    if arr.ndim == 1:
        if arr.shape[0] != dim:
            raise ValueError(
                f"{name}: needs {dim} values (the diagonal) or a {dim} x {dim} matrix, got {arr.shape[0]}"
            )
        arr = np.diag(arr)
    if arr.shape != (dim, dim):
        raise ValueError(
            f"{name}: needs {dim} values (the diagonal) or a {dim} x {dim} matrix, got shape {arr.shape}"
        )
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.abs(arr).max()))):
        raise ValueError(f"{name}: must be symmetric")
    arr = 0.5 * (arr + arr.T)
    low = float(np.linalg.eigvalsh(arr)[0])
    if definite and low <= 0.0:
        raise ValueError(f"{name}: must be positive definite (smallest eigenvalue {low:.3g})")
    if not definite and low < -1e-12 * max(1.0, float(np.abs(arr).max())):
        raise ValueError(f"{name}: must be positive semi-definite (smallest eigenvalue {low:.3g})")
    return arr


def check_weights(lti: Any, q: Any, r: Any) -> None:
    """The LQR weights' shapes for the plant ``lti`` (a ``plant.lti`` config; ``controller.q``:
    n, ``controller.r``: m). This module sits below the config and takes it by its fields."""
    weight_matrix(q, lti.n_states, "controller.q", definite=False)
    weight_matrix(r, lti.n_inputs, "controller.r", definite=True)


@dataclass(frozen=True)
class LtiModel:
    """The plant's matrices and its exact sampled model at ``dt``."""

    a: FloatArray
    b: FloatArray
    c: FloatArray
    dt: float
    phi: FloatArray
    gamma: FloatArray
    c_pinv: FloatArray
    """The controller's state from a measurement: ``x_hat = c_pinv y`` (least squares)."""
    state_ref: FloatArray
    """Nx (n,): the state that holds the first output at 1."""
    input_ref: FloatArray
    """Nu (m,): the input that holds it there."""

    @property
    def n(self) -> int:
        return int(self.a.shape[0])

    @property
    def m(self) -> int:
        return int(self.b.shape[1])

    @property
    def p(self) -> int:
        return int(self.c.shape[0])

    @property
    def rows(self) -> int:
        """Rows of the per-axis layout: ``max(p, m)``."""
        return max(self.p, self.m)

    @property
    def output_ref(self) -> FloatArray:
        """``C Nx`` (p,): each output's value while the first is held at 1."""
        return np.asarray(self.c @ self.state_ref)

    @classmethod
    def build(cls, a: Any, b: Any, c: Any, dt: float) -> LtiModel:
        """The model of ``(A, B, C)`` sampled at ``dt``; built once per distinct plant and
        shared (read-only arrays): the plants, the reference, the controllers and the
        analysis of a run all take it from here."""
        return _model(_frozen(a), _frozen(b), None if c is None else _frozen(c), float(dt))

    @classmethod
    def _compute(cls, a: Any, b: Any, c: Any, dt: float) -> LtiModel:
        import scipy.linalg

        a = np.array(a, dtype=float)
        b = np.array(b, dtype=float)
        n, m = b.shape
        c = np.eye(n) if c is None else np.array(c, dtype=float)
        big = np.zeros((n + m, n + m))
        big[:n, :n] = a
        big[:n, n:] = b
        e = scipy.linalg.expm(big * dt)
        nx, nu = steady_state(a, b, c)
        arrays = (a, b, c, e[:n, :n].copy(), e[:n, n:].copy(), np.linalg.pinv(c), nx, nu)
        for arr in arrays:
            arr.setflags(write=False)
        a, b, c, phi, gamma, c_pinv, nx, nu = arrays
        return cls(a, b, c, float(dt), phi, gamma, c_pinv, nx, nu)

    @classmethod
    def from_config(cls, lti: Any, dt: float) -> LtiModel:
        """From a ``plant.lti`` config (its ``a``, ``b``, ``c``)."""
        return cls.build(lti.a, lti.b, lti.c, dt)


def _frozen(m: Any) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in row) for row in np.atleast_2d(np.asarray(m, dtype=float)))


@functools.lru_cache(maxsize=64)
def _model(a: Any, b: Any, c: Any, dt: float) -> LtiModel:
    return LtiModel._compute(a, b, c, dt)


def steady_state(a: FloatArray, b: FloatArray, c: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(Nx, Nu) with ``A Nx + B Nu = 0`` and ``C1 Nx = 1`` (least norm); ``ValueError`` when the
    first output cannot be held at a constant (a zero of the plant at s = 0)."""
    n, m = b.shape
    lhs = np.zeros((n + 1, n + m))
    lhs[:n, :n] = a
    lhs[:n, n:] = b
    lhs[n, :n] = c[0]
    rhs = np.zeros(n + 1)
    rhs[n] = 1.0
    sol = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    if not np.allclose(lhs @ sol, rhs, atol=1e-9):
        raise ValueError(
            "plant.lti: the first output cannot be held at a constant reference (the plant has a zero at s = 0)"
        )
    return sol[:n].copy(), sol[n:].copy()
