"""From the nodes' records to a run result: the offline trace and metrics, plus real-time ones.

The plant's record gives the true, ideal and measured states, inputs and tick timing; the
controller's log gives, per state packet it answered, its parameter estimate and RTT
estimate and when it read and answered the packet. Both clocks are the host's
CLOCK_MONOTONIC, so the controller's quantities are placed on the plant's ticks by time (the
newest answer given before a tick started, as the offline trace records the controller's
state at each tick) and one-way delays are measured end to end: from the sender's ``sendto``
to the moment the receiving node read the datagram.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..control.unit import UNIT_COUNTERS, run_gain
from ..metrics import AXIS_NAMES, PER_AXIS, metrics_from_trace
from ..model import NOMINAL_THETA
from ..network.auth import REJECT_REASONS
from ..result import RunResult
from .clock import percentiles
from .controller_node import LOG_COLUMNS, controller_summary
from .plant_node import PlantRecord, brake_episodes

__all__ = ["assemble", "REALTIME_KEYS"]

FloatArray = NDArray[np.float64]

REALTIME_KEYS = (
    "tick_lateness_p50_s",
    "tick_lateness_p99_s",
    "tick_lateness_max_s",
    "late_ticks",
    "missed_ticks",
    "compute_time_p50_s",
    "compute_time_p99_s",
    "forward_delay_mean_s",
    "forward_delay_p99_s",
    "feedback_delay_mean_s",
    "feedback_delay_p99_s",
    "packets_rejected",
    "host_steal_fraction",
)
"""The keys ``npcs realtime`` adds to the metrics of ``npcs simulate``."""

_COL = {name: i for i, name in enumerate(LOG_COLUMNS)}


def _mean_p99(v: FloatArray) -> tuple[float | None, float | None]:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None, None
    return float(v.mean()), float(np.percentile(v, 99))


def assemble(
    cfg: Config,
    plant: PlantRecord,
    controller: tuple[FloatArray, dict[str, int]] | None,
    *,
    relay: dict[str, Any] | None = None,
    relay_packets: dict[str, FloatArray] | None = None,
    wall_time_s: float = math.nan,
    host_steal_fraction: float | None = None,
    extra: dict[str, Any] | None = None,
) -> RunResult:
    """Merge the records of one run into a :class:`~npcs.sim.offline.RunResult`.

    Parameters
    ----------
    cfg : Config
    plant : PlantRecord
    controller : (rows, counts) or None
        The controller's log (see :class:`~npcs.realtime.controller_node.ControllerLog`);
        None when there is none (a standalone plant), which leaves the controller's columns
        NaN and its counts 0.
    relay : dict, optional
        The relay's statistics, reported as they are.
    relay_packets : dict, optional
        Per direction, the relay's rows of (sequence number, applied delay [s], lateness [s]);
        with them the excess of each measured one-way delay over the delay the channel
        applied is reported (what real time adds: relay lateness, loopback, wake-ups).
    wall_time_s : float
    host_steal_fraction : float, optional
        The share of CPU time the machine's hypervisor took during the run
        (:func:`~npcs.realtime.clock.steal_fraction`); None where unknown.
    extra : dict, optional
        More keys for the metrics (e.g. how the controller process ended).
    """
    dt = cfg.sim.time_step_s
    view = _ControllerView(cfg, plant, controller)
    trace = _trace(plant, dt, view.theta_hat, view.rtt_est, view.fwd_in_use, view.fb_delay)
    metrics = metrics_from_trace(
        trace,
        n_axes=plant.n_axes,
        time_step=dt,
        eval_start_s=cfg.sim.eval_start_s,
        accel_limit=cfg.plant.accel_limit_mps2,
        ticks_run=plant.ticks_run,
        diverged=plant.diverged,
        rtt_samples_ticks=view.rtt_samples,
        lqr_gain=run_gain(cfg),
        counts=_counts(plant, view.csum),
        wall_time_s=wall_time_s,
        compute_s=(view.csum.get("compute_time_p50_s"), view.csum.get("compute_time_p99_s")),
    )
    more: dict[str, Any] = {}
    if controller is None:  # only the controller's log knows these: unknown, not zero
        more.update(dict.fromkeys(_CONTROLLER_ONLY))
    more.update(_realtime_keys(cfg, plant, view, controller is not None))
    if relay_packets is not None:
        more.update(_delay_excess(relay_packets, view))
    if relay is not None:
        more["relay"] = relay
    more["host_steal_fraction"] = host_steal_fraction
    if extra:
        more.update(extra)
    return RunResult(cfg, metrics.with_extra(**more), trace)


_CONTROLLER_ONLY = (
    "state_packets_delivered",
    "control_packets_sent",
    "control_bytes",
    "controller_bytes_per_s",
    *UNIT_COUNTERS,
    "controller_compute_p50_s",
    "controller_compute_p99_s",
)


class _ControllerView:
    """The controller's log placed on the plant's ticks (its newest answer before each tick
    started), and the one-way delays measured end to end."""

    def __init__(
        self, cfg: Config, plant: PlantRecord, controller: tuple[FloatArray, dict[str, int]] | None
    ) -> None:
        n, na = plant.ticks_run, plant.n_axes
        self.theta_hat = np.tile(np.asarray(NOMINAL_THETA, dtype=float), (n, na, 1))
        self.rtt_est = np.full(n, cfg.controller.initial_rtt_s)
        self.fb_delay = np.full(n, np.nan)
        self.fwd_in_use = np.full(n, np.nan)
        self.fwd_all = np.zeros(0)
        self.fwd_seq = np.zeros(0, dtype=np.int64)
        self.fb_seq_delay: tuple[NDArray[np.int64], FloatArray] = (np.zeros(0, dtype=np.int64), np.zeros(0))
        self.rtt_samples: list[int] = []
        self.csum: dict[str, Any] = controller_summary(np.zeros((0, len(LOG_COLUMNS) + 3 * na)), {})
        if controller is None:
            return
        rows_all, counts = controller
        rows = rows_all[rows_all[:, _COL["session"]] == 0] if rows_all.size else rows_all
        self.csum = controller_summary(rows, counts)
        if rows.shape[0]:
            self._place(cfg, plant, rows)
            self._forward(plant, rows)

    def _place(self, cfg: Config, plant: PlantRecord, rows: FloatArray) -> None:
        n, na, dt = plant.ticks_run, plant.n_axes, cfg.sim.time_step_s
        t_tick = plant.epoch + np.arange(n) * dt + plant.lateness
        idx = np.searchsorted(rows[:, _COL["t_done"]], t_tick, side="right") - 1
        have = idx >= 0
        w = len(LOG_COLUMNS)
        self.theta_hat[have] = rows[idx[have], w:].reshape(-1, na, 3)
        self.rtt_est[have] = rows[idx[have], _COL["rtt_s"]]
        ticks = rows[:, _COL["tick"]].astype(np.int64)
        ok = (ticks >= 0) & (ticks < n)
        self.fb_delay[ticks[ok]] = rows[ok, _COL["t_recv"]] - plant.t_state[ticks[ok]]
        # the plant's state packet of tick k has sequence number k + 1
        self.fb_seq_delay = (ticks[ok] + 1, rows[ok, _COL["t_recv"]] - plant.t_state[ticks[ok]])
        samples = rows[:, _COL["rtt_sample"]]
        self.rtt_samples = [int(s) for s in samples[samples >= 0]]

    def _forward(self, plant: PlantRecord, rows: FloatArray) -> None:
        seqs = rows[:, _COL["seq"]]
        sent = seqs >= 1
        if not sent.any():
            return
        size = int(seqs[sent].max()) + 1
        send_time = np.full(size, np.nan)
        send_time[seqs[sent].astype(np.int64)] = rows[sent, _COL["t_done"]]
        arr_time = np.full(size, np.nan)
        arr = plant.arrivals
        if arr.size:
            s = arr[:, 0].astype(np.int64)
            inside = (s >= 1) & (s < size)
            self.fwd_all = arr[inside, 1] - send_time[s[inside]]
            self.fwd_seq = s[inside]
            arr_time[s[inside]] = arr[inside, 1]
        use = plant.in_use_seq.astype(np.int64)
        known = (use >= 1) & (use < size)
        self.fwd_in_use[known] = arr_time[use[known]] - send_time[use[known]]


def _counts(plant: PlantRecord, csum: dict[str, Any]) -> dict[str, int | None]:
    """The counters of :data:`npcs.metrics.COUNT_KEYS`, from whichever node knows each."""
    pc = plant.counts
    return {
        "state_packets_sent": pc.get("state_packets_sent", 0),
        "state_packets_delivered": csum["state_packets_valid"],
        "control_packets_sent": csum["control_packets_sent"],
        "control_packets_delivered": pc.get("control_packets_valid", 0),
        "control_bytes": csum["control_bytes"],
        "stale_packets": pc.get("stale_packets", 0),
        "old_states": csum["old_states"],
        "hold_ticks": pc.get("hold_ticks", 0),
        "early_ticks": pc.get("early_ticks", 0),
        "empty_ticks": pc.get("empty_ticks", 0),
        "brake_ticks": pc.get("brake_ticks", 0),
        "brake_trips": pc.get("brake_trips", 0),
        "clamped_ticks": pc.get("clamped_ticks", 0),
        "nonfinite_inputs": pc.get("nonfinite_inputs", 0),
        "horizon_overruns": csum["horizon_overruns"],
        "unanswered_states": csum["unanswered_states"],
        "nonfinite_plans": csum["nonfinite_plans"],
        "mpc_infeasible": csum["mpc_infeasible"],
        "mpc_overruns": csum["mpc_overruns"],
        **plant.plant_counters,
    }


def _realtime_keys(
    cfg: Config, plant: PlantRecord, view: _ControllerView, has_controller: bool
) -> dict[str, Any]:
    """What only a real-time run has: timing, measured delays, rejections, brake episodes."""
    dt, pc, csum = cfg.sim.time_step_s, plant.counts, view.csum
    lat50, lat99, latmax = percentiles(plant.lateness, (50.0, 99.0, 100.0))
    work50, work99, workmax = percentiles(plant.work, (50.0, 99.0, 100.0))
    fwd_mean, fwd_p99 = _mean_p99(view.fwd_all)
    fb_mean, fb_p99 = _mean_p99(view.fb_delay)
    episodes = brake_episodes(plant.braking, dt)
    got = np.flatnonzero(plant.in_use_answer >= 0)
    first_control_s = float(got[0] * dt) if got.size else None
    rejected_plant = {r: int(plant.rejected.get(r, 0)) for r in REJECT_REASONS}
    rejected_ctrl = dict(csum["packets_rejected"])
    return {
        "mode": "realtime",
        "tick_lateness_p50_s": lat50,
        "tick_lateness_p99_s": lat99,
        "tick_lateness_max_s": latmax,
        "late_ticks": pc.get("late_ticks", 0),
        "missed_ticks": pc.get("missed_ticks", 0),
        "tick_work_p50_s": work50,
        "tick_work_p99_s": work99,
        "tick_work_max_s": workmax,
        "compute_time_p50_s": csum["compute_time_p50_s"],
        "compute_time_p99_s": csum["compute_time_p99_s"],
        "compute_time_max_s": csum["compute_time_max_s"],
        "forward_delay_mean_s": fwd_mean,
        "forward_delay_p99_s": fwd_p99,
        "feedback_delay_mean_s": fb_mean,
        "feedback_delay_p99_s": fb_p99,
        "packets_rejected": {"plant": rejected_plant, "controller": rejected_ctrl},
        "packets_rejected_total": sum(rejected_plant.values()) + sum(rejected_ctrl.values()),
        "kernel_drops": {"plant": pc.get("kernel_drops"), "controller": csum["kernel_drops"]},
        "watchdog_s": cfg.realtime.watchdog_s,
        "brake_episodes": [list(e) for e in episodes],
        "first_control_s": first_control_s,
        "watchdog_trips": sum(1 for a, _ in episodes if first_control_s is not None and a > first_control_s),
        "stopped_early": plant.stopped_early,
        "session": f"{plant.session:016x}",
        "controller_report": has_controller,
        "plant_counts": dict(pc),
    }


def _delay_excess(relay_packets: dict[str, FloatArray], view: _ControllerView) -> dict[str, Any]:
    """Per direction, how much each measured one-way delay exceeds what the relay applied."""
    out: dict[str, Any] = {}
    for name, (seqs, measured) in (
        ("forward", (view.fwd_seq, view.fwd_all)),
        ("feedback", view.fb_seq_delay),
    ):
        rp = relay_packets.get(name)
        e50, e99, emean = None, None, None
        if rp is not None and rp.size and seqs.size:
            applied = dict(zip(rp[:, 0].astype(np.int64).tolist(), rp[:, 1].tolist(), strict=True))
            ex = np.array(
                [
                    m_ - applied[q]
                    for q, m_ in zip(seqs.tolist(), measured.tolist(), strict=True)
                    if q in applied
                ]
            )
            ex = ex[np.isfinite(ex)]
            if ex.size:
                emean = float(ex.mean())
                e50, e99 = (float(v) for v in np.percentile(ex, [50, 99]))
        out[f"{name}_delay_excess_mean_s"] = emean
        out[f"{name}_delay_excess_p50_s"] = e50
        out[f"{name}_delay_excess_p99_s"] = e99
    return out


def _trace(
    plant: PlantRecord,
    dt: float,
    theta_hat: FloatArray,
    rtt_est: FloatArray,
    fwd: FloatArray,
    fb: FloatArray,
) -> dict[str, FloatArray]:
    """The offline runner's trace columns (see :func:`npcs.metrics.trace_columns`)."""
    n = plant.ticks_run
    na = plant.n_axes
    per_axis: dict[str, FloatArray] = {
        "x1": plant.x[:, :, 0],
        "x2": plant.x[:, :, 1],
        "x1_ideal": plant.xi[:, :, 0],
        "x2_ideal": plant.xi[:, :, 1],
        "y1": plant.y[:, :, 0],
        "y2": plant.y[:, :, 1],
        "r": plant.r,
        "u": plant.u,
        "u_ideal": plant.ui,
        "theta1": plant.theta[:, :, 0],
        "theta2": plant.theta[:, :, 1],
        "theta3": plant.theta[:, :, 2],
        "theta_hat1": theta_hat[:, :, 0],
        "theta_hat2": theta_hat[:, :, 1],
        "theta_hat3": theta_hat[:, :, 2],
    }
    trace: dict[str, FloatArray] = {"t": np.arange(n, dtype=np.float64) * dt}
    for q in PER_AXIS:
        for i in range(na):
            name = q if na == 1 else f"{q}_{AXIS_NAMES[i]}"
            trace[name] = np.ascontiguousarray(per_axis[q][:, i], dtype=float)
    trace["rtt_estimate"] = np.asarray(rtt_est, dtype=float)
    trace["forward_delay"] = np.asarray(fwd, dtype=float)
    trace["feedback_delay"] = np.asarray(fb, dtype=float)
    trace["packet_in_use"] = np.asarray(plant.in_use_answer, dtype=float)
    return trace
