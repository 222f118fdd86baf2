"""Fuzzing the receive path: decoder + authentication + session + replay + the plant's checks.

Whatever arrives, the only exception that may leave ``PacketGuard.open`` is ``WireError``,
every refusal is counted under its reason, and nothing from a refused datagram reaches the
delay compensator. Forged or mutated datagrams on an authenticated link are all refused; on
an insecure link, what gets through is well-formed, finite and in range.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from npcs.config import load_config
from npcs.network.auth import REJECT_REASONS, ControllerGuard, PlantGuard, connect
from npcs.network.wire import (
    CONTROL,
    HEADER_SIZE,
    MAX_TICK,
    STATE,
    TAG_SIZE,
    ControlPacket,
    StatePacket,
    WireError,
    encode,
    sign,
)
from npcs.realtime.plant_node import PlantNode

KEY = bytes(range(32))
SESSION = 0x1234_5678_9ABC_DEF0

_COMMON = {
    "deadline": None,
    "database": None,
    "derandomize": True,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
}
FUZZ = settings(max_examples=2000, **_COMMON)
MUTATE = settings(max_examples=1500, **_COMMON)
STRUCTURED = settings(max_examples=1500, **_COMMON)


@pytest.fixture(scope="module")
def plant_node():
    cfg = load_config(None, ["sim.duration_s=2", "sim.eval_start_s=1"])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    node = PlantNode(cfg, sock=sock, controller=("127.0.0.1", 9), key=KEY, session=SESSION)
    ctrl = ControllerGuard(KEY)
    connect(node.guard, ctrl)  # the plant now takes control packets of ctrl's epoch
    _EPOCH["key"] = ctrl.epoch
    node._last_sent = 10**6  # every answer tick is "already sent": only the wire checks refuse
    yield node
    sock.close()


_EPOCH: dict[str, int] = {}


def _signed_control(seq: int, values: np.ndarray, answer: int = 5, start: int = 7) -> bytes:
    packet = ControlPacket(answer, start, values)
    return sign(KEY, encode(packet, session=SESSION, seq=seq, epoch=_EPOCH["key"]))


def _insecure_plant() -> tuple[PlantGuard, int]:
    guard = PlantGuard(None, session=SESSION)
    ctrl = ControllerGuard(None)
    connect(guard, ctrl)
    guard.rejected = dict.fromkeys(guard.rejected, 0)
    guard.accepted = 0
    return guard, ctrl.epoch


def _assert_nothing_applied(node: PlantNode, before_accepted: int) -> None:
    assert node._inbox == []
    assert node.comp.accepted == 0
    assert node.counts["control_packets_valid"] == 0
    assert node.guard.accepted == before_accepted


# ---------------------------------------------------------------------- random bytes


@FUZZ
@given(data=st.binary(min_size=0, max_size=600))
def test_random_bytes_are_refused_with_wire_error_only(plant_node, data):
    before = plant_node.guard.accepted
    total = plant_node.guard.rejected_total
    plant_node._accept(data, 0.0)  # the plant's own receive path: must not raise
    assert plant_node.guard.rejected_total == total + 1
    _assert_nothing_applied(plant_node, before)


@FUZZ
@given(data=st.binary(min_size=0, max_size=600))
def test_random_bytes_insecure_decoder_raises_only_wire_error(data):
    guard, _ = _insecure_plant()
    try:
        _, pkt = guard.open(data)
    except WireError as err:
        assert err.reason in REJECT_REASONS
        assert guard.rejected[err.reason] == 1
        return
    # random bytes that parse must still be a sane control packet of this session
    assert isinstance(pkt, ControlPacket)
    assert np.isfinite(pkt.values).all()


# ---------------------------------------------------------------------- mutated valid packets

mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(0, 7)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("extend"), st.integers(1, 64), st.integers(0, 255)),
    st.tuples(st.just("set"), st.integers(0, 10**6), st.integers(0, 255)),
)


def _mutate(data: bytes, muts: list[tuple[str, int, int]]) -> bytes:
    b = bytearray(data)
    for kind, a, c in muts:
        if not b:
            b = bytearray(b"\x00")
        if kind == "flip":
            b[a % len(b)] ^= 1 << c
        elif kind == "truncate":
            del b[a % len(b) :]
        elif kind == "extend":
            b += bytes([c]) * a
        else:
            b[a % len(b)] = c
    return bytes(b)


@MUTATE
@given(
    n_axes=st.integers(1, 3),
    count=st.integers(1, 24),
    seq=st.integers(1, 2**40),
    muts=st.lists(mutation, min_size=1, max_size=4),
    scale=st.floats(1e-3, 1e3),
)
def test_mutated_authentic_packets_are_never_applied(plant_node, n_axes, count, seq, muts, scale):
    rng = np.random.default_rng(seq)
    good = _signed_control(seq, rng.standard_normal((n_axes, count)) * scale)
    bad = _mutate(good, muts)
    if bad == good:
        return  # the mutations cancelled out; nothing to test
    before = plant_node.guard.accepted
    total = plant_node.guard.rejected_total
    plant_node._accept(bad, 0.0)
    assert plant_node.guard.rejected_total == total + 1
    _assert_nothing_applied(plant_node, before)


def test_a_hundred_thousand_mutations_all_refused(plant_node):
    """A plain, seeded sweep beyond what hypothesis runs: bit flips, truncations, splices."""
    rng = np.random.default_rng(2024)
    good = [_signed_control(s, rng.standard_normal((1, 16))) for s in range(1, 65)]
    state = sign(KEY, encode(StatePacket(3, rng.standard_normal((1, 4))), session=SESSION, seq=9, version=2))
    guard = plant_node.guard
    before = guard.accepted
    total = guard.rejected_total
    n = 100_000
    originals = set(good)
    unchanged = 0
    for i in range(n):
        b = bytearray(good[i % len(good)])
        op = i % 5
        if op == 0:  # one bit
            pos = int(rng.integers(len(b)))
            b[pos] ^= 1 << int(rng.integers(8))
        elif op == 1:  # truncate
            del b[int(rng.integers(len(b))) :]
        elif op == 2:  # splice two authentic packets: one's header and values, the other's tag
            other = good[(i + 1 + int(rng.integers(len(good) - 1))) % len(good)]
            cut = int(rng.integers(HEADER_SIZE, len(b)))
            b = b[:cut] + bytearray(other[cut:])
        elif op == 3:  # random tag
            b[-TAG_SIZE:] = rng.bytes(TAG_SIZE)
        else:  # header field rewritten
            pos = int(rng.integers(HEADER_SIZE))
            b[pos] = (b[pos] + 1 + int(rng.integers(255))) % 256
        if bytes(b) in originals:  # a splice can rebuild one (the same last tag byte, 1 in 256)
            unchanged += 1
            continue
        plant_node._accept(bytes(b), 0.0)
    plant_node._accept(state, 0.0)  # authentic, but the wrong direction
    assert unchanged < 10
    assert guard.rejected_total == total + n - unchanged + 1
    assert guard.rejected["direction"] >= 1
    _assert_nothing_applied(plant_node, before)


# ---------------------------------------------------------------------- structured, insecure

mostly = st.integers(0, 9)  # 0 = corrupt this field, else keep it valid


@STRUCTURED
@given(
    kind=st.sampled_from([CONTROL, CONTROL, CONTROL, STATE, 0, 3, 4]),
    bad=st.tuples(mostly, mostly, mostly, mostly, mostly),
    n=st.integers(1, 3),
    count=st.integers(1, 24),
    ticks=st.tuples(st.integers(0, 10**6), st.integers(0, 10**6)),
    huge=st.integers(MAX_TICK, 2**64 - 1),
    seed=st.integers(0, 2**32 - 1),
    scale=st.sampled_from([1e-3, 1.0, 10.0, 1e6, 1e300]),
    poison=st.sampled_from([None, None, None, math.nan, math.inf, -math.inf]),
    seq=st.integers(1, 2**64 - 1),
)
def test_structured_packets_insecure(kind, bad, n, count, ticks, huge, seed, scale, poison, seq):
    """Hand-built datagrams, mostly well formed, each field now and then corrupted: the deep
    checks must hold and what is accepted must be safe to apply."""
    import struct

    bad_version, bad_shape, bad_tick, bad_length, bad_session = (b == 0 for b in bad)
    answer, start = ticks
    if bad_tick:
        answer = huge
    n_field = 7 if bad_shape else n
    if kind == CONTROL:
        body = struct.pack("!QQBxH", answer, start, n_field, count)
        n_values = n * count
    else:
        body = struct.pack("!QqqB3x", answer, -1, -1, n_field)
        n_values = 4 * n
    rng = np.random.default_rng(seed)
    values = rng.standard_normal(n_values) * scale
    if poison is not None:
        values[rng.integers(n_values)] = poison
    body += values.astype(">f8").tobytes()
    plen = len(body) + (8 if bad_length else 0)
    guard, epoch = _insecure_plant()
    data = (
        struct.pack(
            "!2sBBHHQQQ",
            b"NP",
            1 if bad_version else 2,
            kind,
            0,
            plen,
            1 if bad_session else SESSION,
            epoch,
            seq,
        )
        + body
    )
    comp_limit = 5.0
    from npcs.control.compensator import DelayCompensator

    comp = DelayCompensator(n, accel_limit=comp_limit, brake_timeout_ticks=25)
    try:
        header, pkt = guard.open(data)
    except WireError as err:
        assert err.reason in REJECT_REASONS
        assert guard.rejected[err.reason] == 1 and guard.accepted == 0
        return
    assert kind == CONTROL and poison is None
    assert not any((bad_version, bad_shape, bad_tick, bad_length, bad_session))
    assert header.type == CONTROL and header.session == SESSION and header.seq == seq
    assert isinstance(pkt, ControlPacket)
    assert np.isfinite(pkt.values).all()
    assert pkt.values.shape == (n, count)
    assert comp.receive(pkt, pkt.start_tick)
    for k in range(pkt.start_tick, pkt.end_tick + 30):
        u = comp.input_for(k, np.zeros(n))
        assert np.isfinite(u).all() and np.abs(u).max() <= comp_limit
