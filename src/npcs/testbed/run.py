"""One real-time run over the testbed, and what it measured: :func:`run_testbed`.

The order of a run:

1. bring the testbed up with the run's config, unless it is up (then the link emulator is
   reconfigured instead);
2. start the controller in B and the plant in A and wait until both are ready;
3. start the cross traffic between E and F and let it settle for ``warmup_s``;
4. reconfigure the emulator with ``t = 0`` of its delay functions at tick 0 (which also
   starts its counters afresh), start the delay probes, and start the plant;
5. when the plant has run its ticks, stop the controller, read the emulator's counters,
   stop the probes and the cross traffic, and merge everything into one result;
6. remove every process it started, its working directory, and the testbed too if it
   brought it up.

Step 6 happens however the run ends: normally, by an error, or by Ctrl-C. After a SIGKILL,
the processes it started die with it (the kernel signals them, PR_SET_PDEATHSIG), its
working directory lives under the testbed's state directory (``down`` removes it), and the
next run removes what is left of it first; a run refuses a testbed another live run uses.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..config import ChannelConfig, Config, DelayConfig, NetworkConfig, build_config, config_to_dict
from ..realtime.clock import cpu_steal, steal_fraction
from ..result import RunResult
from .cross import CrossTraffic
from .emulator import DIRECTIONS
from .linux import check_available
from .nodes import NodePair
from .probe import summarise
from .procs import spawn
from .topology import DEFAULT_NAME, Testbed

__all__ = ["run_testbed", "run_testbed_result", "offline_equivalent", "with_overrides", "testbed_metrics"]

START_LEAD_S = 0.3
"""Tick 0 is this long after the emulator was reconfigured and the probes started."""


def with_overrides(
    cfg: Config, *, cross_load: float | None = None, duration_s: float | None = None
) -> Config:
    """``cfg`` with the cross-traffic load and the run's duration replaced (validated again)."""
    if cross_load is None and duration_s is None:
        return cfg
    data = config_to_dict(cfg)
    if cross_load is not None:
        data.setdefault("testbed", {}).setdefault("cross", {})["load"] = cross_load
    if duration_s is not None:
        data.setdefault("sim", {})["duration_s"] = duration_s
    return build_config(data)


def _path_configs(cfg: Config, name: str) -> tuple[DelayConfig, Any]:
    if cfg.testbed.channels == "network":
        ch: ChannelConfig = getattr(cfg.network, name)
        return ch.delay, ch.loss
    p = getattr(cfg.testbed, name)
    return DelayConfig(**p.delay.model_dump()), p.loss


def offline_equivalent(cfg: Config) -> Config:
    """The offline config whose channels are the testbed's bottleneck without cross traffic.

    Each channel gets the direction's delay function and loss (same random streams, so the
    same phases and the same loss draws per packet). The capacity is left out: at 25 Mbit/s
    the loop's ~200-byte packets take 0.06 ms to send and never queue behind each other.
    """
    chans = {}
    for name in ("forward", "feedback"):
        delay, loss = _path_configs(cfg, name)
        chans[name] = ChannelConfig(delay=delay, loss=loss)
    net = NetworkConfig(**chans)
    return cfg.model_copy(update={"network": net})


def _direction_summary(d: dict[str, Any]) -> dict[str, Any]:
    cross_tcp = d["cross_tcp"]["throughput_bps"]
    cross_udp = d["cross_udp"]["throughput_bps"]
    return {
        "bottleneck_delay_s": d["loop_delay_s"],
        "lateness_s": d["lateness_s"],
        "loop_lateness_s": d["loop_lateness_s"],
        "loop_lost": d["loop"]["lost"],
        "loop_queue_drops": d["loop"]["queue_drops"],
        "cross_tcp_bps": cross_tcp,
        "cross_udp_bps": cross_udp,
        "cross_bps": cross_tcp + cross_udp,
        "cross_lost": d["cross_tcp"]["lost"] + d["cross_udp"]["lost"],
        "cross_queue_drops": d["cross_tcp"]["queue_drops"] + d["cross_udp"]["queue_drops"],
        "throughput_bps": d["throughput_bps"],
        "max_backlog_bytes": d["max_backlog_bytes"],
        "window_s": d["window_s"],
    }


