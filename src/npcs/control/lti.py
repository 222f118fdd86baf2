"""The predictor and the LQR of an lti plant, in matrix form (:mod:`npcs.lti`).

The law is the continuous LQR of ``(A, B, Q, R)`` (as for the axis) with the reference on the
first output: ``u = -K (x - Nx r) + Nu r``. :class:`LtiPlanner` is the controller's plan for
one state packet, the axis's three modes in matrix form (``control/predictor.py`` gives them
in words): with the predictor, the model runs from ``x_hat = C^+ y`` through the inputs
already sent and closes the loop from the predicted arrival on; without it, the paper's
reading (the state taken as the one at arrival) or the plain delayed LQR. The control unit's
compiled rule (:class:`npcs.rules.ControllerCore`) does the rest as for every plant: the RTT,
old states, the window's place, the inputs sent, the non-finite check.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import Config, ControllerConfig
from ..lti import LtiModel, weight_matrix
from ..rules import ReferenceWindow
from .lqr import DelayMargin, lqr_gain

__all__ = ["LtiDesign", "LtiPlanner", "lti_delay_margin", "lti_design"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LtiDesign:
    """The plant's model and the law's gains."""

    model: LtiModel
    gain: FloatArray
    """K (m, n)."""
    q: FloatArray
    r: FloatArray

    @property
    def ref_gain(self) -> FloatArray:
        """``K Nx + Nu`` (m,): the law's gain on the reference."""
        return np.asarray(self.gain @ self.model.state_ref + self.model.input_ref)

    @classmethod
    def from_config(cls, cfg: Config) -> LtiDesign:
        """The design of a run's lti plant; solved once per distinct plant, weights and sample
        time, and shared (read-only arrays) by the run's controllers and its analysis."""
        ctl = cfg.controller
        return _design(cfg.plant.lti, ctl.q, ctl.r, cfg.sim.time_step_s)


def lti_design(cfg: Config) -> LtiDesign | None:
    """The run's :class:`LtiDesign` for an lti plant, None for every other plant."""
    return LtiDesign.from_config(cfg) if cfg.plant.kind == "lti" else None


@functools.lru_cache(maxsize=64)
def _design(lti: Any, q: Any, r: Any, dt: float) -> LtiDesign:
    model = LtiModel.from_config(lti, dt)
    qm = weight_matrix(q, model.n, "controller.q", definite=False)
    rm = weight_matrix(r, model.m, "controller.r", definite=True)
    with np.errstate(all="ignore"):
        try:
            gain = np.atleast_2d(lqr_gain(model.a, model.b, qm, rm))
        except (np.linalg.LinAlgError, ValueError):
            gain = np.full((model.m, model.n), math.nan)
    for arr in (qm, rm, gain):
        arr.setflags(write=False)
    return LtiDesign(model, gain, qm, rm)


