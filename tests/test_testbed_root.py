"""The testbed for real: namespaces, the link emulator on TUN, cross traffic, a short run.

Needs root, ``/dev/net/tun`` and iproute2 (CI has them); cross traffic needs d-itg and
iperf3. Elsewhere every test here is skipped with the reason. Each test uses testbed names
of its own (``npcs-t<pid>...``), and checks that nothing of it is left behind.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from npcs.config import config_to_dict, load_config
from npcs.realtime.clock import BUSY_HOST_STEAL, cpu_steal, steal_fraction
from npcs.testbed.cross import CrossTraffic
from npcs.testbed.linux import in_netns, netns_list
from npcs.testbed.probe import run_probes, summarise
from npcs.testbed.topology import STATE_ROOT, Testbed, host_addr

pytestmark = pytest.mark.root  # run only when asked for, and skipped with the reason (conftest.py)
needs_cross = pytest.mark.root(cross=True)
PREFIX = f"npcs-t{os.getpid() % 100000}"


def _can_fifo() -> bool:
    """Whether this machine lets a process run SCHED_FIFO (a container may not)."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


@functools.cache
def can_fifo() -> bool:
    return _can_fifo()


# Functional bounds on the emulator's timing [s]. The accuracy targets themselves (mean within
# 0.3 ms, p99 within 1.5 ms) are speed figures of a shared 2-core VM and are measured by
# benchmarks/bench_linkemu.py (docs/testbed.md has the figures); in the test suite, where other
# tests have just run, they are held with a margin that still catches any real fault: a wrong
# delay, a missed or early release, a queueing error all land far outside these bounds.
MEAN_TARGET = 1.0e-3
P99_TARGET = 5.0e-3

# A host quiet enough for the bounds on end-to-end timing and on tails: its hypervisor took at
# most this share of CPU time during the probes. An oversubscribed host takes more (a CI run:
# 19 % over the whole suite, 7.5 % with the VM idle): it stalls the virtual CPUs for
# milliseconds at a time, which moved the delayed probes' median by 0.6-2.2 ms and their p99
# by up to 7 ms (15 ms under cross traffic) against the baseline's, while the emulator's
# hold, timed on its own clock, stayed on time at the median (0.15-0.5 ms) and the way to and
# from it was the baseline's (within 0.1 ms). On such a host the medians of those two parts
# are held (a wrong delay, a late release, a detour still fail them) and the rest is
# reported, not asserted.
QUIET_STEAL = BUSY_HOST_STEAL


def _quiet(*probes: dict) -> bool:
    return all(p["host_steal"] is None or p["host_steal"] <= QUIET_STEAL for p in probes)


def _not_checked_on_a_busy_host(*probes: dict, what: str) -> None:
    import warnings

    stolen = ", ".join(f"{p['host_steal']:.1%}" for p in probes if p["host_steal"] is not None)
    warnings.warn(
        f"the host's hypervisor took {stolen} of CPU time during the probes: {what} not checked", stacklevel=2
    )


def _leftovers(name: str) -> list[str]:
    """Anything of testbed ``name`` that still exists: namespaces, state, processes (those
    naming it on their command line, and any process in a network namespace that has no
    name any more, which is what a process kept alive in a deleted namespace looks like)."""
    left = [n for n in netns_list() if n.startswith(name + "-")]
    if (STATE_ROOT / name).exists():
        left.append(str(STATE_ROOT / name))
    known = {os.stat("/proc/self/ns/net").st_ino}
    netns_dir = Path("/run/netns")
    if netns_dir.is_dir():
        for f in netns_dir.iterdir():
            with contextlib.suppress(OSError):
                known.add(f.stat().st_ino)
    me = os.getpid()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == me:
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
            ns = (d / "ns" / "net").stat().st_ino
        except OSError:
            continue
        if state == "Z":
            continue
        if (name + "-" in cmd and "pytest" not in cmd) or ns not in known:
            left.append(f"pid {d.name}: {cmd[:80]}")
    return left


