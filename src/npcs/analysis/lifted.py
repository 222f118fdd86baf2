"""The networked loop of a linear plant as a lifted linear system, one plant tick per step.

With constant parameters, the exact model, no clamp and no estimator, every rule of the loop
(``docs/design.md``) is linear in the plant's state, the sensor noise and the reference; only
*which* packets arrive, and when, is random. At the start of step ``m`` (plant tick ``m``) the
lifted state is::

    z = [ x (nx) | e (nx) | V[0 .. L-1] | R[0 .. L-1] ]        e = x_ideal - x

(the axis: nx = 2 and one input; an lti plant: its n states and m inputs per register tick).

``V[i]`` is the controller's timeline: the input it believes the plant holds at tick ``m + i``
(each packet's values from its predicted arrival on, the last value held past the newest
window). ``R[i]`` is the input the compensator will apply at tick ``m + i`` given every
packet answering states before ``m`` (newest packet wins, its window, then its last value
held). One step, with the state packet of tick ``m``:

1. the controller answers it (unless it is lost or overtaken) with a window computed from
   ``y = x + n``, its timeline ``V`` and the reference; the timeline takes the window's values
   from the predicted arrival ``a`` on;
2. if the answer reaches the plant, after ``d`` ticks, it overrides ``R`` from ``max(d, s)``
   on (``s`` the window's start; an early packet leaves the ticks before ``s`` to the packet
   it replaced);
3. the plant applies ``R[0]``; the ideal loop applies the law to ``x_ideal`` and the noise
   (kept as the error ``e`` to it, so the RSS is a quadratic form of a moment, not a
   difference); both registers move one tick (the last entry held).

Each of these is a matrix on ``xi = [z | n (ny) | w (2)]``, where the reference is the output
of a rotation ``w' = Rot w`` (the axis: ``r = (w1, omega w2)``; an lti plant: ``r = w1`` on
its first output). The step's matrices are built here;
:mod:`npcs.analysis.mjls` takes their expectations over the network's randomness.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

__all__ = ["LoopSpec", "LoopMatrices", "LiftedLoop", "Branch"]

FloatArray = NDArray[np.float64]

Mode = Literal["predictor", "paper", "delayed_lqr"]


Matrix = tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class LoopSpec:
    """The loop's constants: plant, law, controller mode, window, noise and reference.

    The plant is the double integrator with ``gain = (k1, k2)`` unless ``plant_a`` is given:
    then it is the lti plant ``(plant_a, plant_b, plant_c)`` (:mod:`npcs.lti`) with ``gain``
    its K (m x n) row by row. Every field is a number or a tuple, so a spec is a cache key.
    """

    dt: float
    gain: tuple[float, ...]
    mode: Mode = "predictor"
    use_old_control: bool = True
    horizon: int = 100
    width: int = 16
    noise_std: tuple[float, ...] = (1e-3, 1e-3)
    amplitude: float = 0.1
    frequency_hz: float = 0.2
    plant_a: Matrix | None = None
    plant_b: Matrix | None = None
    plant_c: Matrix | None = None

    @property
    def omega(self) -> float:
        return 2.0 * math.pi * self.frequency_hz

    @property
    def half(self) -> int:
        return self.width // 2

    def arrival_offset(self, rtt_estimate: int) -> int:
        """The predicted arrival ``a - m`` for an RTT estimate, capped by the horizon."""
        return min(int(rtt_estimate), self.horizon - self.width + self.half)

    def window_start(self, rtt_estimate: int) -> int:
        return max(self.arrival_offset(rtt_estimate) - self.half, 0)

    def matrices(self) -> LoopMatrices:
        """The plant's sampled model and the law in matrix form."""
        return _matrices(self)

    def plant(self) -> tuple[FloatArray, FloatArray]:
        """Exact ZOH model: Phi (n, n), Gamma (n, m)."""
        mx = self.matrices()
        return mx.phi, mx.gamma

    def rotation(self) -> FloatArray:
        """``w' = Rot w`` with ``w = A (sin wt, cos wt)``."""
        c, s = math.cos(self.omega * self.dt), math.sin(self.omega * self.dt)
        return np.array([[c, s], [-s, c]])

    def reference_moment(self) -> FloatArray:
        """``E[w w']`` over a uniform phase."""
        return 0.5 * self.amplitude**2 * np.eye(2)

    def noise_moment(self) -> FloatArray:
        return np.diag(np.square(np.asarray(self.noise_std, dtype=float)))


