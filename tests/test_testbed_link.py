"""The testbed's pure parts, no root needed: the link model (delay, rate, drop-tail queue), the
release heap, packet classification, the cross-traffic plan, probe statistics, the config,
the emulator's select loop over socket pairs standing in for TUN devices, and the
command line's refusals."""

from __future__ import annotations

import math
import os
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs.cli import main
from npcs.config import ConfigError, load_config
from npcs.network.channel import Channel
from npcs.network.delay import ConstantDelay, SumOfSinesDelay
from npcs.network.loss import BernoulliLoss
from npcs.testbed import linux
from npcs.testbed.cross import TCP_IP_PACKET, TCP_MSS, UDP_IP_OVERHEAD, iperf_client_argv, itg_script, plan
from npcs.testbed.emulator import (
    CROSS_TCP,
    CROSS_UDP,
    LOOP,
    OTHER,
    PROBE,
    PROBE_PORT,
    Emulator,
    build_links,
    classify,
    probe_seq,
)
from npcs.testbed.link import LinkDirection, ReleaseHeap, backlog_bytes, select_timeout, serialisation_s
from npcs.testbed.probe import summarise
from npcs.testbed.topology import check_name

# ----------------------------------------------------------------------------- link model


def test_serialisation_and_backlog_math() -> None:
    assert serialisation_s(1500, 25e6) == pytest.approx(0.48e-3)
    assert serialisation_s(0, 1e6) == 0.0
    # 1 ms of work left at 8 Mbit/s is 1000 bytes
    assert backlog_bytes(1.0, 1.001, 8e6) == pytest.approx(1000.0)
    assert backlog_bytes(2.0, 1.001, 8e6) == 0.0


def test_admit_constant_delay_and_back_to_back_queueing() -> None:
    link = LinkDirection(rate_bps=8e6, queue_bytes=10_000, delay=ConstantDelay(0.125))
    a = link.admit(10.0, 1000)
    assert a is not None
    assert a.wait_s == 0.0
    assert a.serialisation_s == pytest.approx(1e-3)
    assert a.due_s == pytest.approx(10.0 + 1e-3 + 0.125)
    # a second packet at the same instant waits for the first to be sent
    b = link.admit(10.0, 500)
    assert b is not None
    assert b.wait_s == pytest.approx(1e-3)
    assert b.due_s == pytest.approx(10.0 + 1.5e-3 + 0.125)
    # once the link is idle again there is no wait
    c = link.admit(11.0, 1000)
    assert c is not None and c.wait_s == 0.0


def test_drop_tail_bound_counts_bytes_not_packets() -> None:
    link = LinkDirection(rate_bps=8e6, queue_bytes=3000, delay=ConstantDelay(0.0))
    assert link.admit(0.0, 1000) is not None
    assert link.admit(0.0, 1000) is not None
    assert link.admit(0.0, 1000) is not None  # exactly full: 3000 bytes
    assert link.admit(0.0, 1) is None  # one more byte does not fit
    assert link.queue_drops == 1
    assert link.backlog_bytes(0.0) == pytest.approx(3000.0)
    # 1 ms later one packet has left: a 1000-byte packet fits, a 1001-byte one does not
    assert link.admit(1e-3, 1001) is None
    assert link.admit(1e-3, 1000) is not None
    assert link.queue_drops == 2
    assert link.admitted == 4


def test_loss_comes_before_the_queue_and_can_be_waived() -> None:
    rng = np.random.default_rng(1)
    link = LinkDirection(
        rate_bps=1e6, queue_bytes=1500, delay=ConstantDelay(0.0), loss=BernoulliLoss(0.5, rng)
    )
    results = [link.admit(float(i), 100) for i in range(2000)]
    lost = sum(r is None for r in results)
    assert link.lost == lost
    assert 900 < lost < 1100
    assert link.queue_drops == 0
    before = link.lost
    assert all(link.admit(5000.0 + i, 100, lossy=False) is not None for i in range(100))
    assert link.lost == before