def testbed_metrics(
    cfg: Config,
    emu: dict[str, Any],
    probes: dict[str, Any] | None,
    cross: CrossTraffic,
) -> dict[str, Any]:
    """The ``testbed`` part of a run's metrics, and the flat keys derived from it."""
    dirs = {name: _direction_summary(emu["directions"][name]) for name in DIRECTIONS}
    configured = {}
    for name in DIRECTIONS:
        delay, loss = _path_configs(cfg, name)
        configured[name] = {"delay_kind": delay.kind, "delay_base_s": delay.base_s, "loss_rate": loss.rate}
    probe_summary = summarise(probes, emu) if probes is not None else None
    tb: dict[str, Any] = {
        "capacity_bps": cfg.testbed.capacity_bps,
        "queue_bytes": cfg.testbed.queue_bytes,
        "channels": cfg.testbed.channels,
        "configured": configured,
        "emulator_priority": emu.get("priority"),
        "directions": dirs,
        "cross": {
            "load": cfg.testbed.cross.load,
            "offered_bps": cross.plan.total_bps,
            "offered_tcp_bps": cross.plan.tcp_bps,
            "offered_udp_bps": cross.plan.udp_bps,
            "iperf3": cross.iperf_report() if cross.plan.tcp_bps > 0 else None,
        },
        "probes": probe_summary,
    }
    flat: dict[str, Any] = {}
    for name in DIRECTIONS:
        bd = dirs[name]["bottleneck_delay_s"]
        flat[f"bottleneck_{name}_delay_mean_s"] = bd["mean"]
        flat[f"bottleneck_{name}_delay_p99_s"] = bd["p99"]
        flat[f"cross_{name}_bps"] = dirs[name]["cross_bps"]
        if probe_summary is not None:
            ow = probe_summary[name]["one_way_s"]
            flat[f"probe_{name}_delay_mean_s"] = ow["mean"]
            flat[f"probe_{name}_delay_p99_s"] = ow["p99"]
    return {"testbed": tb, **flat}


def run_testbed_result(
    cfg: Config,
    *,
    cross_load: float | None = None,
    duration_s: float | None = None,
    name: str = DEFAULT_NAME,
    keep_up: bool = False,
    warmup_s: float = 2.5,
    probe_rate_hz: float = 50.0,
    compare_offline: bool = True,
    workdir: Path | None = None,
    status: Callable[[dict[str, Any]], None] | None = None,
    cipher: str = "hmac",
) -> RunResult:
    """Like :func:`run_testbed`, but returns the whole :class:`~npcs.sim.offline.RunResult`
    (metrics and the per-tick trace, as ``npcs realtime`` and ``npcs simulate`` give)."""
    check_available()
    cfg = with_overrides(cfg, cross_load=cross_load, duration_s=duration_s)
    tb = Testbed(name)
    tb.check_free()  # another live run: refused before anything is touched
    brought_up = _bring_up(tb, cfg, keep_up)
    own_dir, stale = tb.claim_run()
    if stale:
        roles = ", ".join(sorted({r.role for r in stale}))
        print(
            f"npcs testbed: warning: {tb.name}: stopped {len(stale)} processes an earlier run left ({roles})",
            file=sys.stderr,
        )
    if workdir is None:
        workdir = own_dir
    nodes = NodePair(tb, cfg, workdir, cipher=cipher)
    cross = CrossTraffic(
        tb, cfg.testbed, duration_s=warmup_s + cfg.sim.duration_s + 0.5, log_dir=workdir / "cross"
    )
    probe_proc = None
    try:
        nodes.start()
        cross.start()
        settle = time.monotonic() + (warmup_s if cross.active else 0.0)
        while time.monotonic() < settle:
            time.sleep(min(0.1, settle - time.monotonic() + 1e-3))
        epoch = time.monotonic() + START_LEAD_S
        tb.client().request({"cmd": "configure", "config": config_to_dict(cfg), "origin_s": epoch})
        probe_out = workdir / "probes.json"
        if probe_rate_hz > 0:
            probe_proc = _start_probes(tb, cfg, probe_rate_hz, probe_out, workdir)
        nodes.go(epoch)
        steal0 = cpu_steal()
        t0 = time.monotonic()
        nodes.wait(timeout_s=START_LEAD_S + cfg.sim.duration_s + 60.0, on_status=status)
        wall = time.monotonic() - t0
        stolen = steal_fraction(steal0)
        nodes.stop()
        probes = _read_probes(probe_proc, probe_out)
        emu = tb.client().request({"cmd": "stats", "records": probes is not None}, timeout_s=10.0)
        cross.wait(timeout_s=2.0)
        cross.stop()
        result = nodes.result(wall_time_s=wall, host_steal_fraction=stolen, extra={"testbed_name": tb.name})
        result.metrics = result.metrics.with_extra(**testbed_metrics(cfg, emu, probes, cross))
        if compare_offline:
            result.metrics = result.metrics.with_extra(**offline_comparison(cfg, result.metrics))
        return result
    finally:
        try:
            nodes.stop()
            cross.stop()
            if probe_proc is not None:
                tb.stop([probe_proc[1]], grace_s=1.0)
        finally:
            tb.release_run(own_dir)
            if brought_up and not keep_up:
                tb.down()


