"""The real-time plant in A and controller in B, supervised over their standard streams.

They are the processes of ``npcs realtime`` (:mod:`npcs.realtime`), started with
``ip netns exec`` in their namespaces and spoken to with the same line protocol
(:mod:`npcs.realtime.process`): each reports ``ready HOST:PORT``; the plant is told
``start EPOCH``; both are told ``stop``. They talk to each other directly, so every datagram
between them crosses the C-D bottleneck. Their records are merged exactly as
``npcs realtime`` merges them (:func:`npcs.realtime.report.assemble`).
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config, config_to_toml
from ..network.auth import KEY_ENV, generate_key, new_session_id
from ..realtime.process import wait_or_kill
from ..result import RunResult
from .procs import ProcRecord, start_time
from .topology import Testbed, host_addr

__all__ = ["NodePair", "PLANT_PORT", "CONTROLLER_PORT", "NodeError"]

PLANT_PORT = 47101
CONTROLLER_PORT = 47102


class NodeError(OSError):
    """A node failed to start or to finish; the message is one line."""


class _Node:
    """One supervised node: its process, its stdout lines, its stderr file."""

    def __init__(self, name: str, proc: subprocess.Popen[bytes], stderr_path: Path, rec: ProcRecord) -> None:
        self.name = name
        self.proc = proc
        self.stderr_path = stderr_path
        self.rec = rec
        self.buf = b""
        self.ready = False
        self.status: dict[str, Any] = {}
        self.exit_code: int | None = None
        assert proc.stdout is not None
        os.set_blocking(proc.stdout.fileno(), False)

    def fileno(self) -> int:
        assert self.proc.stdout is not None
        return self.proc.stdout.fileno()

    def lines(self) -> list[str]:
        assert self.proc.stdout is not None
        while True:
            try:
                chunk = os.read(self.proc.stdout.fileno(), 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            self.buf += chunk
        out = []
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            text = line.decode("utf-8", "replace").strip()
            if text.startswith("ready "):
                self.ready = True
            elif text.startswith("status "):
                with contextlib.suppress(ValueError):
                    self.status = json.loads(text[7:])
            out.append(text)
        return out

    def last_error(self) -> str:
        try:
            text = self.stderr_path.read_text(errors="replace").strip()
        except OSError:
            text = ""
        return text.splitlines()[-1] if text else f"{self.name} exited with status {self.proc.poll()}"

    def send(self, line: str) -> None:
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(OSError):
                self.proc.stdin.write((line + "\n").encode())
                self.proc.stdin.flush()

    def stop(self, timeout_s: float) -> int | None:
        """``stop``, end of file, then SIGTERM, then SIGKILL; the exit status."""
        if self.proc.poll() is None:
            self.send("stop")
            with contextlib.suppress(OSError):
                if self.proc.stdin is not None:
                    self.proc.stdin.close()
            wait_or_kill(self.proc, timeout_s)
        for f in (self.proc.stdin, self.proc.stdout):
            with contextlib.suppress(OSError):
                if f is not None:
                    f.close()
        self.exit_code = self.proc.returncode
        return self.exit_code


class NodePair:
    """The plant (in A) and the controller (in B) of one run.

    Parameters
    ----------
    testbed : Testbed
        An up testbed; the nodes are recorded in its state, so ``down`` ends them too.
    cfg : Config
        Written to ``workdir`` and given to both nodes.
    workdir : Path
        Config, stderr files and the nodes' raw records go here.
    key : bytes, optional
        Pre-shared key (a one-run key by default), passed in the environment.
    cipher : {"hmac", "aead"}
        The protocol version both nodes run (2: HMAC-SHA256; 3: ChaCha20-Poly1305).
    """

    def __init__(
        self, testbed: Testbed, cfg: Config, workdir: Path, *, key: bytes | None = None, cipher: str = "hmac"
    ) -> None:
        self.cipher = cipher
        self.tb = testbed
        self.cfg = cfg
        self.workdir = workdir
        self.key = key if key is not None else generate_key()
        self.session = new_session_id()
        self.nodes: list[_Node] = []
        self.epoch = float("nan")

    def _spawn(self, node: str, role: str, args: list[str]) -> _Node:
        env = dict(os.environ)
        env[KEY_ENV] = self.key.hex()
        cmd = [
            "ip", "netns", "exec", self.tb.ns(node),
            sys.executable, "-m", "npcs.realtime", role, *args,
            "--supervised", "--session", f"{self.session:x}", "--cipher", self.cipher,
        ]  # fmt: skip
        err = self.workdir / f"{role}.stderr"
        with open(err, "wb") as ef:
            p = subprocess.Popen(
                cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=ef, env=env, start_new_session=True
            )
        st = start_time(p.pid)
        rec = ProcRecord(p.pid, st if st is not None else -1, role, self.tb.ns(node))
        self.tb.record(rec)
        n = _Node(role, p, err, rec)
        self.nodes.append(n)
        return n

    def start(self, *, ready_timeout_s: float = 120.0) -> None:
        """Start both nodes and wait until they are ready (the controller has compiled its kernels)."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        cfg_path = self.workdir / "config.toml"
        cfg_path.write_text(config_to_toml(self.cfg), encoding="utf-8")
        b, a = host_addr("B"), host_addr("A")
        self.controller = self._spawn(
            "B",
            "controller",
            ["--listen", f"{b}:{CONTROLLER_PORT}", str(cfg_path), "--raw", str(self.workdir / "controller")],
        )
        self.plant = self._spawn(
            "A",
            "plant",
            [
                "--listen", f"{a}:{PLANT_PORT}",
                "--controller", f"{b}:{CONTROLLER_PORT}",
                str(cfg_path),
                "--raw", str(self.workdir / "plant"),
            ],
        )  # fmt: skip
        deadline = time.monotonic() + ready_timeout_s
        while not all(n.ready for n in self.nodes):
            left = deadline - time.monotonic()
            if left <= 0:
                waiting = next(n.name for n in self.nodes if not n.ready)
                raise NodeError(f"{waiting} did not start within {ready_timeout_s:g} s")
            r, _, _ = select.select([n for n in self.nodes if not n.ready], [], [], min(left, 0.5))
            for n in r:
                n.lines()
            for n in self.nodes:
                if not n.ready and n.proc.poll() is not None:
                    n.lines()
                    if not n.ready:
                        raise NodeError(f"{n.name} failed to start: {n.last_error()}")

    def go(self, epoch: float) -> None:
        """Tell the plant that tick 0 is at ``epoch`` (monotonic clock) [s]."""
        self.epoch = epoch
        self.plant.send(f"start {epoch!r}")

    def wait(self, *, timeout_s: float, on_status: Callable[[dict[str, Any]], None] | None = None) -> None:
        """Until the plant has run its ticks (and exited)."""
        deadline = time.monotonic() + timeout_s
        while self.plant.proc.poll() is None:
            if time.monotonic() > deadline:
                raise NodeError("the plant did not finish in time")
            r, _, _ = select.select(self.nodes, [], [], 0.2)
            for n in r:
                n.lines()
            if on_status is not None and self.plant.status:
                on_status(self.plant.status)
        self.plant.lines()

    def stop(self) -> None:
        """Stop both nodes (the plant first) and forget them."""
        for n in (getattr(self, "plant", None), getattr(self, "controller", None)):
            if n is not None:
                n.stop(timeout_s=10.0)
        self.tb.forget([n.rec for n in self.nodes])

    def result(
        self,
        *,
        wall_time_s: float,
        host_steal_fraction: float | None = None,
        extra: dict[str, Any] | None = None,
    ) -> RunResult:
        """The merged result, as ``npcs realtime`` makes it."""
        from ..realtime.controller_node import ControllerLog
        from ..realtime.plant_node import PlantRecord
        from ..realtime.report import assemble

        path = self.workdir / "plant" / "plant.npz"
        if not path.is_file():
            raise NodeError(f"the plant left no record: {self.plant.last_error()}")
        with np.load(path) as z:
            record = PlantRecord.from_arrays(z)
        clog = ControllerLog.read(self.workdir / "controller")
        info = {
            "authenticated": True,
            "plant_exit": self.plant.exit_code,
            "controller_exit": self.controller.exit_code,
            **(extra or {}),
        }
        return assemble(
            self.cfg,
            record,
            clog,
            wall_time_s=wall_time_s,
            host_steal_fraction=host_steal_fraction,
            extra=info,
        )
