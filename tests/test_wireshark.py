"""The Wireshark dissector, run by tshark on the packets of real runs and on malformed ones.

Every field tshark decodes (name, byte range and value, from its PDML output) is compared with
npcs's own codec (``npcs.network.wire``) on the same bytes: the datagrams of an ``npcs
realtime`` run in protocol version 2 (every field) and in version 3 (the clear header, the
encrypted payload, nonce and tag), and the hellos of a handshake between standalone nodes.
Every crafted malformed datagram's reason is compared with the reason the codec refuses it for.
"""

from __future__ import annotations

import hmac
import math
import os
import shutil
import struct
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from _standalone import start_controller, start_plant, stop
from npcs.network import wire
from npcs.network.auth import ControllerGuard, PlantGuard, connect, write_key_file
from npcs.wireshark import dissector_path

PORT = 47999
KEY = bytes(range(32))
"""The key of every run and crafted datagram here (so the test can check tags and decrypt)."""
MALFORMED = str(0x07000000)  # Wireshark's PI_MALFORMED expert group
AEAD = wire.AEAD_TAG_SIZE
HMAC = wire.TAG_SIZE
RUN_S = 1.0
"""Each captured run's length [s]: long enough for the loop to close (at about 0.25 s) and for
the low acceleration limit to clamp inputs (at about 0.3-0.5 s)."""
TICKS = RUN_S / 0.008
"""Ticks of each run (the default time step, 8 ms): one state packet each, which an ``npcs
realtime`` capture holds twice (into and out of its relay) and the standalone nodes' once; the
controller answers each from the first one that closes the loop (at about 0.25 s). The counts
asserted below ask for half of that: that a run's worth of datagrams was checked."""
GENERATED = {"npcs.aead.nonce", "npcs.aead.key", "npcs.tag.status", "npcs.malformed.reason"}
"""Fields the dissector derives (the nonce is built from the sequence number, in its own buffer)."""


def _need(tool: str) -> None:
    if shutil.which(tool) is None:
        pytest.skip(f"{tool} is not installed (Debian package; .ci/run installs it)")


# ---------------------------------------------------------------------- what tshark shows


@dataclass
class Field:
    name: str
    offset: int
    """Bytes from the start of the datagram (-1: not in the datagram, e.g. a generated nonce)."""
    size: int
    show: str
    value: str


@dataclass
class Dissected:
    fields: list[Field] = field(default_factory=list)
    experts: list[tuple[str, str]] = field(default_factory=list)
    """(expert name, group) of each expert item."""

    @property
    def reasons(self) -> list[str]:
        return [f.show for f in self.fields if f.name == "npcs.malformed.reason"]

    def get(self, name: str) -> list[Field]:
        return [f for f in self.fields if f.name == name]


def _walk(node: ET.Element, d: Dissected, start: int) -> None:
    for e in node:
        name = e.get("name", "")
        if name == "_ws.expert":
            (kind,) = [c.get("name", "") for c in e if not c.get("name", "").startswith("_ws.")]
            (group,) = [c.get("show", "") for c in e if c.get("name") == "_ws.expert.group"]
            d.experts.append((kind, group))
            continue
        if not name.startswith("_ws."):
            pos, size = int(e.get("pos", "0")), int(e.get("size", "0"))
            offset = -1 if name in GENERATED or size == 0 else pos - start
            d.fields.append(Field(name, offset, size, e.get("show", ""), e.get("value", "")))
        _walk(e, d, start)


def _tshark(pcap: Path, *extra: str) -> list[Dissected]:
    """Every packet's npcs tree, as tshark's PDML gives it."""
    _need("tshark")
    lua = f"lua_script:{dissector_path()}"
    cmd = ["tshark", "-r", str(pcap), "-X", lua, "-T", "pdml", "-J", "npcs", *extra]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "Lua: Error" not in p.stderr and "Lua: Error" not in p.stdout, p.stderr
    out = []
    for packet in ET.fromstring(p.stdout).iter("packet"):
        (proto,) = [e for e in packet if e.get("name") == "npcs"]
        d = Dissected()
        _walk(proto, d, int(proto.get("pos", "0")))
        out.append(d)
    return out


