"""The compiled offline engine: the whole discrete-event run of an axis plant in one kernel.

It is the same loop as :func:`npcs.sim.offline.simulate` with the same control unit and
compensator rules, transcribed into compiled code so a 60 s run takes milliseconds. The
object engine stays the reference: tests require the two to give the same trace to the
last bit over a range of configs (delay functions, loss, reordering, every feature switch,
the brake). Packet sizes come from the codec's size formulas, which tests hold equal to the
length of the encoded bytes.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from ..config import ChannelConfig, Config
from ..control.estimator import HISTORY, baseline_sample, history_store, rls_update_fast
from ..control.lqr import axis_lqr_gain
from ..control.predictor import plan_fast
from ..network.channel import channel_streams, make_delay
from ..network.delay import ConstantDelay, SumOfSinesDelay, TraceDelay
from ..network.wire import control_packet_size, state_packet_size
from ..plants.axis import AxisPlant, make_plants
from ..reference import ReferenceTable
from .metrics import compute_metrics, trace_columns

if TYPE_CHECKING:
    from .offline import RunResult

__all__ = ["simulate_fast", "fast_supported"]

FloatArray = NDArray[np.float64]

# counter slots
(
    C_STATE_SENT,
    C_STATE_DELIVERED,
    C_CONTROL_SENT,
    C_CONTROL_DELIVERED,
    C_CONTROL_BYTES,
    C_STALE,
    C_OLD_STATES,
    C_HOLD,
    C_EARLY,
    C_EMPTY,
    C_BRAKE_TICKS,
    C_BRAKE_TRIPS,
    C_CLAMPS,
    C_OVERRUNS,
    C_TICKS_RUN,
    C_DIVERGED,
    C_N_RTT,
    C_FB_LOST,
    C_FWD_LOST,
    C_FB_QDROP,
    C_FWD_QDROP,
    C_UNANSWERED,
    C_NONFINITE_PLANS,
    C_NONFINITE_INPUTS,
    N_COUNTERS,
) = range(25)


def fast_supported(cfg: Config) -> bool:
    """The compiled engine covers the axis plant; other plants use the object engine."""
    from ..network.engines import needs_objects

    return cfg.plant.kind == "axis" and not needs_objects(cfg)


def _channel_arrays(
    ch: ChannelConfig, delay_rng: np.random.Generator, loss_rng: np.random.Generator, n_draws: int
) -> tuple[Any, ...]:
    d = make_delay(ch.delay, delay_rng)
    if isinstance(d, ConstantDelay):
        kind, base = 0, d.delay
        a1: FloatArray = np.zeros(1)
        a2: FloatArray = a1
        a3: FloatArray = a1
    elif isinstance(d, SumOfSinesDelay):
        kind, base = 1, d.base
        a1, a2, a3 = d.omegas.copy(), d.phases.copy(), d.amplitudes.copy()
    else:
        assert isinstance(d, TraceDelay)
        kind, base = 2, 0.0
        a1, a2, a3 = d.times.copy(), d.delays.copy(), np.zeros(1)
    loss = ch.loss
    if loss.kind == "none" or loss.rate == 0.0:
        lkind, rate, p_gb, p_bg = 0, 0.0, 0.0, 0.0
        uniforms = np.zeros(1)
    else:
        uniforms = loss_rng.random(n_draws)
        rate = float(loss.rate)
        if loss.kind == "bernoulli":
            lkind, p_gb, p_bg = 1, 0.0, 0.0
        else:
            lkind = 2
            p_bg = 1.0 / loss.mean_burst
            p_gb = min(1.0, rate * p_bg / (1.0 - rate))
    rate_bps = -1.0 if ch.rate_bps is None else float(ch.rate_bps)
    queue = -1.0 if ch.queue_bytes is None else float(ch.queue_bytes)
    ip = np.array([kind, lkind], dtype=np.int64)
    fp = np.array([base, rate, p_gb, p_bg, rate_bps, queue])
    return ip, fp, a1, a2, a3, uniforms


@njit(cache=True, nogil=True)
def _delay_at(ip: Any, fp: Any, a1: Any, a2: Any, a3: Any, t: float) -> float:  # pragma: no cover
    kind = ip[0]
    if kind == 0:
        return fp[0]
    if kind == 1:
        d = fp[0]
        for i in range(a1.shape[0]):
            d += a3[i] * math.sin(a1[i] * t + a2[i])
        return d if d > 0.0 else 0.0
    return np.interp(t, a1, a2)


@njit(cache=True, nogil=True)
def _transmit(
    ip: Any, fp: Any, a1: Any, a2: Any, a3: Any, uni: Any, st: Any, t: float, nbytes: float
) -> float:  # pragma: no cover
    """Arrival time, or -1 when lost. ``st``: [draw index, bad state, busy_until, lost, qdrops]."""
    lkind = ip[1]
    lost = False
    if lkind == 1:
        i = int(st[0])
        st[0] += 1
        lost = uni[i] < fp[1]
    elif lkind == 2:
        i = int(st[0])
        st[0] += 1
        if st[1] > 0.5:
            bad = uni[i] >= fp[3]
        else:
            bad = uni[i] < fp[2]
        st[1] = 1.0 if bad else 0.0
        lost = bad
    if lost:
        st[3] += 1
        return -1.0
    depart = t
    rate = fp[4]
    if rate > 0.0:
        start = st[2] if st[2] > t else t
        if fp[5] > 0.0:
            backlog = (start - t) * rate / 8.0
            if backlog + nbytes > fp[5]:
                st[4] += 1
                return -1.0
        depart = start + nbytes * 8.0 / rate
        st[2] = depart
    return depart + _delay_at(ip, fp, a1, a2, a3, t)


@njit(cache=True, nogil=True, inline="always")
def _less(ht: Any, hk: Any, i: int, j: int) -> bool:  # pragma: no cover
    if ht[i] != ht[j]:
        return ht[i] < ht[j]
    return hk[i, 0] < hk[j, 0] or (hk[i, 0] == hk[j, 0] and hk[i, 1] < hk[j, 1])


@njit(cache=True, nogil=True)
def _heap_swap(ht: Any, hk: Any, hs: Any, i: int, j: int) -> None:  # pragma: no cover
    ht[i], ht[j] = ht[j], ht[i]
    hs[i], hs[j] = hs[j], hs[i]
    for c in range(4):
        hk[i, c], hk[j, c] = hk[j, c], hk[i, c]


@njit(cache=True, nogil=True)
def _heap_push(
    ht: Any, hk: Any, hs: Any, n: int, t: float, prio: int, seq: int, kind: int, idx: int, t_sent: float
) -> int:  # pragma: no cover
    """Push onto the array heap of size ``n`` ordered by (time, priority, sequence); new size."""
    i = n
    ht[i] = t
    hk[i, 0] = prio
    hk[i, 1] = seq
    hk[i, 2] = kind
    hk[i, 3] = idx
    hs[i] = t_sent
    while i > 0:
        parent = (i - 1) >> 1
        if _less(ht, hk, i, parent):
            _heap_swap(ht, hk, hs, i, parent)
            i = parent
        else:
            break
    return n + 1


@njit(cache=True, nogil=True)
def _heap_pop(ht: Any, hk: Any, hs: Any, n: int) -> int:  # pragma: no cover
    """Move the smallest entry to slot ``n - 1`` and restore the heap on ``0 .. n-2``; new size."""
    last = n - 1
    _heap_swap(ht, hk, hs, 0, last)
    i = 0
    while True:
        left = 2 * i + 1
        if left >= last:
            break
        child = left
        right = left + 1
        if right < last and _less(ht, hk, right, left):
            child = right
        if _less(ht, hk, child, i):
            _heap_swap(ht, hk, hs, i, child)
            i = child
        else:
            break
    return last


@njit(cache=True, nogil=True)
def _run(
    n_ticks: int,
    dt: float,
    coef: Any,  # (n, 6): phi12, phi22, g1, g2, theta1, theta3
    theta_tab: Any,  # (n, 3)
    noise: Any,  # (n, 2)
    x0: Any,  # (2,)
    ref: Any,  # (1, nref, 2)
    gain: Any,
    limit: float,
    iparams: Any,  # horizon, margin, use_pred, use_int, use_old, use_est, brake_timeout(-1), state/control size, baseline
    fparams: Any,  # lam, p0, initial_rtt_ticks, alpha, brake_gain, divergence
    fb_ip: Any,
    fb_fp: Any,
    fb_a1: Any,
    fb_a2: Any,
    fb_a3: Any,
    fb_u: Any,
    fw_ip: Any,
    fw_fp: Any,
    fw_a1: Any,
    fw_a2: Any,
    fw_a3: Any,
    fw_u: Any,
    rows: Any,
    counters: Any,
    rtt_samples: Any,
) -> None:  # pragma: no cover - compiled; tested against the object engine
    horizon = iparams[0]
    width = iparams[1]
    use_pred = iparams[2] != 0
    use_int = iparams[3] != 0
    use_old = iparams[4] != 0
    use_est = iparams[5] != 0
    brake_timeout = iparams[6]
    state_size = iparams[7]
    control_size = iparams[8]
    baseline = iparams[9]
    answer_every = iparams[10]
    delayed_lqr = iparams[11] != 0
    lam = fparams[0]
    alpha = fparams[3]
    brake_gain = fparams[4]
    divergence = fparams[5]
    k1 = gain[0]
    k2 = gain[1]

    # ---- controller state
    theta = np.zeros((1, 3))
    theta[0, 0] = 1.0
    p = np.zeros((1, 3, 3))
    for i in range(3):
        p[0, i, i] = fparams[1]
    phi = np.empty(3)
    hy = np.zeros(HISTORY)
    hu = np.zeros(HISTORY)
    hyt = np.full(HISTORY, -1, dtype=np.int64)
    hut = np.full(HISTORY, -1, dtype=np.int64)
    est_newest = -1
    rtt_ticks = fparams[2]
    n_rtt = 0
    newest_answer_seen = -1
    newest_state = -1
    fresh_states = 0
    buf_len = max(4 * (horizon + width), 1024)
    buf = np.zeros((1, buf_len))
    base = 0
    plan_end = 0
    plan_last = 0.0
    out = np.empty((1, width))
    y_in = np.empty((1, 4))
    half = width // 2

    # ---- packets in flight: per state tick and per control packet
    pk_answer = np.empty(n_ticks, dtype=np.int64)
    pk_start = np.empty(n_ticks, dtype=np.int64)
    pk_values = np.empty((n_ticks, width))
    n_packets = 0
    sent_samples = np.empty((n_ticks, 4))
    sent_ans = np.empty(n_ticks, dtype=np.int64)
    sent_arr = np.empty(n_ticks, dtype=np.int64)

    # ---- compensator state
    has_newest = False
    c_answer = -1
    c_start = 0
    c_arrival = -1
    c_vals = np.empty(width)
    has_prev = False
    p_start = 0
    p_vals = np.empty(width)
    braking = False
    clamped = False

    # ---- channels: [draw index, bad, busy_until, lost, qdrops]
    fb_st = np.zeros(5)
    fw_st = np.zeros(5)
    if fb_ip[1] == 2:
        fb_st[1] = 1.0 if fb_u[0] < fb_fp[1] else 0.0
        fb_st[0] = 1
    if fw_ip[1] == 2:
        fw_st[1] = 1.0 if fw_u[0] < fw_fp[1] else 0.0
        fw_st[0] = 1

    cap = 2 * n_ticks + 8
    ht = np.empty(cap)
    hk = np.empty((cap, 4), dtype=np.int64)
    hs = np.empty(cap)
    nh = 0
    seq = 0
    in_idx = np.empty(n_ticks, dtype=np.int64)
    in_sent = np.empty(n_ticks)
    in_arr = np.empty(n_ticks)
    n_in = 0

    x1 = x0[0]
    x2 = x0[1]
    xi1 = x0[0]
    xi2 = x0[1]
    y2_prev = 0.0
    u_prev = 0.0
    fwd_in_use = np.nan
    flags_braking = False
    ticks_run = 0
    diverged = False

    for k in range(n_ticks):
        t = k * dt
        # 1. sample, send the state
        y1 = x1 + noise[k, 0]
        y2 = x2 + noise[k, 1]
        sent_samples[k, 0] = y1
        sent_samples[k, 1] = y2
        sent_samples[k, 2] = y2_prev
        sent_samples[k, 3] = u_prev
        sent_ans[k] = c_answer if has_newest else -1
        sent_arr[k] = c_arrival if has_newest else -1
        counters[C_STATE_SENT] += 1
        arrival = _transmit(fb_ip, fb_fp, fb_a1, fb_a2, fb_a3, fb_u, fb_st, t, state_size)
        fb_delay = np.nan
        if arrival >= 0.0:
            fb_delay = arrival - t
            nh = _heap_push(ht, hk, hs, nh, arrival, 1, seq, 0, k, t)
            seq += 1
        # 2. arrivals due by now
        while nh > 0 and ht[0] <= t:
            nh = _heap_pop(ht, hk, hs, nh)
            t_ev = ht[nh]
            kind = hk[nh, 2]
            idx = hk[nh, 3]
            t_sent = hs[nh]
            if kind == 0:
                counters[C_STATE_DELIVERED] += 1
                m = idx
                ans = sent_ans[m]
                arr = sent_arr[m]
                if ans > newest_answer_seen and arr >= ans:
                    newest_answer_seen = ans
                    sample = arr - ans
                    rtt_samples[n_rtt] = sample
                    n_rtt += 1
                    if n_rtt == 1:
                        rtt_ticks = float(sample)
                    else:
                        rtt_ticks += alpha * (sample - rtt_ticks)
                if use_est and baseline <= 1 and m >= 1:
                    z = (sent_samples[m, 1] - sent_samples[m, 2]) / dt
                    if np.isfinite(z) and np.isfinite(sent_samples[m, 3]) and np.isfinite(sent_samples[m, 2]):
                        phi[0] = sent_samples[m, 3]
                        phi[1] = sent_samples[m, 2]
                        phi[2] = 1.0
                        rls_update_fast(theta[0], p[0], phi, z, lam)
                elif use_est and baseline > 1:
                    history_store(hy, hyt, hu, hut, m, sent_samples[m, 1], sent_samples[m, 3])
                    if m > est_newest:
                        est_newest = m
                        ok, ubar, ybar, z = baseline_sample(hy, hyt, hu, hut, m, baseline, dt)
                        if ok:
                            phi[0] = ubar
                            phi[1] = ybar
                            phi[2] = 1.0
                            rls_update_fast(theta[0], p[0], phi, z, lam)
                if m <= newest_state:
                    counters[C_OLD_STATES] += 1
                    continue
                newest_state = m
                fresh_states += 1
                if (fresh_states - 1) % answer_every != 0:
                    counters[C_UNANSWERED] += 1
                    continue
                a = m + math.floor(rtt_ticks + 0.5)
                a_max = m + horizon - width + half
                if a > a_max:
                    a = a_max
                    counters[C_OVERRUNS] += 1
                s = a - half if a - half > m else m
                # planned inputs for m .. a-1
                need = max(a, plan_end, m + horizon) - base
                if need > buf_len:
                    if plan_end > m:
                        nkeep = plan_end - m
                        keep = buf[0, m - base : plan_end - base].copy()
                        buf[:] = 0.0
                        buf[0, :nkeep] = keep
                    else:
                        buf[:] = 0.0
                    base = m
                if plan_end < a:
                    lo = max(plan_end, m) - base
                    buf[0, lo : a - base] = plan_last
                y_in[0, 0] = sent_samples[m, 0]
                y_in[0, 1] = sent_samples[m, 1]
                plan_fast(
                    y_in,
                    theta,
                    gain,
                    dt,
                    use_int,
                    use_pred,
                    use_old,
                    delayed_lqr,
                    m,
                    a,
                    s,
                    buf[:, m - base : a - base],
                    ref,
                    out,
                )
                finite = True
                for j in range(width):
                    if not math.isfinite(out[0, j]):
                        finite = False
                if not finite:
                    counters[C_NONFINITE_PLANS] += 1
                    continue
                end = s + width
                buf[0, a - base : end - base] = out[0, a - s :]
                plan_end = end
                plan_last = out[0, width - 1]
                # encode & send
                pk_answer[n_packets] = m
                pk_start[n_packets] = s
                pk_values[n_packets, :] = out[0, :]
                counters[C_CONTROL_BYTES] += control_size
                counters[C_CONTROL_SENT] += 1
                arr_t = _transmit(fw_ip, fw_fp, fw_a1, fw_a2, fw_a3, fw_u, fw_st, t_ev, control_size)
                if arr_t >= 0.0:
                    nh = _heap_push(ht, hk, hs, nh, arr_t, 1, seq, 1, n_packets, t_ev)
                    seq += 1
                n_packets += 1
            else:
                counters[C_CONTROL_DELIVERED] += 1
                in_idx[n_in] = idx
                in_sent[n_in] = t_sent
                in_arr[n_in] = t_ev
                n_in += 1
        # 3. apply
        for j in range(n_in):
            idx = in_idx[j]
            t_sent = in_sent[j]
            t_arr = in_arr[j]
            if has_newest and pk_answer[idx] <= c_answer:
                counters[C_STALE] += 1
                continue
            if has_newest:
                has_prev = True
                p_start = c_start
                p_vals[:] = c_vals
            has_newest = True
            c_answer = pk_answer[idx]
            c_start = pk_start[idx]
            c_arrival = k
            c_vals[:] = pk_values[idx]
            fwd_in_use = t_arr - t_sent
        n_in = 0
        was_braking = braking
        braking = False
        if not has_newest:
            counters[C_EMPTY] += 1
            u = 0.0
            if brake_timeout >= 0 and k > brake_timeout:
                braking = True
                u = -brake_gain * y2
        else:
            idx = k - c_start
            if idx < 0:
                counters[C_EARLY] += 1
                if has_prev and k >= p_start:
                    u = p_vals[min(k - p_start, width - 1)]
                else:
                    u = c_vals[0]
            elif idx < width:
                u = c_vals[idx]
            else:
                counters[C_HOLD] += 1
                if brake_timeout >= 0 and idx - width >= brake_timeout:
                    braking = True
                    u = -brake_gain * y2
                else:
                    u = c_vals[width - 1]
        if not math.isfinite(u):
            counters[C_NONFINITE_INPUTS] += 1
            braking = True
            u = -brake_gain * y2
            if not math.isfinite(u):
                u = 0.0
        if braking:
            counters[C_BRAKE_TICKS] += 1
            if not was_braking:
                counters[C_BRAKE_TRIPS] += 1
        clamped = abs(u) > limit
        if clamped:
            counters[C_CLAMPS] += 1
            u = max(-limit, min(limit, u))
        flags_braking = braking
        # ideal twin
        yi1 = xi1 + noise[k, 0]
        yi2 = xi2 + noise[k, 1]
        ui = -((yi1 - ref[0, k, 0]) * k1 + (yi2 - ref[0, k, 1]) * k2)
        ui = max(-limit, min(limit, ui))
        # trace
        row = rows[k]
        row[0] = t
        row[1] = x1
        row[2] = x2
        row[3] = xi1
        row[4] = xi2
        row[5] = y1
        row[6] = y2
        row[7] = ref[0, k, 0]
        row[8] = u
        row[9] = ui
        row[10] = theta_tab[k, 0]
        row[11] = theta_tab[k, 1]
        row[12] = theta_tab[k, 2]
        row[13] = theta[0, 0]
        row[14] = theta[0, 1]
        row[15] = theta[0, 2]
        row[16] = rtt_ticks * dt
        row[17] = fwd_in_use
        row[18] = fb_delay
        row[19] = c_answer if has_newest else -1
        # step both plants
        c = coef[k]
        w = c[4] * u + c[5]
        x1 += c[0] * x2 + c[2] * w
        x2 = c[1] * x2 + c[3] * w
        wi = c[4] * ui + c[5]
        xi1 += c[0] * xi2 + c[2] * wi
        xi2 = c[1] * xi2 + c[3] * wi
        y2_prev = y2
        u_prev = u
        ticks_run = k + 1
        if not abs(row[1] - row[3]) <= divergence:  # NaN counts as diverged
            diverged = True
            break
    _ = flags_braking, clamped
    counters[C_TICKS_RUN] = ticks_run
    counters[C_DIVERGED] = 1 if diverged else 0
    counters[C_N_RTT] = n_rtt
    counters[C_FB_LOST] = int(fb_st[3])
    counters[C_FWD_LOST] = int(fw_st[3])
    counters[C_FB_QDROP] = int(fb_st[4])
    counters[C_FWD_QDROP] = int(fw_st[4])


def simulate_fast(cfg: Config) -> RunResult:
    """Run ``cfg`` with the compiled engine; returns a :class:`~npcs.sim.offline.RunResult`."""
    if not fast_supported(cfg):
        raise ValueError(f"the compiled engine does not cover plant.kind = {cfg.plant.kind!r}")
    wall0 = time.perf_counter()
    dt = cfg.sim.time_step_s
    n = cfg.n_ticks
    plant, _, reference = make_plants(cfg, n)
    assert isinstance(plant, AxisPlant)
    ctl = cfg.controller
    ref = ReferenceTable(reference, dt, n + ctl.horizon + ctl.delay_margin + 2).table
    coef = plant.tables.coef
    gain = np.ascontiguousarray(axis_lqr_gain(ctl.q, ctl.r))
    timeout = cfg.compensator.brake_timeout_s
    iparams = np.array(
        [
            ctl.horizon,
            ctl.delay_margin,
            ctl.use_predictor,
            ctl.use_integrator,
            ctl.use_old_control,
            ctl.use_estimator,
            -1 if timeout is None else math.ceil(timeout / dt),
            state_packet_size(1),
            control_packet_size(1, ctl.delay_margin),
            ctl.estimator_baseline_ticks,
            ctl.answer_every,
            ctl.without_predictor == "delayed_lqr",
        ],
        dtype=np.int64,
    )
    fparams = np.array(
        [
            ctl.forgetting_factor,
            ctl.estimator_p0,
            ctl.initial_rtt_s / dt,
            ctl.rtt_smoothing,
            cfg.compensator.brake_gain_per_s,
            cfg.sim.divergence_m,
        ]
    )
    net = cfg.network
    fb = _channel_arrays(net.feedback, *channel_streams(cfg, "feedback"), n + 2)
    fw = _channel_arrays(net.forward, *channel_streams(cfg, "forward"), n + 2)
    columns = trace_columns(1)
    rows = np.full((n, len(columns)), np.nan)
    counters = np.zeros(N_COUNTERS, dtype=np.int64)
    rtt_samples = np.zeros(n, dtype=np.int64)
    _run(  # type: ignore[call-arg]
        n, dt, coef, np.ascontiguousarray(plant.theta), np.ascontiguousarray(plant.noise),
        np.asarray(cfg.plant.initial_state, dtype=float), ref, gain, cfg.plant.accel_limit_mps2,
        iparams, fparams, *fb, *fw, rows, counters, rtt_samples,
    )  # fmt: skip
    from .offline import RunResult

    ticks_run = int(counters[C_TICKS_RUN])
    trace = {name: rows[:ticks_run, i] for i, name in enumerate(columns)}
    counts = {
        "state_packets_sent": int(counters[C_STATE_SENT]),
        "state_packets_delivered": int(counters[C_STATE_DELIVERED]),
        "control_packets_sent": int(counters[C_CONTROL_SENT]),
        "control_packets_delivered": int(counters[C_CONTROL_DELIVERED]),
        "control_bytes": int(counters[C_CONTROL_BYTES]),
        "stale_packets": int(counters[C_STALE]),
        "old_states": int(counters[C_OLD_STATES]),
        "hold_ticks": int(counters[C_HOLD]),
        "early_ticks": int(counters[C_EARLY]),
        "empty_ticks": int(counters[C_EMPTY]),
        "brake_ticks": int(counters[C_BRAKE_TICKS]),
        "brake_trips": int(counters[C_BRAKE_TRIPS]),
        "clamped_ticks": int(counters[C_CLAMPS]),
        "horizon_overruns": int(counters[C_OVERRUNS]),
        "unanswered_states": int(counters[C_UNANSWERED]),
        "nonfinite_plans": int(counters[C_NONFINITE_PLANS]),
        "nonfinite_inputs": int(counters[C_NONFINITE_INPUTS]),
    }
    metrics = compute_metrics(
        cfg,
        trace,
        n_axes=1,
        ticks_run=ticks_run,
        diverged=bool(counters[C_DIVERGED]),
        rtt_samples_ticks=rtt_samples[: counters[C_N_RTT]].tolist(),
        lqr_gain=gain,
        counts=counts,
        wall_time_s=time.perf_counter() - wall0,
    )
    return RunResult(cfg, metrics, trace)
