"""The Wireshark dissector, run by tshark on packets of a real-time run and on malformed ones.

Every field tshark decodes is compared with npcs's own codec (``npcs.network.wire``) on the
same bytes, and every malformed datagram's reason with the reason the codec rejects it for.
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from npcs.network import wire
from npcs.wireshark import dissector_path

PORT = 47999
FIELDS = [
    "frame.number", "npcs.version", "npcs.type", "npcs.flags", "npcs.length", "npcs.session", "npcs.seq",
    "npcs.state.tick", "npcs.state.in_use_answer", "npcs.state.in_use_arrival", "npcs.axes",
    "npcs.state.y1", "npcs.state.y2", "npcs.state.y2_prev", "npcs.state.u_prev",
    "npcs.control.answer_tick", "npcs.control.start_tick", "npcs.control.count", "npcs.control.value",
    "npcs.mac", "npcs.mac.status", "npcs.malformed.reason", "_ws.expert.group",
]  # fmt: skip


def _need(tool: str) -> None:
    if shutil.which(tool) is None:
        pytest.skip(f"{tool} is not installed (Debian package; .ci/run installs it)")


def _tshark(pcap: Path, *extra: str) -> list[dict[str, str]]:
    _need("tshark")
    cmd = ["tshark", "-r", str(pcap), "-X", f"lua_script:{dissector_path()}", "-T", "fields", "-E", "separator=\t",
           "-E", "aggregator=;", "-E", "occurrence=a", *extra]  # fmt: skip
    for name in FIELDS:
        cmd += ["-e", name]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "Lua: Error" not in p.stderr, p.stderr
    return [dict(zip(FIELDS, line.split("\t"), strict=True)) for line in p.stdout.splitlines() if line]


def _payloads(pcap: Path) -> list[bytes]:
    from npcs.traces.pcap import udp_datagrams

    return [d[5] for d in udp_datagrams(pcap)]


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(";")] if text else []


def test_the_dissector_ships_with_the_package() -> None:
    path = dissector_path()
    assert path.is_file() and path.suffix == ".lua"
    p = subprocess.run(
        [sys.executable, "-m", "npcs.cli", "wireshark", "--path"], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 0 and Path(p.stdout.strip()) == path


@pytest.fixture(scope="module")
def run_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    _need("tcpdump")
    _need("tshark")
    if os.geteuid() != 0:
        pytest.skip("capturing on the loopback needs root")
    pcap = tmp_path_factory.mktemp("pcap") / "run.pcap"
    p = subprocess.run(
        [sys.executable, "-m", "npcs.cli", "realtime", "--duration", "6", "--set", "sim.eval_start_s=1",
         "--set", "plant.accel_limit_mps2=0.3", "--quiet", "--pcap", str(pcap)],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert f"wrote {pcap}" in p.stderr
    return pcap


def test_every_field_of_a_realtime_run_decodes_as_npcs_reads_it(run_capture: Path) -> None:
    rows = _tshark(run_capture)
    datagrams = _payloads(run_capture)
    assert len(rows) == len(datagrams) > 1400  # 750 state packets each way through the relay, and answers
    kinds = {"1": 0, "2": 0}
    clamped = 0
    for row, data in zip(rows, datagrams, strict=True):
        header, pkt = wire.decode(data[: -wire.TAG_SIZE])
        assert row["npcs.malformed.reason"] == ""
        assert row["npcs.version"] == "1" and int(row["npcs.type"]) == header.type
        assert int(row["npcs.flags"], 16) == header.flags and int(row["npcs.length"]) == len(data) - 24 - 32
        assert int(row["npcs.session"], 16) == header.session and int(row["npcs.seq"]) == header.seq
        assert row["npcs.mac"].replace(":", "") == data[-32:].hex()
        assert row["npcs.mac.status"].startswith("present, not verified")
        kinds[row["npcs.type"]] += 1
        if isinstance(pkt, wire.StatePacket):
            assert int(row["npcs.state.tick"]) == pkt.tick
            assert (int(row["npcs.state.in_use_answer"]), int(row["npcs.state.in_use_arrival"])) == (
                pkt.in_use_answer,
                pkt.in_use_arrival,
            )
            assert int(row["npcs.axes"]) == pkt.n_axes
            for j, name in enumerate(("y1", "y2", "y2_prev", "u_prev")):
                np.testing.assert_allclose(
                    _floats(row[f"npcs.state.{name}"]), pkt.samples[:, j], rtol=1e-14, atol=0
                )
            clamped += bool(header.flags & wire.FLAG_CLAMPED)
        else:
            assert (int(row["npcs.control.answer_tick"]), int(row["npcs.control.start_tick"])) == (
                pkt.answer_tick,
                pkt.start_tick,
            )
            assert (int(row["npcs.axes"]), int(row["npcs.control.count"])) == pkt.values.shape
            np.testing.assert_allclose(
                _floats(row["npcs.control.value"]), pkt.values.ravel(), rtol=1e-14, atol=0
            )
    assert kinds["1"] > 700 and kinds["2"] > 700
    assert clamped > 0  # the flags are decoded where they are set (a low acceleration limit clamps)


def _frame(payload: bytes) -> bytes:
    import dpkt

    udp = dpkt.udp.UDP(sport=40000, dport=PORT, data=payload)
    udp.ulen = len(udp)
    ip = dpkt.ip.IP(src=bytes([127, 0, 0, 1]), dst=bytes([127, 0, 0, 1]), p=dpkt.ip.IP_PROTO_UDP, data=udp)
    ip.len = len(ip)
    return bytes(
        dpkt.ethernet.Ethernet(src=b"\0" * 6, dst=b"\0" * 6, type=dpkt.ethernet.ETH_TYPE_IP, data=ip)
    )


def _malformed_cases() -> list[tuple[str, bytes]]:
    state = wire.encode(wire.StatePacket(7, np.arange(8.0).reshape(2, 4), 3, 5, 1), session=0xABC, seq=9)
    control = wire.encode(wire.ControlPacket(7, 9, np.ones((1, 4))), session=0xABC, seq=10)

    def patch(data: bytes, offset: int, fmt: str, value: object) -> bytes:
        b = bytearray(data)
        struct.pack_into(fmt, b, offset, value)
        return bytes(b)

    nan = patch(state, 24 + 28 + 8, "!d", float("nan"))
    return [
        ("valid state", state),
        ("valid control", control),
        ("valid tagged", wire.sign(b"k" * 32, state)),
        ("short", state[:20]),
        ("magic", patch(state, 0, "!2s", b"XY")),
        ("version", patch(state, 2, "!B", 2)),
        ("length", state[:-8]),
        ("type", patch(control, 3, "!B", 3)),
        ("reserved state", patch(state, 24 + 25, "!B", 1)),
        ("reserved control", patch(control, 24 + 17, "!B", 1)),
        (
            "shape axes",
            patch(patch(state, 24 + 24, "!B", 7), 6, "!H", 28 + 32 * 7)[: 24 + 28] + b"\0" * (32 * 7),
        ),
        ("shape count", patch(control, 24 + 18, "!H", 0)),
        ("range", patch(state, 24, "!Q", 2**62)),
        ("range in use", patch(state, 24 + 8, "!q", -2)),
        ("nonfinite", nan),
        ("nonfinite tagged", wire.sign(b"k" * 32, patch(control, 24 + 20, "!d", float("inf")))),
    ]


def test_malformed_datagrams_are_flagged_with_the_receivers_reason(tmp_path: Path) -> None:
    import dpkt

    cases = _malformed_cases()
    pcap = tmp_path / "malformed.pcap"
    with pcap.open("wb") as f:
        w = dpkt.pcap.Writer(f)
        for i, (_, payload) in enumerate(cases):
            w.writepkt(_frame(payload), ts=1.0 + i * 0.01)
    rows = _tshark(pcap, "-d", f"udp.port=={PORT},npcs")
    assert len(rows) == len(cases)
    for (name, payload), row in zip(cases, rows, strict=True):
        data = payload[: -wire.TAG_SIZE] if "tagged" in name else payload
        try:
            wire.decode(data)
            expected = ""
        except wire.WireError as err:
            expected = err.reason
        assert row["npcs.malformed.reason"] == expected, (name, row)
        malformed_group = str(0x07000000)  # PI_MALFORMED
        assert (malformed_group in row["_ws.expert.group"].split(";")) == bool(expected), (name, row)
    assert {r["npcs.malformed.reason"] for r in rows} >= {
        "short", "magic", "version", "length", "type", "reserved", "shape", "range", "nonfinite",
    }  # fmt: skip
    (payload, tagged), *_ = [(p, r) for (n, p), r in zip(cases, rows, strict=True) if n == "valid tagged"]
    assert (
        tagged["npcs.mac.status"].startswith("present")
        and tagged["npcs.mac"].replace(":", "") == payload[-32:].hex()
    )
    untagged = rows[0]
    assert untagged["npcs.mac.status"].startswith("absent")


def test_captures_merge_by_time(run_capture: Path, tmp_path: Path) -> None:
    # the testbed captures A and B apart and merges them: split a capture by direction, merge it back
    import dpkt

    from npcs.wireshark.capture import merge

    with run_capture.open("rb") as f:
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
