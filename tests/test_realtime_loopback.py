"""Real-time loopback runs: plant and controller processes over UDP through the channel relay.

Each run is a few seconds of wall clock. Thresholds come from the offline run of the same
config and seed (the real-time loop is the same loop with a wall clock and sockets, so its
RSS may be larger, by the issue's bound at most 3 times) or from the delay functions and
the brake's dynamics.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npcs.config import load_config
from npcs.network.auth import ControllerGuard, PlantGuard, generate_key
from npcs.network.channel import make_delay
from npcs.network.wire import CONTROL, ControlPacket, StatePacket, peek
from npcs.realtime import REALTIME_KEYS, LoopbackRun
from npcs.realtime.clock import cpu_steal
from npcs.result import read_trace, write_run
from npcs.seeding import stream
from npcs.sim.offline import simulate

RSS_FACTOR = 3.0


def _max_delay(cfg, direction: str) -> float:
    """The largest delay the channel gives over the run [s], from its delay function."""
    ch = getattr(cfg.network, direction)
    d = make_delay(ch.delay, stream(cfg.sim.seed, f"{direction}.delay", ch.delay.seed))
    return float(d.at_array(np.arange(0.0, cfg.sim.duration_s + 1.0, 0.001)).max())


def _realtime_json(overrides: list[str], *args: str) -> dict:
    """``npcs realtime ARGS --json`` on a loopback (a one-run key): its metrics."""
    env = {k: v for k, v in os.environ.items() if k != "NPCS_KEY"}
    r = subprocess.run(
        [sys.executable, "-m", "npcs.realtime", "realtime", *args, "--json", "--quiet"]
        + [a for o in overrides for a in ("--set", o)],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_loopback_run_from_the_command_line_matches_offline(tmp_path):
    """``npcs realtime --json --out``: the offline metrics plus the real-time ones, the offline
    trace columns, and a loop that performs like the offline one."""
    overrides = ["sim.duration_s=3", "sim.eval_start_s=1"]
    cfg = load_config(None, overrides)
    out = tmp_path / "rt"
    m = _realtime_json(overrides, "--out", str(out))
    offline = simulate(cfg)
    om = offline.metrics
    # every key of `npcs simulate --json`, and the real-time ones
    assert set(om) <= set(m)
    assert set(REALTIME_KEYS) <= set(m)
    assert m["authenticated"] is True and m["controller_exit"] == 0 and m["plant_exit"] == 0
    # the host's steal over the run: a share, read from /proc/stat where there is one
    stolen = m["host_steal_fraction"]
    assert (stolen is None) == (cpu_steal() is None) and (stolen is None or 0.0 <= stolen < 1.0)
    # the whole run, every tick
    n = cfg.n_ticks
    assert m["sim_time_s"] == pytest.approx(cfg.sim.duration_s)
    assert m["state_packets_sent"] == n and not m["diverged"]
    # a clean run refuses nothing, and the watchdog never trips once the loop is closed
    assert m["packets_rejected_total"] == 0
    assert m["watchdog_trips"] == 0
    # performance: RSS within the bound of the offline run of the same config and seed
    assert m["rss"] <= RSS_FACTOR * om["rss"], (m["rss"], om["rss"])
    # the RTT is the offline one plus scheduling and compute: well inside two ticks
    dt = cfg.sim.time_step_s
    assert abs(m["mean_rtt_s"] - om["mean_rtt_s"]) <= 2 * dt
    # measured one-way delays, packet by packet: what the relay applied plus its own lateness,
    # loopback and wake-ups; never less (up to timestamping order, 0.5 ms), on average < 1 tick
    for direction in ("forward", "feedback"):
        excess = m[f"{direction}_delay_excess_mean_s"]
        assert -5e-4 <= excess <= dt, (direction, excess)
        assert abs(m[f"{direction}_delay_mean_s"] - m["relay"][direction]["applied_delay_mean_s"]) <= dt
    # timing figures are present and sane (their targets are the benchmark's business)
    assert 0.0 <= m["tick_lateness_p50_s"] <= m["tick_lateness_p99_s"] <= m["tick_lateness_max_s"]
    assert 0.0 < m["compute_time_p50_s"] <= m["compute_time_p99_s"]
    # --out writes the offline runner's files, with its trace columns
    assert {p.name for p in out.iterdir()} >= {"config.toml", "metrics.json", "trace.parquet"}
    write_run(offline, tmp_path / "off")
    rt_trace = read_trace(out / "trace.parquet")
    off_trace = read_trace(tmp_path / "off" / "trace.parquet")
    assert list(rt_trace) == list(off_trace)
    assert len(rt_trace["t"]) == n
    assert np.isfinite(rt_trace["theta_hat1"]).all()
    assert json.loads((out / "metrics.json").read_text())["rss"] == pytest.approx(m["rss"])


def test_forged_replayed_and_cross_session_packets_are_refused_during_a_run():
    """Another socket sends forged, replayed and foreign-session packets to both nodes while
    the loop runs: each is refused and counted under its reason, none is applied, and the
    run performs as without them."""
    cfg = load_config(None, ["sim.duration_s=3", "sim.eval_start_s=1"])
    key = generate_key()
    captured: dict[str, list[bytes]] = {"forward": [], "feedback": []}

    def tap(direction: str, data: bytes, _t: float) -> None:
        h = peek(data, tag=32)
        # once the handshake is done: control packets, and state packets echoing the epoch
        if len(captured[direction]) < 50 and (h.type == CONTROL if direction == "forward" else h.epoch != 0):
            captured[direction].append(data)

    sent = {"forged_c": 0, "forged_s": 0, "replay_c": 0, "replay_s": 0, "cross_c": 0, "cross_s": 0}
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def attack(run: LoopbackRun) -> None:
        rng = np.random.default_rng(7)
        plant, ctrl = run.plant_address, run.controller_address
        epoch = peek(captured["forward"][0], tag=32).epoch  # in clear: the header is not secret
        wrong = ControllerGuard(generate_key())  # the right session and epoch, the wrong key
        wrong.session, wrong.epoch = run.session, epoch
        foreign_c = ControllerGuard(key)
        foreign_c.session, foreign_c.epoch = run.session ^ 0xFFFF, epoch
        foreign_s = PlantGuard(key, session=run.session ^ 0xFFFF)
        for i in range(40):
            cp = ControlPacket(5 + i, 8 + i, rng.standard_normal((1, 16)) * 50.0)
            attacker.sendto(wrong.seal(cp), plant)  # forged: wrong key
            attacker.sendto(foreign_c.seal(cp), plant)  # right key, another session
            sp = StatePacket(3 + i, rng.standard_normal((1, 4)))
            attacker.sendto(bytes(rng.bytes(116)), ctrl)  # forged: random bytes
            attacker.sendto(foreign_s.seal(sp), ctrl)
            sent["forged_c"] += 1
            sent["cross_c"] += 1
            sent["forged_s"] += 1
            sent["cross_s"] += 1
        for data in captured["forward"][:30]:  # authentic, already delivered
            attacker.sendto(data, plant)
            sent["replay_c"] += 1
        for data in captured["feedback"][:30]:
            attacker.sendto(data, ctrl)
            sent["replay_s"] += 1

    run = LoopbackRun(cfg, key=key, tap=tap, schedule=[(1.0, attack), (1.8, attack)])
    try:
        result = run.run()
    finally:
        attacker.close()
    m = result.metrics
    plant_rej, ctrl_rej = m["packets_rejected"]["plant"], m["packets_rejected"]["controller"]
    assert sent["replay_c"] == 60 and sent["replay_s"] == 60
    # exactly the attack, by reason: nothing genuine refused, nothing forged let through
    assert plant_rej["auth"] == sent["forged_c"]
    assert plant_rej["session"] == sent["cross_c"]
    assert plant_rej["replay"] + plant_rej["too_old"] == sent["replay_c"]
    assert sum(plant_rej.values()) == sent["forged_c"] + sent["cross_c"] + sent["replay_c"]
    # random bytes fail the checks that need no key (cheapest first), or else the tag
    garbage = ("short", "magic", "version", "length", "type", "auth")
    assert sum(ctrl_rej[r] for r in garbage) == sent["forged_s"]
    assert ctrl_rej["session"] == sent["cross_s"]
    assert ctrl_rej["replay"] + ctrl_rej["too_old"] == sent["replay_s"]
    assert sum(ctrl_rej.values()) == sent["forged_s"] + sent["cross_s"] + sent["replay_s"]
    # nothing applied: every packet the plant took in is one the relay delivered
    valid = m["plant_counts"]["control_packets_valid"]
    assert valid <= m["relay"]["forward"]["forwarded"]
    assert m["clamped_ticks"] == 0  # the forged values (|u| ~ 50 m/s^2) never reached the plant
    offline = simulate(cfg)
    assert m["rss"] <= RSS_FACTOR * offline.metrics["rss"]


def test_killed_controller_leaves_the_plant_at_rest():
    """Pause the controller (the watchdog brakes, then releases when packets return), then
    kill it: the plant brakes within the watchdog bound and is at rest a second later."""
    cfg = load_config(
        None,
        ["sim.duration_s=4.2", "sim.eval_start_s=1", "plant.variation='none'"],
    )
    dt = cfg.sim.time_step_s
    t_stop, t_cont, t_kill = 0.6, 1.4, 2.0

    def sig(s: int):
        def hook(run: LoopbackRun) -> None:
            assert run.controller is not None
            os.kill(run.controller.proc.pid, s)

        return hook

    run = LoopbackRun(
        cfg,
        schedule=[
            (t_stop, sig(signal.SIGSTOP)),
            (t_cont, sig(signal.SIGCONT)),
            (t_kill, sig(signal.SIGKILL)),
        ],
    )
    result = run.run()
    m, tr = result.metrics, result.trace
    assert m["controller_exit"] == -signal.SIGKILL
    assert m["sim_time_s"] == pytest.approx(cfg.sim.duration_s)
    # Latest trip after the controller goes silent at t: its last packet arrives by
    # t + d_fwd_max and answers a state sent by t, so its window ends by t + RTT_max + M/2 T
    # (the window is centred on the predicted arrival); the brake follows watchdog_s later.
    rtt_max = _max_delay(cfg, "forward") + _max_delay(cfg, "feedback")
    slack = 0.1  # scheduling on a busy 2-core machine, a few ticks
    trip_bound = rtt_max + cfg.controller.delay_margin / 2 * dt + cfg.realtime.watchdog_s + slack
    episodes = [(a, b) for a, b in m["brake_episodes"] if a > m["first_control_s"]]
    assert m["watchdog_trips"] == len(episodes) == 2, m["brake_episodes"]
    (a1, b1), (a2, b2) = episodes
    assert t_stop < a1 <= t_stop + trip_bound
    # resumes when valid packets come back: the first fresh answer arrives within a forward delay
    assert b1 is not None and t_cont < b1 <= t_cont + _max_delay(cfg, "forward") + slack
    assert t_kill < a2 <= t_kill + trip_bound and b2 is None
    # at rest one second after the trip: v decays as (1 - g T)^k under u = -g (v + noise); the
    # noise leaves a stationary std of sigma_n sqrt(g T / (2 - g T)) [m/s]
    g = cfg.compensator.brake_gain_per_s
    k_trip = round(a2 / dt)
    k_rest = k_trip + round(1.0 / dt)
    assert k_rest < len(tr["t"])
    v_trip = abs(tr["x2"][k_trip])
    sigma_v = cfg.plant.noise_std[1] * math.sqrt(g * dt / (2 - g * dt))
    bound_v = v_trip * (1 - g * dt) ** (k_rest - k_trip) + 6 * sigma_v
    assert np.abs(tr["x2"][k_rest:]).max() <= bound_v, (np.abs(tr["x2"][k_rest:]).max(), bound_v)
    # and it did not run away: the position moves at most v/g after the trip (plus noise)
    drift = np.abs(tr["x1"][k_trip:] - tr["x1"][k_trip]).max()
    assert drift <= v_trip / g + 0.01
    # braking all the way to the end of the run
    assert np.all(np.abs(tr["u"][k_trip + 1 :] + g * tr["y2"][k_trip + 1 :]) < 1e-9)


_FLOODER = r"""
import socket, sys, time
ports = [int(p) for p in sys.argv[1].split(",")]
templates = [bytearray(bytes.fromhex(t)) for t in sys.argv[2].split(",")]
rate, duration = float(sys.argv[3]), float(sys.argv[4])
for b in templates:
    b[-1] ^= 0x5A
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sent = [0] * len(ports)
seq = 1 << 62
end = time.monotonic() + duration
nxt = time.monotonic()
while time.monotonic() < end:
    time.sleep(max(nxt - time.monotonic(), 0))
    nxt += 40 / rate
    for i in range(40):
        j = i % len(ports)
        seq += 1
        templates[j][24:32] = seq.to_bytes(8, "big")
        try:
            s.sendto(templates[j], ("127.0.0.1", ports[j]))
            sent[j] += 1
        except OSError:
            pass
