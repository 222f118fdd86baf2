"""LQR gains from the Riccati equations: the paper's continuous design and its exact discrete twin."""

from __future__ import annotations

import functools
import json
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DiscreteLQR",
    "axis_discrete_lqr",
    "axis_lqr_gain",
    "DelayMargin",
    "axis_delay_margin",
    "delay_margin_s",
    "discrete_lqr",
    "dlqr",
    "frozen_delay_margin_s",
    "lqr_gain",
    "sampled_weights",
]


def lqr_gain(a: ArrayLike, b: ArrayLike, q: ArrayLike, r: ArrayLike) -> NDArray[np.float64]:
    """Gain ``K`` minimising the integral of x'Qx + u'Ru for x' = Ax + Bu, with u = -Kx.

    Returns
    -------
    ndarray, shape (n_inputs, n_states)
    """
    a_ = np.atleast_2d(np.asarray(a, dtype=float))
    b_ = np.asarray(b, dtype=float)
    if b_.ndim == 1:
        b_ = b_[:, None]
    q_ = np.atleast_2d(np.asarray(q, dtype=float))
    r_ = np.atleast_2d(np.asarray(r, dtype=float))
    import scipy.linalg

    s = scipy.linalg.solve_continuous_are(a_, b_, q_, r_)
    return np.asarray(np.linalg.solve(r_, b_.T @ s), dtype=float)


def axis_lqr_gain(
    q: tuple[float, float], r: float, theta: tuple[float, float, float] = (1.0, 0.0, 0.0)
) -> NDArray[np.float64]:
    """The gain of one axis, ``x1' = x2, x2' = theta1 u + theta2 x2``, Q = diag(q1, q2), R = r.

    For the paper's weights Q = diag(1, 0.5), R = 0.1 and the nominal model this is
    K = [3.1623, 3.3652] (scipy's Riccati solver; tests hold it to python-control's and to the
    closed form K1 = sqrt(q1/r), K2 = sqrt(q2/r + 2 sqrt(q1/r))). Each solution is kept in a
    small file cache (see :func:`_gain`), so a run does not import scipy to get its gain.
    Non-finite entries mean the weights have no usable solution (q = 1e308, r = 5e-324).

    Returns
    -------
    ndarray, shape (2,)
    """
    key = (float(q[0]), float(q[1]), float(r), float(theta[0]), float(theta[1]))
    return np.array(_gain(key))


_CACHE_FILE = "lqr-gains.json"


def _cache_path() -> Path | None:
    base = os.environ.get("NPCS_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "npcs"
    )
    return Path(base) / _CACHE_FILE if base else None


@functools.lru_cache(maxsize=1)
def _disk() -> dict[str, list[float]]:
    path = _cache_path()
    try:
        data = json.loads(path.read_text(encoding="utf-8")) if path is not None else {}
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


@functools.lru_cache(maxsize=4096)
def _gain(key: tuple[float, float, float, float, float]) -> tuple[float, float]:
    """scipy's solution for ``key`` = (q1, q2, r, theta1, theta2), from the file cache when it
    holds it."""

    def solve() -> tuple[float, ...]:
        q1, q2, r, t1, t2 = key
        with np.errstate(all="ignore"):
            k = lqr_gain([[0.0, 1.0], [0.0, t2]], [0.0, t1], np.diag([q1, q2]), [[r]])[0]
        return float(k[0]), float(k[1])

    k1, k2 = cached_gain("lqr", key, solve, size=2)
    return k1, k2


@functools.lru_cache(maxsize=1)
def _scipy_version() -> str:
    """scipy's version, read from its ``version.py`` without importing scipy (about 0.05 s of
    CPU a process otherwise); the import's ``__version__`` where the file is not there."""
    import importlib.util

    spec = importlib.util.find_spec("scipy")
    for where in (spec.submodule_search_locations or []) if spec is not None else []:
        try:
            text = (Path(where) / "version.py").read_text(encoding="utf-8")
        except OSError:
            continue
        found = re.search(r"^version\s*=\s*['\"]([^'\"]+)['\"]", text, re.M)
        if found:
            return found.group(1)
    import scipy

    return str(scipy.__version__)