def test_rate_limit_long_run_throughput_equals_capacity() -> None:
    """Offered at twice the capacity, the link carries exactly its capacity and drops the rest."""
    rate = 2e6
    link = LinkDirection(rate_bps=rate, queue_bytes=20_000, delay=ConstantDelay(0.01))
    size, gap = 1000, 1000 * 8 / (2 * rate)
    dues = [a.due_s for i in range(4000) if (a := link.admit(i * gap, size)) is not None]
    span = dues[-1] - dues[0]
    carried = (len(dues) - 1) * size * 8 / span
    assert carried == pytest.approx(rate, rel=1e-6)
    assert link.queue_drops > 1500
    # packets leave one serialisation time apart once the queue is busy
    assert np.allclose(np.diff(dues[-100:]), size * 8 / rate)


@settings(max_examples=60, deadline=None)
@given(
    gaps=st.lists(st.floats(0, 5e-3, allow_nan=False), min_size=1, max_size=200),
    sizes=st.lists(st.integers(20, 1500), min_size=200, max_size=200),
    seed=st.integers(0, 2**32 - 1),
    queue=st.integers(1500, 20_000),
)
def test_link_agrees_with_the_offline_channel(
    gaps: list[float], sizes: list[int], seed: int, queue: int
) -> None:
    """Two forms that must agree: the emulator's link and the offline Channel, same draws."""
    rate = 4e6

    def parts() -> tuple[SumOfSinesDelay, BernoulliLoss]:
        return (
            SumOfSinesDelay(0.125, 0.1, 0.4, 20, np.random.default_rng(seed)),
            BernoulliLoss(0.2, np.random.default_rng(seed + 1)),
        )

    d1, l1 = parts()
    d2, l2 = parts()
    link = LinkDirection(rate_bps=rate, queue_bytes=queue, delay=d1, loss=l1)
    chan = Channel(d2, l2, rate_bps=rate, queue_bytes=queue)
    t = 0.0
    for gap, size in zip(gaps, sizes, strict=False):
        t += gap
        a = link.admit(t, size)
        b = chan.transmit(t, size)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert a.due_s == pytest.approx(b, abs=1e-12)
            assert a.due_s >= t  # never delivered before it was read
            assert a.due_s == pytest.approx(t + a.wait_s + a.serialisation_s + a.delay_s)
    assert link.lost == chan.lost and link.queue_drops == chan.queue_drops


def test_delay_origin_and_keep_order() -> None:
    class Falling(ConstantDelay):
        def at(self, t: float) -> float:
            return max(0.0, 0.5 - 2.0 * t)  # falls 2 s per s: a later packet overtakes

    free = LinkDirection(rate_bps=1e9, queue_bytes=10**6, delay=Falling(0.0), origin_s=100.0)
    a, b = free.admit(100.0, 100), free.admit(100.3, 100)
    assert a is not None and b is not None
    assert a.delay_s == pytest.approx(0.5)  # t is measured from the origin
    assert b.due_s < a.due_s  # reordered, as offline
    assert b.delay_s == 0.0  # clipped at zero
    fifo = LinkDirection(rate_bps=1e9, queue_bytes=10**6, delay=Falling(0.0), origin_s=100.0, keep_order=True)
    a, b = fifo.admit(100.0, 100), fifo.admit(100.3, 100)
    assert a is not None and b is not None
    assert b.due_s == a.due_s


def test_release_heap_order_and_ties() -> None:
    h: ReleaseHeap[str] = ReleaseHeap()
    assert h.next_due() is None and len(h) == 0
    for due, item in [(3.0, "c"), (1.0, "a"), (2.0, "b1"), (2.0, "b2"), (5.0, "e")]:
        h.push(due, item)
    assert h.next_due() == 1.0
    assert h.pop_due(0.5) == []
    assert h.pop_due(2.0) == [(1.0, "a"), (2.0, "b1"), (2.0, "b2")]  # ties in push order
    assert h.pop() == (3.0, "c")
    assert len(h) == 1 and h.next_due() == 5.0


