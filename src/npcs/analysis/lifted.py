"""The networked loop of one axis as a lifted linear system, one plant tick per step.

With constant parameters, the exact model, no clamp and no estimator, every rule of the loop
(``docs/design.md``) is linear in the plant's state, the sensor noise and the reference; only
*which* packets arrive, and when, is random. At the start of step ``m`` (plant tick ``m``) the
lifted state is::

    z = [ x (2) | e (2) | V[0 .. L-1] | R[0 .. L-1] ]        e = x_ideal - x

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
3. the plant applies ``R[0]``; the ideal loop applies ``-K (x_ideal + n - r)`` (kept as the
   error ``e`` to it, so the RSS is a diagonal entry, not a difference); both registers move
   one tick (the last entry held).

Each of these is a matrix on ``xi = [z | n (2) | w (2)]``, where the reference is the output
of a rotation ``w' = Rot w`` (``r = (w1, omega w2)``). The step's matrices are built here;
:mod:`npcs.analysis.mjls` takes their expectations over the network's randomness.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

__all__ = ["LoopSpec", "LiftedLoop", "Branch"]

FloatArray = NDArray[np.float64]

Mode = Literal["predictor", "paper", "delayed_lqr"]


@dataclass(frozen=True)
class LoopSpec:
    """The loop's constants: plant, law, controller mode, window, noise and reference."""

    dt: float
    gain: tuple[float, float]
    mode: Mode = "predictor"
    use_old_control: bool = True
    horizon: int = 100
    width: int = 16
    noise_std: tuple[float, float] = (1e-3, 1e-3)
    amplitude: float = 0.1
    frequency_hz: float = 0.2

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

    def plant(self) -> tuple[FloatArray, FloatArray]:
        """Exact ZOH model of the double integrator: Phi (2, 2), Gamma (2,)."""
        t = self.dt
        return np.array([[1.0, t], [0.0, 1.0]]), np.array([0.5 * t * t, t])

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
    (:meth:`needed_length`).
    """

    def __init__(self, spec: LoopSpec, length: int) -> None:
        self.spec = spec
        self.L = int(length)
        L = self.L
        self.n = 4 + 2 * L
        self.nb = self.n + 4
        # indices in z (and in xi, whose first n entries are z)
        self.ix, self.ixi = 0, 2
        self.iv, self.ir = 4, 4 + L
        self.inoise, self.iw = self.n, self.n + 2
        self.phi, self.gamma = spec.plant()
        self.k = np.asarray(spec.gain, dtype=float)
        self.rot = spec.rotation()
        self._packets: dict[int, tuple[FloatArray, int]] = {}
        self._mix_coef: dict[bytes, tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
        self._post = self._post_matrix()
        self._rot_pow = [np.eye(2)]

    @staticmethod
    def needed_length(spec: LoopSpec, max_rtt: int, max_estimate: int) -> int:
        cover = spec.window_start(max_estimate) + spec.width
        return max(int(max_rtt) + 1, cover + 1, spec.arrival_offset(max_estimate) + 1, 2)

    # ------------------------------------------------------------------ linear forms on xi
    def _unit(self, i: int) -> FloatArray:
        e = np.zeros(self.nb)
        e[i] = 1.0
        return e

    def _ref(self, j: int) -> FloatArray:
        """Rows (2, nb): the reference (position, velocity) at tick m + j."""
        while len(self._rot_pow) <= j:
            self._rot_pow.append(self.rot @ self._rot_pow[-1])
        p = self._rot_pow[j]
        out = np.zeros((2, self.nb))
        out[0, self.iw : self.iw + 2] = p[0]
        out[1, self.iw : self.iw + 2] = self.spec.omega * p[1]
        return out

    def _law(self, xhat: FloatArray, j: int) -> FloatArray:
        return np.asarray(-(self.k @ (xhat - self._ref(j))))

    def packet(self, rtt_estimate: int) -> tuple[FloatArray, int]:
        """The answer to the state of tick m as values by tick (L, nb): row i is what the
        compensator applies at m + i once it holds this packet (rows before the window's
        start are unused), and the predicted arrival offset ``a``."""
        got = self._packets.get(rtt_estimate)
        if got is not None:
            return got
        spec, L = self.spec, self.L
        a = spec.arrival_offset(rtt_estimate)
        s = spec.window_start(rtt_estimate)
        end = s + spec.width
        y = np.zeros((2, self.nb))
        y[0, self.ix] = y[0, self.inoise] = 1.0
        y[1, self.ix + 1] = y[1, self.inoise + 1] = 1.0
        vals = np.zeros((spec.width, self.nb))

        def old(j: int) -> FloatArray:
            return self._unit(self.iv + j)

        if spec.mode == "predictor":
            xhat = y.copy()
            closed_from = a if spec.use_old_control else 0
            for j in range(end):
                u = old(j) if j < closed_from else self._law(xhat, j)
                if j >= s:
                    vals[j - s] = u
                xhat = self.phi @ xhat + np.outer(self.gamma, u)
        elif spec.mode == "paper":
            for j in range(s, a):
                vals[j - s] = old(j) if spec.use_old_control else self._law(y, j)
            xhat = y.copy()
            for j in range(a, end):
                u = self._law(xhat, j)
                vals[j - s] = u
                xhat = self.phi @ xhat + np.outer(self.gamma, u)
        else:  # delayed_lqr
            vals[:] = self._law(y, 0)
        rows = np.zeros((L, self.nb))
        for i in range(s, L):
            rows[i] = vals[min(i - s, spec.width - 1)]
        self._packets[rtt_estimate] = (rows, a)
        return rows, a

    # ------------------------------------------------------------------ the step
    # The step runs through an intermediate vector zeta = [keep | Ro | PV] where keep =
    # [x, e, V_new, n, w] (k = 8 + L entries), Ro the register before the answer and PV
    # the answer's values; the register after is Rm_i = D_i Ro_i + (1 - D_i) PV_i with D_i the
    # (random) "keeps" indicator. pre() maps xi to zeta; post() maps [keep | Rm] to z'.
    @property
    def kdim(self) -> int:
        return 8 + self.L

    def pre(self, rtt_estimate: int | None) -> FloatArray:
        L, k = self.L, self.kdim
        out = np.zeros((k + 2 * L, self.nb))
        out[0:4, 0:4] = np.eye(4)
        v = np.eye(L, self.nb, self.iv)
        if rtt_estimate is not None:
            rows, a = self.packet(rtt_estimate)
            v[a:] = rows[a:]
            out[k + L :] = rows
        out[4 : 4 + L] = v
        out[4 + L : 8 + L, self.n : self.n + 4] = np.eye(4)
        out[k : k + L] = np.eye(L, self.nb, self.ir)
        return out

    def _post_matrix(self) -> FloatArray:
        L, k = self.L, self.kdim
        out = np.zeros((self.n, k + L))
        phi, gam, kk = self.phi, self.gamma, self.k
        # plant: x' = Phi x + Gamma Rm[0]
        out[0:2, 0:2] = phi
        out[0:2, k] = gam
        # the error to the ideal, e = x_i - x, whose loop applies -K (x_i + n - r0):
        # e' = (Phi - Gamma K) e - Gamma K (x + n - r0) - Gamma Rm[0]
        gk = np.outer(gam, kk)
        out[2:4, 2:4] = phi - gk
        out[2:4, 0:2] = -gk
        out[2:4, k] = -gam
        iv0, in0, iw0 = 4, 4 + L, 6 + L
        out[2:4, in0 : in0 + 2] = -gk
        ref0 = np.array([[1.0, 0.0], [0.0, self.spec.omega]])
        out[2:4, iw0 : iw0 + 2] = gk @ ref0
        shift = np.eye(L, L, 1)
        shift[L - 1, L - 1] = 1.0
        out[4 : 4 + L, iv0 : iv0 + L] = shift
        out[4 + L :, k : k + L] = shift
        return out

    @property
    def post(self) -> FloatArray:
        return self._post

    def mix_mean(self, keep: FloatArray) -> FloatArray:
        """E[Mix] ((k + L) x (k + 2L)): zeta -> [keep | Rm] in mean."""
        L, k = self.L, self.kdim
        m = np.zeros((k + L, k + 2 * L))
        m[:k, :k] = np.eye(k)
        m[k:, k : k + L] = np.diag(keep)
        m[k:, k + L :] = np.diag(1.0 - keep)
        return m

    def step_matrix(self, branch: Branch) -> FloatArray:
        """The mean step matrix (n x nb) of one branch (exact when ``keep`` is 0/1)."""
        return np.asarray(self._post @ self.mix_mean(branch.keep) @ self.pre(branch.rtt_estimate))

    def mix_second(self, y: FloatArray, keep: FloatArray) -> FloatArray:
        """E[Mix Y Mix'] for the second moment ``y`` of zeta, with independent-of-Y indicators
        ``D_i = 1{i < t}`` (one random threshold t, so P(D_i D_j) = keep[max(i, j)])."""
        L, k = self.L, self.kdim
        a = keep
        key = a.tobytes()
        coef = self._mix_coef.get(key)
        if coef is None:
            b = a[np.maximum.outer(np.arange(L), np.arange(L))]
            ai, aj = a[:, None], a[None, :]
            coef = (b, ai - b, aj - b, 1.0 - ai - aj + b)
            self._mix_coef[key] = coef
        c_rr, c_rp, c_pr, c_pp = coef
        kk = y[:k, :k]
        kro, kpv = y[:k, k : k + L], y[:k, k + L :]
        roro, ropv = y[k : k + L, k : k + L], y[k : k + L, k + L :]
        pvro, pvpv = y[k + L :, k : k + L], y[k + L :, k + L :]
        kr = kro * a[None, :] + kpv * (1.0 - a)[None, :]
        rk = y[k : k + L, :k] * a[:, None] + y[k + L :, :k] * (1.0 - a)[:, None]
        rr = c_rr * roro + c_rp * ropv + c_pr * pvro + c_pp * pvpv
        out = np.empty((k + L, k + L))
        out[:k, :k] = kk
        out[:k, k:] = kr
        out[k:, :k] = rk
        out[k:, k:] = rr
        return out

    def keep_for(self, rtt_estimate: int, rtt_pmf: FloatArray | None) -> FloatArray:
        """``keep`` of an answered packet that arrives with RTT distributed as ``rtt_pmf``
        (ticks 0 ..; None: lost)."""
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
        """The constant-RTT closed loop without the ideal, on the subspace V = R it keeps
        (every packet arrives when predicted, so the timeline is what the plant applies)."""
        L = self.L
        rows = np.r_[0:2, self.ir : self.ir + L]
        out = a[np.ix_(rows, rows)].copy()
        out[:, 2:] += a[np.ix_(rows, np.arange(self.iv, self.iv + L))]
        return np.asarray(out)
