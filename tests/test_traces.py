"""Delay traces: the lost column, the importers on captures the tests make, the statistics."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from npcs.config import load_config
from npcs.network.channel import make_channel
from npcs.network.delay import TraceDelay, TraceError
from npcs.sim.offline import simulate
from npcs.traces import Trace, read_trace, trace_stats, write_trace
from npcs.traces.model import TraceFormatError


def _run(*args: str, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "npcs.cli", *args], capture_output=True, text=True, timeout=180, **kw
    )


def _import(source: str, path: Path, out: Path, *options: str) -> dict[str, object]:
    """``npcs trace import --json``'s statistics (the command must succeed)."""
    p = _run("trace", "import", "--from", source, str(path), *options, "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr
    stats: dict[str, object] = json.loads(p.stdout)
    return stats


def _irtt_client(target_port: int, out: Path) -> None:
    c = subprocess.run(
        ["irtt", "client", "-q", "-i", "10ms", "-d", "1s", "-o", str(out), f"127.0.0.1:{target_port}"],
        capture_output=True, timeout=30,
    )  # fmt: skip
    assert c.returncode == 0, c.stderr


def _need(tool: str) -> None:
    if shutil.which(tool) is None:
        pytest.skip(f"{tool} is not installed (Debian package; .ci/run installs it)")


# ---------------------------------------------------------------------- the lost column


def test_lost_column_is_parsed_and_held_until_the_next_received_probe(tmp_path: Path) -> None:
    f = tmp_path / "t.csv"
    f.write_text("send_time_s,delay_s,lost\n0.0,0.010,0\n0.1,,1\n0.2,0.030,0\n0.3,nan,1\n0.4,0.050,0\n")
    d = TraceDelay.from_csv(f)
    np.testing.assert_array_equal(d.times, [0.0, 0.2, 0.4])  # delays interpolate over received rows
    assert d.at(0.1) == pytest.approx(0.02)
    assert [d.lost_at(t) for t in (-1.0, 0.05, 0.1, 0.15, 0.2, 0.35, 0.4, 9.0)] == [
        False, False, True, True, False, True, False, False,
    ]  # fmt: skip
    # no column, or a header without it: as before, nothing lost
    g = tmp_path / "g.csv"
    g.write_text("0,0.01\n1,0.02\n")
    assert not TraceDelay.from_csv(g).has_loss and not TraceDelay.from_csv(g).lost_at(0.5)
    for bad, msg in (
        ("0,0.01,2\n", "lost must be 0 or 1"),
        ("0,,1\n", "every probe is lost"),
        ("0,,0\n", "not a number"),
    ):
        g.write_text(bad)
        with pytest.raises(TraceError, match=msg):
            TraceDelay.from_csv(g)


def test_the_channel_drops_what_the_trace_lost(tmp_path: Path) -> None:
    f = tmp_path / "t.csv"
    rows = ["send_time_s,delay_s,lost"] + [
        f"{k * 0.1:.1f},{'' if 10 <= k < 20 else '0.02'},{int(10 <= k < 20)}" for k in range(40)
    ]
    f.write_text("\n".join(rows) + "\n")
    cfg = load_config(None, ["network.forward.delay.kind=trace", f"network.forward.delay.path={f}"])
    ch = make_channel(cfg.network.forward, np.random.default_rng(0), np.random.default_rng(1))
    arrivals = [ch.transmit(k * 0.01, 60) for k in range(400)]
    lost = [a is None for a in arrivals]
    assert lost == [1.0 <= k * 0.01 + 1e-12 < 2.0 for k in range(400)]
    assert ch.lost == 100 and ch.sent == 400


def test_a_trace_with_loss_runs_alike_on_both_engines(tmp_path: Path) -> None:
    f = tmp_path / "t.csv"
    rows = ["send_time_s,delay_s,lost"] + [f"{k * 0.05:.2f},0.05,{int(k % 10 == 3)}" for k in range(200)]
    f.write_text("\n".join(rows) + "\n")
    sets = ["sim.duration_s=8", "network.feedback.delay.kind=trace", f"network.feedback.delay.path={f}"]
    a = simulate(load_config(None, [*sets, "sim.engine=compiled"]))
    b = simulate(load_config(None, [*sets, "sim.engine=objects"]))
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name
    m = a.metrics
    # a tenth of the trace is lost: a tenth of the state packets (within the holds' granularity)
    assert 1 - m["state_packets_delivered"] / m["state_packets_sent"] == pytest.approx(0.1, abs=0.01)


def test_write_and_read_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.001, 0.02, 300))
    lost = rng.random(300) < 0.1
    d = np.where(lost, np.nan, rng.uniform(0, 0.2, 300))
    trace = Trace.from_probes(t.tolist(), d.tolist(), lost.tolist(), "test")
    back = read_trace(write_trace(trace, tmp_path / "x.csv"))
    np.testing.assert_allclose(back.send_time_s, trace.send_time_s, atol=1e-9)
    np.testing.assert_array_equal(back.lost, trace.lost)
    np.testing.assert_allclose(back.delay_s[~back.lost], trace.delay_s[~trace.lost], atol=1e-9)


