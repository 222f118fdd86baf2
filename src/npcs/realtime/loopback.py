"""``npcs realtime``: plant and controller as two processes, the channel relay between them.

The supervisor (this module, in the calling process) binds the relay's two sockets on
127.0.0.1, starts ``npcs controller`` and ``npcs plant`` as child processes with the resolved
config, a one-run key in their environment (never on the command line) and a fresh session
id, waits until both report ready (the controller has compiled its kernels by then), names
the epoch of tick 0, and relays until the plant has run its ticks. Then it stops the
controller, reads both records and merges them into one result.

No process outlives the run: the children stop on ``stop`` or at end of file on their stdin
(the supervisor gone, however it ended), and anything still alive at the end is terminated,
then killed. Ctrl-C stops both children cleanly and still yields the partial result.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config, config_to_toml
from ..errors import UsageError
from ..network.auth import KEY_ENV, generate_key, new_session_id
from ..result import RunResult
from .clock import cpu_steal, now, steal_fraction
from .controller_node import ControllerLog
from .plant_node import PlantRecord
from .process import lower_priority, raise_priority, tighten_timer_slack, wait_or_kill
from .relay import LoopbackRelay
from .report import assemble
from .udp import Address, format_address, parse_address

__all__ = ["LoopbackRun", "RealtimeError", "Child", "format_status"]

Hook = Callable[["LoopbackRun"], None]

START_LEAD_S = 0.2
"""Tick 0 is this long after both nodes are ready."""
STATUS_EVERY_S = 0.2


class RealtimeError(UsageError):
    """A real-time run that could not be carried out; one line, exit status 2."""


@dataclass
class Child:
    """A node process and the lines it has sent."""

    name: str
    proc: subprocess.Popen[bytes]
    stderr_path: Path
    buf: bytes = b""
    address: Address | None = None
    status: dict[str, Any] = field(default_factory=dict)
    exit_code: int | None = None

    def fileno(self) -> int:
        assert self.proc.stdout is not None
        return self.proc.stdout.fileno()

    def read_lines(self) -> list[str]:
        """Complete lines the child has written to its stdout so far."""
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        while True:
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            self.buf += chunk
        lines = []
        while b"\n" in self.buf:
            line, self.buf = self.buf.split(b"\n", 1)
            lines.append(line.decode("utf-8", "replace").strip())
        return lines

    def last_error(self) -> str:
        """The child's last line on stderr (its one-line error), or its exit status."""
        try:
            text = self.stderr_path.read_text(encoding="utf-8", errors="replace").strip()
        except OSError:
            text = ""
        if text:
            return text.splitlines()[-1]
        code = self.proc.poll()
        return f"{self.name} exited with status {code}"

    def send(self, line: str) -> None:
        stdin = self.proc.stdin
        if stdin is None or stdin.closed:
            return
        with contextlib.suppress(OSError):
            stdin.write((line + "\n").encode())
            stdin.flush()

    def close_stdin(self) -> None:
        stdin = self.proc.stdin
        if stdin is not None and not stdin.closed:
            with contextlib.suppress(OSError):
                stdin.close()

    def stop(self, timeout: float) -> int:
        """Ask the child to stop, then terminate, then kill it; its exit status."""
        if self.proc.poll() is None:
            self.send("stop")
            self.close_stdin()
            wait_or_kill(self.proc, timeout)
        self.close_stdin()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.exit_code = self.proc.returncode
        return int(self.proc.returncode)


