"""Constrained model predictive control of one axis over the horizon, solved with OSQP.

From the state ``x0`` at tick ``m`` the plan is the input sequence ``u[0 .. H-1]`` (ticks
``m .. m+H-1``) minimising, under the model with the estimated parameters (bias included)::

    sum_{j<H} [ e_j' Qd e_j + 2 e_j' Nd (u_j - v_j) + (u_j - v_j)' Rd (u_j - v_j) ] + e_H' S e_H
    e_j = x_j - r_j
    x_{j+1} = Phi x_j + gamma (theta1 u_j + theta3)
    |u_j| <= accel_limit,  |x2_j| <= velocity_limit,  position_limits[0] <= x1_j <= position_limits[1]
    u_j = u_fixed_j  for j < n_fixed (inputs already sent)

with ``(Qd, Rd, Nd)`` the paper's continuous weights Q, R sampled exactly over a held input
and ``S`` the discrete Riccati solution of the same sampled problem, so that where no
constraint is active the plan is the discrete LQR's (:func:`npcs.control.lqr.discrete_lqr`)
and the finite horizon costs nothing. ``v_j`` is the input reference: zero gives the cost
on ``u`` itself; the feedforward of :func:`npcs.control.tracking.feedforward` along the
reference makes a reachable reference cost-free, the MPC counterpart of the servo law.

The quadratic program is sparse (states and inputs both variables, the dynamics as equality
rows), set up once; each solve changes only vectors (the reference, the initial state, the
bias, the fixed inputs) and, when the estimated parameters move, the values of the dynamics
entries of the constraint matrix; it starts from the previous solution shifted by the ticks
that passed. A solve that fails (infeasible, iteration or OSQP time limit) or runs past the
wall-clock budget returns a status that is not ``"solved"`` and, in place of the plan, the
fixed inputs followed by :func:`braking_sequence`: the caller sends that and counts the event.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..model import NOMINAL_THETA, zoh_coefficients
from ..rules import axis_rollout
from .lqr import axis_discrete_lqr
from .tracking import THETA1_MIN

__all__ = ["AxisMPC", "MPCPlanner", "MPCResult", "braking_sequence"]

FloatArray = NDArray[np.float64]

INPUT_SCALE = 20.0
"""The QP's input variables are ``u T / INPUT_SCALE`` [m/s]: an input scaled to the size of the
velocity change it makes (and by 1/20 more) lets ADMM converge on stretches where a velocity
limit binds (where it otherwise needed thousands of iterations); 20 needed the fewest
iterations of 1 .. 40 on the axis problem, with and without active limits (docs/controllers.md)."""

_STATUS = {
    1: "solved",
    2: "solved_inaccurate",
    3: "infeasible",
    4: "infeasible",
    5: "unbounded",
    6: "unbounded",
    7: "max_iter",
    8: "time_limit",
}
_OK = ("solved", "solved_inaccurate")


@dataclass(frozen=True)
class MPCResult:
    """One solve.

    Attributes
    ----------
    u : ndarray, shape (H,)
        What to send for ticks ``m .. m+H-1`` [m/s^2]: the plan when :attr:`ok`, else the
        fixed inputs followed by the braking sequence. Always within the acceleration limit
        (fixed inputs are clamped to it, as the plant clamps them).
    x : ndarray, shape (H + 1, 2)
        The model's states under ``u`` from ``x0`` [m, m/s].
    status : str
        "solved", or "solved_inaccurate" (OSQP stopped at its iteration cap within ten times
        its tolerances; the plan still meets the limits, checked on the model); or why not:
        "infeasible", "unbounded", "max_iter", "time_limit" (OSQP's), "violates_limits" (the
        model's states under the plan break a limit by more than ``constraint_tol``),
        "overrun" (solved, but past the wall-clock budget), "error" (OSQP raised or the
        inputs or its answer were not finite).
    solve_time_s : float
        Wall-clock time of the update and solve, by the MPC's clock [s].
    iterations : int
        ADMM iterations.
    """

    u: FloatArray
    x: FloatArray
    status: str
    solve_time_s: float
    iterations: int

    @property
    def ok(self) -> bool:
        """The plan is the QP's answer (within the limits), not the braking sequence."""
        return self.status in _OK


def _rollout(x0: FloatArray, u: FloatArray, theta: FloatArray, dt: float) -> FloatArray:
    """The model's states from ``x0`` under ``u`` (exact ZOH, bias included), shape (len(u) + 1, 2):
    the plant's own step (:func:`npcs.rules.axis_rollout`)."""
    return np.asarray(axis_rollout(x0, u, theta, dt))


def braking_sequence(
    x0: ArrayLike,
    horizon: int,
    limit: float,
    dt: float,
    *,
    theta: ArrayLike = NOMINAL_THETA,
) -> FloatArray:
    """Inputs that bring the velocity to zero as fast as the limit allows, then hold it there.

    Each tick takes the input that would stop the model within that tick, clamped to
    ``[-limit, limit]``: ``|x2|`` falls monotonically to zero within
    ``ceil(|x2| / ((theta1 limit - |theta3|) dt))`` ticks (about; exactly for theta2 = 0),
    and the input then holds the model at rest, ``-theta3 / theta1``.

    Parameters
    ----------
    x0 : array_like, shape (>= 2,)  state [m, m/s]
    horizon : int                   number of inputs
    limit : float                   acceleration limit [m/s^2]
    dt : float                      T [s]
    theta : array_like, shape (3,)  model parameters (default nominal)

    Returns
    -------
    ndarray, shape (horizon,)  [m/s^2]
    """
    th = np.asarray(theta, dtype=float)
    _, phi22, _, g2 = (float(c) for c in zoh_coefficients(float(th[1]), dt))
    t1 = max(float(th[0]), 1e-6)
    v = float(np.asarray(x0, dtype=float)[1])
    out = np.empty(int(horizon))
    for j in range(out.shape[0]):
        w = -phi22 * v / g2  # stops the velocity within this tick
        u = min(max((w - th[2]) / t1, -limit), limit)
        out[j] = u
        v = phi22 * v + g2 * (th[0] * u + th[2])
    return out


def _osqp_settings(
    max_iter: int,
    eps_abs: float,
    eps_rel: float,
    rho: float,
    polish: bool,
    warm_start: bool,
    time_budget_s: float | None,
) -> dict[str, Any]:
    return {
        "verbose": False,
        "max_iter": int(max_iter),
        "eps_abs": float(eps_abs),
        "eps_rel": float(eps_rel),
        "rho": float(rho),
        "polishing": bool(polish),
        "warm_starting": bool(warm_start),
        "time_limit": float(time_budget_s) if time_budget_s is not None else 1e10,
        # rho adapted every 50 iterations: OSQP's default interval is timed, so the
        # iterates (and the plan) would depend on the machine's load
        "adaptive_rho": True,
        "adaptive_rho_interval": 50,
    }


class AxisMPC:
    """Constrained MPC of one axis, one OSQP problem set up once and updated per solve.

    Parameters
    ----------
    horizon : int
        H, inputs planned per solve (config ``controller.horizon``).
    dt : float
        T [s].
    q, r : (float, float), float
        The continuous weights on ``(x1 - r, x2 - r')`` and ``u`` (config ``controller.q``,
        ``controller.r``), sampled exactly over the tick.
    accel_limit : float
        ``|u| <=`` this [m/s^2] (config ``plant.accel_limit_mps2``).
    velocity_limit : float
        ``|x2| <=`` this on the predicted states [m/s] (config ``controller.mpc.velocity_limit_mps``:
        "speed limit of the plan; inf for none"). Default inf.
    position_limits : (float, float)
        Bounds on the predicted positions [m] (config ``controller.mpc.position_limits_m``:
        "lower and upper position bounds of the plan"). Default unbounded.
    design_theta : (float, float, float)
        The parameters the weights and the terminal cost are designed on (once): the paper's
        gain uses the nominal (1, 0, 0), so does this. The dynamics use the theta of each solve.
    time_budget_s : float or None
        Wall-clock budget of one solve [s] (config ``controller.mpc.time_budget_s``: "a solve
        longer than this sends the braking sequence instead; none disables the check, which
        an offline run that must repeat bit for bit needs"). Passed to OSQP as its time limit
        and checked on ``clock``. Default 5 ms, within one 8 ms tick.
    max_iter : int
        OSQP iteration cap (config ``controller.mpc.max_iter``).
    eps_abs, eps_rel : float
        OSQP's ADMM tolerances (config ``controller.mpc.eps_abs`` / ``eps_rel``). Loose by
        default: polishing makes the answer exact once ADMM has found the active constraints.
    rho : float
        OSQP's initial ADMM step (config ``controller.mpc.rho``), adapted every 50 iterations.
    polish : bool
        OSQP's solution polishing (config ``controller.mpc.polish``): it solves the KKT system
        of the active constraints, which makes the plan exact (about 1e-9) where ADMM alone
        stops at its tolerances.
    constraint_tol : float
        The model's states under the returned plan must meet the velocity and position limits
        within this [m/s, m]; a plan that does not (ADMM stopped at its tolerances on an
        active limit and polishing failed) is refined once with tolerances a hundred times
        tighter, and brakes, status "violates_limits", if it still does not.
    warm_start : bool
        Start each solve from the last solution shifted (config ``controller.mpc.warm_start``).
    clock : callable
        Seconds, for the budget (injected; default ``time.perf_counter``).
    """

    def __init__(
        self,
        *,
        horizon: int = 100,
        dt: float = 0.008,
        q: tuple[float, float] = (1.0, 0.5),
        r: float = 0.1,
        accel_limit: float = 5.0,
        velocity_limit: float = np.inf,
        position_limits: tuple[float, float] = (-np.inf, np.inf),
        design_theta: tuple[float, float, float] = NOMINAL_THETA,
        time_budget_s: float | None = 0.005,
        max_iter: int = 4000,
        eps_abs: float = 1e-4,
        eps_rel: float = 1e-4,
        rho: float = 1.0,
        polish: bool = True,
        constraint_tol: float = 1e-6,
        warm_start: bool = True,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        import osqp

        if horizon < 1:
            raise ValueError(f"mpc: horizon must be >= 1, got {horizon}")
        if not accel_limit > 0 or not velocity_limit > 0 or not position_limits[0] < position_limits[1]:
            raise ValueError("mpc: limits must be positive and position_limits increasing")
        self.horizon = h = int(horizon)
        self.dt = float(dt)
        self.accel_limit = float(accel_limit)
        self.velocity_limit = float(velocity_limit)
        self.position_limits = (float(position_limits[0]), float(position_limits[1]))
        self.time_budget_s = time_budget_s
        self.clock = clock
        self.constraint_tol = float(constraint_tol)
        self._eps = (float(eps_abs), float(eps_rel))
        self.design = design = axis_discrete_lqr(q, r, dt, design_theta)
        scale = 1.0 / self.dt  # weights of order Q and R, not Q T
        self._qd = design.qd * scale
        self._rd = float(design.rd[0, 0]) * scale
        self._nd = design.nd[:, 0] * scale
        self._s = design.riccati * scale
        self.n_var = n = 3 * h  # u_0 .. u_{H-1}, then x_1 .. x_H (two each)
        self._su = INPUT_SCALE / self.dt  # u = su * variable

        p = self._hessian()
        a = self._constraint_matrix(np.asarray(design_theta, dtype=float))
        self._l, self._u = self._bounds()
        self._q = np.zeros(n)
        settings = _osqp_settings(max_iter, eps_abs, eps_rel, rho, polish, warm_start, time_budget_s)
        self._solver = osqp.OSQP()
        self._solver.setup(p, self._q, a, self._l, self._u, **settings)
        self._warm = bool(warm_start)
        self._last_x: FloatArray | None = None
        self._last_y: FloatArray | None = None
        self._last_tick: int | None = None
        self._set_theta(np.asarray(design_theta, dtype=float))
        _rollout(np.zeros(2), np.zeros(1), self._theta, self.dt)  # load the compiled code now, not in a solve
        # counters
        self.solves = 0
        self.failures = 0
        self.overruns = 0

    def _hessian(self) -> Any:
        """The cost's Hessian ``P`` of ``1/2 z' P z`` (upper triangle, CSC): fixed."""
        import scipy.sparse as sp

        h, su = self.horizon, self._su
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []

        def put(i: int, j: int, v: float) -> None:
            if i <= j:  # upper triangle
                rows.append(i)
                cols.append(j)
                vals.append(v)

        for j in range(h):
            put(j, j, 2.0 * self._rd * su * su)
        for j in range(1, h + 1):
            xi = self._xi(j)
            w = self._s if j == h else self._qd
            for a in range(2):
                for b in range(2):
                    put(xi + a, xi + b, 2.0 * w[a, b])
            if j < h:
                for a in range(2):
                    put(j, xi + a, 2.0 * self._nd[a] * su)
        return sp.csc_matrix((vals, (rows, cols)), shape=(self.n_var, self.n_var))

    def _constraint_matrix(self, theta: FloatArray) -> Any:
        """The constraints' matrix: dynamics (2H equality rows), u bounds (H), x bounds (2H).

        Its sparsity is fixed; each entry's tag says which model coefficient it holds, so a
        new theta updates the values in place (:meth:`_a_values`)."""
        import scipy.sparse as sp

        h, n = self.horizon, self.n_var
        rows: list[int] = []
        cols: list[int] = []
        tags: list[int] = []

        def ent(i: int, j: int, tag: int) -> None:
            rows.append(i)
            cols.append(j)
            tags.append(tag)

        # tags: 0: +1, 1: -1, 2: -phi12, 3: -phi22, 4: -gamma1, 5: -gamma2
        for j in range(h):  # rows 2j, 2j+1: x_{j+1} - Phi x_j - gamma theta1 u_j = ...
            xn = self._xi(j + 1)
            ent(2 * j, xn, 0)
            ent(2 * j + 1, xn + 1, 0)
            ent(2 * j, j, 4)
            ent(2 * j + 1, j, 5)
            if j >= 1:
                xc = self._xi(j)
                ent(2 * j, xc, 1)
                ent(2 * j, xc + 1, 2)
                ent(2 * j + 1, xc + 1, 3)
        for j in range(h):
            ent(2 * h + j, j, 0)
        for j in range(1, h + 1):
            xi = self._xi(j)
            ent(3 * h + 2 * (j - 1), xi, 0)
            ent(3 * h + 2 * (j - 1) + 1, xi + 1, 0)
        ids = np.arange(1, len(rows) + 1, dtype=float)
        order = sp.csc_matrix((ids, (rows, cols)), shape=(5 * h, n))
        order.sort_indices()
        self._a_tags = np.asarray(tags)[order.data.astype(np.int64) - 1]
        self._a_shape = (5 * h, n)
        self._theta = np.array([np.nan, np.nan, np.nan])
        return sp.csc_matrix((self._a_values(theta), order.indices, order.indptr), shape=self._a_shape)

    def _bounds(self) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bounds of the constraints' rows (the dynamics rows set per solve)."""
        h, su = self.horizon, self._su
        lo = np.zeros(5 * h)
        hi = np.zeros(5 * h)
        lo[2 * h : 3 * h] = -self.accel_limit / su
        hi[2 * h : 3 * h] = self.accel_limit / su
        lo[3 * h :: 2] = self.position_limits[0]
        hi[3 * h :: 2] = self.position_limits[1]
        lo[3 * h + 1 :: 2] = -self.velocity_limit
        hi[3 * h + 1 :: 2] = self.velocity_limit
        big = 1e20
        np.clip(lo, -big, big, out=lo)
        np.clip(hi, -big, big, out=hi)
        return lo, hi

    def _xi(self, j: int) -> int:
        """Index of x_j (j = 1 .. H) in the variable vector."""
        return self.horizon + 2 * (j - 1)

    def _a_values(self, theta: FloatArray) -> FloatArray:
        phi12, phi22, g1, g2 = (float(c) for c in zoh_coefficients(float(theta[1]), self.dt))
        su = self._su
        table = np.array([1.0, -1.0, -phi12, -phi22, -theta[0] * g1 * su, -theta[0] * g2 * su])
        return np.asarray(table[self._a_tags])

    def _set_theta(self, theta: FloatArray) -> None:
        if np.array_equal(theta, self._theta):
            return
        self._solver.update(Ax=self._a_values(theta))
        self._theta = theta.copy()

    def solve(
        self,
        x0: ArrayLike,
        ref: ArrayLike,
        theta: ArrayLike = NOMINAL_THETA,
        *,
        u_ref: ArrayLike | None = None,
        u_fixed: ArrayLike | None = None,
        tick: int | None = None,
    ) -> MPCResult:
        """Plan ``H`` inputs from ``x0``.

        Parameters
        ----------
        x0 : array_like, shape (>= 2,)
            State at the first planned tick [m, m/s].
        ref : array_like, shape (>= H + 1, >= 2)
            Reference for ticks ``m .. m+H`` (a :class:`~npcs.reference.ReferenceTable` slice)
            [m, m/s].
        theta : array_like, shape (3,)
            Model parameters (the estimate), bias included.
        u_ref : array_like, shape (H,), optional
            The input reference ``v`` of the cost (default zero).
        u_fixed : array_like, shape (n_fixed,), optional
            Inputs already sent for the first ``n_fixed <= H`` ticks; clamped to the limit.
        tick : int, optional
            Tick of ``x0``; the warm start shifts the last solution by the ticks since the
            last solve (one when not given).
        """
        t0 = self.clock()
        h = self.horizon
        x0_ = np.asarray(x0, dtype=float)[:2]
        r = np.asarray(ref, dtype=float)[: h + 1, :2]
        th = np.asarray(theta, dtype=float)
        if r.shape[0] < h + 1:
            raise ValueError(f"mpc: the reference needs {h + 1} ticks, got {r.shape[0]}")
        v = np.zeros(h) if u_ref is None else np.asarray(u_ref, dtype=float)[:h]
        fixed = np.zeros(0) if u_fixed is None else np.asarray(u_fixed, dtype=float).ravel()
        nf = fixed.shape[0]
        if nf > h:
            raise ValueError(f"mpc: {nf} fixed inputs exceed the horizon {h}")
        fixed = np.clip(fixed, -self.accel_limit, self.accel_limit)
        if not (np.isfinite(x0_).all() and np.isfinite(r).all() and np.isfinite(th).all()):
            return self._fail("error", x0_, fixed, th, t0, 0)

        self._set_theta(th)
        q = self._linear_cost(x0_, r, v)
        lo, hi = self._row_bounds(x0_, th, fixed)
        self._solver.update(q=q, l=lo, u=hi)
        return self._run(x0_, fixed, th, t0, tick)

    def _run(
        self, x0_: FloatArray, fixed: FloatArray, th: FloatArray, t0: float, tick: int | None
    ) -> MPCResult:
        """Solve the updated problem (warm-started), refine once if the answer breaks a
        limit, and judge it: a plan, the braking sequence of a late solve, or a failure."""
        h, nf = self.horizon, fixed.shape[0]
        if self._warm and self._last_x is not None:
            shift = 1 if tick is None or self._last_tick is None else tick - self._last_tick
            self._solver.warm_start(
                x=self._shift_x(self._last_x, shift), y=self._shift_y(self._last_y, shift)
            )
        iters = 0
        for attempt in range(2):
            try:
                res = self._solver.solve(raise_error=False)
            except Exception:
                return self._fail("error", x0_, fixed, th, t0, iters)
            finally:
                if attempt:
                    self._solver.update_settings(eps_abs=self._eps[0], eps_rel=self._eps[1])
            self._last_tick = tick
            status = _STATUS.get(int(res.info.status_val), "error")
            iters += int(res.info.iter)
            sol = np.array(res.x, dtype=float)
            if status in _OK and not np.isfinite(sol).all():
                status = "error"
            if status == "time_limit":  # OSQP stopped at the budget: late, not infeasible
                self.solves += 1
                self.overruns += 1
                self._last_x = self._last_y = None
                return self._braking("overrun", x0_, fixed, th, self.clock() - t0, iters)
            if status not in _OK:
                return self._fail(status, x0_, fixed, th, t0, iters)
            u = np.clip(sol[:h] * self._su, -self.accel_limit, self.accel_limit)
            u[:nf] = fixed
            x = _rollout(x0_, u, th, self.dt)
            if self._within_limits(x):
                break
            if attempt:
                return self._fail("violates_limits", x0_, fixed, th, t0, iters)
            # ADMM stopped at its tolerance on an active limit and polishing failed: refine
            # once, from where it stopped, with tolerances a hundred times tighter
            self._solver.update_settings(eps_abs=self._eps[0] * 1e-2, eps_rel=self._eps[1] * 1e-2)
        self._last_x = sol
        self._last_y = np.array(res.y, dtype=float)
        elapsed = self.clock() - t0
        self.solves += 1
        if self.time_budget_s is not None and elapsed > self.time_budget_s:
            self.overruns += 1
            return self._braking("overrun", x0_, fixed, th, elapsed, iters)
        return MPCResult(u, x, status, elapsed, iters)

    def _linear_cost(self, x0: FloatArray, r: FloatArray, v: FloatArray) -> FloatArray:
        """``q`` of ``1/2 z'Pz + q'z`` for the state ``x0``, reference ``r`` and input
        reference ``v`` (in place in the solver's vector)."""
        h = self.horizon
        q = self._q
        qd, nd, rd = self._qd, self._nd, self._rd
        q[:h] = -2.0 * rd * v
        q[1:h] -= 2.0 * (r[1:h] @ nd)
        q[0] += 2.0 * float(nd @ (x0 - r[0]))
        q[:h] *= self._su
        xs = q[h:].reshape(h, 2)
        xs[:] = -2.0 * (r[1 : h + 1] @ qd)  # Qd symmetric
        xs[:-1] -= 2.0 * np.outer(v[1:h], nd)
        xs[-1] = -2.0 * (self._s @ r[h])
        return q

    def _row_bounds(self, x0: FloatArray, th: FloatArray, fixed: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The rows' bounds for this solve: the dynamics' right-hand sides (the bias every
        tick, ``Phi x0`` in the first) and the inputs already sent held fixed."""
        h, nf = self.horizon, fixed.shape[0]
        phi12, phi22, g1, g2 = (float(c) for c in zoh_coefficients(float(th[1]), self.dt))
        lo, hi = self._l, self._u
        lo[0 : 2 * h : 2] = g1 * th[2]
        lo[1 : 2 * h : 2] = g2 * th[2]
        lo[0] += x0[0] + phi12 * x0[1]
        lo[1] += phi22 * x0[1]
        hi[: 2 * h] = lo[: 2 * h]
        lo[2 * h : 3 * h] = -self.accel_limit / self._su
        hi[2 * h : 3 * h] = self.accel_limit / self._su
        lo[2 * h : 2 * h + nf] = fixed / self._su
        hi[2 * h : 2 * h + nf] = fixed / self._su
        return lo, hi

    def _within_limits(self, x: FloatArray) -> bool:
        tol = self.constraint_tol
        (plo, phi), vmax = self.position_limits, self.velocity_limit
        return bool(
            np.abs(x[1:, 1]).max() <= vmax + tol
            and x[1:, 0].min() >= plo - tol
            and x[1:, 0].max() <= phi + tol
        )

    def _fail(
        self, status: str, x0: FloatArray, fixed: FloatArray, theta: FloatArray, t0: float, iters: int
    ) -> MPCResult:
        self.solves += 1
        self.failures += 1
        self._last_x = self._last_y = None  # do not warm start from a failed iterate
        return self._braking(status, x0, fixed, theta, self.clock() - t0, iters)

    def _braking(
        self, status: str, x0: FloatArray, fixed: FloatArray, theta: FloatArray, elapsed: float, iters: int
    ) -> MPCResult:
        h = self.horizon
        nf = fixed.shape[0]
        th = theta if np.isfinite(theta).all() else np.asarray(NOMINAL_THETA, dtype=float)
        start = np.nan_to_num(x0)
        u = np.empty(h)
        u[:nf] = fixed
        xf = _rollout(start, fixed, th, self.dt)[-1]
        u[nf:] = braking_sequence(xf, h - nf, self.accel_limit, self.dt, theta=th)
        return MPCResult(u, _rollout(start, u, th, self.dt), status, elapsed, iters)

    def _shift_x(self, z: FloatArray, k: int) -> FloatArray:
        h = self.horizon
        k = min(max(k, 0), h - 1)
        u = z[:h]
        x = z[h:].reshape(h, 2)
        out = np.empty_like(z)
        out[: h - k] = u[k:]
        out[h - k : h] = u[-1]
        ox = out[h:].reshape(h, 2)
        ox[: h - k] = x[k:]
        ox[h - k :] = x[-1]
        return out

    def _shift_y(self, y: FloatArray | None, k: int) -> FloatArray | None:
        if y is None:
            return None
        h = self.horizon
        k = min(max(k, 0), h - 1)
        out = np.empty_like(y)
        for lo, width in ((0, 2), (2 * h, 1), (3 * h, 2)):
            blk = y[lo : lo + width * h].reshape(h, width)
            ob = out[lo : lo + width * h].reshape(h, width)
            ob[: h - k] = blk[k:]
            ob[h - k :] = 0.0
        return out


class MPCPlanner:
    """The control unit's planner for ``controller.kind = "mpc"``: one :class:`AxisMPC` per axis.

    The control unit calls :meth:`plan` where the paper's loop runs the predictor and the LQR:
    from the state at tick ``m`` (measured or filtered), with the inputs already sent for
    ``m .. a-1`` fixed, it plans ``H`` inputs and copies the window ``s .. s+M-1`` into ``out``.
    The input reference is the feedforward along the horizon with the estimated theta, so a
    reachable reference costs nothing. A failed or late solve gives the braking sequence (after
    the fixed inputs), which is sent like any plan; :attr:`failures` and :attr:`overruns` count.

    Parameters
    ----------
    n_axes : int
    reference : ReferenceWindow
        The reference by tick (position, velocity, acceleration columns).
    horizon, dt, q, r, accel_limit : see :class:`AxisMPC`
    settings : MPCConfig-like
        ``time_budget_s``, ``max_iter``, ``eps_abs``, ``eps_rel``, ``rho``, ``polish``,
        ``warm_start``.
    velocity_limits : sequence of float, one per axis [m/s]
    position_limits : sequence of (float, float), one per axis [m]
    """

    def __init__(
        self,
        n_axes: int,
        reference: Any,
        *,
        horizon: int,
        dt: float,
        q: tuple[float, float],
        r: float,
        accel_limit: float,
        settings: Any,
        velocity_limits: Sequence[float],
        position_limits: Sequence[tuple[float, float]],
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if len(velocity_limits) != n_axes or len(position_limits) != n_axes:
            raise ValueError(f"mpc: one velocity and one position limit per axis ({n_axes})")
        self.reference = reference
        self.horizon = int(horizon)
        self.axes = [
            AxisMPC(
                horizon=horizon,
                dt=dt,
                q=q,
                r=r,
                accel_limit=accel_limit,
                velocity_limit=float(velocity_limits[ax]),
                position_limits=(float(position_limits[ax][0]), float(position_limits[ax][1])),
                time_budget_s=settings.time_budget_s,
                max_iter=settings.max_iter,
                eps_abs=settings.eps_abs,
                eps_rel=settings.eps_rel,
                rho=settings.rho,
                polish=settings.polish,
                warm_start=settings.warm_start,
                clock=clock,
            )
            for ax in range(n_axes)
        ]
        self._u_ref = np.empty(self.horizon)
        self.solve_times: list[float] = []

    @property
    def failures(self) -> int:
        """Solves that failed (infeasible, unbounded, iteration cap, error, limits broken)."""
        return sum(a.failures for a in self.axes)

    @property
    def overruns(self) -> int:
        """Solves that ran past the time budget."""
        return sum(a.overruns for a in self.axes)

    @property
    def solves(self) -> int:
        return sum(a.solves for a in self.axes)

    def plan(
        self, m: int, a: int, s: int, x0: FloatArray, theta: FloatArray, planned: FloatArray, out: FloatArray
    ) -> bool:
        """Fill ``out`` (n_axes, M) with the inputs for ticks ``s ..``; False when some axis braked."""
        h = self.horizon
        width = out.shape[1]
        table = self.reference.at_ticks(m, m + h + 1)
        ok = True
        for ax, mpc in enumerate(self.axes):
            th = theta[ax]
            ref = table[ax]
            t1 = max(float(th[0]), THETA1_MIN)
            np.divide(ref[:h, 2] - th[1] * ref[:h, 1] - th[2], t1, out=self._u_ref)
            res = mpc.solve(x0[ax], ref, th, u_ref=self._u_ref, u_fixed=planned[ax, : a - m], tick=m)
            ok = ok and res.ok
            out[ax, :] = res.u[s - m : s - m + width]
        return ok