def test_statistics_of_a_known_trace() -> None:
    # sent every 10 ms; the third overtakes the second (arrives at 25 ms, before 40 ms)
    t = [0.00, 0.01, 0.02, 0.03, 0.04, 0.05]
    d = [0.01, 0.03, 0.005, float("nan"), float("nan"), 0.01]
    s = trace_stats(Trace.from_probes(t, d, [False, False, False, True, True, False], "known"))
    assert (s.probes, s.received, s.lost, s.loss_bursts, s.mean_burst) == (6, 4, 2, 1, 2.0)
    assert (
        s.mean_s == pytest.approx(0.01375)
        and s.max_s == pytest.approx(0.03)
        and s.min_s == pytest.approx(0.005)
    )
    assert s.p50_s == pytest.approx(0.01)
    assert s.reordered == 1 and s.reordered_rate == pytest.approx(0.25)
    assert s.jitter_s == pytest.approx((0.02 + 0.025 + 0.005) / 3)


# ---------------------------------------------------------------------- irtt


def _irtt_server(port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        ["irtt", "server", "-b", f"127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    time.sleep(0.3)
    return proc


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_irtt_import_agrees_with_irtt_on_loopback(tmp_path: Path) -> None:
    _need("irtt")
    port = _free_udp_port()
    server = _irtt_server(port)
    out = tmp_path / "irtt.json"
    try:
        _irtt_client(port, out)
    finally:
        server.terminate()
        server.wait(timeout=10)
    stats = json.loads(out.read_text())["stats"]
    for direction, key in (("up", "send_delay"), ("down", "receive_delay")):
        mine = _import("irtt", out, tmp_path / f"{direction}.csv", "--direction", direction)
        assert mine["received"] == stats[key]["n"]
        assert mine["mean_s"] == pytest.approx(stats[key]["mean"] / 1e9, abs=2e-9)  # irtt rounds to ns
        assert mine["p50_s"] == pytest.approx(stats[key]["median"] / 1e9, abs=2e-9)
        assert mine["max_s"] == pytest.approx(stats[key]["max"] / 1e9, abs=1e-9)
        # the CSV runs: it is a delay trace the simulator reads
        assert TraceDelay.from_csv(tmp_path / f"{direction}.csv").mean_s == pytest.approx(mine["mean_s"])


class LossyForwarder:
    """A UDP forwarder on loopback between one client and one server that drops every
    ``every``-th datagram going to the server (a loss the test knows exactly)."""

    def __init__(self, server_port: int, every: int) -> None:
        import socket
        import threading

        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.port = self.front.getsockname()[1]
        self.server = ("127.0.0.1", server_port)
        self.every = every
        self.client: tuple[str, int] | None = None
        self.up = self.dropped = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                data, addr = sock.recvfrom(65536)
                if sock is self.front:
                    self.client = addr
                    self.up += 1
                    if self.up % self.every == 0:
                        self.dropped += 1
                        continue
                    self.back.sendto(data, self.server)
                elif self.client is not None:
                    self.front.sendto(data, self.client)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.front.close()
        self.back.close()


def test_irtt_losses_through_a_lossy_link(tmp_path: Path) -> None:
    _need("irtt")
    port = _free_udp_port()
    server = _irtt_server(port)
    link = LossyForwarder(port, every=5)
    out = tmp_path / "irtt.json"
    try:
        _irtt_client(link.port, out)
    finally:
        link.close()
        server.terminate()
        server.wait(timeout=10)
    data = json.loads(out.read_text())
    stats = data["stats"]
    flags = [rt["lost"] for rt in data["round_trips"]]
    assert flags.count("true_up") > 10  # irtt told the direction: lost on the way to the server
    up = _import("irtt", out, tmp_path / "up.csv")
    assert up["probes"] == stats["packets_sent"]
    assert up["lost"] == flags.count("true_up") + flags.count("true")
    # every fifth datagram to the server was dropped; the handshake's datagrams count in the
    # forwarder's tally but are no probes, so the probes' loss is a fifth to within two
    assert abs(up["lost"] - link.dropped) <= 2 and up["loss_rate"] == pytest.approx(0.2, abs=0.02)
    assert up["loss_bursts"] == up["lost"]  # isolated losses
    down = _import("irtt", out, tmp_path / "down.csv", "--direction", "down")
    # the replies: one per probe that reached the server, none lost on the way back
    assert down["probes"] == up["probes"] - flags.count("true_up")
    assert down["lost"] == flags.count("true_down") + flags.count("true")
    assert flags.count("true_down") == 0  # (irtt may not know the direction of the very last ones)
    assert TraceDelay.from_csv(tmp_path / "up.csv").has_loss


# ---------------------------------------------------------------------- D-ITG


def test_ditg_import_agrees_with_itgdec(tmp_path: Path) -> None:
    for tool in ("ITGSend", "ITGRecv", "ITGDec"):
        _need(tool)
    recv = subprocess.Popen(["ITGRecv"], cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(0.5)
        s = subprocess.run(
            ["ITGSend", "-a", "127.0.0.1", "-T", "UDP", "-C", "200", "-c", "120", "-t", "1000", "-x", "recv.log"],
            cwd=tmp_path, capture_output=True, timeout=30,
        )  # fmt: skip
        assert s.returncode == 0, s.stderr
        time.sleep(0.5)
    finally:
        recv.terminate()
        recv.wait(timeout=10)
    subprocess.run(["ITGDec", "recv.log", "-l", "decoded.txt"], cwd=tmp_path, capture_output=True, timeout=30)
    dec = subprocess.run(["ITGDec", "recv.log"], cwd=tmp_path, capture_output=True, text=True, timeout=30)
    summary = dict(
        (k.strip(), v.split()[0])
        for k, _, v in (line.partition("=") for line in dec.stdout.splitlines())
        if v.strip()
    )
    mine = _import("ditg", tmp_path / "decoded.txt", tmp_path / "d.csv")
    assert mine["received"] == int(summary["Total packets"])
    assert mine["mean_s"] == pytest.approx(
        float(summary["Average delay"]), abs=1e-6
    )  # ITGDec prints microseconds
    assert mine["max_s"] == pytest.approx(float(summary["Maximum delay"]), abs=1e-6)
    assert mine["duration_s"] == pytest.approx(1.0, abs=0.05)


# ---------------------------------------------------------------------- a pcap of a real-time run


@pytest.fixture
def realtime_capture(tmp_path: Path) -> tuple[Path, dict[str, object], str]:
    _need("tcpdump")
    if os.geteuid() != 0:
        pytest.skip("tcpdump on the loopback needs root")
    cap = tmp_path / "run.pcap"
    p = _run(
        "realtime", "--duration", "6", "--set", "sim.eval_start_s=1", "--json", "--pcap", str(cap),
        "--set", "network.forward.delay.kind=constant", "--set", "network.forward.delay.base_s=0.05",
        "--set", "network.feedback.delay.kind=constant", "--set", "network.feedback.delay.base_s=0.03",
        "--set", "network.forward.loss.kind=bernoulli", "--set", "network.forward.loss.rate=0.2",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    return cap, json.loads(p.stdout), p.stderr


def test_pcap_import_of_a_realtime_run(
    realtime_capture: tuple[Path, dict[str, object], str], tmp_path: Path
) -> None:
    import re

    cap, metrics, announce = realtime_capture
    m = re.search(r"relay 127\.0\.0\.1:(\d+) / 127\.0\.0\.1:(\d+)", announce)
    assert m is not None, announce
    plant_side, controller_side = m.group(1), m.group(2)
    # both directions are in the capture: the importer asks which
    p = _run("trace", "import", "--from", "pcap", str(cap), "--out", str(tmp_path / "x.csv"))
    assert p.returncode == 2 and "several directions" in p.stderr and "--flow" in p.stderr
    got = {}
    for name, port in (("feedback", plant_side), ("forward", controller_side)):
        got[name] = _import("pcap", cap, tmp_path / f"{name}.csv", "--flow", port)
    fb, fw = got["feedback"], got["forward"]
    # the relay's constant delays, plus what the relay adds, at the median: less than half a
    # tick (4 ms), where a datagram paired with its neighbour would be a whole tick off (a CI
    # run whose hypervisor took about a fifth of the CPU: 2.8 ms)
    assert 0.030 <= fb["p50_s"] < 0.034 and 0.050 <= fw["p50_s"] < 0.054
    # the capture sees each datagram enter and leave the relay, a part of the way the nodes
    # measured end to end (after sendto returns, to recv): never early, and not longer than that
    # way by more than a sendto call (0.2 ms)
    assert fb["min_s"] >= 0.030 and fb["mean_s"] <= metrics["feedback_delay_mean_s"] + 2e-4
    assert fw["min_s"] >= 0.050 and fw["mean_s"] <= metrics["forward_delay_mean_s"] + 2e-4
    # the forward channel's 20 % Bernoulli loss (four standard deviations), and those still in
    # flight when the run ended (at most 50 ms of packets)
    n = fw["probes"]
    assert abs(fw["lost"] - 0.2 * n) < 4 * np.sqrt(0.2 * 0.8 * n) + 7
    assert fb["probes"] == metrics["state_packets_sent"] and fb["lost"] <= 5
    assert fb["reordered"] == 0 and fw["reordered"] == 0  # constant delays do not reorder


def test_bad_measurement_files_are_one_line_errors(tmp_path: Path) -> None:
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00\x01garbage")
    for source in ("irtt", "pcap", "ditg"):
        p = _run("trace", "import", "--from", source, str(junk), "--out", str(tmp_path / "t.csv"))
        assert (
            p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
        ), p.stderr
        assert str(junk) in p.stderr
    p = _run("trace", "stats", str(tmp_path / "none.csv"))
    assert p.returncode == 2 and "none.csv" in p.stderr
    with pytest.raises(TraceFormatError, match="no probes"):
        Trace.from_probes([], [], [], "empty")
