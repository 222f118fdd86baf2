"""Process plumbing of the nodes: stop requests, and the pipe to a supervising ``npcs realtime``.

A supervised node (started by ``npcs realtime``) talks to its parent over its standard
streams, one line per message:

* node -> parent (stdout): ``ready HOST:PORT``, then ``status {json}`` now and then;
* parent -> node (stdin): ``start EPOCH`` (the plant: the monotonic time of tick 0) and
  ``stop``. End of file on stdin also means stop, so a node never outlives its parent,
  whatever way the parent ended.

A supervised node ignores SIGINT (Ctrl-C reaches the whole process group; the parent
decides) and stops cleanly on SIGTERM. A standalone node stops cleanly on either.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import sys
from typing import Any

__all__ = [
    "StopFlag",
    "install_stop_handlers",
    "SupervisorLink",
    "raise_priority",
    "lower_priority",
    "tighten_timer_slack",
    "exit_with_parent",
    "die_with_parent",
    "pdeathsig_setter",
]


def wait_or_kill(proc: Any, timeout_s: float, *, term_grace_s: float = 2.0) -> int:
    """Wait ``timeout_s`` for a child that was asked to stop, then SIGTERM it, then SIGKILL."""
    import subprocess

    try:
        return int(proc.wait(timeout_s))
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            return int(proc.wait(term_grace_s))
        except subprocess.TimeoutExpired:
            proc.kill()
            return int(proc.wait())


class StopFlag:
    """Set by a signal or a ``stop`` command; the loops poll it."""

    def __init__(self) -> None:
        self.set = False
        self.signal: int | None = None

    def __bool__(self) -> bool:
        return self.set

    def request(self, signum: int | None = None) -> None:
        self.set = True
        if signum is not None:
            self.signal = signum


def install_stop_handlers(*, supervised: bool) -> StopFlag:
    """Route SIGTERM (and, standalone, SIGINT) to a :class:`StopFlag`."""
    flag = StopFlag()

    def handler(signum: int, _frame: Any) -> None:
        flag.request(signum)

    signal.signal(signal.SIGTERM, handler)
    if supervised:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    else:
        signal.signal(signal.SIGINT, handler)
    return flag


class SupervisorLink:
    """The node's end of the line protocol on stdin/stdout."""

    def __init__(self, stdin_fd: int | None = None, stdout_fd: int | None = None) -> None:
        self.in_fd = sys.stdin.fileno() if stdin_fd is None else stdin_fd
        self.out_fd = sys.stdout.fileno() if stdout_fd is None else stdout_fd
        os.set_blocking(self.in_fd, False)
        self._buf = b""
        self.eof = False
        self.dropped = 0

    def fileno(self) -> int:
        return self.in_fd

    def commands(self) -> list[str]:
        """Complete lines received so far; ``"stop"`` is appended at end of file."""
        out: list[str] = []
        while not self.eof:
            try:
                chunk = os.read(self.in_fd, 4096)
            except BlockingIOError:
                break
            except InterruptedError:
                continue
            if not chunk:
                self.eof = True
                out_tail = self._buf.decode("utf-8", "replace").strip()
                if out_tail:
                    out.append(out_tail)
                self._buf = b""
                out.append("stop")
                break
            self._buf += chunk
        while b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            text = line.decode("utf-8", "replace").strip()
            if text:
                out.append(text)
        return out

    def send(self, line: str, *, blocking: bool = True) -> None:
        """Write one line to the parent; non-blocking writes drop the line if the pipe is full."""
        data = (line.rstrip("\n") + "\n").encode()
        if blocking:
            os.set_blocking(self.out_fd, True)
            os.write(self.out_fd, data)
            return
        os.set_blocking(self.out_fd, False)
        try:
            os.write(self.out_fd, data)
        except BlockingIOError:
            self.dropped += 1
        except OSError as err:  # the parent is gone; the stdin EOF will stop us
            if err.errno != errno.EPIPE:
                raise
            self.dropped += 1

    def status(self, fields: dict[str, Any]) -> None:
        self.send("status " + json.dumps(fields, separators=(",", ":")), blocking=False)


def tighten_timer_slack(ns: int = 1000) -> bool:
    """Let this process's timed waits overshoot by at most ``ns`` [ns] (Linux default 50 us).

    Uses ``prctl(PR_SET_TIMERSLACK)``, which needs no privileges; False where unavailable.
    """
    import ctypes
    import ctypes.util

    pr_set_timerslack = 29
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return int(libc.prctl(pr_set_timerslack, ctypes.c_ulong(ns), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def lower_priority() -> None:
    """Back to normal scheduling (after a real-time section)."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def raise_priority(priority: int) -> str | None:
    """Ask for SCHED_FIFO at ``priority`` (1..99) for this process; 0 leaves it as it is.

    Returns
    -------
    str or None
        Why it could not be done (the caller warns and runs on), or None.
    """
    if priority <= 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as err:
        reason = getattr(err, "strerror", None) or str(err)
        return f"realtime.priority {priority}: SCHED_FIFO refused ({reason}); running at normal priority"
    return None


_WATCHED: set[int] = set()


def exit_with_parent(parent: int, *, every_s: float = 0.5, code: int = 3) -> None:
    """End this process within ``every_s`` once ``parent`` (its parent's pid) is gone.

    A daemon thread polls the parent pid (the process is re-parented when its parent
    dies, whatever way it died); for worker processes that a pool would otherwise keep
    alive after a SIGKILL of the process that started them. Idempotent.
    """
    import threading
    import time

    if parent in _WATCHED or os.getpid() == parent:
        return
    _WATCHED.add(parent)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(code)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def pdeathsig_setter(sig: int = signal.SIGTERM) -> Any:
    """A callable that asks the kernel to send ``sig`` to the calling process when its
    parent dies (PR_SET_PDEATHSIG); libc is loaded now, so the callable does nothing but the
    system call (safe as a ``preexec_fn`` between fork and exec). None where unavailable."""
    import ctypes
    import ctypes.util

    pr_set_pdeathsig = 1
    try:
        prctl = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    arg = ctypes.c_ulong(sig)
    zero = ctypes.c_ulong(0)

    def set_it() -> None:
        prctl(pr_set_pdeathsig, arg, zero, zero, zero)

    return set_it


def die_with_parent(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies (PR_SET_PDEATHSIG).

    A backstop for processes that also stop on their own (end of file on a pipe from the
    parent): the signal comes even after a SIGKILL of the parent. If the parent is already
    gone (re-parented to init), the signal is sent at once. False where unavailable.
    """
    parent = os.getppid()
    setter = pdeathsig_setter(sig)
    if setter is None:
        return False
    setter()
    if parent == 1:
        os.kill(os.getpid(), sig)
    return True