def test_select_timeout_sleeps_until_the_spin_window() -> None:
    assert select_timeout(0.0, None, 1e-4, 0.1) == 0.1
    assert select_timeout(0.0, 0.05, 1e-4, 0.1) == pytest.approx(0.0499)
    assert select_timeout(0.0, 5.0, 1e-4, 0.1) == 0.1
    assert select_timeout(0.0, 5e-5, 1e-4, 0.1) == 0.0  # inside the window: spin
    assert select_timeout(1.0, 0.5, 1e-4, 0.1) == 0.0  # overdue


# ----------------------------------------------------------------------------- packets


def _ipv4(src: str, dst: str, proto: int, payload: bytes, dport: int = 9) -> bytes:
    if proto == 17:
        body = struct.pack("!HHHH", 40000, dport, 8 + len(payload), 0) + payload
    else:
        body = payload
    hdr = struct.pack(
        "!BBHHHBBH4s4s",
        0x45,
        0,
        20 + len(body),
        0,
        0,
        64,
        proto,
        0,
        socket.inet_aton(src),
        socket.inet_aton(dst),
    )
    return hdr + body


def test_classify_by_source_subnet_and_protocol() -> None:
    assert classify(_ipv4("10.70.1.2", "10.70.3.2", 17, b"x" * 100)) == LOOP
    assert classify(_ipv4("10.70.3.2", "10.70.1.2", 17, b"x" * 100)) == LOOP
    assert classify(_ipv4("10.70.2.2", "10.70.4.2", 6, b"x" * 40)) == CROSS_TCP
    assert classify(_ipv4("10.70.4.2", "10.70.2.2", 17, b"x" * 40)) == CROSS_UDP
    assert classify(_ipv4("10.70.0.1", "10.70.4.2", 1, b"x" * 40)) == OTHER
    assert classify(_ipv4("192.168.1.1", "10.70.4.2", 17, b"x")) == OTHER
    assert classify(b"\x60" + b"\0" * 39) == OTHER  # IPv6
    assert classify(b"") == OTHER
    probe = _ipv4("10.70.1.2", "10.70.3.2", 17, struct.pack("!Q", 1234) + b"\0" * 20, dport=PROBE_PORT)
    assert classify(probe) == PROBE
    assert probe_seq(probe) == 1234
    assert probe_seq(_ipv4("10.70.1.2", "10.70.3.2", 17, b"\0" * 20, dport=9)) == -1
    assert probe_seq(_ipv4("10.70.1.2", "10.70.3.2", 17, b"\0" * 4, dport=PROBE_PORT)) == -1


# ----------------------------------------------------------------------------- config


def test_testbed_config_defaults_and_partial_overrides() -> None:
    cfg = load_config(None, [])
    tb = cfg.testbed
    assert tb.capacity_bps == 25e6
    assert tb.forward.delay.kind == "constant" and tb.forward.delay.base_s == 0.125
    assert tb.feedback.loss.rate == 0.0
    # overriding one field of a delay keeps its kind: still the paper's constant delay
    cfg = load_config(None, ["testbed.forward.delay.base_s=0.05"])
    assert cfg.testbed.forward.delay.kind == "constant"
    assert cfg.testbed.forward.delay.base_s == 0.05
    assert cfg.testbed.feedback.delay.base_s == 0.125
    for bad, key in [
        ("testbed.capacity_bps=0", "testbed.capacity_bps"),
        ("testbed.cross.load=1.5", "testbed.cross.load"),
        ("testbed.cross.packet_bytes=[1000, 100]", "testbed.cross"),
        ("testbed.queue_bytes=10", "testbed.queue_bytes"),
        ("testbed.bogus=1", "testbed.bogus"),
    ]:
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_config(None, [bad])


