"""The codec: round trip, sizes, and rejection of malformed bytes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from npcs.network import wire
from npcs.network.wire import ControlPacket, StatePacket, WireError, decode, encode, sign, verify

finite = st.floats(-wire.MAX_VALUE, wire.MAX_VALUE, allow_nan=False, allow_infinity=False, width=64)


@given(
    tick=st.integers(0, 2**40),
    n_axes=st.integers(1, wire.MAX_AXES),
    ans=st.integers(-1, 2**40),
    arr=st.integers(-1, 2**40),
    flags=st.integers(0, 3),
    data=st.data(),
)
@settings(max_examples=200, deadline=None)
def test_state_round_trip(
    tick: int, n_axes: int, ans: int, arr: int, flags: int, data: st.DataObject
) -> None:
    samples = np.array(data.draw(st.lists(finite, min_size=4 * n_axes, max_size=4 * n_axes))).reshape(
        n_axes, 4
    )
    pkt = StatePacket(tick, samples, ans, arr, flags)
    raw = encode(pkt, session=123, seq=9, epoch=77)
    assert len(raw) + wire.TAG_SIZE == wire.state_packet_size(n_axes)
    assert len(raw) + wire.AEAD_TAG_SIZE == wire.state_packet_size(n_axes, version=wire.VERSION_AEAD)
    header, back = decode(raw)
    assert isinstance(back, StatePacket)
    assert (header.session, header.seq, header.flags, header.epoch) == (123, 9, flags, 77)
    assert (back.tick, back.in_use_answer, back.in_use_arrival) == (tick, ans, arr)
    assert np.array_equal(back.samples, samples)


@given(
    answer=st.integers(0, 2**40),
    start=st.integers(0, 2**40),
    n_axes=st.integers(1, 3),
    count=st.integers(1, 64),
    seed=st.integers(0, 2**32 - 1),
)
@settings(max_examples=200, deadline=None)
def test_control_round_trip(answer: int, start: int, n_axes: int, count: int, seed: int) -> None:
    values = np.random.default_rng(seed).normal(size=(n_axes, count))
    raw = encode(ControlPacket(answer, start, values), seq=5)
    assert len(raw) + wire.TAG_SIZE == wire.control_packet_size(n_axes, count)
    _, back = decode(raw)
    assert isinstance(back, ControlPacket)
    assert (back.answer_tick, back.start_tick) == (answer, start)
    assert np.array_equal(back.values, values)


def test_size_is_linear_in_margin() -> None:
    sizes = [wire.control_packet_size(1, m) for m in range(1, 33)]
    assert set(np.diff(sizes)) == {8}


def _valid_control() -> bytes:
    return encode(ControlPacket(10, 20, np.ones((1, 16))))


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda b: b[:10], "short"),
        (lambda b: b"XX" + b[2:], "magic"),
        (lambda b: b[:2] + bytes([9]) + b[3:], "version"),
        (lambda b: b[:3] + bytes([7]) + b[4:], "type"),
        (lambda b: b[:-1], "length"),
        (lambda b: b + b"\x00", "length"),
    ],
)
def test_rejects_malformed(mutate, reason: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(WireError) as err:
        decode(mutate(_valid_control()))
    assert err.value.reason == reason


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_rejects_non_finite_values(bad: float) -> None:
    values = np.ones((1, 4))
    values[0, 2] = bad
    with pytest.raises(WireError) as err:
        decode(encode(ControlPacket(1, 1, values)))
    assert err.value.reason == "nonfinite"
    samples = np.ones((1, 4))
    samples[0, 1] = bad
    with pytest.raises(WireError) as err:
        decode(encode(StatePacket(1, samples)))
    assert err.value.reason == "nonfinite"


@pytest.mark.parametrize("big", [1.0000001e12, 1e300, 1.7976931348623157e308])
def test_rejects_values_beyond_the_bound(big: float) -> None:
    """Finite but huge values overflow the controller's numerics (1e308 turned every later
    control packet NaN): refused as out of range, both directions, either sign."""
    for sign_ in (1.0, -1.0):
        samples = np.zeros((1, 4))
        samples[0, 3] = sign_ * big
        with pytest.raises(WireError) as err:
            decode(encode(StatePacket(1, samples)))
        assert err.value.reason == "range"
        with pytest.raises(WireError) as err:
            decode(encode(ControlPacket(1, 1, np.full((1, 2), sign_ * big))))
        assert err.value.reason == "range"
    edge = np.full((1, 4), wire.MAX_VALUE)
    assert np.array_equal(decode(encode(StatePacket(1, edge)))[1].samples, edge)  # type: ignore[union-attr]


def test_hello_round_trip_and_checks() -> None:
    raw = encode(wire.HelloPacket(41), session=5, epoch=9, seq=3)
    assert len(raw) == wire.HEADER_SIZE + 8
    header, back = decode(raw)
    assert back == wire.HelloPacket(41) and (header.type, header.epoch, header.seq) == (wire.HELLO, 9, 3)
    bad = bytearray(raw)
    bad[5] = 1  # flags must be zero
    with pytest.raises(WireError, match="reserved"):
        decode(bytes(bad))
    with pytest.raises(WireError, match="length"):
        decode(raw + b"\0" * 8)


def test_peek_checks_the_clear_header_against_the_datagram_size() -> None:
    raw = sign(b"k" * 32, _valid_control())
    h = wire.peek(raw, tag=wire.TAG_SIZE)
    assert (h.type, h.length) == (wire.CONTROL, len(raw) - wire.HEADER_SIZE - wire.TAG_SIZE)
    for mutate, reason in [
        (lambda b: b[:20], "short"),
        (lambda b: b"XX" + b[2:], "magic"),
        (lambda b: b[:2] + bytes([1]) + b[3:], "version"),  # the retired 24-byte header
        (lambda b: b[:3] + bytes([9]) + b[4:], "type"),
        (lambda b: b + b"\0", "length"),
    ]:
        with pytest.raises(WireError) as err:
            wire.peek(mutate(raw), tag=wire.TAG_SIZE)
        assert err.value.reason == reason


def test_rejects_inconsistent_shape() -> None:
    raw = bytearray(_valid_control())
    raw[wire.HEADER_SIZE + 19] = 15  # count 16 -> 15 while payload keeps 16 values
    with pytest.raises(WireError) as err:
        decode(bytes(raw))
    assert err.value.reason == "length"


def _check_decoder(data: bytes) -> bool:
    """Either a WireError with a known reason, or a packet that re-encodes to the same bytes."""
    try:
        header, pkt = decode(data)
    except WireError as err:
        assert err.reason in wire.REASONS
        return False
    assert (
        encode(
            pkt,
            session=header.session,
            seq=header.seq,
            flags=header.flags,
            epoch=header.epoch,
            version=header.version,
        )
        == data
    )
    return True


@given(st.binary(max_size=400))
@settings(max_examples=2000, deadline=None)
def test_decoder_on_random_bytes(data: bytes) -> None:
    _check_decoder(data)


@given(pos=st.integers(0, 10_000), bit=st.integers(0, 7), state=st.booleans())
@settings(max_examples=2000, deadline=None)
def test_decoder_on_bit_flips(pos: int, bit: int, state: bool) -> None:
    good = encode(StatePacket(3, np.ones((2, 4)), 1, 2)) if state else _valid_control()
    raw = bytearray(good)
    raw[pos % len(raw)] ^= 1 << bit
    _check_decoder(bytes(raw))


def test_padding_must_be_zero() -> None:
    raw = bytearray(_valid_control())
    raw[wire.HEADER_SIZE + 17] = 1
    with pytest.raises(WireError) as err:
        decode(bytes(raw))
    assert err.value.reason == "reserved"


@pytest.mark.parametrize(
    ("kind", "flags"), [("control", 1), ("control", 0x8000), ("state", 4), ("state", 0xFFFF)]
)
def test_undefined_flags_are_reserved(kind: str, flags: int) -> None:
    """Only a state's bits 0 (braking) and 1 (clamped) mean something; every other flag bit is
    refused, so an accepted datagram is the one encoding of its packet."""
    pkt = StatePacket(3, np.ones((2, 4)), 1, 2) if kind == "state" else None
    raw = encode(pkt, flags=flags) if pkt is not None else bytearray(_valid_control())
    if pkt is None:
        raw[4:6] = flags.to_bytes(2, "big")
    with pytest.raises(WireError) as err:
        decode(bytes(raw))
    assert err.value.reason == "reserved"
    if kind == "state":  # the defined bits pass
        assert decode(encode(pkt, flags=flags & wire.STATE_FLAGS))[1].flags == flags & 3


def test_sign_verify() -> None:
    key = b"k" * 32
    raw = _valid_control()
    signed = sign(key, raw)
    assert verify(key, signed) == raw
    with pytest.raises(WireError) as err:
        verify(b"x" * 32, signed)
    assert err.value.reason == "auth"
    tampered = bytearray(signed)
    tampered[30] ^= 1
    with pytest.raises(WireError):
        verify(key, bytes(tampered))