def _root_links() -> set[str]:
    out = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True, check=True).stdout
    return {line.split(":")[1].strip().split("@")[0] for line in out.splitlines()}


@pytest.fixture(scope="module")
def testbed() -> Iterator[Testbed]:
    name = f"{PREFIX}a"
    tb = Testbed(name)
    links_before = _root_links()
    tb.up(load_config(None, ["testbed.cross.load=0"]))
    try:
        yield tb
    finally:
        tb.down()
    assert _leftovers(name) == []
    assert _root_links() <= links_before


def _configure(tb: Testbed, *overrides: str) -> None:
    """New link settings and fresh counters, once what earlier tests sent has drained."""
    deadline = time.monotonic() + 3.0
    while tb.client().request({"cmd": "stats"})["in_flight"] and time.monotonic() < deadline:
        time.sleep(0.05)
    cfg = load_config(None, list(overrides))
    tb.client().request({"cmd": "configure", "config": config_to_dict(cfg)})


def test_topology(testbed: Testbed) -> None:
    tb = testbed
    assert sorted(tb.existing_namespaces()) == sorted(tb.ns(n) for n in "ABCDEF")
    routes_c = subprocess.run(["ip", "-n", tb.ns("C"), "route"], capture_output=True, text=True).stdout
    assert "10.70.3.0/24 dev tun0" in routes_c and "10.70.4.0/24 dev tun0" in routes_c
    routes_a = subprocess.run(["ip", "-n", tb.ns("A"), "route"], capture_output=True, text=True).stdout
    assert "default via 10.70.1.1" in routes_a
    emu = tb.emulator()
    assert emu is not None
    st = tb.status()
    assert st["up"]
    if can_fifo():
        assert os.sched_getscheduler(emu.pid) == os.SCHED_FIFO
        assert st["emulator"]["priority"].startswith("SCHED_FIFO")
    else:  # the fallback, where real-time scheduling is not allowed
        assert st["emulator"]["priority"] in ("nice -20", "default")
    # E reaches F, and only through the bottleneck
    _configure(
        tb, "testbed.cross.load=0", "testbed.forward.delay.base_s=0.02", "testbed.feedback.delay.base_s=0.02"
    )
    with in_netns(tb.ns("F")):
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with in_netns(tb.ns("E")):
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with rx, tx:
        rx.bind((host_addr("F"), 5999))
        rx.settimeout(2.0)
        t0 = time.monotonic()
        tx.sendto(b"hello", (host_addr("F"), 5999))
        assert rx.recv(100) == b"hello"
        assert time.monotonic() - t0 >= 0.02
    d = tb.client().request({"cmd": "stats"})["directions"]["feedback"]
    assert d["cross_udp"]["packets_out"] == 1


def _probe(tb: Testbed, seconds: float) -> dict:
    tb.client().request({"cmd": "reset"})
    before = cpu_steal()
    pr = run_probes(tb.ns("A"), tb.ns("B"), duration_s=seconds, rate_hz=200, drain_s=0.5)
    stolen = steal_fraction(before)
    emu = tb.client().request({"cmd": "stats", "records": True})
    return summarise(pr, emu) | {"emulator": emu, "host_steal": stolen}


def _paired_probe(tb: Testbed, seconds: float, key: str, *overrides: str) -> tuple[dict, dict]:
    """Two probes of the same path, the link's delay first at 0 and then as configured: the
    first is this run's baseline of what the host's own path adds (veth, TUN, wake-ups), so
    what the emulator adds is held against it, not against a figure of some other machine.
    A slow spell of the shared VM's host that slows its path (one CI run had every packet
    about 2.5 ms late for half a minute, the retake too) moves both; a fault of the emulator (a
    wrong delay, a late or early release, a queueing error) moves only the second, in every
    take. Taken again, up to ``TAKES`` times in all, while a direction is off by more than its
    bound: a spell that starts or ends between the two passes moves one of them only; and while
    the host's hypervisor takes more than ``QUIET_STEAL`` of the CPU (see there)."""

    def once() -> tuple[dict, dict]:
        _configure(
            tb,
            *overrides,
            "testbed.forward.delay.base_s=0",
            "testbed.feedback.delay.base_s=0",
        )
        base = _probe(tb, seconds)
        _configure(tb, *overrides)
        return base, _probe(tb, seconds)

    base, s = once()
    for _ in range(TAKES - 1):
        if not _off(base, s, key) and _quiet(base, s):
            break
        base, s = once()
    return base, s