def cached_gain(
    kind: str, key: tuple[float, ...], solve: Callable[[], tuple[float, ...]], *, size: int
) -> tuple[float, ...]:
    """A gain from the file cache, keyed by ``kind``, ``key`` and scipy's version (the same
    solver, the same bits), else ``solve()``'s (remembered when finite; a solver error gives
    infinities)."""
    name = f"{_scipy_version()}|{kind}|{key!r}"
    hit = _disk().get(name)
    if isinstance(hit, list) and len(hit) == size:
        return tuple(float(v) for v in hit)
    try:
        value = tuple(float(v) for v in solve())
    except (np.linalg.LinAlgError, ValueError, OverflowError, ZeroDivisionError):
        return (math.inf,) * size
    if all(math.isfinite(v) for v in value):
        _remember(name, value)
    return value


def _remember(name: str, value: tuple[float, ...]) -> None:
    """Add one solution to the file cache (atomically; a cache that cannot be written is skipped)."""
    path = _cache_path()
    if path is None:
        return
    data = dict(_disk())
    data[name] = list(value)
    if len(data) > 4096:  # keep it small: the newest solutions
        data = dict(list(data.items())[-4096:])
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data), encoding="utf-8")
        os.replace(tmp, path)
    except OSError:
        return
    _disk().clear()
    _disk().update(data)


@dataclass(frozen=True)
class DelayMargin:
    """Delay margin [s], phase margin [rad] and gain crossover frequency [rad/s]."""

    delay_s: float
    phase_rad: float
    crossover_rad_s: float