def test_build_links_uses_the_offline_random_streams() -> None:
    from npcs.network.channel import make_delay
    from npcs.seeding import stream

    cfg = load_config(None, ["testbed.forward.delay.kind=sines", "sim.seed=7"])
    fb, fwd = build_links(cfg, origin_s=50.0)
    offline = make_delay(cfg.testbed.forward.delay, stream(7, "forward.delay"))
    for t in (0.0, 0.37, 3.1):
        assert fwd.delay.at(t) == offline.at(t)
    assert fb.delay.at(1.0) == 0.125
    assert fwd.origin_s == 50.0 and fwd.rate_bps == 25e6
    # 'network' takes the offline channels as they are
    cfg = load_config(None, ["testbed.channels=network"])
    fb, fwd = build_links(cfg, origin_s=0.0)
    assert isinstance(fwd.delay, SumOfSinesDelay)


def test_check_name() -> None:
    assert check_name("npcs-tb") == "npcs-tb"
    for bad in ("tb", "npcs-", "npcs-UPPER", "npcs-a/b", "npcs-" + "x" * 20):
        with pytest.raises(ConfigError):
            check_name(bad)


# ----------------------------------------------------------------------------- cross traffic


def test_cross_plan_rates_add_up_to_the_load() -> None:
    cfg = load_config(None, ["testbed.cross.load=0.4", "testbed.cross.tcp_share=0.25"])
    p = plan(cfg.testbed)
    assert p.total_bps == pytest.approx(10e6)
    assert p.tcp_bps == pytest.approx(2.5e6) and p.udp_bps == pytest.approx(7.5e6)
    cx = cfg.testbed.cross
    duty = cx.mean_on_s / (cx.mean_on_s + cx.mean_off_s)
    mean_ip = (cx.packet_bytes[0] + cx.packet_bytes[1]) / 2 + UDP_IP_OVERHEAD
    mean_udp = sum(f.peak_pps * duty * mean_ip * 8 for f in p.itg_flows)
    assert mean_udp == pytest.approx(p.udp_bps)
    assert len(p.itg_flows) == cx.pareto_flows
    assert len({f.port for f in p.itg_flows}) == cx.pareto_flows
    # Pareto scale from the mean: mean = shape * scale / (shape - 1)
    f = p.itg_flows[0]
    assert f.shape * f.on_scale_ms / (f.shape - 1) == pytest.approx(1e3 * cx.mean_on_s)
    assert p.iperf_stream_bps * p.tcp_streams == pytest.approx(p.tcp_bps * TCP_MSS / TCP_IP_PACKET)
    script = itg_script(p, "10.70.4.2", 12.5)
    lines = script.strip().splitlines()
    assert len(lines) == cx.pareto_flows
    assert all("-a 10.70.4.2" in x and "-t 12500" in x and "-B V 1.5" in x and "-T UDP" in x for x in lines)
    argv = iperf_client_argv(p, "10.70.4.2", 12.2)
    assert argv[:3] == ["iperf3", "--client", "10.70.4.2"]
    assert argv[argv.index("--time") + 1] == "13"
    assert "--fq-rate" in argv and "--bidir" not in argv


def test_cross_plan_extremes() -> None:
    none = plan(load_config(None, ["testbed.cross.load=0"]).testbed)
    assert none.total_bps == 0 and not none.itg_flows and none.tcp_bps == 0
    tcp_only = plan(load_config(None, ["testbed.cross.tcp_share=1"]).testbed)
    assert not tcp_only.itg_flows and tcp_only.tcp_bps == pytest.approx(10e6)


# ----------------------------------------------------------------------------- probes