print(",".join(map(str, sent)))
"""


def test_a_flood_of_bad_tags_at_both_nodes_is_counted_and_the_loop_stays_closed():
    """20,000 datagrams/s with the run's session, epoch and fresh numbers in clear but a
    wrong tag, at both nodes for 1.5 s: each one read is refused as ``auth`` (nothing else
    refused, nothing applied), what the kernel dropped is counted, and the loop stays
    closed (the flood's timing figures are ``benchmarks/bench_flood.py``'s)."""
    cfg = load_config(None, ["sim.duration_s=3", "sim.eval_start_s=1"])
    templates: dict[int, bytes] = {}

    def tap(direction: str, data: bytes, _t: float) -> None:
        h = peek(data, tag=32)
        if h.type == CONTROL or h.epoch:
            templates[h.type] = data

    proc: dict[str, subprocess.Popen[str]] = {}

    def start(run: LoopbackRun) -> None:
        ports = f"{run.plant_address[1]},{run.controller_address[1]}"
        hexes = f"{templates[CONTROL].hex()},{templates[1].hex()}"
        proc["p"] = subprocess.Popen(
            [sys.executable, "-c", _FLOODER, ports, hexes, "20000", "1.5"], stdout=subprocess.PIPE, text=True
        )

    result = LoopbackRun(cfg, tap=tap, schedule=[(1.0, start)]).run()
    out, _ = proc["p"].communicate(timeout=30)
    sent_plant, sent_ctrl = (int(x) for x in out.split(","))
    m = result.metrics
    rej_p, rej_c = m["packets_rejected"]["plant"], m["packets_rejected"]["controller"]
    drops = m["kernel_drops"]
    # 20,000/s asked for, half to each node for 1.5 s; a loaded machine sends fewer, but a
    # flood it must be: at least 2,000/s at each node, 16 times the plant's own rate
    assert sent_plant > 3_000 and sent_ctrl > 3_000, (sent_plant, sent_ctrl)
    for rej, sent, dropped in ((rej_p, sent_plant, drops["plant"]), (rej_c, sent_ctrl, drops["controller"])):
        assert sum(rej.values()) == rej["auth"]  # only the flood is refused, all for its tag
        # the kernel's drops may include the run's own packets (at most one a tick each way)
        assert dropped >= 0 and rej["auth"] + dropped <= sent + cfg.n_ticks
        assert rej["auth"] >= sent // 2  # most of it was read and refused, not left unseen
    assert m["state_packets_sent"] == cfg.n_ticks and not m["diverged"]
    assert m["watchdog_trips"] == 0, m["brake_episodes"]
    assert m["clamped_ticks"] == 0
    assert m["rss"] <= RSS_FACTOR * simulate(cfg).metrics["rss"]


@pytest.mark.parametrize(
    "controller",
    [
        ("controller.tracking=servo", "controller.state_filter=kalman"),
        ("controller.kind=mpc", "controller.state_filter=kalman"),
    ],
    ids=["servo+kalman", "mpc+kalman"],
)
def test_the_controllers_beyond_the_paper_close_the_loop_in_real_time(controller):
    """The servo law with the Kalman filter, and the MPC, run in the controller node: the loop
    closes, nothing is refused, the controller's time and the MPC's counters are reported, and
    the servo's error to the reference stays within the real-time bound of the offline run's
    (the MPC's depends on its solve time against the tick, which a loaded machine stretches)."""
    overrides = ["sim.duration_s=4", "sim.eval_start_s=2", *controller]
    m = _realtime_json(overrides)
    om = simulate(load_config(None, overrides)).metrics
    assert m["controller_exit"] == 0 and m["plant_exit"] == 0
    assert m["packets_rejected_total"] == 0 and not m["diverged"]
    assert m["control_packets_sent"] > 0.5 * m["state_packets_sent"]
    assert 0.0 < m["controller_compute_p50_s"] <= m["controller_compute_p99_s"]
    assert m["mpc_infeasible"] == 0 and m["mpc_overruns"] >= 0
    if "controller.kind=mpc" not in controller:
        assert m["reference_rms_error_m"] <= RSS_FACTOR * om["reference_rms_error_m"], (
            m["reference_rms_error_m"],
            om["reference_rms_error_m"],
        )


def test_a_linear_plant_closes_its_loop_over_udp_in_real_time():
    """The DC motor of examples/dc_motor.toml (plant.kind = "lti", three rows): the real-time
    nodes drive the same planner and plant as the offline run, the loop closes and its RSS is
    within the loopback tests' factor of the offline run's."""
    motor = str(Path(__file__).resolve().parent.parent / "examples" / "dc_motor.toml")
    overrides = ["sim.duration_s=4", "sim.eval_start_s=2"]
    m = _realtime_json(overrides, motor)
    om = simulate(load_config(motor, overrides)).metrics
    assert m["controller_exit"] == 0 and m["plant_exit"] == 0 and not m["diverged"]
    assert m["packets_rejected_total"] == 0 and m["n_axes"] == 3
    assert m["control_packets_sent"] > 0.5 * m["state_packets_sent"]
    assert m["rss"] <= RSS_FACTOR * om["rss"], (m["rss"], om["rss"])