class LoopbackRun:
    """One real-time run on the loopback interface.

    Parameters
    ----------
    cfg : Config
    key : bytes or None
        The pre-shared key; None with ``insecure``, else a one-run key is made.
    insecure : bool
        Run without authentication (no tags).
    cipher : {"hmac", "aead"}
        Protocol version 2 (HMAC-SHA256) or 3 (ChaCha20-Poly1305) between the nodes.
    tap : callable(direction, datagram, time), optional
        Sees every datagram the relay forwards (tests use it to record packets to replay).
    schedule : sequence of (seconds after tick 0, callable(run))
        Actions to take during the run (tests: attack packets, killing the controller).
    status : callable(dict), optional
        Called about every 0.2 s with the live status (see :meth:`status`).
    on_start : callable(run), optional
        Called once both nodes are ready and tick 0 is set.
    ready_timeout_s : float
        How long the nodes may take to start (importing, compiling kernels).
    python : str
        Interpreter for the node processes.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        key: bytes | None = None,
        insecure: bool = False,
        cipher: str = "hmac",
        tap: Callable[[str, bytes, float], None] | None = None,
        schedule: Sequence[tuple[float, Hook]] = (),
        status: Callable[[dict[str, Any]], None] | None = None,
        on_start: Hook | None = None,
        ready_timeout_s: float = 120.0,
        python: str = sys.executable,
    ) -> None:
        self.cfg = cfg
        self.insecure = insecure
        self.cipher = cipher
        self.key = None if insecure else (key if key is not None else generate_key())
        self.session = new_session_id()
        self.tap = tap
        self.schedule = sorted(schedule, key=lambda e: e[0])
        self.status_cb = status
        self.on_start = on_start
        self.ready_timeout_s = ready_timeout_s
        self.python = python
        self.epoch = float("nan")
        self._steal0: tuple[int, int] | None = None
        self.plant: Child | None = None
        self.controller: Child | None = None
        self.relay: LoopbackRelay | None = None
        self.interrupted = False

    # ------------------------------------------------------------------ children

    def _spawn(self, name: str, args: list[str], workdir: Path) -> Child:
        env = dict(os.environ)
        env.pop(KEY_ENV, None)
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")  # no BLAS worker threads competing with the tick loop
        if self.key is not None:
            env[KEY_ENV] = self.key.hex()
        cmd = [
            self.python,
            "-m",
            "npcs.realtime",
            name,
            *args,
            "--supervised",
            "--session",
            f"{self.session:x}",
        ]
        if self.insecure:
            cmd.append("--insecure")
        else:
            cmd += ["--cipher", self.cipher]
        err_path = workdir / f"{name}.stderr"
        with open(err_path, "wb") as err:
            proc = subprocess.Popen(
                cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, env=env, close_fds=True
            )
        assert proc.stdout is not None
        os.set_blocking(proc.stdout.fileno(), False)
        return Child(name, proc, err_path)

    def _wait_ready(self, children: list[Child]) -> None:
        deadline = now() + self.ready_timeout_s
        pending = list(children)
        while pending:
            left = deadline - now()
            if left <= 0:
                raise RealtimeError(f"{pending[0].name} did not start within {self.ready_timeout_s:g} s")
            ready, _, _ = select.select(pending, [], [], min(left, 0.5))
            for c in ready:
                for line in c.read_lines():
                    if line.startswith("ready "):
                        host, port = parse_address(line[6:], option=c.name)
                        c.address = (host, port)
                        pending.remove(c)
                        break
            for c in list(pending):
                if c.proc.poll() is not None:
                    c.read_lines()
                    raise RealtimeError(f"{c.name} failed to start: {c.last_error()}")

    # ------------------------------------------------------------------ the run

    def run(self) -> RunResult:
        """Start everything, run the configured duration, stop everything; the merged result."""
        with tempfile.TemporaryDirectory(prefix="npcs-rt-") as tmp:
            return self._run(Path(tmp))

    def _run(self, workdir: Path) -> RunResult:
        cfg = self.cfg
        cfg_path = workdir / "config.toml"
        cfg_path.write_text(config_to_toml(cfg), encoding="utf-8")
        children: list[Child] = []
        t_start = now()
        try:
            self.relay = relay = LoopbackRelay(cfg, tap=self.tap)
            self.controller = ctrl = self._spawn(
                "controller",
                ["--listen", "127.0.0.1:0", str(cfg_path), "--raw", str(workdir / "controller")],
                workdir,
            )
            children.append(ctrl)
            self.plant = plant = self._spawn(
                "plant",
                [
                    "--listen", "127.0.0.1:0",
                    "--controller", format_address(relay.plant_side_address),
                    str(cfg_path),
                    "--raw", str(workdir / "plant"),
                ],
                workdir,
            )  # fmt: skip
            children.append(plant)
            self._wait_ready(children)
            assert plant.address is not None and ctrl.address is not None
            self.epoch = now() + START_LEAD_S
            relay.connect(plant=plant.address, controller=ctrl.address, epoch=self.epoch)
            plant.send(f"start {self.epoch!r}")
            if self.on_start is not None:
                self.on_start(self)
            t_start = now()
            self._steal0 = cpu_steal()
            rt_relay = self._relay_priority()
            try:
                self._loop(relay, plant, ctrl)
            except KeyboardInterrupt:
                self.interrupted = True
                plant.send("stop")
                ctrl.send("stop")
            finally:
                if rt_relay:
                    lower_priority()
            plant.stop(timeout=10.0)
            ctrl.stop(timeout=10.0)
            wall = now() - t_start
            return self._collect(workdir, relay, plant, ctrl, wall)
        finally:
            for c in children:
                c.stop(timeout=2.0)
            if self.relay is not None:
                self.relay.close()

    def _relay_priority(self) -> bool:
        """With ``realtime.priority``, relay at SCHED_FIFO two below the plant; True if raised."""
        p = self.cfg.realtime.priority
        tighten_timer_slack()
        if p <= 0:
            return False
        problem = raise_priority(max(1, p - 2))
        if problem is not None:
            print(f"npcs realtime: warning: relay: {problem}", file=sys.stderr)
            return False
        return True

    def _loop(self, relay: LoopbackRelay, plant: Child, ctrl: Child) -> None:
        cfg = self.cfg
        end_by = self.epoch + cfg.sim.duration_s + 30.0
        next_status = now()
        hooks = list(self.schedule)
        socks = relay.sockets()
        while True:
            t = now()
            wake = min(relay.next_due(), next_status)
            if hooks:
                wake = min(wake, self.epoch + hooks[0][0])
            rfds: list[Any] = [*socks, plant]
            if ctrl.exit_code is None:
                rfds.append(ctrl)
            ready, _, _ = select.select(rfds, [], [], min(max(wake - t, 0.0), 0.05))
            for r in ready:
                if r is plant or r is ctrl:
                    for line in r.read_lines():
                        if line.startswith("status "):
                            with contextlib.suppress(ValueError):
                                r.status = json.loads(line[7:])
                else:
                    relay.on_readable(r)
            relay.flush()
            t = now()
            while hooks and t >= self.epoch + hooks[0][0]:
                _, hook = hooks.pop(0)
                hook(self)
            if t >= next_status:
                next_status = t + STATUS_EVERY_S
                if self.status_cb is not None:
                    self.status_cb(self.status())
            if ctrl.exit_code is None and ctrl.proc.poll() is not None:
                ctrl.exit_code = ctrl.proc.returncode
            if plant.proc.poll() is not None:
                plant.read_lines()
                return
            if t > end_by:
                raise RealtimeError("the plant did not finish in time")

    def status(self) -> dict[str, Any]:
        """The live status: the plant's last report and the relay's counters."""
        s = dict(self.plant.status) if self.plant is not None else {}
        if self.relay is not None:
            s["feedback"] = (self.relay.feedback.forwarded, self.relay.feedback.received)
            s["forward"] = (self.relay.forward.forwarded, self.relay.forward.received)
        s["duration"] = self.cfg.sim.duration_s
        s["controller_alive"] = self.controller is not None and self.controller.proc.poll() is None
        return s

    def _collect(
        self, workdir: Path, relay: LoopbackRelay, plant: Child, ctrl: Child, wall: float
    ) -> RunResult:
        path = workdir / "plant" / "plant.npz"
        if not path.is_file():
            raise RealtimeError(f"the plant left no record: {plant.last_error()}")
        with np.load(path) as z:
            record = PlantRecord.from_arrays(z)
        clog = ControllerLog.read(workdir / "controller")
        extra = {
            "authenticated": self.key is not None,
            "plant_exit": plant.exit_code,
            "controller_exit": ctrl.exit_code,
            "interrupted": self.interrupted,
        }
        packets = {"forward": relay.forward.packets(), "feedback": relay.feedback.packets()}
        return assemble(
            self.cfg,
            record,
            clog,
            relay=relay.stats(),
            relay_packets=packets,
            wall_time_s=wall,
            host_steal_fraction=steal_fraction(self._steal0),
            extra=extra,
        )

    # ------------------------------------------------------------------ for tests and hooks

    @property
    def plant_address(self) -> Address:
        assert self.plant is not None and self.plant.address is not None
        return self.plant.address

    @property
    def controller_address(self) -> Address:
        assert self.controller is not None and self.controller.address is not None
        return self.controller.address


def format_status(s: dict[str, Any]) -> str:
    """One line for the terminal from :meth:`LoopbackRun.status`."""
    if "t" not in s:
        return "starting ..."
    fb = s.get("feedback", (0, 0))
    fwd = s.get("forward", (0, 0))
    brake = "BRAKING" if s.get("braking") else "ok"
    trips = s.get("watchdog_trips", 0)
    ctrl = "" if s.get("controller_alive", True) else "  controller DOWN"
    return (
        f"t {s['t']:6.2f}/{s.get('duration', 0):.1f} s  late {s.get('late', 0)} missed {s.get('missed', 0)}"
        f"  max {s.get('late_max_ms', 0):.2f} ms  watchdog {brake} (trips {trips})"
        f"  rejected {s.get('rejected', 0)}  fb {fb[0]}/{fb[1]}  fwd {fwd[0]}/{fwd[1]}{ctrl}"
    )