# A pair of probes is taken at most this many times (see _paired_probe).
TAKES = 3


def _off(base: dict, s: dict, key: str) -> list[str]:
    """The directions whose ``key`` delay, against the baseline's, is off by more than a bound:
    its median shifted by ``MEAN_TARGET`` or more, or its p99 by ``P99_TARGET``.

    The median, not the mean, holds where the delay lies: a window of a few seconds on this
    shared VM can hold a few packets tens of milliseconds late (the host, not the emulator),
    which move a mean by a millisecond (a CI run: median shift 0.48 ms, mean shift 1.14 ms)
    and a median not at all; the tail has its own bound, the p99's. A wrong delay or a release
    late or early by a constant moves the median; late releases now and then move the p99."""
    return [
        d
        for d in ("feedback", "forward")
        if abs(s[d][key]["p50"] - base[d][key]["p50"]) >= MEAN_TARGET
        or s[d][key]["p99"] - base[d][key]["p99"] >= P99_TARGET
    ]


# The host's own path, whatever its spell, stays below this [s]: slower is a fault (the
# emulator's loop stuck, packets taking a detour), not a busy machine.
HOST_PATH_LIMIT = 20e-3


def test_added_delay_without_cross_traffic(testbed: Testbed) -> None:
    base, s = _paired_probe(testbed, 3.0, "added_s", "testbed.cross.load=0")
    quiet = _quiet(base, s)
    for name in ("feedback", "forward"):
        d, b = s[name], base[name]
        assert d["lost"] == 0 and b["lost"] == 0
        assert b["added_s"]["mean"] < HOST_PATH_LIMIT, b
        emu = s["emulator"]["directions"][name]
        # the configured delay is the one applied, to every probe; at this load nothing queues
        # beyond a packet's serialisation (a probe read just behind another waits for it)
        rows = np.asarray(emu["probe_records"]["rows"], dtype=float)
        cols = emu["probe_records"]["columns"]
        assert np.all(rows[:, cols.index("delay_s")] == 0.125)
        assert rows[:, cols.index("wait_s")].max() < MEAN_TARGET
        assert d["added_s"]["p50"] > 0  # the kernel's hops take time; nothing arrives early
        # the emulator holds each probe the configured 125 ms on its own clock, released on time
        # (lateness: release minus due), and the way to and from it is the baseline's
        assert 0.0 <= d["hold_error_s"]["p50"] < MEAN_TARGET, d
        assert emu["lateness_s"]["p50"] < MEAN_TARGET, emu
        assert abs(d["path_s"]["p50"] - b["one_way_s"]["p50"]) < MEAN_TARGET, (d, b)
        if quiet:
            # end to end: what the emulator adds is the configured 125 ms, within the baseline's bound
            shift = d["one_way_s"]["p50"] - b["one_way_s"]["p50"]
            assert shift == pytest.approx(0.125, abs=MEAN_TARGET), (d, b)
            assert d["added_s"]["p99"] - b["added_s"]["p99"] < P99_TARGET, (d, b)
            assert emu["lateness_s"]["p99"] < P99_TARGET, emu
    if not quiet:
        _not_checked_on_a_busy_host(base, s, what="the end-to-end median shift and the tails")