class LtiPlanner:
    """The plan of one state packet for an lti plant (the control unit's ``planner``)."""

    failures = 0
    overruns = 0

    def __init__(self, design: LtiDesign, reference: ReferenceWindow, cfg: ControllerConfig) -> None:
        self.design = design
        self.reference = reference
        self.use_predictor = cfg.use_predictor
        self.use_old_control = cfg.use_old_control
        self.delayed_lqr = cfg.without_predictor == "delayed_lqr"
        mdl = design.model
        self._phi, self._gamma, self._k = mdl.phi, mdl.gamma, design.gain
        self._rf = design.ref_gain
        self._acl = self._phi - self._gamma @ self._k
        self._open_cache: dict[int, tuple[FloatArray, FloatArray]] = {}
        self._closed_cache: dict[int, tuple[FloatArray, FloatArray]] = {}

    def plan(
        self,
        m: int,
        a: int,
        s: int,
        state: FloatArray,
        theta: FloatArray,
        planned: FloatArray,
        out: FloatArray,
    ) -> None:
        """Fill ``out`` (rows, width) with the inputs for ticks ``s ..``; ``state``'s first
        column holds the measured outputs, ``planned`` (rows, a - m) the inputs sent for
        ticks ``m .. a - 1``."""
        mdl = self.design.model
        nu, width = mdl.m, out.shape[1]
        end = s + width
        xhat = mdl.c_pinv @ state[: mdl.p, 0]
        ref = self.reference.at_ticks(m, end)[0, :, 0]  # the first output's reference (C1 Nx = 1)
        k, rf = self._k, self._rf
        out[:] = 0.0
        if self.use_predictor and self.use_old_control:
            # the model through the inputs already sent, then the loop closed from a
            out[:nu, : a - s] = planned[:nu, s - m : a - m]
            self._closed(self._open(xhat, planned[:nu, : a - m]), ref[a - m :], out[:nu, a - s :])
        elif self.use_predictor:
            self._closed(self._closed_state(xhat, ref[: s - m]), ref[s - m :], out[:nu])
        elif self.delayed_lqr:
            out[:nu, :] = (rf * ref[0] - k @ xhat)[:, None]
        else:  # the paper's reading: y taken as the state at arrival
            if self.use_old_control:
                out[:nu, : a - s] = planned[:nu, s - m : a - m]
            else:
                out[:nu, : a - s] = rf[:, None] * ref[None, s - m : a - m] - (k @ xhat)[:, None]
            self._closed(xhat, ref[a - m :], out[:nu, a - s :])

    def _open(self, x: FloatArray, inputs: FloatArray) -> FloatArray:
        """The model's state after the inputs (nu, L): ``Phi^L x + [Phi^(L-1) Gamma .. Gamma] u``."""
        n_steps = inputs.shape[1]
        mats = self._open_cache.get(n_steps)
        if mats is None:
            mats = self._powers(self._phi, self._gamma, n_steps)
            self._open_cache[n_steps] = mats
        power, stack = mats
        return np.asarray(power @ x + stack @ inputs.T.ravel())

    def _closed_state(self, x: FloatArray, ref: FloatArray) -> FloatArray:
        """The closed loop's state after ``len(ref)`` ticks of the law from ``x``."""
        n_steps = ref.shape[0]
        mats = self._closed_cache.get(n_steps)
        if mats is None:
            mats = self._powers(self._acl, self._gamma @ self._rf[:, None], n_steps)
            self._closed_cache[n_steps] = mats
        power, stack = mats
        return np.asarray(power @ x + stack @ ref)

    @staticmethod
    def _powers(a: FloatArray, b: FloatArray, n_steps: int) -> tuple[FloatArray, FloatArray]:
        """``a^L`` and ``[a^(L-1) b, .., a b, b]`` (n, L * columns of b)."""
        blocks = []
        power = np.eye(a.shape[0])
        for _ in range(n_steps):
            blocks.append(power @ b)
            power = a @ power
        stack = np.hstack(blocks[::-1]) if blocks else np.zeros((a.shape[0], 0))
        return power, stack

    def _closed(self, x: FloatArray, ref: FloatArray, out: FloatArray) -> None:
        """The law from state ``x`` over ``out``'s ticks, the model stepped with each input."""
        phi, gamma, k, rf = self._phi, self._gamma, self._k, self._rf
        for j in range(out.shape[1]):
            u = rf * ref[j] - k @ x
            out[:, j] = u
            x = phi @ x + gamma @ u


def lti_delay_margin(design: LtiDesign) -> DelayMargin | None:
    """The continuous loop ``u(t) = -K x(t - tau)`` broken at its one input: ``L(s) = K (sI -
    A)^-1 B``; the delay margin is the smallest phase margin over crossover frequency over the
    crossings of ``|L(j w)| = 1``. None with several inputs (no single loop to break) or when
    ``|L|`` never reaches one (any delay is tolerated by the gain alone: infinite margin)."""
    mdl = design.model
    if mdl.m != 1:
        return None
    a, b, k = mdl.a, mdl.b[:, 0], design.gain[0]
    eye = np.eye(mdl.n)

    def loop(w: float) -> complex:
        return complex(k @ np.linalg.solve(1j * w * eye - a, b))

    import scipy.optimize

    grid = np.logspace(-4, 4, 4001)
    mag = np.array([abs(loop(w)) for w in grid]) - 1.0
    best: DelayMargin | None = None
    for i in np.nonzero(np.sign(mag[:-1]) != np.sign(mag[1:]))[0]:
        wc = float(
            scipy.optimize.brentq(lambda w: abs(loop(w)) - 1.0, grid[i], grid[i + 1], xtol=1e-14, rtol=1e-15)
        )
        pm = (math.pi + np.angle(loop(wc))) % (2.0 * math.pi)
        cand = DelayMargin(pm / wc, pm, wc)
        if best is None or cand.delay_s < best.delay_s:
            best = cand
    return best
