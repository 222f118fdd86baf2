"""Packets and their bytes: versioned, length-checked, float64, authenticated or encrypted.

Every datagram is ``header | payload | tag``, all integers big-endian (network order):

====== ===== ==========================================================
offset size  field
====== ===== ==========================================================
0      2     magic ``b"NP"``
2      1     version: 2 (HMAC-SHA256 tag, or none on an insecure link),
             3 (ChaCha20-Poly1305: payload encrypted, header authenticated)
3      1     type: 1 state packet, 2 control packet, 3 hello
4      2     flags (state: bit 0 braking, bit 1 clamped)
6      2     payload length in bytes
8      8     session id (the plant's, random per plant run)
16     8     epoch (control, hello: the controller's; state: the one echoed)
24     8     sequence number
32     ...   payload (version 3: its ciphertext, same length)
end    32/16 version 2: HMAC-SHA256 over header and payload; version 3: the AEAD tag
====== ===== ==========================================================

State payload: ``tick u64, in_use_answer i64, in_use_arrival i64, n_axes u8, 3 pad bytes``,
then per axis ``y1, y2, y2_prev, u_prev`` as float64. Control payload: ``answer_tick u64,
start_tick u64, n_axes u8, pad u8, count u16``, then ``n_axes * count`` float64 values, axis
by axis. Hello payload: ``answer_tick u64``. Padding bytes must be zero; every float must be
finite and at most :data:`MAX_VALUE` in magnitude. :func:`decode` raises only
:class:`WireError`, whose ``reason`` names the check that failed; a datagram it accepts
re-encodes to the same bytes. The cryptography (tags, encryption, keys) is
:mod:`npcs.network.auth`'s; this module only frames.
"""

from __future__ import annotations

import hmac
import struct
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "MAGIC",
    "VERSION",
    "VERSION_AEAD",
    "VERSIONS",
    "STATE",
    "CONTROL",
    "HELLO",
    "HEADER_SIZE",
    "TAG_SIZE",
    "AEAD_TAG_SIZE",
    "MAX_AXES",
    "MAX_COUNT",
    "MAX_TICK",
    "MAX_VALUE",
    "FLAG_BRAKING",
    "FLAG_CLAMPED",
    "StatePacket",
    "ControlPacket",
    "HelloPacket",
    "Header",
    "WireError",
    "encode",
    "decode",
    "peek",
    "scan",
    "sign",
    "verify",
    "tag_size",
    "control_packet_size",
    "state_packet_size",
]

FloatArray = NDArray[np.float64]

MAGIC = b"NP"
VERSION = 2
"""Authenticated with HMAC-SHA256 (or untagged on an ``--insecure`` link)."""
VERSION_AEAD = 3
"""Encrypted and authenticated with ChaCha20-Poly1305."""
VERSIONS = (VERSION, VERSION_AEAD)
STATE = 1
CONTROL = 2
HELLO = 3
TYPES = (STATE, CONTROL, HELLO)
FLAG_BRAKING = 1
FLAG_CLAMPED = 2
STATE_FLAGS = FLAG_BRAKING | FLAG_CLAMPED  # the state flags defined; others are reserved
TAG_SIZE = 32
"""The HMAC-SHA256 tag of version 2 [bytes]."""
AEAD_TAG_SIZE = 16
"""The Poly1305 tag of version 3 [bytes]."""
MAX_AXES = 6
MAX_COUNT = 4096
MAX_TICK = 2**62
MAX_VALUE = 1e12
"""Largest magnitude of a float on the wire: far beyond any position [m], velocity [m/s] or
acceleration [m/s^2] of a plant, and small enough that no product of two of them overflows."""

_HEADER = struct.Struct("!2sBBHHQQQ")
_STATE = struct.Struct("!QqqB3s")
_CONTROL = struct.Struct("!QQBBH")
_HELLO = struct.Struct("!Q")
HEADER_SIZE = _HEADER.size  # 32


REASONS = frozenset(
    {"type", "short", "magic", "version", "length", "reserved", "shape", "range", "nonfinite", "auth"}
)


class WireError(ValueError):
    """A datagram that is not a valid packet; ``reason`` is a short machine-readable code."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class Header(NamedTuple):
    """A datagram's header fields (a tuple: built for every datagram that arrives)."""

    type: int
    flags: int
    session: int
    seq: int
    epoch: int = 0
    version: int = VERSION
    length: int = 0
    """Payload length [bytes]."""