@dataclass(frozen=True)
class LoopMatrices:
    """The loop in matrix form: ``x+ = phi x + gamma u``; the controller's state from the
    measurement ``x_hat = x + noise_map n``; the law ``u = -K (x_hat - ref_state w_j) +
    ref_input w_j`` with ``w_j`` the reference's rotation state ``j`` ticks ahead; the RSS
    ``e' rss_weight e`` of the error ``e`` to the ideal."""

    phi: FloatArray
    gamma: FloatArray
    k: FloatArray
    noise_map: FloatArray
    ref_state: FloatArray
    ref_input: FloatArray
    rss_weight: FloatArray

    @property
    def nx(self) -> int:
        return int(self.phi.shape[0])

    @property
    def nu(self) -> int:
        return int(self.gamma.shape[1])

    @property
    def ny(self) -> int:
        return int(self.noise_map.shape[1])


@functools.lru_cache(maxsize=64)
def _matrices(spec: LoopSpec) -> LoopMatrices:
    sine = np.array([[1.0, 0.0]])  # r = w1
    if spec.plant_a is None:
        t = spec.dt
        return LoopMatrices(
            phi=np.array([[1.0, t], [0.0, 1.0]]),
            gamma=np.array([[0.5 * t * t], [t]]),
            k=np.asarray(spec.gain, dtype=float).reshape(1, 2),
            noise_map=np.eye(2),
            ref_state=np.array([[1.0, 0.0], [0.0, spec.omega]]),  # (r, r')
            ref_input=np.zeros((1, 2)),
            rss_weight=np.diag([1.0, 0.0]),
        )
    from ..lti import LtiModel

    mdl = LtiModel.build(spec.plant_a, spec.plant_b, spec.plant_c, spec.dt)
    return LoopMatrices(
        phi=mdl.phi,
        gamma=mdl.gamma,
        k=np.asarray(spec.gain, dtype=float).reshape(mdl.m, mdl.n),
        noise_map=mdl.c_pinv,
        ref_state=mdl.state_ref[:, None] @ sine,
        ref_input=mdl.input_ref[:, None] @ sine,
        rss_weight=mdl.c.T @ mdl.c,
    )


@dataclass(frozen=True)
class Branch:
    """One way a step can go: the state packet answered with RTT estimate ``rtt_estimate``
    (None: not answered) and the answer's arrival offset distributed as ``keep`` says:
    ``keep[i]`` is the probability that ``R[i]`` keeps its value (1: the answer did not
    arrive, or arrives after tick ``m + i``)."""

    probability: float
    rtt_estimate: int | None
    keep: FloatArray


