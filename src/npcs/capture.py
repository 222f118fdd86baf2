"""Capturing a run's datagrams into a pcap file, with tcpdump.

A run's sockets get their ports when the nodes start, so the capture starts before them, on
all UDP of the interface, and is cut down to the run's ports afterwards
(:func:`keep_ports`). On the testbed the plant's and the controller's namespaces are captured
separately and merged by time (:func:`merge`): one clock, both ends of every datagram.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from .errors import UsageError

__all__ = ["PacketCapture", "capture_problem", "keep_ports", "merge"]


def capture_problem() -> str | None:
    """Why this machine cannot capture (tcpdump missing, not permitted), or None."""
    if shutil.which("tcpdump") is None:
        return "--pcap needs tcpdump (Debian package tcpdump)"
    if os.geteuid() != 0 and not _has_capability():
        return "--pcap needs the right to capture: root, or tcpdump with CAP_NET_RAW"
    return None


def _has_capability() -> bool:
    getcap = shutil.which("getcap")
    tcpdump = shutil.which("tcpdump")
    if getcap is None or tcpdump is None:
        return False
    out = subprocess.run([getcap, tcpdump], capture_output=True, text=True, check=False).stdout
    return "cap_net_raw" in out


class PacketCapture:
    """tcpdump writing ``path``, on ``interface`` (in network namespace ``netns``).

    Parameters
    ----------
    path : Path
    interface : str
    bpf : str
        The capture filter.
    netns : str, optional
        Run inside this network namespace (``ip netns exec``).
    """

    def __init__(
        self, path: Path, *, interface: str = "lo", bpf: str = "udp", netns: str | None = None
    ) -> None:
        self.path = Path(path)
        argv = [
            "tcpdump",
            "-i",
            interface,
            "--immediate-mode",
            "-U",
            "-n",
            "-s",
            "0",
            "-w",
            str(self.path),
            bpf,
        ]
        self.argv = (["ip", "netns", "exec", netns] if netns else []) + argv
        self.proc: subprocess.Popen[bytes] | None = None
        self.summary = ""

    def start(self, timeout_s: float = 10.0) -> PacketCapture:
        """Start, and return once tcpdump is listening."""
        self.proc = subprocess.Popen(
            self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        assert self.proc.stderr is not None
        os.set_blocking(self.proc.stderr.fileno(), False)
        said = b""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            chunk = self.proc.stderr.read() or b""
            said += chunk
            if b"listening on" in said:
                return self
            if self.proc.poll() is not None:
                break
            time.sleep(0.02)
        self.stop()
        last = said.decode(errors="replace").strip().splitlines()
        raise UsageError(f"--pcap: tcpdump did not start: {last[-1] if last else 'no output'}")

    def stop(self, settle_s: float = 2.0) -> None:
        """Stop tcpdump (SIGINT, as Ctrl-C) once it has caught up, and wait for the file.

        tcpdump stops at once on SIGINT, leaving what it has not read yet from the kernel
        behind (a loaded machine lags it by a tenth of a second and more); so it stops only
        once the file has not grown for 0.3 s, or after ``settle_s``.
        """
        proc = self.proc
        if proc is None:
            return
        self.proc = None
        deadline = time.monotonic() + settle_s
        size, still = -1, 0
        while proc.poll() is None and time.monotonic() < deadline and still < 3:
            now = self.path.stat().st_size if self.path.exists() else 0
            still = still + 1 if now == size else 0
            size = now
            time.sleep(0.1)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)
        if proc.stderr is not None:
            os.set_blocking(proc.stderr.fileno(), True)
            self.summary = proc.stderr.read().decode(errors="replace")
            proc.stderr.close()

    def __enter__(self) -> PacketCapture:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class UnsupportedLink(ValueError):
    """A capture whose link type has no known way to its IP packets."""


def open_reader(f: Any) -> Any:
    """A dpkt reader of an open pcap or pcapng file (told apart by their first four bytes)."""
    import dpkt

    magic = f.read(4)
    f.seek(0)
    return dpkt.pcapng.Reader(f) if magic == b"\x0a\x0d\x0d\x0a" else dpkt.pcap.Reader(f)


def network_layer(link: int, buf: bytes) -> Any:
    """The IP (v4 or v6) packet in one frame of link type ``link``, or None when it holds none."""
    import dpkt

    if link == dpkt.pcap.DLT_EN10MB:
        data = dpkt.ethernet.Ethernet(buf).data
    elif link == dpkt.pcap.DLT_LINUX_SLL:
        data = dpkt.sll.SLL(buf).data
    elif link == 276:  # DLT_LINUX_SLL2
        data = dpkt.sll2.SLL2(buf).data
    elif link in (dpkt.pcap.DLT_RAW, 101, 228, 229):
        data = dpkt.ip6.IP6(buf) if buf[0] >> 4 == 6 else dpkt.ip.IP(buf)
    elif link in (dpkt.pcap.DLT_NULL, dpkt.pcap.DLT_LOOP):
        data = dpkt.loopback.Loopback(buf).data
    else:
        raise UnsupportedLink(f"link type {link} is not supported (Ethernet, Linux cooked, raw IP, loopback)")
    return data if isinstance(data, (dpkt.ip.IP, dpkt.ip6.IP6)) else None


def keep_ports(src: Path, dst: Path, ports: Iterable[int]) -> int:
    """Copy to ``dst`` the UDP datagrams of ``src`` from one of ``ports`` to one of them; how
    many. Both ends: a run's datagrams go between its own sockets, while a datagram of another
    program that only shares one port number with the run (a socket of it that bound the same
    ephemeral port before or after the run's, within the capture) is not the run's."""
    import dpkt

    wanted = set(ports)
    kept = 0
    with src.open("rb") as fi, dst.open("wb") as fo:
        reader = open_reader(fi)
        link = reader.datalink()
        writer = dpkt.pcap.Writer(fo, linktype=link, snaplen=262144, nano=False)
        for ts, buf in reader:
            try:
                ip = network_layer(link, buf)
            except (dpkt.dpkt.UnpackError, IndexError, ValueError):
                continue
            if (
                ip is not None
                and isinstance(ip.data, dpkt.udp.UDP)
                and ip.data.sport in wanted
                and ip.data.dport in wanted
            ):
                writer.writepkt(buf, ts=ts)
                kept += 1
    return kept


def merge(sources: Sequence[Path], dst: Path) -> int:
    """Merge captures of one link type into ``dst`` by time stamp; the number of packets."""
    import dpkt

    packets: list[tuple[float, int, bytes]] = []
    link = None
    for i, src in enumerate(sources):
        with src.open("rb") as f:
            reader = open_reader(f)
            if link is not None and reader.datalink() != link:
                raise UsageError(f"--pcap: {src} has another link type than {sources[0]}")
            link = reader.datalink()
            packets.extend((ts, i, bytes(buf)) for ts, buf in reader)
    packets.sort(key=lambda p: (p[0], p[1]))
    with dst.open("wb") as fo:
        writer = dpkt.pcap.Writer(fo, linktype=link if link is not None else 1, snaplen=262144)
        for ts, _, buf in packets:
            writer.writepkt(buf, ts=ts)
    return len(packets)