@dataclass(frozen=True, slots=True, eq=False)
class StatePacket:
    """What the plant reports at tick ``tick``.

    ``samples`` has shape (n_axes, 4): measured position and velocity at this tick, the
    velocity measured at the previous tick, and the input applied over the previous tick.
    ``in_use_answer`` / ``in_use_arrival`` name the newest control packet the plant holds
    (the state tick it answers and the tick it arrived), or -1 when it holds none.
    """

    tick: int
    samples: FloatArray
    in_use_answer: int = -1
    in_use_arrival: int = -1
    flags: int = 0

    @property
    def n_axes(self) -> int:
        return int(self.samples.shape[0])

    @property
    def y(self) -> FloatArray:
        return self.samples[:, 0:2]


@dataclass(frozen=True, slots=True, eq=False)
class ControlPacket:
    """Inputs for ticks ``start_tick .. start_tick + count - 1``, answering state ``answer_tick``.

    ``values`` has shape (n_axes, count) [m/s^2].
    """

    answer_tick: int
    start_tick: int
    values: FloatArray
    seq: int = field(default=0)

    @property
    def count(self) -> int:
        return int(self.values.shape[1])

    @property
    def end_tick(self) -> int:
        """The first tick after the window."""
        return self.start_tick + int(self.values.shape[1])


@dataclass(frozen=True, slots=True)
class HelloPacket:
    """The controller's challenge: "echo my epoch", in answer to state ``answer_tick``.

    It carries the controller's fresh epoch in the header; the plant echoes that epoch in its
    next state packets, which proves to the controller that they are fresh (see
    :mod:`npcs.network.auth`).
    """

    answer_tick: int


Packet = StatePacket | ControlPacket | HelloPacket


def tag_size(version: int, authenticated: bool = True) -> int:
    """Bytes of the tag that ends a datagram of ``version``."""
    if not authenticated:
        return 0
    return AEAD_TAG_SIZE if version == VERSION_AEAD else TAG_SIZE


def state_packet_size(n_axes: int, *, authenticated: bool = True, version: int = VERSION) -> int:
    return HEADER_SIZE + _STATE.size + 32 * n_axes + tag_size(version, authenticated)


def control_packet_size(
    n_axes: int, count: int, *, authenticated: bool = True, version: int = VERSION
) -> int:
    return HEADER_SIZE + _CONTROL.size + 8 * n_axes * count + tag_size(version, authenticated)


def encode(
    packet: Packet,
    *,
    session: int = 0,
    seq: int = 0,
    flags: int | None = None,
    epoch: int = 0,
    version: int = VERSION,
) -> bytes:
    """Bytes of ``packet`` (header and clear payload) without a tag (see :mod:`.auth`)."""
    if isinstance(packet, StatePacket):
        n = packet.samples.shape[0]
        if not 1 <= n <= MAX_AXES:
            raise ValueError(f"n_axes must be 1..{MAX_AXES}, got {n}")
        body = _STATE.pack(packet.tick, packet.in_use_answer, packet.in_use_arrival, n, b"\0\0\0")
        body += np.ascontiguousarray(packet.samples, dtype=">f8").tobytes()
        kind = STATE
        fl = packet.flags if flags is None else flags
    elif isinstance(packet, ControlPacket):
        n, count = packet.values.shape
        if not 1 <= n <= MAX_AXES or not 1 <= count <= MAX_COUNT:
            raise ValueError(f"bad control packet shape {packet.values.shape}")
        body = _CONTROL.pack(packet.answer_tick, packet.start_tick, n, 0, count)
        body += np.ascontiguousarray(packet.values, dtype=">f8").tobytes()
        kind = CONTROL
        fl = 0 if flags is None else flags
    else:
        body = _HELLO.pack(packet.answer_tick)
        kind = HELLO
        fl = 0 if flags is None else flags
    return _HEADER.pack(MAGIC, version, kind, fl, len(body), session, epoch, seq) + body


def sign(key: bytes, data: bytes) -> bytes:
    """``data`` with its HMAC-SHA256 tag appended."""
    return data + hmac.digest(key, data, "sha256")


def verify(key: bytes, datagram: bytes) -> bytes:
    """The datagram without its tag, or :class:`WireError` ``auth`` if the tag is wrong."""
    if len(datagram) < HEADER_SIZE + TAG_SIZE:
        raise WireError("short", f"{len(datagram)} bytes")
    data, tag = datagram[:-TAG_SIZE], datagram[-TAG_SIZE:]
    if not hmac.compare_digest(hmac.digest(key, data, "sha256"), tag):
        raise WireError("auth", "bad tag")
    return bytes(data)