class LiftedLoop:
    """Matrices of the lifted loop for registers of ``length`` ticks.

    ``length`` must exceed every RTT the step sees and cover every window
    (:meth:`needed_length`). With ``nx`` states, ``nu`` inputs and ``ny`` measured values,
    ``z = [x (nx) | e (nx) | V (L nu) | R (L nu)]`` (registers tick by tick, each tick's
    inputs together) and ``xi = [z | n (ny) | w (2)]``.
    """

    def __init__(self, spec: LoopSpec, length: int) -> None:
        self.spec = spec
        self.L = int(length)
        mx = spec.matrices()
        self.mx = mx
        nx, nu, ny = mx.nx, mx.nu, mx.ny
        self.nx, self.nu, self.ny = nx, nu, ny
        L = self.L
        self.n = 2 * nx + 2 * L * nu
        self.nb = self.n + ny + 2
        # indices in z (and in xi, whose first n entries are z)
        self.ix, self.ixi = 0, nx
        self.iv, self.ir = 2 * nx, 2 * nx + L * nu
        self.inoise, self.iw = self.n, self.n + ny
        self.phi, self.gamma = mx.phi, mx.gamma
        self.k = mx.k
        self.rot = spec.rotation()
        self.tick_of = np.arange(L * nu) // nu
        self._packets: dict[int, tuple[FloatArray, int]] = {}
        self._pre: dict[int | None, FloatArray] = {}
        # what other modules derive from this loop, under their own keys: it lives as long
        # as the loop (the points sharing a loop share it too)
        self.derived: dict[object, object] = {}
        self._mix_coef: dict[bytes, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
        self._post = self._post_matrix()
        import scipy.sparse

        self._post_sparse = scipy.sparse.csr_matrix(self._post)  # its rows are mostly shifts
        self._rot_pow = [np.eye(2)]

    @staticmethod
    def needed_length(spec: LoopSpec, max_rtt: int, max_estimate: int) -> int:
        cover = spec.window_start(max_estimate) + spec.width
        return max(int(max_rtt) + 1, cover + 1, spec.arrival_offset(max_estimate) + 1, 2)

    @staticmethod
    def size(spec: LoopSpec, length: int) -> int:
        """The lifted state's size for registers of ``length`` ticks."""
        mx = spec.matrices()
        return 2 * mx.nx + 2 * int(length) * mx.nu

    @property
    def networked_index(self) -> NDArray[np.intp]:
        """The entries of z without the error to the ideal: x and the registers."""
        return np.r_[0 : self.nx, 2 * self.nx : self.n]

    # ------------------------------------------------------------------ linear forms on xi
    def _w_pow(self, j: int) -> FloatArray:
        while len(self._rot_pow) <= j:
            self._rot_pow.append(self.rot @ self._rot_pow[-1])
        return self._rot_pow[j]

    def _law(self, xhat: FloatArray, j: int) -> FloatArray:
        """Rows (nu, nb): ``-K (x_hat - ref_state w_j) + ref_input w_j``."""
        mx = self.mx
        out = -(self.k @ xhat)
        out[:, self.iw : self.iw + 2] += (self.k @ mx.ref_state + mx.ref_input) @ self._w_pow(j)
        return np.asarray(out)

    def _old(self, j: int) -> FloatArray:
        """Rows (nu, nb): the timeline's inputs for tick m + j."""
        return np.eye(self.nu, self.nb, self.iv + j * self.nu)

    def packet(self, rtt_estimate: int) -> tuple[FloatArray, int]:
        """The answer to the state of tick m as values by tick (L, nu, nb): row i is what the
        compensator applies at m + i once it holds this packet (rows before the window's
        start are unused), and the predicted arrival offset ``a``."""
        got = self._packets.get(rtt_estimate)
        if got is not None:
            return got
        spec, L, nx, nu = self.spec, self.L, self.nx, self.nu
        a = spec.arrival_offset(rtt_estimate)
        s = spec.window_start(rtt_estimate)
        end = s + spec.width
        y = np.zeros((nx, self.nb))
        y[:, self.ix : self.ix + nx] = np.eye(nx)
        y[:, self.inoise : self.inoise + self.ny] = self.mx.noise_map
        vals = np.zeros((spec.width, nu, self.nb))
        if spec.mode == "predictor":
            xhat = y.copy()
            closed_from = a if spec.use_old_control else 0
            for j in range(end):
                u = self._old(j) if j < closed_from else self._law(xhat, j)
                if j >= s:
                    vals[j - s] = u
                xhat = self.phi @ xhat + self.gamma @ u
        elif spec.mode == "paper":
            for j in range(s, a):
                vals[j - s] = self._old(j) if spec.use_old_control else self._law(y, j)
            xhat = y.copy()
            for j in range(a, end):
                u = self._law(xhat, j)
                vals[j - s] = u
                xhat = self.phi @ xhat + self.gamma @ u
        else:  # delayed_lqr
            vals[:] = self._law(y, 0)
        rows: FloatArray = np.zeros((L, nu, self.nb))
        for i in range(s, L):
            rows[i] = vals[min(i - s, spec.width - 1)]
        self._packets[rtt_estimate] = (rows, a)
        return rows, a

    # ------------------------------------------------------------------ the step
    # The step runs through an intermediate vector zeta = [keep | Ro | PV] where keep =
    # [x, e, V_new, n, w] (k = 2 nx + L nu + ny + 2 entries), Ro the register before the
    # answer and PV the answer's values; the register after is Rm_i = D_i Ro_i + (1 - D_i) PV_i
    # with D_i the (random) "keeps" indicator of tick i. pre() maps xi to zeta; post() maps
    # [keep | Rm] to z'.
    @property
    def kdim(self) -> int:
        return 2 * self.nx + self.L * self.nu + self.ny + 2

    def pre(self, rtt_estimate: int | None) -> FloatArray:
        """xi -> zeta for an answer computed with ``rtt_estimate`` (None: no answer); built
        once per estimate (read-only: the same array is returned each time)."""
        got = self._pre.get(rtt_estimate)
        if got is None:
            got = self._pre[rtt_estimate] = self._pre_matrix(rtt_estimate)
            got.flags.writeable = False
        return got

    def _pre_matrix(self, rtt_estimate: int | None) -> FloatArray:
        L, k, nx, nu = self.L, self.kdim, self.nx, self.nu
        lu = L * nu
        out = np.zeros((k + 2 * lu, self.nb))
        out[0 : 2 * nx, 0 : 2 * nx] = np.eye(2 * nx)
        v = np.eye(lu, self.nb, self.iv)
        if rtt_estimate is not None:
            rows, a = self.packet(rtt_estimate)
            flat = rows.reshape(lu, self.nb)
            v[a * nu :] = flat[a * nu :]
            out[k + lu :] = flat
        out[2 * nx : 2 * nx + lu] = v
        out[2 * nx + lu : k, self.n : self.nb] = np.eye(self.ny + 2)
        out[k : k + lu] = np.eye(lu, self.nb, self.ir)
        return out

    def _post_matrix(self) -> FloatArray:
        L, k, nx, nu, ny = self.L, self.kdim, self.nx, self.nu, self.ny
        lu = L * nu
        mx = self.mx
        out = np.zeros((self.n, k + lu))
        phi, gam, kk = self.phi, self.gamma, self.k
        # plant: x' = Phi x + Gamma Rm[0]
        out[0:nx, 0:nx] = phi
        out[0:nx, k : k + nu] = gam
        # the error to the ideal, e = x_i - x, whose loop applies -K (x_i + N n) + F w with
        # F = K ref_state + ref_input:
        # e' = (Phi - Gamma K) e - Gamma K (x + N n) + Gamma F w - Gamma Rm[0]
        gk = gam @ kk
        ex = slice(nx, 2 * nx)
        out[ex, nx : 2 * nx] = phi - gk
        out[ex, 0:nx] = -gk
        out[ex, k : k + nu] = -gam
        iv0, in0, iw0 = 2 * nx, 2 * nx + lu, 2 * nx + lu + ny
        out[ex, in0 : in0 + ny] = -gk @ mx.noise_map
        out[ex, iw0 : iw0 + 2] = gam @ (kk @ mx.ref_state + mx.ref_input)
        one = np.eye(L, L, 1)
        one[L - 1, L - 1] = 1.0
        shift = np.kron(one, np.eye(nu))
        out[iv0 : iv0 + lu, iv0 : iv0 + lu] = shift
        out[iv0 + lu :, k : k + lu] = shift
        return out

    @property
    def post(self) -> FloatArray:
        return self._post

    def _per_input(self, keep: FloatArray) -> FloatArray:
        return np.asarray(keep[self.tick_of])

    def mix_mean(self, keep: FloatArray) -> FloatArray:
        """E[Mix] ((k + L nu) x (k + 2 L nu)): zeta -> [keep | Rm] in mean."""
        lu, k = self.L * self.nu, self.kdim
        a = self._per_input(keep)
        m = np.zeros((k + lu, k + 2 * lu))
        m[:k, :k] = np.eye(k)
        m[k:, k : k + lu] = np.diag(a)
        m[k:, k + lu :] = np.diag(1.0 - a)
        return m

    def mixed(self, keep: FloatArray, pre: FloatArray) -> FloatArray:
        """``mix_mean(keep) @ pre`` without the product: the kept rows, and the register's rows
        mixed row by row."""
        lu, k = self.L * self.nu, self.kdim
        a = self._per_input(keep)[:, None]
        return np.vstack([pre[:k], a * pre[k : k + lu] + (1.0 - a) * pre[k + lu :]])

    def step_from(self, keep: FloatArray, pre: FloatArray) -> FloatArray:
        """``post @ mix_mean(keep) @ pre`` (n x nb), ``post`` taken as the sparse matrix it is."""
        return np.asarray(self._post_sparse @ self.mixed(keep, pre))

    def step_matrix(self, branch: Branch) -> FloatArray:
        """The mean step matrix (n x nb) of one branch (exact when ``keep`` is 0/1)."""
        return self.step_from(branch.keep, self.pre(branch.rtt_estimate))

    def mix_second(self, y: FloatArray, keep: FloatArray) -> FloatArray:
        """E[Mix Y Mix'] for the second moment ``y`` of zeta, with independent-of-Y indicators
        ``D_i = 1{i < t}`` (one random threshold t, so P(D_i D_j) = keep[max(i, j)] over the
        ticks of the two entries)."""
        lu, k = self.L * self.nu, self.kdim
        a = self._per_input(keep)
        key = keep.tobytes()
        coef = self._mix_coef.get(key)
        if coef is None:
            b = keep[np.maximum.outer(self.tick_of, self.tick_of)]
            ai, aj = a[:, None], a[None, :]
            coef = (b, ai - b, aj - b, 1.0 - ai - aj + b)
            self._mix_coef[key] = coef
        c_rr, c_rp, c_pr, c_pp = coef
        kk = y[:k, :k]
        kro, kpv = y[:k, k : k + lu], y[:k, k + lu :]
        roro, ropv = y[k : k + lu, k : k + lu], y[k : k + lu, k + lu :]
        pvro, pvpv = y[k + lu :, k : k + lu], y[k + lu :, k + lu :]
        kr = kro * a[None, :] + kpv * (1.0 - a)[None, :]
        rk = y[k : k + lu, :k] * a[:, None] + y[k + lu :, :k] * (1.0 - a)[:, None]
        rr = c_rr * roro + c_rp * ropv + c_pr * pvro + c_pp * pvpv
        out = np.empty((k + lu, k + lu))
        out[:k, :k] = kk
        out[:k, k:] = kr
        out[k:, :k] = rk
        out[k:, k:] = rr
        return out

    def keep_for(self, rtt_estimate: int, rtt_pmf: FloatArray | None) -> FloatArray:
        """``keep`` (per tick) of an answered packet that arrives with RTT distributed as
        ``rtt_pmf`` (ticks 0 ..; None: lost)."""
        L = self.L
        if rtt_pmf is None:
            return np.ones(L)
        s = self.spec.window_start(rtt_estimate)
        tail = np.zeros(L)
        # P(d > i) for i = 0 .. L-1
        cdf = np.cumsum(rtt_pmf)
        cdf = np.concatenate([cdf, np.ones(max(0, L - cdf.size))])[:L]
        tail[:] = 1.0 - cdf
        tail[np.abs(tail) < 1e-15] = 0.0
        keep = np.where(np.arange(L) < s, 1.0, tail)
        return np.asarray(keep)

    def constant_rtt_matrix(self, rtt: int) -> FloatArray:
        """Step matrix (n x nb) of a loop whose every packet makes the round trip in ``rtt``
        ticks, which the controller knows."""
        pmf = np.zeros(rtt + 1)
        pmf[rtt] = 1.0
        return self.step_matrix(Branch(1.0, rtt, self.keep_for(rtt, pmf)))

    def networked_reduced(self, a: FloatArray) -> FloatArray:
        """The constant-RTT closed loop without the ideal, on the subspace V = R: invariant
        only when every packet arrives when predicted (the RTT within the horizon's reach),
        so that the timeline is what the plant applies."""
        lu, nx = self.L * self.nu, self.nx
        rows = np.r_[0:nx, self.ir : self.ir + lu]
        out = a[np.ix_(rows, rows)].copy()
        out[:, nx:] += a[np.ix_(rows, np.arange(self.iv, self.iv + lu))]
        return np.asarray(out)
