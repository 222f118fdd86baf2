"""The continuous loop's delay margin: phase margin over crossover frequency.

For state feedback ``u = -K x`` on ``x' = A x + B u`` the loop broken at the input is
``L(s) = K (sI - A)^{-1} B``; a delay ``tau`` in the loop multiplies it by ``exp(-s tau)``,
which turns the phase at each gain crossover ``|L(j w)| = 1`` by ``-w tau``. The smallest
``tau`` that brings a crossover's phase to -180 degrees is the delay margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike

__all__ = ["DelayMargin", "delay_margin"]


@dataclass(frozen=True)
class DelayMargin:
    """Delay margin [s], phase margin [rad] and crossover frequency [rad/s]."""

    delay_s: float
    phase_rad: float
    crossover_rad_s: float


def delay_margin(a: ArrayLike, b: ArrayLike, k: ArrayLike) -> DelayMargin:
    """The delay margin of ``L(s) = K (sI - A)^{-1} B`` (single input)."""
    a_ = np.atleast_2d(np.asarray(a, dtype=float))
    b_ = np.asarray(b, dtype=float).reshape(-1, 1)
    k_ = np.asarray(k, dtype=float).reshape(1, -1)
    num, den = scipy.signal.ss2tf(a_, b_, k_, np.zeros((1, 1)))
    num = np.trim_zeros(np.atleast_1d(np.squeeze(num)), "f")
    den = np.atleast_1d(np.squeeze(den))
    # |N(jw)|^2 - |D(jw)|^2 as a polynomial in w (coefficients highest first)
    gap = np.polysub(_magnitude_squared(num), _magnitude_squared(den))
    roots = np.roots(np.trim_zeros(gap, "f"))
    crossings = sorted(
        float(r.real) for r in roots if abs(r.imag) <= 1e-9 * max(1.0, abs(r)) and r.real > 0.0
    )
    best = DelayMargin(math.inf, math.inf, math.nan)
    for w in crossings:
        lj = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
        pm = (math.pi + float(np.angle(lj))) % (2.0 * math.pi)
        tau = pm / w
        if tau < best.delay_s:
            best = DelayMargin(tau, pm, w)
    return best


def _magnitude_squared(p: np.ndarray) -> np.ndarray:
    """Coefficients of |p(j w)|^2 = p(j w) p(-j w) in w."""
    deg = p.size - 1
    pj = np.array([c * (1j) ** (deg - i) for i, c in enumerate(p)])
    return np.real(np.polymul(pj, np.conj(pj)))
