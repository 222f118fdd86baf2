"""The delay compensator: newest packet wins, value for the tick, hold, brake, clamp."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs.control.compensator import DelayCompensator
from npcs.network.wire import ControlPacket


def _pkt(answer: int, start: int, width: int = 4) -> ControlPacket:
    # the value encodes (answer, offset) so every applied input names its source
    return ControlPacket(answer, start, (answer * 1000 + np.arange(width, dtype=float))[None, :])


def test_value_for_tick_then_hold() -> None:
    c = DelayCompensator()
    assert c.input_for(0)[0] == 0.0 and c.empty_ticks == 1
    c.receive(_pkt(5, 10), tick=9)
    assert c.input_for(10)[0] == 5000.0
    assert c.input_for(12)[0] == 5002.0
    assert c.input_for(13)[0] == 5003.0
    assert c.input_for(20)[0] == 5003.0  # past the end: hold the last value
    assert c.hold_ticks == 1


def test_late_reordered_packet_never_replaces_newer() -> None:
    c = DelayCompensator()
    assert c.receive(_pkt(7, 10), tick=11)
    assert not c.receive(_pkt(6, 9), tick=12)
    assert c.stale == 1
    assert c.input_for(12)[0] == 7002.0
    assert (c.in_use_answer, c.in_use_arrival) == (7, 11)


def test_early_packet_falls_back_to_previous() -> None:
    c = DelayCompensator()
    c.receive(_pkt(1, 0), tick=0)
    c.receive(_pkt(2, 10), tick=5)
    assert c.input_for(5)[0] == 1003.0  # previous packet, held
    assert c.input_for(10)[0] == 2000.0
    assert c.early_ticks == 1


def test_brake_after_timeout_and_resume() -> None:
    c = DelayCompensator(accel_limit=2000.0, brake_timeout_ticks=3, brake_gain=5.0)
    c.receive(_pkt(0, 0, width=2), tick=0)
    v = np.array([0.1])
    assert c.input_for(4, v)[0] == 1.0  # 3 ticks past the end (2, 3, 4): still holding
    u = c.input_for(5, v)
    assert c.braking and u[0] == -0.5  # u = -gain * v
    assert c.input_for(6, np.array([1000.0]))[0] == -2000.0  # within the limit
    assert c.brake_trips == 1
    c.receive(_pkt(1, 6, width=2), tick=6)
    assert c.input_for(7, v)[0] == 1001.0
    assert not c.braking


def test_clamp_counts() -> None:
    c = DelayCompensator(accel_limit=1.0)
    c.receive(ControlPacket(0, 0, np.array([[5.0, -5.0, 0.5]])), tick=0)
    assert c.input_for(0)[0] == 1.0
    assert c.input_for(1)[0] == -1.0
    assert c.input_for(2)[0] == 0.5
    assert c.clamps == 2


@given(
    events=st.lists(
        st.tuples(st.integers(0, 200), st.integers(0, 40), st.integers(1, 16)),
        min_size=1,
        max_size=80,
    )
)
@settings(max_examples=300, deadline=None)
def test_never_applies_an_older_packet(events: list[tuple[int, int, int]]) -> None:
    """Packets arrive in any order (reordering) and some never (loss): the input applied at a
    tick always comes from the newest packet received so far, or the one it replaced."""
    c = DelayCompensator()
    newest = -1
    held: list[int] = []
    for tick, (answer, lead, width) in enumerate(events):
        accepted = c.receive(_pkt(answer, answer + lead, width), tick)
        assert accepted == (answer > newest)
        if accepted:
            held = [newest, answer]
            newest = answer
        u = c.input_for(tick)[0]
        source = int(u // 1000)
        assert source in held
        assert source <= newest


def test_non_finite_input_is_never_applied() -> None:
    # a NaN or infinite value (an upstream bug; the codec refuses them on the wire) makes the
    # plant brake on its measured velocity instead, and is counted
    c = DelayCompensator(accel_limit=5.0, brake_gain=2.0)
    bad = ControlPacket(3, 10, np.array([[1.0, np.nan, np.inf, -np.inf]]))
    c.receive(bad, tick=9)
    assert c.input_for(10, np.array([0.5]))[0] == 1.0
    for tick in (11, 12, 13):
        u = c.input_for(tick, np.array([0.5]))
        assert np.isfinite(u).all() and u[0] == -1.0 and c.braking
    assert c.nonfinite_inputs == 3
    assert np.isfinite(c.input_for(14, np.array([np.nan]))).all()  # no velocity either: hold still