@needs_cross
def test_added_delay_with_cross_traffic(testbed: Testbed, tmp_path: Path) -> None:
    """With 40 % cross load both ways the emulator still keeps its time: what the delay
    function and the queue do not explain stays within the targets of the same path just
    before, without the cross traffic (the baseline; changing the delay under a running TCP
    flow would upset the flow, so the baseline is taken before it starts). Taken again, the
    baseline and the cross traffic with it, up to ``TAKES`` times while a direction is off
    (as :func:`_paired_probe`, against a spell of the host between the two probes)."""
    cfg = load_config(None, ["testbed.cross.load=0.4"])

    def once(k: int) -> tuple[dict, dict]:
        _configure(testbed, "testbed.cross.load=0.4")
        base = _probe(testbed, 4.0)
        with CrossTraffic(testbed, cfg.testbed, duration_s=8.0, log_dir=tmp_path / str(k)) as ct:
            time.sleep(2.5)
            s = _probe(testbed, 4.0)
            assert ct.procs
        assert _leftovers_of(ct) == []
        return base, s

    base, s = once(0)
    for k in range(1, TAKES):
        if not _off(base, s, "unmodelled_s") and _quiet(base, s):
            break
        base, s = once(k)
    quiet = _quiet(base, s)
    for name in ("feedback", "forward"):
        d, b = s[name], base[name]
        emu, emu_b = s["emulator"]["directions"][name], base["emulator"]["directions"][name]
        assert b["unmodelled_s"]["mean"] < HOST_PATH_LIMIT, b
        assert abs(d["unmodelled_s"]["p50"] - b["unmodelled_s"]["p50"]) < MEAN_TARGET, (d, b)
        # the unmodelled part's two halves, each against the baseline's
        assert abs(d["hold_error_s"]["p50"] - b["hold_error_s"]["p50"]) < MEAN_TARGET, (d, b)
        assert abs(d["path_s"]["p50"] - b["path_s"]["p50"]) < MEAN_TARGET, (d, b)
        if quiet:
            assert d["unmodelled_s"]["p99"] - b["unmodelled_s"]["p99"] < P99_TARGET, (d, b)
        # the queueing the emulated link imposes is real, and small at this load
        assert d["added_s"]["mean"] - b["unmodelled_s"]["mean"] < 3 * MEAN_TARGET, (d, b)
        cross = emu["cross_tcp"]["throughput_bps"] + emu["cross_udp"]["throughput_bps"]
        assert 0.5 * 10e6 < cross < 1.7 * 10e6, emu
        assert emu["cross_tcp"]["throughput_bps"] > 0.7 * 5e6
        # the emulator's own release lateness is one part of the unmodelled delay: same bound
        if quiet:
            assert emu["lateness_s"]["p99"] - emu_b["lateness_s"]["p99"] < P99_TARGET, (emu, emu_b)
    if not quiet:
        _not_checked_on_a_busy_host(base, s, what="the tails")


def _leftovers_of(ct: CrossTraffic) -> list[int]:
    from npcs.testbed.procs import is_alive

    return [r.pid for r in ct.procs if is_alive(r)] + [
        r.pid for r in ct.tb.processes() if r.role.startswith(("itg", "iperf")) and is_alive(r)
    ]


def test_rate_limit_and_drop_tail_queue(testbed: Testbed) -> None:
    """2 Mbit/s and a 20 kB queue: a burst leaves one serialisation time apart, the rest drops."""
    _configure(
        testbed,
        "testbed.cross.load=0",
        "testbed.capacity_bps=2e6",
        "testbed.queue_bytes=20000",
        "testbed.feedback.delay.base_s=0.01",
    )
    with in_netns(testbed.ns("F")):
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with in_netns(testbed.ns("E")):
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    size = 1000 - 28  # 1000 bytes of IP packet: 4 ms at 2 Mbit/s
    with rx, tx:
        rx.bind((host_addr("F"), 6000))
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        rx.settimeout(0.5)
        for _ in range(100):
            tx.sendto(b"\0" * size, (host_addr("F"), 6000))
        arrivals = []
        try:
            while True:
                rx.recv(2048)
                arrivals.append(time.monotonic())
        except TimeoutError:
            pass
    d = testbed.client().request({"cmd": "stats"})["directions"]["feedback"]
    u = d["cross_udp"]
    assert u["packets_in"] == 100
    assert u["queue_drops"] > 0 and u["packets_out"] == len(arrivals) == 100 - u["queue_drops"], d
    assert d["max_backlog_bytes"] <= 20000
    # 20 kB hold 20 packets; a few more leave while the burst is still being read
    assert 20 <= len(arrivals) <= 30
    gaps = np.diff(arrivals)
    assert float(np.median(gaps)) == pytest.approx(4e-3, rel=0.1)