def peek(datagram: bytes | bytearray | memoryview, *, tag: int) -> Header:
    """The header of a received datagram after the checks that need no key.

    Magic, version, type and the payload length against the datagram's size (with a tag of
    ``tag`` bytes at its end): what a flood of garbage fails at the cost of one ``unpack``,
    before any MAC is computed. Nothing in the returned header is trusted yet.
    """
    h = scan(datagram, tag)
    if isinstance(h, str):
        raise WireError(h)
    return h


def scan(datagram: bytes | bytearray | memoryview, tag: int) -> Header | str:
    """:func:`peek` without an exception: the header, or the reason it is refused (the hot path)."""
    size = len(datagram)
    if size < HEADER_SIZE + tag:
        return "short"
    magic, version, kind, flags, plen, session, epoch, seq = _HEADER.unpack_from(datagram, 0)
    if magic != MAGIC:
        return "magic"
    if version not in VERSIONS:
        return "version"
    if plen != size - HEADER_SIZE - tag:
        return "length"
    if kind not in TYPES:
        return "type"
    return Header(kind, flags, session, seq, epoch, version, plen)


def _floats(data: bytes, offset: int) -> FloatArray:
    v = np.frombuffer(data, dtype=">f8", offset=offset).astype(np.float64)
    # one reduction on the way every valid packet takes: NaN and inf fail ``<=`` too, and only
    # then is it worked out which of the two errors it is
    if v.size and not np.abs(v).max() <= MAX_VALUE:
        if not np.isfinite(v).all():
            raise WireError("nonfinite")
        raise WireError("range", f"a value beyond {MAX_VALUE:g}")
    return v


def decode(data: bytes | bytearray | memoryview) -> tuple[Header, Packet]:
    """Parse untagged packet bytes (header and clear payload); every failure is a :class:`WireError`."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError("type", "not bytes")
    data = bytes(data)
    if len(data) < HEADER_SIZE:
        raise WireError("short", f"{len(data)} bytes")
    magic, version, kind, flags, plen, session, epoch, seq = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise WireError("magic")
    if version not in VERSIONS:
        raise WireError("version", str(version))
    if plen != len(data) - HEADER_SIZE:
        raise WireError("length", f"header says {plen}, got {len(data) - HEADER_SIZE}")
    header = Header(kind, flags, session, seq, epoch, version, plen)
    if kind == STATE:
        if plen < _STATE.size:
            raise WireError("length", "state payload too short")
        tick, ans, arr, n, pad = _STATE.unpack_from(data, HEADER_SIZE)
        if pad != b"\0\0\0":
            raise WireError("reserved", "padding must be zero")
        if flags & ~STATE_FLAGS:
            raise WireError("reserved", "state flags beyond bits 0 and 1")
        if not 1 <= n <= MAX_AXES:
            raise WireError("shape", f"n_axes {n}")
        if plen != _STATE.size + 32 * n:
            raise WireError("length", "state payload size does not match n_axes")
        if tick >= MAX_TICK or not -1 <= ans < MAX_TICK or not -1 <= arr < MAX_TICK:
            raise WireError("range", "tick out of range")
        samples = _floats(data, HEADER_SIZE + _STATE.size)
        return header, StatePacket(tick, samples.reshape(n, 4), ans, arr, flags)
    if kind == CONTROL:
        if plen < _CONTROL.size:
            raise WireError("length", "control payload too short")
        answer, start, n, pad, count = _CONTROL.unpack_from(data, HEADER_SIZE)
        if pad != 0:
            raise WireError("reserved", "padding must be zero")
        if flags != 0:
            raise WireError("reserved", "control flags must be zero")
        if not 1 <= n <= MAX_AXES or not 1 <= count <= MAX_COUNT:
            raise WireError("shape", f"n_axes {n}, count {count}")
        if plen != _CONTROL.size + 8 * n * count:
            raise WireError("length", "control payload size does not match its shape")
        if answer >= MAX_TICK or start >= MAX_TICK:
            raise WireError("range", "tick out of range")
        values = _floats(data, HEADER_SIZE + _CONTROL.size)
        return header, ControlPacket(answer, start, values.reshape(n, count), seq)
    if kind == HELLO:
        if plen != _HELLO.size:
            raise WireError("length", "hello payload must be 8 bytes")
        if flags != 0:
            raise WireError("reserved", "hello flags must be zero")
        (answer,) = _HELLO.unpack_from(data, HEADER_SIZE)
        if answer >= MAX_TICK:
            raise WireError("range", "tick out of range")
        return header, HelloPacket(answer)
    raise WireError("type", str(kind))
