"""Restarts and replayed sessions with standalone nodes on loopback (issue 13, items 1 and 2).

The nodes run as a user runs them: ``npcs controller`` and ``npcs plant`` processes with a
shared key, the plant sending straight to the controller's port.
"""

from __future__ import annotations

import os
import select
import signal
import socket
import threading
import time
from pathlib import Path

from _standalone import plant_record, start_controller, start_plant, stop
from npcs.network.auth import generate_key

RECOVERY_S = 0.5
"""The issue's target: after a restart, the loop is closed again within this long [s]."""


def closed_after(raw: Path, t: float) -> float | None:
    """When [s, monotonic] the plant first applied a control packet that arrived after ``t``."""
    rec = plant_record(raw)
    arr = rec.arrivals
    fresh = arr[(arr[:, 1] > t) & (arr[:, 3] == 1)]
    if fresh.size == 0:
        return None
    dt = 0.008
    return float(rec.epoch + fresh[:, 2].min() * dt)


def test_a_restarted_controller_closes_the_loop_within_half_a_second(tmp_path):
    """Killed with SIGKILL and started again on its port, the controller numbers its packets
    from 1 again; they must be taken at once (before: refused as replays until the new count
    passed the old one, about as long as the old controller had run)."""
    key = generate_key()
    ctrl, port, _ = start_controller(key)
    raw = tmp_path / "plant"
    plant = start_plant(key, port, raw, duration=7.0)
    ctrl2 = None
    try:
        time.sleep(3.5)  # the plant has started (warm-up) and ticked a good while
        assert plant.poll() is None
        os.kill(ctrl.pid, signal.SIGKILL)
        ctrl.wait()
        t_kill = time.monotonic()
        ctrl2, port2, t_ready = start_controller(key, port=port)
        assert port2 == port
        _, err = plant.communicate(timeout=30)
        assert plant.returncode == 0, err
    finally:
        stop(plant)
        stop(ctrl)
        if ctrl2 is not None:
            stop(ctrl2)
    t_closed = closed_after(raw, t_kill)
    assert t_closed is not None, "the loop never closed again"
    recovery = t_closed - t_ready
    print(
        f"restart: new controller ready {t_ready - t_kill:.3f} s after the kill, loop closed {recovery:.3f} s later"
    )
    assert recovery <= RECOVERY_S, recovery


class _Recorder(threading.Thread):
    """A UDP forwarder between a plant and the controller that keeps what the plant sent."""

    def __init__(self, controller_port: int) -> None:
        super().__init__(daemon=True)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.dest = ("127.0.0.1", controller_port)
        self.plant: tuple[str, int] | None = None
        self.recorded: list[bytes] = []
        self.done = False

    @property
    def port(self) -> int:
        return int(self.front.getsockname()[1])

    def run(self) -> None:
        while not self.done:
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                data, addr = sock.recvfrom(65535)
                if sock is self.front:
                    self.plant = addr
                    self.recorded.append(data)
                    self.back.sendto(data, self.dest)
                elif self.plant is not None:
                    self.front.sendto(data, self.plant)

    def close(self) -> None:
        self.done = True
        self.join(2)
        self.front.close()
        self.back.close()


def test_replayed_traffic_of_an_earlier_session_never_takes_the_controller(tmp_path):
    """Plant A runs through a recorder and ends. A new controller starts (the same key); an
    attacker without the key replays A's recorded state packets to it, one every 0.2 s, until
    plant B has run. B's loop must close at once and stay closed (before: the controller took
    up the replayed session A, each replayed packet kept it busy, and B was refused as another
    session for its whole run)."""
    import json

    key = generate_key()
    first, port, _ = start_controller(key)
    rec = _Recorder(port)
    rec.start()
    try:
        plant_a = start_plant(key, rec.port, tmp_path / "a", duration=1.5)
        plant_a.communicate(timeout=60)
        assert plant_a.returncode == 0 and len(rec.recorded) > 100
    finally:
        rec.close()
        stop(first)
    ctrl, port, _ = start_controller(key)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stop_replay = threading.Event()

    def replay() -> None:
        i = 0
        while not stop_replay.is_set():
            attacker.sendto(rec.recorded[i % len(rec.recorded)], ("127.0.0.1", port))
            i += 1
            stop_replay.wait(0.2)

    replayer = threading.Thread(target=replay, daemon=True)
    replayer.start()
    try:
        time.sleep(1.5)  # long enough to take up a session and hold it past session_idle_s
        plant_b = start_plant(key, port, tmp_path / "b", duration=3.0)
        out_b, err_b = plant_b.communicate(timeout=60)
        assert plant_b.returncode == 0, err_b
    finally:
        stop_replay.set()
        replayer.join(2)
        attacker.close()
        out_c, _ = stop(ctrl)
    mb = json.loads(out_b)
    assert mb["first_control_s"] is not None, "plant B never got a control packet"
    assert mb["first_control_s"] <= RECOVERY_S, mb["first_control_s"]
    assert mb["watchdog_trips"] == 0, mb["brake_episodes"]
    summary = json.loads(out_c)
    assert summary["sessions"] == 1  # B only: the replayed session was never taken up
    assert summary["hellos_sent"] >= 5  # each replayed packet was greeted, never trusted
    b = plant_record(tmp_path / "b")
    assert (b.in_use_answer[round(mb["first_control_s"] / 0.008) :] >= 0).all()
