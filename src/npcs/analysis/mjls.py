"""Stationary moments of the lifted loop as a Markov jump linear system.

The network is a Markov chain of modes (a single mode for independent losses; the joint
Gilbert-Elliott states otherwise). In mode ``i`` a step is one of several branches
(:class:`~npcs.analysis.lifted.Branch`), each a matrix on ``xi = [z | n | w]``; the noise is
white, the reference ``w`` a rotation of uniform phase. With ``S_i = E[z z' 1{mode = i}]``,
``C_i = E[z w' 1{mode = i}]``, ``pi`` the stationary distribution and ``P`` the transition
matrix (row: from), the stationary moments solve

    C_j = sum_i P_ij  E_i[A] [C_i; 0; pi_i Sw] Rot'
    S_j = sum_i P_ij  E_i[A X_i A'],   X_i = [[S_i, 0, C_i], [0, pi_i W, 0], [C_i', 0, pi_i Sw]]

where ``E_i`` averages the branches of mode ``i``. The first is a small dense linear system;
the second is ``(I - T) S = F`` with ``T`` positive, solved by GMRES. The loop is mean-square
stable when the spectral radius of ``T`` (restricted to the networked loop, the ideal being
stable by design) is below one; ARPACK finds it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse.linalg
from numpy.typing import NDArray

from .lifted import Branch, LiftedLoop

__all__ = ["NetworkModes", "Moments", "stationary_moments", "ms_spectral_radius"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class NetworkModes:
    """A Markov chain of network modes, each with its branches (probabilities summing to 1)."""

    transition: FloatArray
    stationary: FloatArray
    branches: tuple[tuple[Branch, ...], ...]

    @property
    def n_modes(self) -> int:
        return len(self.branches)


@dataclass(frozen=True)
class Moments:
    """Stationary moments of the lifted state: total ``E[z z']``, ``E[z w']`` and ``E[u u']``
    (the input the plant applies; ``u2`` its trace), and how the solve went."""

    s: FloatArray
    c: FloatArray
    uu: FloatArray
    iterations: int
    residual: float
    ms_stable: bool

    @property
    def u2(self) -> float:
        return float(np.trace(self.uu))


def _blocks(rows: np.ndarray, cols: np.ndarray) -> list[tuple[slice, slice]]:
    """Unit rows ``rows[i]`` taking column ``cols[i]``, as runs where both go up by one: the
    (output rows, input columns) slice pairs of a block copy."""
    out: list[tuple[slice, slice]] = []
    start = 0
    for i in range(1, rows.size + 1):
        if i == rows.size or rows[i] != rows[i - 1] + 1 or cols[i] != cols[i - 1] + 1:
            out.append(
                (slice(int(rows[start]), int(rows[i - 1]) + 1), slice(int(cols[start]), int(cols[i - 1]) + 1))
            )
            start = i
    return out


class _Sandwich:
    """``M X M'`` for a matrix whose rows are mostly unit rows (the lifted step's identities and
    shifts): those are copied, in a few blocks (runs of consecutive rows taking consecutive
    columns), and only the dense rows are multiplied (their runs of consecutive rows written
    as blocks too)."""

    def __init__(self, m: FloatArray) -> None:
        nz = m != 0.0
        count = nz.sum(axis=1)
        unit = (count == 1) & (np.abs(m).max(axis=1) == 1.0) & (m.max(axis=1) == 1.0)
        self.rows = m.shape[0]
        rows = np.nonzero(unit)[0]
        cols = np.argmax(nz[rows], axis=1) if rows.size else np.zeros(0, dtype=int)
        self.blocks = _blocks(rows, cols)
        dense = np.nonzero(~unit & (count > 0))[0]
        self.dense_count = dense.size
        # the dense rows' runs: (output rows, their positions in dense_rows)
        self.dense_runs = _blocks(dense, np.arange(dense.size))
        self.dense_rows = np.ascontiguousarray(m[dense])

    def apply(self, x: FloatArray) -> FloatArray:
        out = np.zeros((self.rows, self.rows))
        for ra, ca in self.blocks:
            for rb, cb in self.blocks:
                out[ra, rb] = x[ca, cb]
        if self.dense_count:
            dx = self.dense_rows @ x
            xd = x @ self.dense_rows.T
            dxd = dx @ self.dense_rows.T
            for ra, pa in self.dense_runs:
                for rb, cb in self.blocks:
                    out[ra, rb] = dx[pa, cb]
                    out[rb, ra] = xd[cb, pa]
                for rb, pb in self.dense_runs:
                    out[ra, rb] = dxd[pa, pb]
        return out


def _sandwich_of(loop: LiftedLoop, key: object, m: FloatArray) -> _Sandwich:
    """The sandwich of the loop's matrix ``m`` (named by ``key``), built once per loop: the
    points that share a loop share its matrices, and so their sandwiches."""
    got = loop.derived.get(("sandwich", key))
    if not isinstance(got, _Sandwich):
        got = loop.derived[("sandwich", key)] = _Sandwich(m)
    return got


class _Groups:
    """A mode's branches grouped by RTT estimate (branches with the same estimate share the
    answer and differ only in when it arrives: their ``keep`` vectors average)."""

    def __init__(self, loop: LiftedLoop, branches: tuple[Branch, ...]) -> None:
        acc: dict[int | None, tuple[float, FloatArray]] = {}
        for b in branches:
            if b.probability <= 0.0:
                continue
            p0, k0 = acc.get(b.rtt_estimate, (0.0, np.zeros(loop.L)))
            acc[b.rtt_estimate] = (p0 + b.probability, k0 + b.probability * b.keep)
        self.items = [(est, p, keep / p, loop.pre(est)) for est, (p, keep) in acc.items()]
        self.loop = loop
        self.pre_z = [_sandwich_of(loop, ("pre", est), pre[:, : loop.n]) for est, _, _, pre in self.items]
        self.post = _sandwich_of(loop, "post", loop.post)
        self.mean = sum(
            (p * loop.step_from(keep, pre) for _, p, keep, pre in self.items),
            np.zeros((loop.n, loop.nb)),
        )

    def second(self, x: FloatArray, z_only: bool = False) -> FloatArray:
        """E[A X A'] (n x n) over the branches, for a moment ``x`` (nb x nb) of xi
        (``z_only``: ``x`` is an n x n moment of z alone)."""
        loop = self.loop
        out = np.zeros((loop.n, loop.n))
        for (_, p, keep, pre), pz in zip(self.items, self.pre_z, strict=True):
            y = pz.apply(x) if z_only else pre @ x @ pre.T
            out += p * self.post.apply(loop.mix_second(y, keep))
        return out

    def u_second(self, x: FloatArray) -> FloatArray:
        """E[u u'] of the applied input (the register's head after the answer)."""
        loop = self.loop
        k, nu = loop.kdim, loop.nu
        total = np.zeros((nu, nu))
        for _, p, keep, pre in self.items:
            y = pre @ x @ pre.T
            total += p * loop.mix_second(y, keep)[k : k + nu, k : k + nu]
        return total


def _augment(
    loop: LiftedLoop, s: FloatArray, c: FloatArray, weight: float, w: FloatArray, sw: FloatArray
) -> FloatArray:
    n, ny = loop.n, loop.ny
    x = np.zeros((loop.nb, loop.nb))
    x[:n, :n] = s
    x[:n, n + ny :] = c
    x[n + ny :, :n] = c.T
    x[n : n + ny, n : n + ny] = weight * w
    x[n + ny :, n + ny :] = weight * sw
    return x


def _mix(p: FloatArray, parts: list[FloatArray], j: int) -> FloatArray:
    """``sum_i P_ij parts[i]``."""
    out = np.zeros_like(parts[0])
    for i, part in enumerate(parts):
        if p[i, j] != 0.0:
            out += p[i, j] * part
    return out


class _Stein:
    """``X = A X A' + R`` for a stable ``A`` by doubling: the sum of ``A^k R A'^k`` over
    ``k < 2^levels`` (a preconditioner: the solve's accuracy is GMRES's)."""

    def __init__(self, a: FloatArray, levels: int = 9) -> None:
        self.powers = [a]
        for _ in range(levels - 1):
            self.powers.append(self.powers[-1] @ self.powers[-1])

    def solve(self, r: FloatArray) -> FloatArray:
        y = r
        for p in self.powers:
            y = y + p @ y @ p.T
        return y


def stationary_moments(
    loop: LiftedLoop, modes: NetworkModes, *, tol: float = 1e-9, maxiter: int = 10
) -> Moments:
    """Solve ``(I - T) S = I`` for the mean-square test (a positive definite solution exists
    exactly when the spectral radius of ``T`` is below one) and, for a stable loop, the
    stationary moment equations above."""
    spec = loop.spec
    n, nm = loop.n, modes.n_modes
    w, sw, rot = spec.noise_moment(), spec.reference_moment(), spec.rotation()
    groups = [_Groups(loop, b) for b in modes.branches]
    p, pi = modes.transition, modes.stationary
    # C: vec(C_j) = sum_i P_ij (Rot kron Abar_i[:, :n]) vec(C_i) + sum_i P_ij pi_i vec(Abar_i[:, w] Sw Rot')
    iw = loop.iw
    a_zz = [g.mean[:, :n] for g in groups]
    big = np.eye(nm * n * 2)
    rhs = np.zeros(nm * n * 2)
    for j in range(nm):
        for i in range(nm):
            if p[i, j] == 0.0:
                continue
            big[j * 2 * n : (j + 1) * 2 * n, i * 2 * n : (i + 1) * 2 * n] -= p[i, j] * np.kron(rot, a_zz[i])
            rhs[j * 2 * n : (j + 1) * 2 * n] += (
                p[i, j] * pi[i] * (groups[i].mean[:, iw : iw + 2] @ sw @ rot.T).ravel(order="F")
            )
    cvec = scipy.linalg.solve(big, rhs)
    cs = [cvec[j * 2 * n : (j + 1) * 2 * n].reshape((n, 2), order="F") for j in range(nm)]
    zero_c, zero_s = np.zeros((n, 2)), np.zeros((n, n))
    zero_n, zero_w = np.zeros((loop.ny, loop.ny)), np.zeros((2, 2))

    def forcing(noise: bool, reference: bool) -> FloatArray:
        parts = [
            groups[i].second(
                _augment(
                    loop,
                    zero_s,
                    cs[i] if reference else zero_c,
                    pi[i],
                    w if noise else zero_n,
                    sw if reference else zero_w,
                )
            )
            for i in range(nm)
        ]
        return np.concatenate([_mix(p, parts, j).ravel() for j in range(nm)])

    solver = _Solver(loop, groups, modes, tol, maxiter)
    keep = loop.networked_index
    ms_stable = _certified_stable(solver, keep)
    if not ms_stable:  # no proof from the rough solve: the probe solved to its tolerance decides
        probe = np.concatenate([pi[j] * np.eye(n).ravel() for j in range(nm)])
        try:
            # only the sign of its smallest eigenvalue matters: a looser tolerance
            s_probe = solver.solve(probe, tol=max(tol, 1e-6)).sum(axis=0)
            ms_stable = bool(np.linalg.eigvalsh(s_probe[np.ix_(keep, keep)])[0] > 0.0)
        except ArithmeticError:
            ms_stable = False
    if not ms_stable:  # no stationary moments to solve for
        zero = np.zeros((n, n))
        return Moments(
            zero, np.sum(cs, axis=0), np.zeros((loop.nu, loop.nu)), solver.count, solver.residual, False
        )
    # the noise's and the reference's parts in one solve, a decade tighter: the reference's
    # part is the larger, and the noise's (the RSS of a loop that tracks as its ideal) must
    # still be resolved far below it
    ss = solver.solve(forcing(True, True), tol=0.1 * tol)
    uu = sum(
        (groups[i].u_second(_augment(loop, ss[i], cs[i], pi[i], w, sw)) for i in range(nm)),
        np.zeros((loop.nu, loop.nu)),
    )
    return Moments(ss.sum(axis=0), np.sum(cs, axis=0), uu, solver.count, solver.residual, ms_stable)


# The rough solve behind a stability certificate: relative residual of GMRES, and the margin
# (relative to the largest entry of X) that the smallest eigenvalues must clear, far above
# the rounding of one application of T.
CERTIFICATE_TOL = 0.1
CERTIFICATE_MARGIN = 1e-9


def _certified_stable(solver: _Solver, keep: NDArray[np.intp]) -> bool:
    """Whether a rough solve of the probe proves the networked loop mean-square stable.

    For the positive operator ``T`` (on the networked states, which do not depend on the
    error to the ideal), stacked matrices ``X_j > 0`` with ``X_j - T(X)_j > 0`` in every mode
    prove its spectral radius below one (Lyapunov's theorem for Markov jump linear systems):
    ``T(X) <= (1 - eps) X`` follows, and so ``T^k(Y) -> 0`` for every ``Y``. Any ``X`` will do,
    so a few GMRES iterations suffice where the loop is comfortably stable, and the check is
    one application of ``T``. False means no proof, not instability. The right-hand side is
    the identity in every mode (not weighted by how often a mode occurs): a rare mode's part
    of the residual then stays as small, relative to its own, as a frequent one's.
    """
    n, nm = solver.loop.n, solver.modes.n_modes
    try:
        x = solver.solve(np.tile(np.eye(n).ravel(), nm), tol=CERTIFICATE_TOL)
    except ArithmeticError:
        return False
    r = solver.image  # (I - T) X
    ix = np.ix_(keep, keep)
    for j in range(x.shape[0]):
        y = x[j][ix]
        d = r[j][ix]
        margin = CERTIFICATE_MARGIN * float(np.abs(y).max())
        if not np.linalg.eigvalsh(y)[0] > margin:
            return False
        if not np.linalg.eigvalsh(0.5 * (d + d.T))[0] > margin:
            return False
    return True


class _LastAnswer:
    """A linear map that answers an input equal to its last one from memory: scipy's GMRES
    applies the preconditioner to the right-hand side twice, and the operator to its answer
    once more than its own residual check needs. Each call returns an array of its own (GMRES
    works in place on what it gets)."""

    def __init__(self, f: Callable[[FloatArray], FloatArray]) -> None:
        self.f = f
        self.last_in: FloatArray | None = None
        self.last_out = np.zeros(0)

    def __call__(self, vec: FloatArray) -> FloatArray:
        vec = np.asarray(vec).ravel()
        if self.last_in is None or not np.array_equal(vec, self.last_in):
            self.last_in, self.last_out = vec.copy(), self.f(vec)
        return self.last_out.copy()


class _Solver:
    """GMRES on ``(I - T) S = F`` (stacked by mode), preconditioned by the Stein solve of the
    mean loop. ``count`` is the number of applications of ``T`` made so far."""

    def __init__(
        self, loop: LiftedLoop, groups: list[_Groups], modes: NetworkModes, tol: float, maxiter: int
    ) -> None:
        self.loop, self.groups, self.modes = loop, groups, modes
        self.tol, self.maxiter = tol, maxiter
        self.count = 0
        self.residual = 0.0
        self.image = np.zeros(0)  # (I - T) X for the last solve's X
        n, nm = loop.n, modes.n_modes
        pi = modes.stationary
        abar = sum(pi[i] * g.mean[:, :n] for i, g in enumerate(groups))
        self.stein = _Stein(np.asarray(abar))
        # for a chain of modes: the doubling of sum_k (P' kron L)^k with L(X) = Abar X Abar'
        self.chain_powers: list[FloatArray] = [np.asarray(modes.transition)]
        for _ in range(len(self.stein.powers) - 1):
            self.chain_powers.append(self.chain_powers[-1] @ self.chain_powers[-1])
        size = nm * n * n
        self.apply = _LastAnswer(self._matvec)
        self.op = scipy.sparse.linalg.LinearOperator((size, size), matvec=self.apply, dtype=float)
        self.pre = scipy.sparse.linalg.LinearOperator(
            (size, size), matvec=_LastAnswer(self._precondition), dtype=float
        )

    def _matvec(self, vec: FloatArray) -> FloatArray:
        self.count += 1
        n, nm = self.loop.n, self.modes.n_modes
        p = self.modes.transition
        ss = np.asarray(vec).reshape(nm, n, n)
        outs = [self.groups[i].second(ss[i], z_only=True) for i in range(nm)]
        t = np.concatenate([_mix(p, outs, j).ravel() for j in range(nm)])
        return np.asarray(vec).ravel() - t

    def _precondition(self, vec: FloatArray) -> FloatArray:
        # the exact inverse of (I - T0), T0(S)_j = sum_i P_ij Abar S_i Abar': the modes' chain
        # with the mean loop, by doubling (one mode: the Stein solve)
        n, nm = self.loop.n, self.modes.n_modes
        if nm == 1:
            return np.asarray(self.stein.solve(np.asarray(vec).reshape(n, n)).ravel())
        y = np.asarray(vec).reshape(nm, n, n).copy()
        for a, q in zip(self.stein.powers, self.chain_powers, strict=True):
            z = np.matmul(np.matmul(a, y), a.T)
            y = y + np.einsum("ij,inm->jnm", q, z)
        return np.asarray(y.ravel())

    def solve(self, f: FloatArray, tol: float | None = None) -> FloatArray:
        """``S`` (modes x n x n, symmetric); ``image`` is then ``(I - T) S``."""
        n, nm = self.loop.n, self.modes.n_modes
        tol = self.tol if tol is None else tol
        scale = float(np.linalg.norm(f))
        if scale == 0.0:
            self.image = np.zeros((nm, n, n))
            return np.zeros((nm, n, n))
        sol, info = scipy.sparse.linalg.gmres(
            self.op, f / scale, rtol=tol, atol=0.0, restart=60, maxiter=self.maxiter, M=self.pre
        )
        image = self.apply(sol)  # GMRES's own last product, from memory
        resid = float(np.linalg.norm(image - f / scale))
        self.residual = max(self.residual, resid)
        if info != 0 or not np.isfinite(resid) or resid > 1e3 * tol:
            raise ArithmeticError(f"the moment equations did not converge (residual {resid:.2g})")
        # T commutes with the transpose: the symmetric part's image is the image's
        self.image = _symmetric(image.reshape(nm, n, n) * scale)
        return _symmetric(sol.reshape(nm, n, n) * scale)


def _symmetric(ss: FloatArray) -> FloatArray:
    return np.asarray(0.5 * (ss + np.transpose(ss, (0, 2, 1))))


def ms_spectral_radius(loop: LiftedLoop, modes: NetworkModes, *, tol: float = 1e-10) -> float:
    """Spectral radius of the second-moment operator of the networked loop (the ideal left
    out): below one exactly when the loop is mean-square stable."""
    n, nm = loop.n, modes.n_modes
    keep = loop.networked_index
    m = keep.size
    groups = [_Groups(loop, b) for b in modes.branches]
    p = modes.transition
    w, zero_w = np.zeros((loop.ny, loop.ny)), np.zeros((2, 2))

    def matvec(vec: FloatArray) -> FloatArray:
        ss = np.asarray(vec).reshape(nm, m, m)
        outs = []
        for i in range(nm):
            full = np.zeros((n, n))
            full[np.ix_(keep, keep)] = ss[i]
            outs.append(
                groups[i].second(_augment(loop, full, np.zeros((n, 2)), 0.0, w, zero_w))[np.ix_(keep, keep)]
            )
        return np.concatenate([_mix(p, outs, j).ravel() for j in range(nm)])

    size = nm * m * m
    op = scipy.sparse.linalg.LinearOperator((size, size), matvec=matvec, dtype=float)
    v0 = np.tile(np.eye(m).ravel(), nm)
    # a few Ritz values (one alone converges poorly on this non-normal operator)
    vals = scipy.sparse.linalg.eigs(op, k=3, which="LM", v0=v0, tol=tol, return_eigenvectors=False)
    return float(np.max(np.abs(vals)))
