"""The nodes' receive paths against a keyed but hostile peer (issue 13, items 4, 5 and 6).

A compromised or buggy peer holding the key must not be able to do more than send bad
values: no crash, no unbounded allocation, no packet that locks the loop for the session.
"""

from __future__ import annotations

import socket

import numpy as np
import pytest

from npcs.config import load_config
from npcs.network.auth import ControllerGuard, PlantGuard, connect
from npcs.network.wire import MAX_VALUE, ControlPacket, StatePacket
from npcs.realtime.controller_node import ControllerNode
from npcs.realtime.plant_node import PlantNode

KEY = bytes(range(32))
SESSION = 0x5EED


@pytest.fixture
def cfg():
    return load_config(None, ["sim.duration_s=2", "sim.eval_start_s=1"])


@pytest.fixture
def udp():
    socks: list[socket.socket] = []

    def make() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(2.0)
        socks.append(s)
        return s

    yield make
    for s in socks:
        s.close()


def test_a_refused_control_packet_never_moves_the_plants_window(cfg, udp):
    """Before: one packet numbered 2^64-2 with the wrong number of axes was recorded in the
    window, then refused; every honest packet after it was too_old for the rest of the run."""
    node = PlantNode(cfg, sock=udp(), controller=("127.0.0.1", 9), key=KEY, session=SESSION)
    ctrl = ControllerGuard(KEY)
    connect(node.guard, ctrl)
    node._last_sent = 100
    honest_next = ctrl.next_seq
    ctrl.next_seq = 2**64 - 2
    node._accept(ctrl.seal(ControlPacket(1, 1, np.zeros((2, 4)))), 0.0)  # two axes: refused
    ctrl.next_seq = 2**64 - 3
    node._accept(ctrl.seal(ControlPacket(200, 200, np.zeros((1, 4)))), 0.0)  # a future tick: refused
    assert node.guard.rejected["axes"] == 1 and node.guard.rejected["future"] == 1
    ctrl.next_seq = honest_next
    for k in range(2, 6):
        node._accept(ctrl.seal(ControlPacket(k, k, np.zeros((1, 4)))), 0.01 * k)
    assert node.counts["control_packets_valid"] == 4 and node.guard.rejected_total == 2


class _Peer:
    """A keyed plant talking to a ControllerNode through real sockets, handshake done."""

    def __init__(self, node: ControllerNode, sock: socket.socket) -> None:
        self.node, self.sock = node, sock
        self.addr = sock.getsockname()
        self.guard = PlantGuard(KEY, session=SESSION)
        self.t = 0.0
        self.send(StatePacket(0, np.zeros((1, 4))))  # -> a hello
        data = sock.recv(65535)
        self.guard.open(data)
        assert self.send(StatePacket(1, np.zeros((1, 4))))  # echoes the epoch: taken up

    def send(self, sp: StatePacket, *, dt: float = 0.008) -> bool:
        self.t += dt
        self.guard.last_tick = max(self.guard.last_tick, sp.tick)
        return self.node.handle(self.guard.seal(sp), self.addr, self.t)

    def answers(self) -> list[ControlPacket]:
        out = []
        self.sock.setblocking(False)
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                break
            _, pkt = self.guard.open(data)
            if isinstance(pkt, ControlPacket):
                out.append(pkt)
        self.sock.setblocking(True)
        return out


def test_ticks_are_bounded_by_the_run_and_by_the_newest_one(cfg, udp):
    """Before: tick 2^61 crashed the controller (np.arange(tick) in the reference table) and
    1e9 asked for 16 GB. Now: refused as out of range, and a jump further ahead than the
    plant can have ticked since the newest state is refused too; the loop goes on."""
    node = ControllerNode(cfg, sock=udp(), key=KEY)
    peer = _Peer(node, udp())
    table = node.reference.table.shape
    for tick in (2**61, 10**9, node.tick_limit):
        assert not peer.send(StatePacket(tick, np.zeros((1, 4))))
    assert node.guard.rejected["range"] == 3
    assert not peer.send(StatePacket(2 + 1100, np.zeros((1, 4))))  # 8.8 s ahead, 8 ms later
    assert node.guard.rejected["too_new"] == 1
    assert node.reference.table.shape == table  # nothing grew
    for k in range(2, 12):
        assert peer.send(StatePacket(k, np.zeros((1, 4))))
    assert [a.answer_tick for a in peer.answers()] == list(range(1, 12))
    assert peer.send(StatePacket(400, np.zeros((1, 4))), dt=2.0)  # after a 2 s outage: possible


def test_extreme_values_never_poison_the_controller(cfg, udp):
    """Before: one state packet with values of 1e308 made every later control packet NaN
    (the predictor overflowed and planned from it). Now the codec refuses them, and values
    at the bound leave every later answer finite and within the bound the plant takes in."""
    node = ControllerNode(cfg, sock=udp(), key=KEY)
    peer = _Peer(node, udp())
    assert not peer.send(StatePacket(2, np.array([[1e308, 1e308, -1e308, 1e308]])))
    assert node.guard.rejected["range"] == 1
    assert peer.send(StatePacket(3, np.full((1, 4), MAX_VALUE), 1, 3))
    for k in range(4, 40):
        assert peer.send(StatePacket(k, np.zeros((1, 4)), k - 2, k))
    answers = peer.answers()
    assert len(answers) >= 37 and all(np.isfinite(a.values).all() for a in answers)
