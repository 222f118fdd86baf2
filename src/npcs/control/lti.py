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

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..config import Config, ControllerConfig
from ..lti import LtiModel, weight_matrix
from ..rules import ReferenceWindow
from .lqr import DelayMargin, lqr_gain

__all__ = ["LtiDesign", "LtiPlanner", "lti_delay_margin"]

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
        model = LtiModel.from_config(cfg.plant.lti, cfg.sim.time_step_s)
        q = weight_matrix(cfg.controller.q, model.n, "controller.q", definite=False)
        r = weight_matrix(cfg.controller.r, model.m, "controller.r", definite=True)
        with np.errstate(all="ignore"):
            try:
                gain = lqr_gain(model.a, model.b, q, r)
            except (np.linalg.LinAlgError, ValueError):
                gain = np.full((model.m, model.n), math.nan)
        return cls(model, np.atleast_2d(gain), q, r)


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
        phi, gamma, k, rf = self._phi, self._gamma, self._k, self._rf
        out[:] = 0.0
        if self.use_predictor:
            closed = a if self.use_old_control else m
            x = xhat
            for j in range(m, end):
                u = planned[:nu, j - m] if j < closed else rf * ref[j - m] - k @ x
                if j >= s:
                    out[:nu, j - s] = u
                x = phi @ x + gamma @ u
        elif self.delayed_lqr:
            out[:nu, :] = (rf * ref[0] - k @ xhat)[:, None]
        else:
            for j in range(s, a):
                out[:nu, j - s] = planned[:nu, j - m] if self.use_old_control else rf * ref[j - m] - k @ xhat
            x = xhat
            for j in range(a, end):
                u = rf * ref[j - m] - k @ x
                out[:nu, j - s] = u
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
