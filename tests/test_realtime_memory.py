"""Bounded memory of the real-time supervisor's relay (issue 13, item 10).

The relay used to append three Python floats to lists per forwarded datagram (about
31 kB/s, 112 MB an hour); its per-datagram record is now an array allocated for the run at
the start. The 10-minute soak of every process is ``benchmarks/bench_soak.py``.
"""

from __future__ import annotations

import socket
import tracemalloc

from npcs.config import load_config
from npcs.realtime.relay import LoopbackRelay


def _pump(relay: LoopbackRelay, plant: socket.socket, ctrl: socket.socket, n: int) -> None:
    data = b"NP" + bytes(200)
    for _ in range(n):
        plant.sendto(data, relay.plant_side_address)
        relay.on_readable(relay.plant_side)
        relay.flush()
        ctrl.recv(65535)


def test_the_relay_keeps_no_per_datagram_python_objects():
    cfg = load_config(
        None,
        [
            "sim.duration_s=1",
            "sim.eval_start_s=0.5",
            "network.feedback.delay.kind='constant'",
            "network.feedback.delay.base_s=0",
        ],
    )
    plant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    plant.bind(("127.0.0.1", 0))
    ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ctrl.bind(("127.0.0.1", 0))
    relay = LoopbackRelay(cfg)
    try:
        relay.connect(plant=plant.getsockname(), controller=ctrl.getsockname(), epoch=0.0)
        _pump(relay, plant, ctrl, 200)  # warm: first allocations, socket buffers
        tracemalloc.start()
        before = tracemalloc.take_snapshot()
        n = 20_000  # 80 times the configured run's packets: far past the record's capacity
        _pump(relay, plant, ctrl, n)
        after = tracemalloc.take_snapshot()
        tracemalloc.stop()
        grown = sum(s.size_diff for s in after.compare_to(before, "filename"))
        assert relay.feedback.forwarded == n + 200
        # a list entry and a float object are 32 bytes each: 3 per datagram would be ~2 MB
        assert grown < 64 * 1024, grown
        # what no longer fits is counted, and the record stays the run's size
        stats = relay.stats()["feedback"]
        assert stats["log_overflow"] == n + 200 - relay.feedback.packets().shape[0] > 0
        assert relay.feedback.packets().shape[0] == 2 * cfg.n_ticks + 1024
    finally:
        relay.close()
        plant.close()
        ctrl.close()
