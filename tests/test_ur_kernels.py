"""The UR arm's compiled linear algebra against LAPACK (numpy.linalg).

The arm's tick is compiled without LAPACK (quick to compile); its three small routines must
agree with numpy's on the 6 x 6 matrices of the arm: random ones, ill-conditioned ones and
singular ones.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("numba")
kernels = pytest.importorskip("npcs.plants.kernels")


def _matrices(n: int = 200, seed: int = 0):
    rng = np.random.default_rng(seed)
    for k in range(n):
        a = rng.normal(size=(6, 6))
        if k % 4 == 1:  # ill-conditioned: singular values down to 1e-9
            u, _, vt = np.linalg.svd(a)
            a = u @ np.diag(np.logspace(0, -9, 6)) @ vt
        elif k % 4 == 2:  # exactly rank-deficient
            a[:, 5] = a[:, 0] - 2 * a[:, 3]
        yield a


def test_smallest_singular_value_is_lapacks():
    for a in _matrices():
        want = np.linalg.svd(a, compute_uv=False)[-1]
        got = kernels.smallest_singular_value(a.copy())
        assert got == pytest.approx(want, rel=1e-8, abs=1e-12 * np.linalg.norm(a, 2))


def test_singular_value_below_proves_the_bound_or_gives_the_value():
    for eps in (1e-3, 0.05, 0.3):
        for a in _matrices(seed=1):
            smin = np.linalg.svd(a, compute_uv=False)[-1]
            got = kernels.singular_value_below(a.copy(), eps)
            if smin > eps * (1 + 1e-9):
                assert got == math.inf or got == pytest.approx(smin, rel=1e-8)
            else:  # at or below eps the value itself comes back
                assert got == pytest.approx(smin, rel=1e-8, abs=1e-12 * np.linalg.norm(a, 2))


def test_solve_linear_is_lapacks():
    rng = np.random.default_rng(2)
    for k in range(200):
        a = rng.normal(size=(6, 6)) + (6 * np.eye(6) if k % 2 else 0)
        b = rng.normal(size=6)
        out = np.empty(6)
        kernels.solve_linear(a.copy(), b.copy(), out)
        want = np.linalg.solve(a, b)
        residual = np.linalg.norm(a @ out - b) / (
            np.linalg.norm(a, 2) * np.linalg.norm(out) + np.linalg.norm(b)
        )
        assert residual < 1e-13
        assert out == pytest.approx(want, rel=1e-9 * np.linalg.cond(a), abs=1e-12)
