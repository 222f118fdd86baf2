"""Processes the testbed starts: spawned in a namespace, remembered by PID, ended by PID.

A PID alone can be reused once its process is gone, so each record also keeps the process's
start time (``/proc/PID/stat`` field 22); a PID whose start time differs is someone else's and
is left alone.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..realtime.process import pdeathsig_setter

__all__ = ["ProcRecord", "start_time", "is_alive", "spawn", "terminate"]


@dataclass(frozen=True)
class ProcRecord:
    """A process the testbed started."""

    pid: int
    start: int
    """Start time in clock ticks since boot; with the PID it names the process uniquely."""
    role: str
    netns: str | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ProcRecord:
        return cls(int(d["pid"]), int(d["start"]), str(d["role"]), d.get("netns"))


def _stat(pid: int) -> list[str] | None:
    try:
        raw = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # the command name is in parentheses and may hold spaces
    return raw[raw.rindex(")") + 2 :].split()


def start_time(pid: int) -> int | None:
    """The start time of ``pid`` in clock ticks since boot, None if there is no such process."""
    f = _stat(pid)
    return int(f[19]) if f else None


def is_alive(rec: ProcRecord) -> bool:
    """True while the recorded process runs (a zombie counts as gone)."""
    f = _stat(rec.pid)
    return f is not None and int(f[19]) == rec.start and f[0] not in ("Z", "X")


def spawn(
    argv: Sequence[str],
    *,
    role: str,
    netns: str | None = None,
    log: Path | None = None,
    env: dict[str, str] | None = None,
    die_with_parent: bool = False,
) -> tuple[subprocess.Popen[bytes], ProcRecord]:
    """Start ``argv`` (inside ``netns`` when given) in its own session.

    Its stdout and stderr go to ``log`` (else nowhere). ``ip netns exec`` replaces itself with
    the command, so the PID returned is the command's, and its process group is its own.
    With ``die_with_parent`` the kernel sends it SIGTERM when this process dies, however it
    dies (PR_SET_PDEATHSIG, kept across ``exec``): a backstop behind the orderly stop.
    """
    cmd = ["ip", "netns", "exec", netns, *argv] if netns else list(argv)
    out = open(log, "ab") if log is not None else subprocess.DEVNULL  # noqa: SIM115
    try:
        p = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
            preexec_fn=pdeathsig_setter(signal.SIGTERM) if die_with_parent else None,
        )
    finally:
        if log is not None and not isinstance(out, int):
            out.close()
    st = start_time(p.pid)
    return p, ProcRecord(p.pid, st if st is not None else -1, role, netns)


def _signal(rec: ProcRecord, sig: int) -> None:
    # the process leads its own group (start_new_session); children it forked go with it
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(rec.pid, sig)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.kill(rec.pid, sig)


def terminate(
    recs: Sequence[ProcRecord],
    *,
    grace_s: float = 2.0,
    popen: dict[int, subprocess.Popen[bytes]] | None = None,
) -> list[ProcRecord]:
    """SIGTERM each still-running record, SIGKILL what remains after ``grace_s``; return the
    ones that were running. Children of this process (``popen``) are reaped."""
    live = [r for r in recs if is_alive(r)]
    for r in live:
        _signal(r, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    pending = list(live)
    while pending and time.monotonic() < deadline:
        for r in list(pending):
            if popen and r.pid in popen:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    popen[r.pid].wait(timeout=0)
            if not is_alive(r):
                pending.remove(r)
        if pending:
            time.sleep(0.02)
    for r in pending:
        _signal(r, signal.SIGKILL)
    for r in live:
        if popen and r.pid in popen:
            with contextlib.suppress(subprocess.TimeoutExpired):
                popen[r.pid].wait(timeout=1.0)
    return live