def test_summarise_joins_probes_with_the_emulator_records() -> None:
    base = 1_000_000_000_000
    probes = {
        name: {
            "sent": 4,
            "seq": [0, 1, 2],
            "t_send_ns": [base, base + 10_000_000, base + 20_000_000],
            "t_recv_ns": [
                base + 125_200_000,
                base + 10_000_000 + 125_100_000,
                base + 20_000_000 + 126_300_000,
            ],
        }
        for name in ("feedback", "forward")
    }
    cols = ["seq", "t_read", "wait_s", "serialisation_s", "delay_s", "t_release"]
    # the emulator's clock (t_read, t_release) is another than the probes': only its differences count
    rows = [
        [0, 50.0001, 0.0, 0.0, 0.125, 50.1252],
        [1, 50.0100, 0.0, 0.0, 0.125, 50.1350],
        [2, 50.0205, 0.001, 0.0002, 0.125, 50.1467],
    ]
    emu = {
        "directions": {n: {"probe_records": {"columns": cols, "rows": rows}} for n in ("feedback", "forward")}
    }
    s = summarise(probes, emu)
    fb = s["feedback"]
    assert fb["lost"] == 1 and fb["received"] == 3
    assert fb["one_way_s"]["mean"] == pytest.approx((0.1252 + 0.1251 + 0.1263) / 3)
    assert fb["added_s"]["mean"] == pytest.approx((0.0002 + 0.0001 + 0.0013) / 3)
    assert fb["unmodelled_s"]["max"] == pytest.approx(0.0002)
    assert fb["matched"] == 3
    # the unmodelled part split: the emulator's hold less d + w + s, and the way to and from it
    hold_error = [0.1251 - 0.125, 0.125 - 0.125, 0.1262 - 0.1262]
    path = [0.1252 - 0.1251, 0.1251 - 0.125, 0.1263 - 0.1262]
    assert fb["hold_error_s"]["mean"] == pytest.approx(np.mean(hold_error), abs=1e-12)
    assert fb["path_s"]["mean"] == pytest.approx(np.mean(path), abs=1e-12)
    assert fb["hold_error_s"]["mean"] + fb["path_s"]["mean"] == pytest.approx(fb["unmodelled_s"]["mean"])
    assert summarise(probes)["forward"].get("added_s") is None


def test_host_steal_is_read_from_proc_stat(tmp_path: Path) -> None:
    from npcs.realtime.clock import cpu_steal, steal_fraction

    stat = tmp_path / "stat"
    # user nice system idle iowait irq softirq steal guest guest_nice
    stat.write_text("cpu  100 0 50 800 10 0 5 35 0 0\ncpu0 50 0 25 400 5 0 2 18 0 0\n")
    before = cpu_steal(str(stat))
    assert before == (35, 1000)
    stat.write_text("cpu  150 0 70 1000 10 0 5 65 0 0\n")
    after = cpu_steal(str(stat))
    assert after == (65, 1300)
    assert steal_fraction(before, after) == pytest.approx(30 / 300)
    assert steal_fraction(after, after) is None and steal_fraction(None, after) is None
    stat.write_text("intr 1 2 3\n")
    assert cpu_steal(str(stat)) is None and cpu_steal(str(tmp_path / "missing")) is None
    live = cpu_steal()
    assert live is None or 0 <= live[0] <= live[1]


# ----------------------------------------------------------------------------- the loop


