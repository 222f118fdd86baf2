"""``analyze(cfg)``: stability and expected cost of a config's loop, without simulating it.

What it needs, and checks first (:func:`check_supported`): the axis plant with constant
parameters (``plant.variation = "none"``) or an lti plant (any linear plant), the paper's LQR law (``controller.kind = "lqr"``,
``tracking = "paper"``, no state filter), the model exact (``use_estimator = false``: the
predictor then knows the plant), every state answered (``answer_every = 1``), no braking
timeout, no link rate or queue, the sine reference. The acceleration clamp is left out (a
linear analysis); a run that hits it is outside what the numbers describe.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..config import Config, ConfigError
from ..control.lqr import DelayMargin, axis_delay_margin
from .lifted import Branch, LiftedLoop, LoopSpec
from .mjls import NetworkModes, stationary_moments
from .network import LossChain, RttModel, combine, loss_chain, rtt_model

__all__ = [
    "AnalysisUnsupported",
    "analyze",
    "boundary_rtt_ticks",
    "check_supported",
    "constant_rtt_radius",
    "loop_spec",
    "network_modes",
]

FloatArray = NDArray[np.float64]

MAX_ESTIMATE_GROUPS = 8
"""The controller's RTT estimate is merged into at most this many values (by quantile)."""

MAX_LIFTED_STATES = 404
"""The largest lifted state analysed (its moments cost about its cube per iteration)."""

BOUNDARY_SCAN_TICKS = 160
"""The constant-RTT boundary is searched up to this many ticks."""


class AnalysisUnsupported(ConfigError):
    """A config outside what the analysis covers (the message says what it needs)."""


def check_supported(cfg: Config) -> None:
    """Raise :class:`AnalysisUnsupported` naming every setting the analysis needs changed."""
    need: list[str] = []
    ctl = cfg.controller
    if cfg.plant.kind not in ("axis", "lti"):
        need.append(f"plant.kind = 'axis' or 'lti' (not {cfg.plant.kind!r}: the arm is not linear)")
    if cfg.plant.kind == "axis" and cfg.plant.variation != "none":
        need.append("plant.variation = 'none' (constant parameters)")
    if ctl.kind != "lqr" or ctl.tracking != "paper" or ctl.state_filter != "none":
        need.append("controller.kind = 'lqr', tracking = 'paper', state_filter = 'none'")
    if ctl.use_estimator:
        need.append("controller.use_estimator = false (the exact model)")
    if ctl.answer_every != 1:
        need.append("controller.answer_every = 1")
    if cfg.compensator.brake_timeout_s is not None:
        need.append("compensator.brake_timeout_s unset (hold, no braking)")
    if cfg.reference.kind not in ("auto", "sine"):
        need.append("reference.kind = 'sine'")
    for name in ("forward", "feedback"):
        ch = getattr(cfg.network, name)
        if ch.rate_bps is not None:
            need.append(f"network.{name}.rate_bps unset (no link queue)")
        if ch.delay.kind == "trace":
            from ..network.delay import TraceDelay

            if ch.delay.path is not None and TraceDelay.from_csv(ch.delay.path).has_loss:
                need.append(f"network.{name}.delay: a trace without lost probes")
    if need:
        raise AnalysisUnsupported("the analysis needs " + "; ".join(need))


def loop_spec(cfg: Config) -> LoopSpec:
    ctl = cfg.controller
    mode: Literal["predictor", "paper", "delayed_lqr"] = (
        "predictor" if ctl.use_predictor else ctl.without_predictor
    )
    plant: dict[str, Any] = {}
    if cfg.plant.kind == "lti":
        from ..control.lti import LtiDesign

        lti = cfg.plant.lti
        gain = tuple(float(v) for v in np.ravel(LtiDesign.from_config(cfg).gain))
        plant = {"plant_a": lti.a, "plant_b": lti.b, "plant_c": lti.c}
    else:
        from ..control.lqr import axis_lqr_gain

        gain = tuple(float(v) for v in axis_lqr_gain(ctl.axis_q, ctl.axis_r))
    return LoopSpec(
        dt=cfg.sim.time_step_s,
        gain=gain,
        mode=mode,
        use_old_control=ctl.use_old_control,
        horizon=ctl.horizon,
        width=ctl.delay_margin,
        noise_std=tuple(float(v) for v in cfg.plant.noise_std),
        amplitude=cfg.reference.amplitude_m,
        frequency_hz=cfg.reference.frequency_hz,
        **plant,
    )