def _bring_up(tb: Testbed, cfg: Config, keep_up: bool) -> bool:
    """Reconfigure a testbed that is up, or bring one up; True when this run brought it up."""
    if tb.is_up():
        tb.client().request({"cmd": "configure", "config": config_to_dict(cfg)})
        return False
    tb.up(cfg, tied=not keep_up)  # a half-dead one is taken down first
    return True


def _start_probes(tb: Testbed, cfg: Config, rate_hz: float, out: Path, workdir: Path) -> tuple[Any, Any]:
    argv = [
        sys.executable, "-m", "npcs.testbed.probe",
        "--a-netns", tb.ns("A"), "--b-netns", tb.ns("B"),
        "--duration", repr(cfg.sim.duration_s), "--rate", repr(rate_hz),
        "--drain", "0.8", "--out", str(out),
    ]  # fmt: skip
    p, rec = spawn(argv, role="probe", log=workdir / "probe.log")
    tb.record(rec)
    return p, rec


def _read_probes(probe_proc: tuple[Any, Any] | None, out: Path) -> Any:
    if probe_proc is None:
        return None
    try:
        probe_proc[0].wait(timeout=5.0)
        return json.loads(out.read_text())
    except (OSError, ValueError):
        return None


def offline_comparison(cfg: Config, metrics: Any) -> dict[str, Any]:
    """The offline run of the same config and seed (the bottleneck's delay and loss as its
    channels) beside a testbed run: its RSS, the ratio, whether it diverged."""
    from ..sim.offline import simulate

    off = simulate(offline_equivalent(cfg), trace=False).metrics
    rss, off_rss = metrics.get("rss"), off.get("rss")
    return {
        "offline_rss": off_rss,
        "rss_ratio": rss / off_rss if rss is not None and off_rss else None,
        "offline_diverged": off.get("diverged"),
    }


def run_testbed(
    cfg: Config,
    *,
    cross_load: float | None = None,
    duration_s: float | None = None,
    name: str = DEFAULT_NAME,
    keep_up: bool = False,
    warmup_s: float = 2.5,
    probe_rate_hz: float = 50.0,
    compare_offline: bool = True,
    out: Path | None = None,
    cipher: str = "hmac",
) -> dict[str, Any]:
    """Run the real-time plant and controller over the testbed; return the run's metrics.

    Parameters
    ----------
    cfg : Config
        The run: everything ``npcs realtime`` uses, plus the ``testbed`` section (bottleneck
        capacity, queue, per-direction delay and loss, cross traffic).
    cross_load : float, optional
        Overrides ``testbed.cross.load``: the cross traffic's mean load per direction as a
        fraction of the capacity (0 for none).
    duration_s : float, optional
        Overrides ``sim.duration_s`` [s].
    name : str
        Testbed instance (namespace prefix). Used if it is up, else brought up for the run.
    keep_up : bool
        Leave a testbed this call brought up running afterwards.
    warmup_s : float
        Cross traffic runs this long before tick 0 [s].
    probe_rate_hz : float
        Delay probes per second each way between A and B (0: none).
    compare_offline : bool
        Also run :func:`offline_equivalent` offline and report ``offline_rss`` and
        ``rss_ratio`` (real time over offline).
    out : Path, optional
        Write config, metrics and trace there, as ``npcs realtime --out`` does.
    cipher : {"hmac", "aead"}
        The nodes' protocol version, as ``npcs realtime --cipher``.

    Returns
    -------
    dict
        The metrics of ``npcs realtime --json`` (RSS, tick lateness, compute time, one-way
        delays measured by the nodes, rejections, ...) plus: ``testbed`` (per direction: the
        bottleneck delay of the loop's packets, the emulator's release lateness, losses and
        queue drops, cross-traffic throughput by kind; the probes' one-way and added delay;
        the offered cross load), the flat keys ``bottleneck_{forward,feedback}_delay_{mean,p99}_s``,
        ``probe_{forward,feedback}_delay_{mean,p99}_s``, ``cross_{forward,feedback}_bps``, and
        ``offline_rss``, ``rss_ratio``. Times in seconds, rates in bit/s. JSON-ready.

    Raises
    ------
    TestbedUnavailable
        Not root, no TUN, or no ``ip``.
    ConfigError
        A bad override.
    OSError
        A process that could not be started (e.g. D-ITG or iperf3 missing), or a node failure.
    """
    from ..result import json_ready, write_run

    result = run_testbed_result(
        cfg,
        cross_load=cross_load,
        duration_s=duration_s,
        name=name,
        keep_up=keep_up,
        warmup_s=warmup_s,
        probe_rate_hz=probe_rate_hz,
        compare_offline=compare_offline,
        cipher=cipher,
    )
    if out is not None:
        write_run(result, out)
    metrics: dict[str, Any] = json_ready(result.metrics)
    return metrics