def test_down_removes_everything(tmp_path: Path) -> None:
    name = f"{PREFIX}b"
    tb = Testbed(name)
    links_before = _root_links()
    tb.up(load_config(None, []))
    try:
        recorded = tb.spawn("A", ["sleep", "300"], role="sleeper")[1]
        # and one the testbed did not start itself, inside one of its namespaces
        stray = subprocess.Popen(["ip", "netns", "exec", tb.ns("E"), "sleep", "300"], start_new_session=True)
        assert len(_leftovers(name)) >= 8
    finally:
        removed = tb.down()
    assert recorded.pid in removed["processes"] and stray.pid in removed["processes"]
    assert stray.wait(timeout=5) != 0
    assert sorted(removed["namespaces"]) == sorted(tb.ns(n) for n in "ABCDEF")
    assert _leftovers(name) == []
    assert _root_links() <= links_before
    assert tb.down() == {"processes": [], "namespaces": []}  # idempotent


def test_down_without_its_state_file() -> None:
    """The state directory lost (say /run was cleared): down still finds the namespaces, what
    runs inside them, and the emulator by its command line."""
    name = f"{PREFIX}f"
    tb = Testbed(name)
    tb.up(load_config(None, []))
    emu = tb.emulator()
    assert emu is not None
    tb.spawn("B", ["sleep", "300"], role="sleeper")
    shutil.rmtree(STATE_ROOT / name)
    removed = tb.down()
    assert emu.pid in removed["processes"] and len(removed["processes"]) == 2
    assert _leftovers(name) == []


def test_command_line_up_status_down(capsys: pytest.CaptureFixture[str]) -> None:
    from npcs.cli import main

    name = f"{PREFIX}g"
    try:
        assert main(["testbed", "up", "--name", name, "--set", "testbed.capacity_bps=10e6"]) == 0
        assert "up" in capsys.readouterr().out
        assert main(["testbed", "status", "--name", name, "--json"]) == 0
        st = json.loads(capsys.readouterr().out)
        assert st["up"] and all(st["namespaces"].values())
        assert st["emulator"]["directions"]["forward"]["window_s"] > 0
        assert main(["testbed", "status", "--name", name]) == 0
        assert "UP" in capsys.readouterr().out
    finally:
        assert main(["testbed", "down", "--name", name]) == 0
    assert "6 namespace(s)" in capsys.readouterr().out
    assert main(["testbed", "status", "--name", name]) == 1
    assert "DOWN" in capsys.readouterr().out
    assert _leftovers(name) == []


def test_failed_up_removes_what_it_made(monkeypatch: pytest.MonkeyPatch) -> None:
    name = f"{PREFIX}c"
    tb = Testbed(name)

    def broken(*args: object, **kwargs: object) -> None:
        raise OSError("injected failure")

    monkeypatch.setattr(tb, "start_emulator", broken)
    with pytest.raises(OSError, match="injected"):
        tb.up(load_config(None, []))
    assert _leftovers(name) == []