def delay_margin(cfg: Config, spec: LoopSpec) -> DelayMargin | None:
    """The continuous loop's delay margin (None: several inputs, or none needed)."""
    if spec.plant_a is None:
        return axis_delay_margin(np.asarray(spec.gain))
    from ..control.lti import LtiDesign, lti_delay_margin

    return lti_delay_margin(LtiDesign.from_config(cfg))


def weights(cfg: Config, spec: LoopSpec) -> tuple[FloatArray, FloatArray]:
    """The cost's Q (n x n) and R (m x m)."""
    from ..lti import weight_matrix

    mx = spec.matrices()
    ctl = cfg.controller
    return (
        weight_matrix(ctl.q, mx.nx, "controller.q", definite=False),
        weight_matrix(ctl.r, mx.nu, "controller.r", definite=True),
    )


def network_modes(loop: LiftedLoop, rtt: RttModel, feedback: LossChain, forward: LossChain) -> NetworkModes:
    """The network as modes and branches (one mode when neither channel has memory)."""
    estimates = rtt.estimates(MAX_ESTIMATE_GROUPS)
    keeps = {e: loop.keep_for(e, rtt.rtt_pmf) for e, _ in estimates}
    ones = np.ones(loop.L)

    def answered(weight: float, fw_loss: float) -> list[Branch]:
        out = []
        for e, pe in estimates:
            if fw_loss > 0.0:
                out.append(Branch(weight * pe * fw_loss, e, ones))
            if fw_loss < 1.0:
                out.append(Branch(weight * pe * (1.0 - fw_loss), e, keeps[e]))
        return out

    feedback = combine(feedback, rtt.overtaken_chain)

    def fb_lost(state: int) -> float:
        return float(feedback.loss[state])

    if feedback.loss.size == 1 and forward.loss.size == 1:
        q = fb_lost(0)
        single = [Branch(q, None, ones), *answered(1.0 - q, float(forward.loss[0]))]
        return _with_estimates(loop, rtt, NetworkModes(np.ones((1, 1)), np.ones(1), (tuple(single),)))
    # modes (feedback state, forward state, answered?) of the step's packets
    nf, nw = feedback.loss.size, forward.loss.size
    modes = [(f, w, a) for f in range(nf) for w in range(nw) for a in (0, 1)]
    index = {m: i for i, m in enumerate(modes)}
    p = np.zeros((len(modes), len(modes)))
    for (f, w, a), i in index.items():
        for f2 in range(nf):
            pf = feedback.transition[f, f2]
            if pf == 0.0:
                continue
            q = fb_lost(f2)
            for w2 in range(nw):
                pw = forward.transition[w, w2] if a else float(w2 == w)
                if pw == 0.0:
                    continue
                p[i, index[(f2, w2, 0)]] += pf * pw * q
                p[i, index[(f2, w2, 1)]] += pf * pw * (1.0 - q)
    pi = _stationary(p)
    alive = pi > 1e-14
    branches: list[tuple[Branch, ...]] = []
    for (_f, w, a), i in index.items():
        if not alive[i]:
            continue
        if a:
            branches.append(tuple(answered(1.0, float(forward.loss[w]))))
        else:
            branches.append((Branch(1.0, None, ones),))
    idx = np.nonzero(alive)[0]
    p = p[np.ix_(idx, idx)]
    p = p / p.sum(axis=1, keepdims=True)
    return _with_estimates(loop, rtt, NetworkModes(p, _stationary(p), tuple(branches)))


def _with_estimates(loop: LiftedLoop, rtt: RttModel, modes: NetworkModes) -> NetworkModes:
    """The modes times the estimate's chain (each answered branch then has one estimate): the
    estimate repeats while the packet in use does."""
    if rtt.estimate_chain is None:
        return modes
    values, p_est = rtt.estimate_chain
    ones = np.ones(loop.L)
    branches: list[tuple[Branch, ...]] = []
    for brs in modes.branches:
        lost = sum(b.probability for b in brs if b.rtt_estimate is None)
        answered = [b for b in brs if b.rtt_estimate is not None]
        total = sum(b.probability for b in answered)
        fw_lost = sum(b.probability for b in answered if b.keep.min() == 1.0) / total if total > 0 else 0.0
        for e in values:
            new = [Branch(lost, None, ones)] if lost > 0 else []
            if total > 0 and fw_lost > 0:
                new.append(Branch(total * fw_lost, int(e), ones))
            if total > 0 and fw_lost < 1:
                new.append(Branch(total * (1.0 - fw_lost), int(e), loop.keep_for(int(e), rtt.rtt_pmf)))
            branches.append(tuple(new))
    p = np.asarray(np.kron(modes.transition, p_est), dtype=np.float64)
    return NetworkModes(p, _stationary(p), tuple(branches))