# ---------------------------------------------------------------------- what npcs reads


def _v3_key(key: bytes, header: wire.Header) -> bytes:
    """The sequence space's key as docs/protocol.md derives it."""
    label = b"npcs-v3 state" + header.session.to_bytes(8, "big")
    if header.type != wire.STATE:
        label = b"npcs-v3 control" + header.session.to_bytes(8, "big") + header.epoch.to_bytes(8, "big")
    return hmac.digest(key, label, "sha256")


def _nonce(header: wire.Header) -> bytes:
    return bytes(4) + header.seq.to_bytes(8, "big")


def _open_v3(key: bytes, data: bytes) -> bytes | None:
    """Header and decrypted payload of a version-3 datagram; None when its tag fails."""
    from cryptography.exceptions import InvalidTag
    from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

    h = wire.peek(data, tag=AEAD)
    try:
        return data[:32] + ChaCha20Poly1305(_v3_key(key, h)).decrypt(_nonce(h), data[32:], data[:32])
    except InvalidTag:
        return None


def _seal_v3(key: bytes, clear: bytes) -> bytes:
    """Encrypt the payload of ``clear`` (header and payload, whatever they hold) as version 3 does."""
    from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

    _, version, kind, flags, plen, session, epoch, seq = struct.unpack_from("!2sBBHHQQQ", clear)
    h = wire.Header(kind, flags, session, seq, epoch, version, plen)
    return clear[:32] + ChaCha20Poly1305(_v3_key(key, h)).encrypt(_nonce(h), clear[32:], clear[:32])


def _codec_reason(data: bytes, tag: int, key: bytes = KEY) -> str:
    """Why a receiver expecting a ``tag``-byte tag refuses ``data`` ("" if it takes it): the
    codec's cheap checks (scan), the tag, then the codec's checks on the authentic bytes."""
    h = wire.scan(data, tag)
    if isinstance(h, str):
        return h
    if h.version == wire.VERSION_AEAD:
        clear = _open_v3(key, data)
        if clear is None:
            return "auth"
    elif tag:
        try:
            clear = wire.verify(key, data)
        except wire.WireError as err:
            return err.reason
    else:
        clear = data
    try:
        wire.decode(clear)
    except wire.WireError as err:
        return err.reason
    return ""