def axis_delay_margin(gain: ArrayLike, theta: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> DelayMargin:
    """The continuous loop ``u(t) = -K x(t - tau)`` of one axis, ``x1' = x2``,
    ``x2' = theta1 u + theta2 x2``: its loop gain broken at the input is
    ``L(s) = theta1 (K2 s + K1) / (s (s - theta2))``, which crosses ``|L(j w)| = 1`` once; the
    delay margin is the phase margin over that crossover frequency.

    This is the loop without the predictor (continuous time; the sampled loop's boundary is
    about half a sample shorter, see :mod:`npcs.analysis`); the bias theta3 does not enter.
    Tested against python-control's ``margin``.
    """
    k1, k2 = (float(v) for v in np.ravel(gain))
    t1, t2 = float(theta[0]), float(theta[1])
    # |L(j w)| = 1  <=>  w^4 + (t2^2 - t1^2 k2^2) w^2 - t1^2 k1^2 = 0
    b = t2 * t2 - t1 * t1 * k2 * k2
    w2 = 0.5 * (-b + np.sqrt(b * b + 4.0 * t1 * t1 * k1 * k1))
    wc = float(np.sqrt(w2))
    # phase margin = pi + arg L(j wc) = pi/2 + atan2(k2 wc, k1) - atan2(wc, -t2)
    phase_margin = 0.5 * np.pi + float(np.arctan2(k2 * wc, k1)) - float(np.arctan2(wc, -t2))
    return DelayMargin(phase_margin / wc, phase_margin, wc)


def delay_margin_s(gain: ArrayLike, theta: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> float:
    """Largest round-trip delay [s] the plain loop ``u(t) = -K x(t - tau)`` of one axis
    tolerates (:func:`axis_delay_margin`'s ``delay_s``)."""
    return axis_delay_margin(gain, theta).delay_s


def frozen_delay_margin_s(gain: ArrayLike, theta: ArrayLike) -> float:
    """The smallest :func:`delay_margin_s` over the parameter values in ``theta`` (rows of
    theta1, theta2, theta3): the delay margin of a loop whose parameters drift, taken
    parameter by parameter as if each were frozen (an approximation for slow drift)."""
    rows = np.unique(np.round(np.atleast_2d(np.asarray(theta, dtype=float))[:, :2], 12), axis=0)
    return min(delay_margin_s(gain, (float(a), float(b), 0.0)) for a, b in rows)


@dataclass(frozen=True)
class DiscreteLQR:
    """A discrete LQR design on the ZOH-sampled plant with exactly sampled weights.

    Attributes
    ----------
    gain : ndarray, shape (n_inputs, n_states)
        ``K`` of ``u[k] = -K x[k]``.
    riccati : ndarray, shape (n_states, n_states)
        ``S`` of the cost to go ``x' S x`` (the DARE solution).
    poles : ndarray, shape (n_states,), complex
        Eigenvalues of ``Phi - Gamma K`` (inside the unit circle).
    phi, gamma : ndarray, shapes (n, n) and (n, n_inputs)
        The ZOH-discretised plant ``x+ = Phi x + Gamma u``.
    qd, rd, nd : ndarray, shapes (n, n), (m, m), (n, m)
        The sampled stage cost ``x' Qd x + 2 x' Nd u + u' Rd u`` of one tick.
    """

    gain: NDArray[np.float64]
    riccati: NDArray[np.float64]
    poles: NDArray[np.complex128]
    phi: NDArray[np.float64]
    gamma: NDArray[np.float64]
    qd: NDArray[np.float64]
    rd: NDArray[np.float64]
    nd: NDArray[np.float64]


def sampled_weights(
    a: ArrayLike, b: ArrayLike, q: ArrayLike, r: ArrayLike, dt: float
) -> tuple[NDArray[np.float64], ...]:
    """The plant and the cost of one tick with the input held (zero-order hold), exactly.

    Over one tick of length ``dt`` with ``u`` held, the continuous cost integrates to
    ``x' Qd x + 2 x' Nd u + u' Rd u``, found with Van Loan's block exponential of the plant
    extended by the held input.

    Returns
    -------
    phi, gamma, qd, rd, nd : ndarray
        Shapes (n, n), (n, m), (n, n), (m, m), (n, m).
    """
    a_ = np.atleast_2d(np.asarray(a, dtype=float))
    b_ = np.asarray(b, dtype=float)
    if b_.ndim == 1:
        b_ = b_[:, None]
    n, m = b_.shape
    ext = np.zeros((n + m, n + m))
    ext[:n, :n] = a_
    ext[:n, n:] = b_
    w = np.zeros((n + m, n + m))
    w[:n, :n] = np.atleast_2d(np.asarray(q, dtype=float))
    w[n:, n:] = np.atleast_2d(np.asarray(r, dtype=float))
    big = np.zeros((2 * (n + m), 2 * (n + m)))
    big[: n + m, : n + m] = -ext.T
    big[: n + m, n + m :] = w
    big[n + m :, n + m :] = ext
    import scipy.linalg

    e = scipy.linalg.expm(big * dt)
    f22 = e[n + m :, n + m :]
    cost = f22.T @ e[: n + m, n + m :]
    cost = 0.5 * (cost + cost.T)
    return f22[:n, :n], f22[:n, n:], cost[:n, :n], cost[n:, n:], cost[:n, n:]


def discrete_lqr(a: ArrayLike, b: ArrayLike, q: ArrayLike, r: ArrayLike, dt: float) -> DiscreteLQR:
    """Discrete LQR of ``x' = Ax + Bu`` sampled at ``dt``, minimising the continuous cost
    ``integral of x'Qx + u'Ru`` exactly over piecewise-constant inputs.

    As ``dt -> 0`` the gain tends to :func:`lqr_gain`'s; at the paper's T = 8 ms it differs
    from it by about 1 %.
    """
    return dlqr(*sampled_weights(a, b, q, r, dt))


def dlqr(phi: ArrayLike, gamma: ArrayLike, qd: ArrayLike, rd: ArrayLike, nd: ArrayLike) -> DiscreteLQR:
    """Discrete LQR of ``x+ = Phi x + Gamma u`` with the stage cost ``x'Qd x + 2x'Nd u + u'Rd u``."""
    phi_ = np.atleast_2d(np.asarray(phi, dtype=float))
    gamma_ = np.asarray(gamma, dtype=float).reshape(phi_.shape[0], -1)
    qd_ = np.atleast_2d(np.asarray(qd, dtype=float))
    rd_ = np.atleast_2d(np.asarray(rd, dtype=float))
    nd_ = np.asarray(nd, dtype=float).reshape(gamma_.shape)
    import scipy.linalg

    s = scipy.linalg.solve_discrete_are(phi_, gamma_, qd_, rd_, s=nd_)
    gain = np.linalg.solve(rd_ + gamma_.T @ s @ gamma_, gamma_.T @ s @ phi_ + nd_.T)
    poles = np.linalg.eigvals(phi_ - gamma_ @ gain)
    return DiscreteLQR(gain, s, poles, phi_, gamma_, qd_, rd_, nd_)


def axis_discrete_lqr(
    q: tuple[float, float], r: float, dt: float, theta: tuple[float, float, float] = (1.0, 0.0, 0.0)
) -> DiscreteLQR:
    """:func:`discrete_lqr` of one axis ``x1' = x2, x2' = theta1 u + theta2 x2`` (no bias)."""
    a = [[0.0, 1.0], [0.0, theta[1]]]
    b = [0.0, theta[0]]
    return discrete_lqr(a, b, np.diag(q), [[r]], dt)