def _stationary(p: FloatArray) -> FloatArray:
    n = p.shape[0]
    a = np.vstack([p.T - np.eye(n), np.ones((1, n))])
    b = np.zeros(n + 1)
    b[-1] = 1.0
    pi = np.clip(np.linalg.lstsq(a, b, rcond=None)[0], 0.0, None)
    return np.asarray(pi / pi.sum())


@functools.lru_cache(maxsize=16)
def lifted_loop(spec: LoopSpec, length: int) -> LiftedLoop:
    """The lifted loop of ``spec`` with registers of ``length`` ticks, shared by the points
    that need the same (a grid's points of one RTT): its step's matrices by RTT estimate and
    its mixing coefficients are built once. The loop only caches what it computes."""
    return LiftedLoop(spec, length)


@functools.lru_cache(maxsize=4096)
def constant_rtt_radius(spec: LoopSpec, rtt: int) -> float:
    """Spectral radius of the lifted closed loop (the ideal left out) when every packet makes
    the round trip in ``rtt`` ticks (cached: the boundary's scan computes the same ones)."""
    loop = lifted_loop(spec, LiftedLoop.needed_length(spec, rtt, rtt))
    a = loop.constant_rtt_matrix(rtt)[:, : loop.n]
    if spec.arrival_offset(rtt) == rtt:
        # every packet arrives when predicted: the timeline V and the register R stay equal
        # (V - R only shifts, to zero), so the loop on V = R has the whole loop's radius
        m = loop.networked_reduced(a)
    else:
        # past the horizon's reach the controller predicts an arrival before the real one:
        # V and R part, and the prediction's error feeds back
        keep = loop.networked_index
        m = a[np.ix_(keep, keep)]
    return float(np.max(np.abs(np.linalg.eigvals(m))))


_BOUNDARY_CACHE: dict[tuple[LoopSpec, int], int | None] = {}


def boundary_rtt_ticks(spec: LoopSpec, max_ticks: int = BOUNDARY_SCAN_TICKS) -> int | None:
    """The first constant RTT (ticks) at which the lifted loop is unstable, None if none up to
    ``max_ticks``."""
    key = (spec, max_ticks)
    if key in _BOUNDARY_CACHE:
        return _BOUNDARY_CACHE[key]
    found = None
    for d in range(max_ticks + 1):
        if constant_rtt_radius(spec, d) >= 1.0:
            found = d
            break
    _BOUNDARY_CACHE[key] = found
    return found


@dataclass(frozen=True)
class _Point:
    spec: LoopSpec
    rtt: RttModel
    feedback: LossChain
    forward: LossChain


def _point(cfg: Config) -> _Point:
    check_supported(cfg)
    return _Point(
        loop_spec(cfg),
        rtt_model(cfg, groups=MAX_ESTIMATE_GROUPS),
        loss_chain(cfg.network.feedback.loss),
        loss_chain(cfg.network.forward.loss),
    )