def test_sigterm_during_run_removes_everything() -> None:
    name = f"{PREFIX}d"
    cmd = [sys.executable, "-m", "npcs", "testbed", "run", "--name", name, "--duration", "30", "--quiet"]
    cmd += ["--set", "testbed.cross.load=0", "--probe-rate", "0", "--no-offline"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        _wait_for_role(name, "plant", p, timeout_s=60)
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            Testbed(name).down()
    assert p.returncode == 130, err
    assert b"interrupted" in err
    assert _leftovers(name) == []


@needs_cross
def test_short_testbed_run() -> None:
    """The CI run: 5 s of the loop over the testbed with cross traffic, JSON metrics."""
    name = f"{PREFIX}e"
    cmd = [sys.executable, "-m", "npcs", "testbed", "run", "--name", name, "--duration", "5", "--json"]
    cmd += ["--set", "sim.eval_start_s=1", "--cross-load", "0.2", "--warmup", "2"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    m = json.loads(p.stdout)
    assert _leftovers(name) == []
    assert not m["diverged"] and m["rss"] is not None and m["rss"] < 0.01
    assert m["offline_rss"] is not None and m["rss_ratio"] is not None
    assert m["state_packets_delivered"] >= 0.95 * m["state_packets_sent"]
    assert m["control_packets_delivered"] >= 0.9 * m["control_packets_sent"]
    assert m["packets_rejected_total"] == 0
    stolen = m["host_steal_fraction"]
    assert stolen is None or 0.0 <= stolen < 1.0
    # the nodes' own measure (user space, at normal priority) loses what the host steals: on a
    # quiet host within 5 ms of the configured 125 ms, on a busy one less than the 8 ms tick
    # that a fault (a packet taken a tick late or early) adds
    node_bound = 5e-3 if stolen is None or stolen <= QUIET_STEAL else 8e-3
    for direction in ("forward", "feedback"):
        # the configured 125 ms, within 5 ms (a loaded VM adds a few ms; a fault adds 8 ms ticks)
        assert m[f"bottleneck_{direction}_delay_mean_s"] == pytest.approx(0.125, abs=5e-3)
        assert m[f"probe_{direction}_delay_mean_s"] == pytest.approx(0.125, abs=5e-3)
        nodes = m[f"{direction}_delay_mean_s"]
        assert abs(nodes - 0.125) < node_bound, (nodes, stolen)
        assert m[f"cross_{direction}_bps"] > 0.3 * 5e6
    assert m["testbed"]["cross"]["offered_bps"] == pytest.approx(5e6)
    assert m["testbed"]["emulator_priority"].startswith("SCHED_FIFO" if can_fifo() else "")


@needs_cross
def test_testbed_run_with_the_aead_cipher() -> None:
    """--cipher aead reaches both nodes: the loop closes with version-3 packets (16-byte tags),
    none refused."""
    pytest.importorskip("cryptography")
    from npcs.network.wire import VERSION_AEAD, control_packet_size

    name = f"{PREFIX}c"
    cmd = [sys.executable, "-m", "npcs", "testbed", "run", "--name", name, "--duration", "3", "--json",
           "--cipher", "aead", "--no-offline", "--cross-load", "0", "--probe-rate", "0", "--set", "sim.eval_start_s=1"]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    m = json.loads(p.stdout)
    assert _leftovers(name) == []
    assert not m["diverged"] and m["packets_rejected_total"] == 0
    assert m["control_packets_sent"] > 200
    size = control_packet_size(1, 16, version=VERSION_AEAD)
    assert m["control_bytes"] == size * m["control_packets_sent"]


def _wait_for_role(name: str, role: str, p: subprocess.Popen, timeout_s: float = 90.0) -> None:
    state = STATE_ROOT / name / "state.json"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            roles = [r["role"] for r in json.loads(state.read_text())["processes"]]
        except (OSError, ValueError):
            roles = []
        if role in roles:
            return
        assert p.poll() is None, p.communicate()
        time.sleep(0.1)
    pytest.fail(f"the run did not start its {role}")


def _run_cmd(name: str, *extra: str) -> list[str]:
    cmd = [sys.executable, "-m", "npcs", "testbed", "run", "--name", name, "--quiet", "--no-offline"]
    return [*cmd, "--probe-rate", "0", *extra]


@needs_cross
def test_a_killed_run_leaves_nothing_running_and_the_next_run_is_clean() -> None:
    """Before: after a SIGKILL of ``npcs testbed run`` the emulator and the cross traffic
    lived on, its /tmp directory stayed, and the next run measured 15.8 of 10 Mbit/s of
    cross traffic (the old flows still sending) and exited 0."""
    name = f"{PREFIX}k"
    tmp_before = set(Path(tempfile.gettempdir()).glob("npcs-testbed-run-*"))
    p = subprocess.Popen(
        _run_cmd(name, "--duration", "30", "--cross-load", "0.4", "--warmup", "1"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        _wait_for_role(name, "plant", p)
        time.sleep(1.5)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and _live_processes(name):
            time.sleep(0.1)
        assert _live_processes(name) == []  # nodes, emulator, D-ITG, iperf3: all died with it
        assert set(Path(tempfile.gettempdir()).glob("npcs-testbed-run-*")) == tmp_before
        r = subprocess.run(
            _run_cmd(name, "--duration", "4", "--set", "sim.eval_start_s=1", "--json", "--cross-load", "0.4",
                     "--warmup", "1"),
            capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        m = json.loads(r.stdout)
        offered = m["testbed"]["cross"]["offered_bps"]
        for direction in ("forward", "feedback"):
            assert m[f"cross_{direction}_bps"] <= 1.1 * offered  # only this run's flows
        assert m["testbed"]["cross"]["iperf3"] is not None
    finally:
        if p.poll() is None:
            p.kill()
        Testbed(name).down()
    assert _leftovers(name) == []


def _live_processes(name: str) -> list[str]:
    """Processes of a testbed's run: those naming it, and the cross-traffic tools."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if (
            state != "Z"
            and "pytest" not in cmd
            and (name + "-" in cmd or cmd.split(" ")[0].endswith(("ITGSend", "ITGRecv", "iperf3")))
        ):
            out.append(cmd[:80])
    return out


def test_a_run_stops_what_an_earlier_run_left_and_refuses_a_busy_testbed() -> None:
    name = f"{PREFIX}s"
    tb = Testbed(name)
    tb.up(load_config(None, ["testbed.cross.load=0"]))
    left = subprocess.Popen(["sleep", "300"], start_new_session=True)  # stands for a flow of a killed run
    try:
        from npcs.testbed.procs import ProcRecord, start_time

        tb.record(ProcRecord(left.pid, start_time(left.pid) or -1, "iperf3-client-E"))
        (tb.state_dir / "run-stale").mkdir()
        r = subprocess.run(_run_cmd(name, "--duration", "2", "--set", "sim.eval_start_s=1", "--keep-up",
                                    "--set", "testbed.cross.load=0"), capture_output=True, text=True, timeout=180)  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert "stopped 1 processes an earlier run left (iperf3-client-E)" in r.stderr
        assert left.wait(timeout=5) is not None and not (tb.state_dir / "run-stale").exists()
        owner = subprocess.Popen(["sleep", "300"], start_new_session=True)  # another run, alive
        try:
            with tb._locked_state() as st:
                st["run"] = ProcRecord(owner.pid, start_time(owner.pid) or -1, "run").to_json()
            r = subprocess.run(_run_cmd(name, "--duration", "2", "--set", "sim.eval_start_s=1"),
                               capture_output=True, text=True, timeout=60)  # fmt: skip
            assert r.returncode == 2 and r.stderr.count("\n") == 1 and "in use by another run" in r.stderr
            assert tb.is_up()  # refused before anything was touched
        finally:
            owner.kill()
            owner.wait()
    finally:
        if left.poll() is None:
            left.kill()
        tb.down()
    assert _leftovers(name) == []


def test_sigint_stops_a_run_started_with_sigint_ignored() -> None:
    """Started from a shell that ignores SIGINT (a background job, nohup), Ctrl-C's signal
    used to do nothing; the run installs its own handler."""
    name = f"{PREFIX}i"
    p = subprocess.Popen(
        _run_cmd(name, "--duration", "30", "--set", "testbed.cross.load=0"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        _wait_for_role(name, "plant", p)
        time.sleep(0.5)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            Testbed(name).down()
    assert p.returncode == 130, err
    assert _leftovers(name) == []