def _mk_ctrl(tmp_path: Path) -> socket.socket:
    path = str(tmp_path / "emu.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)
    s.listen(4)
    s.setblocking(False)
    return s


def test_emulator_loop_over_socket_pairs(tmp_path: Path) -> None:
    """The real select loop, with datagram socket pairs in place of the two TUN devices."""
    c_emu, c_host = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    d_emu, d_host = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    for s in (c_emu, d_emu):
        s.setblocking(False)
    cfg = load_config(
        None,
        [
            "testbed.forward.delay.base_s=0.03",
            "testbed.feedback.delay.base_s=0.02",
            "testbed.capacity_bps=1e6",
        ],
    )
    ctrl = _mk_ctrl(tmp_path)
    emu = Emulator(c_emu.fileno(), d_emu.fileno(), ctrl, cfg, origin_s=time.monotonic())
    th = threading.Thread(target=emu.run, daemon=True)
    th.start()
    try:
        size = 125  # 1 ms at 1 Mbit/s
        pkt = _ipv4("10.70.1.2", "10.70.3.2", 17, b"\0" * (size - 28))
        assert len(pkt) == size
        d_host.settimeout(2.0)
        c_host.settimeout(2.0)
        delays = []
        for _ in range(5):
            t0 = time.monotonic()
            c_host.send(pkt)  # C -> D: feedback, 20 ms + 1 ms serialisation
            assert d_host.recv(2048) == pkt
            delays.append(time.monotonic() - t0)
            time.sleep(0.005)
        assert min(delays) >= 0.021 - 1e-4
        assert float(np.median(delays)) < 0.021 + 0.003
        t0 = time.monotonic()
        d_host.send(_ipv4("10.70.3.2", "10.70.1.2", 17, b"\0" * 97))  # D -> C: forward, 30 ms
        c_host.recv(2048)
        assert time.monotonic() - t0 >= 0.031 - 1e-4
        # a burst of 10 leaves one serialisation time (1 ms) apart: the last cannot arrive before
        # 10 serialisation times plus the 20 ms delay. (Timed from the send, not between receive
        # timestamps, which a descheduled reader compresses.)
        t_burst = time.monotonic()
        for _ in range(10):
            c_host.send(pkt)
        for _ in range(10):
            d_host.recv(2048)
        assert time.monotonic() - t_burst >= 0.02 + 10 * 1e-3 - 2e-4
        time.sleep(0.05)  # the loop counts a packet just after writing it
        st_ = emu.handle({"cmd": "stats"})
        fb = st_["directions"]["feedback"]
        assert fb["loop"]["packets_out"] == 15 and fb["loop"]["bytes_out"] == 15 * size
        assert fb["loop_delay_s"]["n"] == 15
        assert fb["lateness_s"]["max"] < 0.02  # generous: CI machines are shared
        assert emu.handle({"cmd": "bogus"})["error"].startswith("unknown command")
    finally:
        emu.stopping = True
        th.join(timeout=2.0)
    assert not th.is_alive()
    for s in (c_emu, c_host, d_emu, d_host, ctrl):
        s.close()


# ----------------------------------------------------------------------------- refusals


def test_cli_refuses_without_root(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    for argv in (["testbed", "up"], ["testbed", "down"], ["testbed", "status"], ["testbed", "run"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "needs root" in err[0]


def test_cli_refuses_without_tun(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 0)
    real = os.path.exists
    monkeypatch.setattr(linux.os.path, "exists", lambda p: False if p == "/dev/net/tun" else real(p))
    assert main(["testbed", "up"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "TUN" in err[0]


def test_cli_bad_config_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["testbed", "run", "--set", "testbed.cross.load=2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "testbed.cross.load" in err[0]
    assert main(["testbed", "up", "--name", "Bad Name"]) == 2
    assert "testbed name" in capsys.readouterr().err


def test_no_stray_nan_in_plan() -> None:
    p = plan(load_config(None, ["testbed.cross.load=1", "testbed.cross.tcp_share=0"]).testbed)
    assert all(math.isfinite(f.peak_pps) and f.peak_pps > 0 for f in p.itg_flows)


def test_trace_delay_on_the_bottleneck_resolves_its_path(tmp_path: Path) -> None:
    """A measured delay trace runs on the testbed too; its path is relative to the config file."""
    d = tmp_path
    (d / "trace.csv").write_text("send_time_s,delay_s\n0,0.1\n10,0.2\n")
    (d / "run.toml").write_text('[testbed.forward.delay]\nkind = "trace"\npath = "trace.csv"\n')
    cfg = load_config(d / "run.toml")
    _, fwd = build_links(cfg, origin_s=0.0)
    assert fwd.delay.at(5.0) == pytest.approx(0.15)
    a = fwd.admit(5.0, 125)
    assert a is not None and a.delay_s == pytest.approx(0.15)