def analyze(cfg: Config, *, boundary: bool = True) -> dict[str, Any]:
    """The analysis of one config: a JSON-ready dict (see docs/analysis.md for each key)."""
    t0 = time.process_time()
    pt = _point(cfg)
    spec, rtt = pt.spec, pt.rtt
    margin = delay_margin(cfg, spec)
    est_max = max(e for e, _ in rtt.estimates(MAX_ESTIMATE_GROUPS))
    length = LiftedLoop.needed_length(spec, rtt.max_rtt, est_max)
    size = LiftedLoop.size(spec, length)
    if size > MAX_LIFTED_STATES:
        mx = spec.matrices()
        most = (MAX_LIFTED_STATES - 2 * mx.nx) // (2 * mx.nu) - 1
        raise AnalysisUnsupported(
            f"round trips up to {rtt.max_rtt} ticks need {size} lifted states; the analysis "
            f"handles at most {MAX_LIFTED_STATES} (RTTs up to about {most} ticks for this plant)"
        )
    loop = lifted_loop(spec, length)
    modes = network_modes(loop, rtt, pt.feedback, pt.forward)
    typical = round(float(np.arange(rtt.rtt_pmf.size) @ rtt.rtt_pmf))
    radius = constant_rtt_radius(spec, typical)
    out: dict[str, Any] = {
        "delay_margin_s": None if margin is None else margin.delay_s,
        "phase_margin_deg": None if margin is None else math.degrees(margin.phase_rad),
        "crossover_rad_s": None if margin is None else margin.crossover_rad_s,
        "boundary_rtt_ticks": boundary_rtt_ticks(spec) if boundary else None,
        "boundary_scan_ticks": BOUNDARY_SCAN_TICKS if boundary else None,
        "rtt_ticks": typical,
        "spectral_radius": radius,
        "mean_rtt_s": rtt.mean_rtt_ticks * spec.dt,
        "feedback_loss": pt.feedback.rate,
        "forward_loss": pt.forward.rate,
        "overtaken_states": rtt.overtaken,
        "lifted_states": loop.n,
        "modes": modes.n_modes,
    }
    try:
        mom = stationary_moments(loop, modes)
    except ArithmeticError:
        mom = None
    if mom is None or not mom.ms_stable:
        out.update(ms_stable=False, expected_cost=math.inf, expected_rss=math.inf, solver_iterations=None)
    else:
        q, r = weights(cfg, spec)
        mx, nx = loop.mx, loop.nx
        d = mx.ref_state  # the state's reference, x_ref = d w
        sxx, cx = mom.s[:nx, :nx], mom.c[:nx]
        track = sxx - cx @ d.T - d @ cx.T + d @ spec.reference_moment() @ d.T
        cost = float(np.trace(q @ track) + np.trace(r @ mom.uu))
        see = mom.s[nx : 2 * nx, nx : 2 * nx]
        out.update(
            ms_stable=True,
            expected_cost=cost,
            expected_rss=float(np.trace(mx.rss_weight @ see)),
            solver_iterations=mom.iterations,
        )
    out["method"] = _method(spec, rtt, pt)
    out["analysis_cpu_s"] = time.process_time() - t0
    return out


def _method(spec: LoopSpec, rtt: RttModel, pt: _Point) -> str:
    mode = {
        "predictor": "predictor with the exact model",
        "paper": "no predictor (the paper's reading)",
        "delayed_lqr": "no predictor (delayed LQR)",
    }[spec.mode]
    memory = pt.feedback.loss.size > 1 or pt.forward.loss.size > 1
    net = "Markov jump linear system (Gilbert-Elliott states)" if memory else "independent losses"
    delay = "constant RTT" if rtt.constant else "i.i.d. RTT sampled from the channels"
    return (
        f"lifted loop, {mode}, window {spec.width} and hold; {delay}; {net}; "
        "stationary second moments (GMRES), reference of uniform phase; clamp not modelled"
    )


def _simulate_rss(payload: tuple[dict[str, Any], int]) -> tuple[float, bool, int]:
    from ..config import build_config
    from ..sim.offline import simulate

    data, seed = payload
    cfg = build_config(data)
    m = simulate(
        cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"seed": seed})}), trace=False
    ).metrics
    return float(m["rss"]), bool(m["unstable"]), int(m["clamped_ticks"])


def simulate_check(cfg: Config, seeds: int = 20, jobs: int = 1) -> dict[str, Any]:
    """Simulate ``cfg`` at seeds ``sim.seed .. sim.seed + seeds - 1``: the median RSS and how
    many runs were unstable or hit the clamp."""
    from ..config import config_to_dict

    data = config_to_dict(cfg)
    todo = [(data, cfg.sim.seed + i) for i in range(seeds)]
    if jobs > 1:
        from joblib import Parallel, delayed

        rows = Parallel(n_jobs=jobs)(delayed(_simulate_rss)(p) for p in todo)
    else:
        rows = [_simulate_rss(p) for p in todo]
    rss = np.array([r[0] for r in rows])
    return {
        "simulated_rss_median": float(np.median(rss)),
        "simulated_rss_p25": float(np.percentile(rss, 25)),
        "simulated_rss_p75": float(np.percentile(rss, 75)),
        "simulated_seeds": seeds,
        "simulated_unstable": int(sum(r[1] for r in rows)),
        "simulated_clamped_runs": int(sum(r[2] > 0 for r in rows)),
    }