def _expected(data: bytes, tag: int) -> list[tuple[str, int, int, Any]]:
    """Every field the dissector must show, in order, with byte range and the codec's value."""
    h = wire.peek(data, tag=tag)
    out: list[tuple[str, int, int, Any]] = [
        ("npcs.magic", 0, 2, "NP"), ("npcs.version", 2, 1, h.version), ("npcs.type", 3, 1, h.type),
        ("npcs.flags", 4, 2, h.flags),
    ]  # fmt: skip
    if h.type == wire.STATE:
        out += [
            ("npcs.flags.braking", 4, 2, bool(h.flags & wire.FLAG_BRAKING)),
            ("npcs.flags.clamped", 4, 2, bool(h.flags & wire.FLAG_CLAMPED)),
        ]
    out += [("npcs.length", 6, 2, h.length), ("npcs.session", 8, 8, h.session), ("npcs.epoch", 16, 8, h.epoch),
            ("npcs.seq", 24, 8, h.seq)]  # fmt: skip
    if h.version == wire.VERSION_AEAD:
        clear = _open_v3(KEY, data)
        assert clear is not None, "a captured datagram that does not decrypt"
        wire.decode(clear)  # valid once decrypted: the dissector must not flag it
        return [*out, ("npcs.aead.ciphertext", 32, h.length, data[32:-AEAD]),
                ("npcs.aead.tag", len(data) - AEAD, AEAD, data[-AEAD:])]  # fmt: skip
    _, pkt = wire.decode(wire.verify(KEY, data) if tag else data)
    if isinstance(pkt, wire.StatePacket):
        out += [("npcs.state.tick", 32, 8, pkt.tick), ("npcs.state.in_use_answer", 40, 8, pkt.in_use_answer),
                ("npcs.state.in_use_arrival", 48, 8, pkt.in_use_arrival), ("npcs.axes", 56, 1, pkt.n_axes),
                ("npcs.padding", 57, 3, bytes(3))]  # fmt: skip
        for a in range(pkt.n_axes):
            base = 60 + 32 * a
            out.append(("npcs.axis", base, 32, a))
            for j, name in enumerate(("y1", "y2", "y2_prev", "u_prev")):
                out.append((f"npcs.state.{name}", base + 8 * j, 8, float(pkt.samples[a, j])))
    elif isinstance(pkt, wire.ControlPacket):
        n, c = pkt.values.shape
        out += [("npcs.control.answer_tick", 32, 8, pkt.answer_tick), ("npcs.control.start_tick", 40, 8, pkt.start_tick),
                ("npcs.axes", 48, 1, n), ("npcs.padding", 49, 1, bytes(1)), ("npcs.control.count", 50, 2, c)]  # fmt: skip
        for a in range(n):
            base = 52 + 8 * c * a
            out.append(("npcs.axis", base, 8 * c, a))
            out += [("npcs.control.value", base + 8 * i, 8, float(pkt.values[a, i])) for i in range(c)]
    else:
        assert isinstance(pkt, wire.HelloPacket)
        out.append(("npcs.hello.answer_tick", 32, 8, pkt.answer_tick))
    if tag:
        out.append(("npcs.mac", len(data) - HMAC, HMAC, data[-HMAC:]))
    return out


def _same(show: str, value: str, expected: Any) -> bool:
    if isinstance(expected, bool):
        return show in ("1", "True") if expected else show in ("0", "False")
    if isinstance(expected, int):
        return int(show, 0) == expected
    if isinstance(expected, float):  # tshark shows 15 digits; the bytes are checked exactly
        return value == struct.pack("!d", expected).hex() and math.isclose(
            float(show), expected, rel_tol=1e-14
        )
    if isinstance(expected, bytes):
        return value == expected.hex()
    return bool(show == expected)


def _check_datagram(d: Dissected, data: bytes, tag: int) -> None:
    """Every positioned field as the codec reads it, and the generated ones."""
    shown = [f for f in d.fields if f.offset >= 0]
    expected = _expected(data, tag)
    assert [(f.name, f.offset, f.size) for f in shown] == [e[:3] for e in expected]
    for f, (name, _, _, v) in zip(shown, expected, strict=True):
        assert _same(f.show, f.value, v), (name, f, v)
    generated = {f.name: f.show for f in d.fields if f.offset < 0}
    assert d.reasons == [] and MALFORMED not in {g for _, g in d.experts}
    h = wire.peek(data, tag=tag)
    if tag == 0:
        assert generated["npcs.tag.status"] == "absent (an --insecure link)"
        assert [e for e, _ in d.experts] == ["npcs.tag.absent"]
        return
    assert generated["npcs.tag.status"] == "present, not verified (needs the key)"
    if h.version == wire.VERSION_AEAD:
        (nonce,) = d.get("npcs.aead.nonce")
        assert nonce.value == _nonce(h).hex()
        what = f'"npcs-v3 state" | session {h.session:016x}'
        if h.type != wire.STATE:
            what = f'"npcs-v3 control" | session {h.session:016x} | epoch {h.epoch:016x}'
        assert generated["npcs.aead.key"] == f"HMAC-SHA256(K, {what})"
        assert sorted(e for e, _ in d.experts) == ["npcs.aead.encrypted", "npcs.tag.unverified"]
    else:
        assert [e for e, _ in d.experts] == ["npcs.tag.unverified"]


def _payloads(pcap: Path) -> list[bytes]:
    from npcs.traces.pcap import udp_datagrams

    return [d[5] for d in udp_datagrams(pcap)]


