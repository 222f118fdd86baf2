"""UDP sockets and ``HOST:PORT`` addresses for the real-time nodes."""

from __future__ import annotations

import socket
from typing import Any

from ..errors import UsageError

__all__ = [
    "Address",
    "parse_address",
    "resolve",
    "open_socket",
    "format_address",
    "drain",
    "kernel_drops",
    "MAX_DATAGRAM",
]

Address = tuple[Any, ...]
"""A socket address as ``socket`` uses it: ``(host, port)`` or ``(host, port, flow, scope)``."""

MAX_DATAGRAM = 65535
RECV_BUFFER = 1 << 20
"""The relay's receive buffer [bytes] (it forwards what it holds at due times)."""
NODE_RECV_BUFFER = 1 << 17
"""The nodes' receive buffer [bytes]: an honest peer sends one datagram a tick, and under a
flood a short queue keeps a valid packet's wait behind it short (the kernel drops the rest,
counted); with 1 MB a flood at the controller added tens of ms to the feedback delay."""


def parse_address(text: str, *, option: str) -> tuple[str, int]:
    """Split ``HOST:PORT`` (``[v6addr]:PORT`` for IPv6); :class:`UsageError` naming ``option``."""
    host, sep, port_s = text.rpartition(":")
    if not sep or not host:
        raise UsageError(f"{option} {text!r}: expected HOST:PORT")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_s)
    except ValueError:
        raise UsageError(f"{option} {text!r}: port must be a number") from None
    if not 0 <= port <= 65535:
        raise UsageError(f"{option} {text!r}: port must be 0..65535")
    return host, port


def resolve(text: str, *, option: str) -> tuple[int, Address]:
    """The address family and socket address of ``HOST:PORT``."""
    host, port = parse_address(text, option=option)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as err:
        raise UsageError(f"{option} {text!r}: {err.strerror}") from None
    family, _, _, _, addr = infos[0]
    return int(family), tuple(addr)


def open_socket(listen: str, *, option: str = "--listen", recv_buffer: int = RECV_BUFFER) -> socket.socket:
    """A non-blocking UDP socket bound to ``listen`` (port 0 picks a free one)."""
    family, addr = resolve(listen, option=option)
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer)
        sock.bind(addr)
    except OSError as err:
        sock.close()
        raise UsageError(f"{option} {listen}: cannot bind: {err.strerror or err}") from None
    sock.setblocking(False)
    return sock


def format_address(addr: Address) -> str:
    host = str(addr[0])
    return f"[{host}]:{addr[1]}" if ":" in host else f"{host}:{addr[1]}"


def drain(sock: socket.socket, limit: int = 1 << 30) -> list[tuple[bytes, Address]]:
    """Every datagram waiting on the non-blocking ``sock`` (at most ``limit``)."""
    out: list[tuple[bytes, Address]] = []
    while len(out) < limit:
        try:
            data, addr = sock.recvfrom(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            break
        except ConnectionRefusedError:  # an ICMP error from an earlier send; not data
            continue
        out.append((data, addr))
    return out


def kernel_drops(sock: socket.socket) -> int:
    """Datagrams the kernel dropped for ``sock`` (its receive queue was full), -1 if unknown.

    Read from the ``drops`` column of ``/proc/self/net/udp`` (or ``udp6``), matched by the
    socket's inode: the drops a node never sees, so no receive path can count them.
    """
    import os

    try:
        inode = str(os.fstat(sock.fileno()).st_ino)
    except OSError:
        return -1
    for name in ("udp", "udp6"):
        try:
            with open(f"/proc/self/net/{name}", encoding="ascii") as fh:
                next(fh, None)
                for line in fh:
                    fields = line.split()
                    if len(fields) >= 13 and fields[9] == inode:
                        return int(fields[12])
        except (OSError, ValueError):
            continue
    return -1