# ---------------------------------------------------------------------- the captures


def test_the_dissector_ships_with_the_package() -> None:
    path = dissector_path()
    assert path.is_file() and path.suffix == ".lua"
    p = subprocess.run(
        [sys.executable, "-m", "npcs.cli", "wireshark", "--path"], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 0 and Path(p.stdout.strip()) == path


@pytest.fixture(scope="module")
def captures(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Four captures made at once: ``npcs realtime`` in versions 2 and 3 (through its relay), and
    in each version a handshake between a standalone controller (no --session: it greets the
    plant with a hello) and a plant."""
    from npcs.capture import PacketCapture

    _need("tcpdump")
    _need("tshark")
    if os.geteuid() != 0:
        pytest.skip("capturing on the loopback needs root")
    tmp = tmp_path_factory.mktemp("pcap")
    key_file = write_key_file(tmp / "key", KEY)
    pcaps = {
        f"{what}-{c}": tmp / f"{what}-{c}.pcap"
        for what in ("realtime", "handshake")
        for c in ("hmac", "aead")
    }
    runs: dict[str, subprocess.Popen[str]] = {}
    controllers: list[subprocess.Popen[str]] = []
    tcpdumps: list[PacketCapture] = []
    try:
        for c in ("hmac", "aead"):
            runs[f"realtime-{c}"] = subprocess.Popen(
                [sys.executable, "-m", "npcs.cli", "realtime", "--duration", str(RUN_S), "--set", "sim.eval_start_s=0.5",
                 "--set", "plant.accel_limit_mps2=0.3", "--quiet", "--pcap", str(pcaps[f"realtime-{c}"]),
                 "--key-file", str(key_file), "--cipher", c],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )  # fmt: skip
        for c in ("hmac", "aead"):
            ctrl, port, _ = start_controller(KEY, args=("--cipher", c))
            controllers.append(ctrl)
            tcpdumps.append(PacketCapture(pcaps[f"handshake-{c}"], bpf=f"udp and port {port}").start())
            runs[f"handshake-{c}"] = start_plant(
                KEY, port, tmp / f"raw-{c}", duration=RUN_S, args=("--cipher", c)
            )
        for name, proc in runs.items():
            _, err = proc.communicate(timeout=180)
            assert proc.returncode == 0, (name, err)
            assert name.startswith("handshake") or f"wrote {pcaps[name]}" in err
    finally:
        for proc in [*runs.values(), *controllers]:
            stop(proc)
        for cap in tcpdumps:
            cap.stop()
    return pcaps


def _check_capture(pcap: Path, tag: int) -> Counter[int]:
    rows = _tshark(pcap)
    datagrams = _payloads(pcap)
    assert len(rows) == len(datagrams)
    for row, data in zip(rows, datagrams, strict=True):
        _check_datagram(row, data, tag)
    return Counter(data[3] for data in datagrams)


def test_every_field_of_a_realtime_run_decodes_as_npcs_reads_it(captures: dict[str, Path]) -> None:
    pcap = captures["realtime-hmac"]
    kinds = _check_capture(pcap, HMAC)
    assert kinds[wire.STATE] >= TICKS and kinds[wire.CONTROL] >= 0.75 * TICKS
    flags = Counter(int.from_bytes(d[4:6], "big") for d in _payloads(pcap) if d[3] == wire.STATE)
    # the flags are decoded where they are set: braking before the first control packet, and
    # clamped inputs (a low acceleration limit)
    assert flags[wire.FLAG_BRAKING] > 0 and flags[wire.FLAG_CLAMPED] > 0


def test_a_v3_run_shows_its_clear_header_and_the_payload_as_encrypted(captures: dict[str, Path]) -> None:
    pcap = captures["realtime-aead"]
    kinds = _check_capture(pcap, AEAD)
    assert kinds[wire.STATE] >= TICKS and kinds[wire.CONTROL] >= 0.75 * TICKS


@pytest.mark.parametrize(("cipher", "tag"), [("hmac", HMAC), ("aead", AEAD)])
def test_the_hello_of_a_handshake_decodes_as_npcs_reads_it(
    captures: dict[str, Path], cipher: str, tag: int
) -> None:
    pcap = captures[f"handshake-{cipher}"]
    kinds = _check_capture(pcap, tag)
    assert (
        kinds[wire.HELLO] >= 1 and kinds[wire.STATE] >= 0.5 * TICKS and kinds[wire.CONTROL] >= 0.375 * TICKS
    )
    # the hello carries the controller's epoch: every control packet's, and the plant echoes it
    # from then on (0 before: none yet)
    datagrams = _payloads(pcap)
    (epoch,) = {d[16:24] for d in datagrams if d[3] == wire.HELLO}
    assert epoch != bytes(8) and {d[16:24] for d in datagrams if d[3] == wire.CONTROL} == {epoch}
    echoes = [d[16:24] for d in datagrams if d[3] == wire.STATE]
    assert echoes[0] == bytes(8) and echoes[-1] == epoch
    assert echoes == sorted(echoes, key=lambda e: e == epoch) and set(echoes) == {bytes(8), epoch}


def test_captures_merge_by_time(captures: dict[str, Path], tmp_path: Path) -> None:
    # the testbed captures A and B apart and merges them: split a capture by direction, merge it back
    import dpkt

    from npcs.capture import merge

    with captures["realtime-hmac"].open("rb") as f:
        frames = list(dpkt.pcap.Reader(f))
    parts = [tmp_path / "a.pcap", tmp_path / "b.pcap"]
    with parts[0].open("wb") as fa, parts[1].open("wb") as fb:
        wa, wb = dpkt.pcap.Writer(fa), dpkt.pcap.Writer(fb)
        for ts, buf in frames:
            (wa if dpkt.ethernet.Ethernet(buf).data.data.data[3] == 1 else wb).writepkt(buf, ts=ts)
    out = tmp_path / "merged.pcap"
    assert merge(parts, out) == len(frames)
    with out.open("rb") as f:
        merged = list(dpkt.pcap.Reader(f))
    assert [ts for ts, _ in merged] == sorted(ts for ts, _ in frames)
    assert sorted(buf for _, buf in merged) == sorted(buf for _, buf in frames)


# ---------------------------------------------------------------------- crafted datagrams


def _frame(payload: bytes) -> bytes:
    import dpkt

    udp = dpkt.udp.UDP(sport=40000, dport=PORT, data=payload)
    udp.ulen = len(udp)
    ip = dpkt.ip.IP(src=bytes([127, 0, 0, 1]), dst=bytes([127, 0, 0, 1]), p=dpkt.ip.IP_PROTO_UDP, data=udp)
    ip.len = len(ip)
    return bytes(
        dpkt.ethernet.Ethernet(src=b"\0" * 6, dst=b"\0" * 6, type=dpkt.ethernet.ETH_TYPE_IP, data=ip)
    )


def _patch(data: bytes, offset: int, fmt: str, value: object) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


def _resize(data: bytes, payload: int) -> bytes:
    """Untagged ``data`` with its payload cut or zero-padded to ``payload`` bytes, the length field set."""
    body = (data[32:] + bytes(payload))[:payload]
    return _patch(data[:32], 6, "!H", payload) + body


def _malformed_cases() -> list[tuple[str, bytes, int]]:
    """(name, datagram, the tag its link's receiver expects); the valid ones are made by npcs."""
    sign = wire.sign
    state = wire.encode(
        wire.StatePacket(7, np.arange(8.0).reshape(2, 4), 3, 5, 1), session=0xABC, seq=9, epoch=5
    )
    control = wire.encode(wire.ControlPacket(7, 9, np.ones((1, 4))), session=0xABC, seq=10, epoch=5)
    hello = wire.encode(wire.HelloPacket(7), session=0xABC, seq=11, epoch=5)
    # version 3, sealed by the nodes' own guards after a handshake
    plant = PlantGuard(KEY, session=0xABC, cipher="aead")
    ctrl = ControllerGuard(KEY, session=0xABC, cipher="aead")
    connect(plant, ctrl, tick=2)
    v3_state = plant.seal(wire.StatePacket(3, np.ones((2, 4)), 1, 2, wire.FLAG_CLAMPED))
    v3_control = ctrl.seal(wire.ControlPacket(3, 4, np.ones((2, 16))))
    v3_hello = ControllerGuard(KEY, cipher="aead").hello(0xABC, 3)
    assert v3_hello is not None
    v3_clear = wire.encode(wire.StatePacket(3, np.ones((1, 4))), session=0xABC, seq=4, version=3)
    v3_control_clear = wire.encode(
        wire.ControlPacket(3, 4, np.ones((1, 2))), session=0xABC, seq=5, epoch=6, version=3
    )
    v3_hello_clear = wire.encode(wire.HelloPacket(3), session=0xABC, seq=4, epoch=6, version=3)
    v1 = struct.pack("!2sBBHHQQ", b"NP", 1, 1, 0, 60, 0xABC, 9) + state[32:92]
    seven = _patch(_resize(state, 28 + 32 * 7), 32 + 24, "!B", 7)
    return [
        ("valid state", sign(KEY, state), HMAC),
        ("valid control", sign(KEY, control), HMAC),
        ("valid hello", sign(KEY, hello), HMAC),
        ("valid insecure state", state, 0),
        ("valid insecure hello", hello, 0),
        ("valid v3 state", v3_state, AEAD),
        ("valid v3 control", v3_control, AEAD),
        ("valid v3 hello", v3_hello, AEAD),
        ("auth: a wrong tag", _patch(sign(KEY, state), 124 + 31, "!B", sign(KEY, state)[-1] ^ 1), HMAC),
        ("auth: another key", sign(b"k" * 32, hello), HMAC),
        ("auth v3: a ciphertext bit", _patch(v3_state, 40, "!B", v3_state[40] ^ 1), AEAD),
        ("short", state[:20], HMAC),
        ("short: under header and tag", sign(KEY, hello)[:60], HMAC),
        ("short v3", v3_hello[:40], AEAD),
        ("magic", sign(KEY, _patch(state, 0, "!2s", b"XY")), HMAC),
        ("short: a bad magic, under header and tag", _patch(hello, 0, "!2s", b"XY"), HMAC),
        ("version 1: retired", sign(KEY, v1), HMAC),
        ("version 4: unknown", sign(KEY, _patch(state, 2, "!B", 4)), HMAC),
        ("length", sign(KEY, state)[:-8], HMAC),
        ("length v3", v3_state[:-8], AEAD),
        ("type", sign(KEY, _patch(control, 3, "!B", 4)), HMAC),
        ("type v3", _patch(v3_control, 3, "!B", 0), AEAD),
        ("length: state payload short", sign(KEY, _resize(state, 20)), HMAC),
        ("length: state axes", sign(KEY, _resize(state, 28 + 32 * 2 + 8)), HMAC),
        ("length: control values", sign(KEY, _resize(control, 20 + 8 * 5)), HMAC),
        ("length: hello", sign(KEY, _resize(hello, 16)), HMAC),
        ("length: v3 state payload short", _seal_v3(KEY, _resize(v3_clear, 20)), AEAD),
        ("length: v3 hello", _seal_v3(KEY, _resize(v3_hello_clear, 9)), AEAD),
        ("length: v3 state, size of no state", _seal_v3(KEY, _resize(v3_clear, 61)), AEAD),
        ("reserved: v3 state, size of no state", _seal_v3(KEY, _patch(_resize(v3_clear, 61), 59, "!B", 1)), AEAD),
        ("shape: v3 control, size of no control", _seal_v3(KEY, _resize(_patch(v3_control_clear, 48, "!B", 7), 27)), AEAD),
        ("reserved state", sign(KEY, _patch(state, 32 + 25, "!B", 1)), HMAC),
        ("reserved control", sign(KEY, _patch(control, 32 + 17, "!B", 1)), HMAC),
        ("reserved hello flags", sign(KEY, _patch(hello, 4, "!H", 1)), HMAC),
        ("reserved insecure", _patch(state, 32 + 27, "!B", 1), 0),
        ("reserved v3 hello flags", _seal_v3(KEY, _patch(v3_hello_clear, 4, "!H", 2)), AEAD),
        ("reserved control flags", sign(KEY, _patch(control, 4, "!H", 1)), HMAC),
        ("reserved state flag bit 2", sign(KEY, _patch(state, 4, "!H", 4)), HMAC),
        ("reserved v3 control flags", _seal_v3(KEY, _patch(v3_control_clear, 4, "!H", 8)), AEAD),
        ("reserved v3 state flag bit 15", _seal_v3(KEY, _patch(v3_clear, 4, "!H", 0x8001)), AEAD),
        ("shape axes", sign(KEY, seven), HMAC),
        ("shape no axes", sign(KEY, _patch(state, 32 + 24, "!B", 0)), HMAC),
        ("shape count", sign(KEY, _patch(control, 32 + 18, "!H", 0)), HMAC),
        ("range tick", sign(KEY, _patch(state, 32, "!Q", 2**62)), HMAC),
        ("range in use", sign(KEY, _patch(state, 32 + 8, "!q", -2)), HMAC),
        ("range start", sign(KEY, _patch(control, 32 + 8, "!Q", 2**62)), HMAC),
        ("range hello", sign(KEY, _patch(hello, 32, "!Q", 2**63)), HMAC),
        ("range value", sign(KEY, _patch(control, 52 + 8, "!d", -1.5e12)), HMAC),
        ("nonfinite state", sign(KEY, _patch(state, 32 + 28 + 8, "!d", float("nan"))), HMAC),
        ("nonfinite before range", sign(KEY, _patch(_patch(state, 60, "!d", 1e13), 60 + 32, "!d", -math.inf)), HMAC),
        ("nonfinite insecure control", _patch(control, 52 + 24, "!d", math.inf), 0),
    ]  # fmt: skip


def test_malformed_datagrams_are_flagged_with_the_codecs_reason(tmp_path: Path) -> None:
    import dpkt

    cases = _malformed_cases()
    pcap = tmp_path / "crafted.pcap"
    with pcap.open("wb") as f:
        w = dpkt.pcap.Writer(f)
        for i, (_, payload, _) in enumerate(cases):
            w.writepkt(_frame(payload), ts=1.0 + i * 0.01)
    rows = _tshark(pcap, "-d", f"udp.port=={PORT},npcs")
    assert len(rows) == len(cases)
    table = []
    for (name, payload, tag), row in zip(cases, rows, strict=True):
        expected = _codec_reason(payload, tag)
        assert name.split()[0].rstrip(":") in ("valid", expected), (name, expected)  # the name says it
        if expected == "auth":  # the tag is shown, not checked: that needs the key
            assert row.reasons == [] and MALFORMED not in {g for _, g in row.experts}, name
            assert [f.show for f in row.get("npcs.tag.status")] == ["present, not verified (needs the key)"]
        elif expected:
            # one reason; several only where the receiver's depends on encrypted bytes (then the
            # dissector names them all, the codec's among them)
            assert expected in row.reasons and (len(row.reasons) == 1 or "size of no" in name), (
                name,
                row.reasons,
            )
            assert MALFORMED in {g for _, g in row.experts}, name
        else:
            _check_datagram(row, payload, tag)
        table.append((name, "/".join(row.reasons), expected))
    print("\n".join(f"{n:<40} {d:<24} {c}" for n, d, c in table))
    assert {c for _, _, c in table} >= {
        "", "auth", "short", "magic", "version", "length", "type", "reserved", "shape", "range", "nonfinite",
    }  # fmt: skip
