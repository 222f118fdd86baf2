"""The paper's six-node network in Linux network namespaces.

::

    A (plant) 10.70.1.2 ---+                             +--- 10.70.3.2 B (controller)
                           C ==tun0== link emulator ==tun0== D
    E (cross) 10.70.2.2 ---+   10.70.0.1        10.70.0.2    +--- 10.70.4.2 F (cross)

Each node is a namespace ``{name}-{node}``. Hosts reach their router over a veth pair (the
host end is ``eth0``, the router end ``v{host}``); router X's side of host subnet is
``10.70.n.1``. C and D forward, and their only route to the other side is their TUN device
``tun0``, held by one link emulator process (:mod:`npcs.testbed.emulator`) that moves every
packet between the two with the configured capacity, queue, delay and loss.

What :meth:`Testbed.up` creates is written down in ``/run/npcs-testbed/{name}/state.json``
before it is created, so :meth:`Testbed.down` removes it even after a crash; processes are
remembered by PID and start time (:mod:`npcs.testbed.procs`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from ..config import Config, ConfigError, config_to_dict
from .control import EmulatorClient
from .linux import check_available, in_netns, netns_list, netns_pids, run_ip
from .procs import ProcRecord, is_alive, spawn, start_time, terminate

__all__ = [
    "TestbedBusy",
    "NODES",
    "HOSTS",
    "ROUTERS",
    "STATE_ROOT",
    "DEFAULT_NAME",
    "Testbed",
    "host_addr",
    "router_addr",
    "check_name",
]

NODES = ("A", "B", "C", "D", "E", "F")
HOSTS: dict[str, tuple[str, int]] = {"A": ("C", 1), "E": ("C", 2), "B": ("D", 3), "F": ("D", 4)}
"""host -> (its router, the third octet of its subnet)."""
ROUTERS = ("C", "D")
TUN_NAME = "tun0"
TUN_ADDR = {"C": "10.70.0.1", "D": "10.70.0.2"}
STATE_ROOT = Path("/run/npcs-testbed")
DEFAULT_NAME = "npcs-tb"
_NAME_RE = re.compile(r"^npcs-[a-z0-9][a-z0-9-]{0,15}$")


class TestbedBusy(OSError):
    """Another live ``npcs testbed run`` is using this testbed; the message is one line."""

    __test__ = False


def host_addr(node: str) -> str:
    """IPv4 address of host ``node`` (A, B, E or F)."""
    return f"10.70.{HOSTS[node][1]}.2"


def router_addr(node: str) -> str:
    """Address of host ``node``'s router on the host's subnet."""
    return f"10.70.{HOSTS[node][1]}.1"


def check_name(name: str) -> str:
    """A testbed name: ``npcs-`` then up to 16 of ``a-z0-9-`` (so cleanup can find it)."""
    if not _NAME_RE.match(name):
        raise ConfigError(f"testbed name {name!r}: expected 'npcs-' followed by up to 16 of a-z, 0-9, '-'")
    return name


def _sysctl(values: dict[str, str], *, optional: tuple[str, ...] = ()) -> None:
    # /proc/sys/net answers for the network namespace of the thread that opens it
    for key, value in values.items():
        path = Path("/proc/sys", *key.split("."))
        if key.startswith(optional) and not path.exists():
            continue  # e.g. a kernel without IPv6
        path.write_text(value)


class Testbed:
    """One instance of the six-node testbed.

    Parameters
    ----------
    name : str
        Prefix of its namespaces (``{name}-A`` ... ``{name}-F``) and its state directory.
    state_root : Path
        Where state directories live.
    """

    __test__ = False  # not a pytest test class, despite the name

    def __init__(self, name: str = DEFAULT_NAME, *, state_root: Path = STATE_ROOT) -> None:
        self.name = check_name(name)
        self.state_dir = state_root / name
        self.state_file = self.state_dir / "state.json"
        self.socket_path = self.state_dir / "emulator.sock"
        self._popen: dict[int, subprocess.Popen[bytes]] = {}

    # ------------------------------------------------------------------ naming

    def ns(self, node: str) -> str:
        """Namespace of ``node``."""
        if node not in NODES:
            raise ValueError(f"no node {node!r}")
        return f"{self.name}-{node}"

    # ------------------------------------------------------------------ state

    @contextlib.contextmanager
    def _locked_state(self) -> Iterator[dict[str, Any]]:
        self.state_dir.mkdir(parents=True, exist_ok=True)
        os.chmod(self.state_dir, 0o700)  # the emulator's control socket lives here
        with open(self.state_dir / "lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            state = self._read_state()
            yield state
            tmp = self.state_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(state, indent=1))
            os.replace(tmp, self.state_file)

    def _read_state(self) -> dict[str, Any]:
        try:
            data: dict[str, Any] = json.loads(self.state_file.read_text())
        except (OSError, ValueError):
            data = {}
        data.setdefault("name", self.name)
        data.setdefault("namespaces", [])
        data.setdefault("processes", [])
        return data

    def _note_ns(self, ns: str) -> None:
        with self._locked_state() as st:
            if ns not in st["namespaces"]:
                st["namespaces"].append(ns)

    def record(self, rec: ProcRecord) -> None:
        """Remember a process so :meth:`down` ends it."""
        with self._locked_state() as st:
            st["processes"].append(rec.to_json())

    def forget(self, recs: Sequence[ProcRecord]) -> None:
        pids = {(r.pid, r.start) for r in recs}
        with self._locked_state() as st:
            st["processes"] = [p for p in st["processes"] if (p["pid"], p["start"]) not in pids]

    def processes(self) -> list[ProcRecord]:
        return [ProcRecord.from_json(p) for p in self._read_state()["processes"]]

    # ------------------------------------------------------------------ queries

    def existing_namespaces(self) -> list[str]:
        mine = {self.ns(n) for n in NODES}
        return [n for n in netns_list() if n in mine]

    def emulator(self) -> ProcRecord | None:
        for r in self.processes():
            if r.role == "emulator" and is_alive(r):
                return r
        return None

    def is_up(self) -> bool:
        """All six namespaces exist and the link emulator answers."""
        if len(self.existing_namespaces()) != len(NODES) or self.emulator() is None:
            return False
        try:
            self.client().request({"cmd": "ping"}, timeout_s=1.0)
        except OSError:
            return False
        return True

    def client(self) -> EmulatorClient:
        return EmulatorClient(self.socket_path)

    def status(self) -> dict[str, Any]:
        """What exists: namespaces, processes, and the emulator's counters when it answers."""
        existing = set(self.existing_namespaces())
        procs = [{**r.to_json(), "alive": is_alive(r)} for r in self.processes()]
        out: dict[str, Any] = {
            "name": self.name,
            "up": False,
            "namespaces": {n: self.ns(n) in existing for n in NODES},
            "processes": procs,
            "emulator": None,
        }
        if self.emulator() is not None:
            try:
                out["emulator"] = self.client().request({"cmd": "stats", "records": False}, timeout_s=2.0)
            except OSError as err:
                out["emulator"] = {"error": str(err)}
        out["up"] = (
            len(existing) == len(NODES)
            and isinstance(out["emulator"], dict)
            and "error" not in out["emulator"]
        )
        return out

    # ------------------------------------------------------------------ up / down

    def up(self, cfg: Config, *, tied: bool = False) -> None:
        """Create the namespaces, links and routes, and start the link emulator with ``cfg``.

        On any failure everything created so far is removed before the error propagates.
        With ``tied`` the emulator dies with this process (a testbed brought up for one run).
        """
        check_available()
        if self.existing_namespaces() or self.processes():
            self.down()
        try:
            self._create_topology()
            self.start_emulator(cfg, tied=tied)
        except BaseException:
            self.down()
            raise

    # ------------------------------------------------------------------ runs

    def check_free(self) -> None:
        """Refuse (:class:`TestbedBusy`) while another live run owns this testbed."""
        owner = self._read_state().get("run") if self.state_file.exists() else None
        if owner is None:
            return
        rec = ProcRecord.from_json(owner)
        if rec.pid != os.getpid() and is_alive(rec):
            raise TestbedBusy(f"testbed {self.name} is in use by another run (pid {rec.pid})")

    def claim_run(self) -> tuple[Path, list[ProcRecord]]:
        """Own the testbed for one run: what an earlier run left (its nodes, cross traffic,
        probes, working directory: a run killed with SIGKILL) is removed first.

        Returns
        -------
        workdir : Path
            The run's own directory under the state directory (so ``down`` removes it too).
        stale : list of ProcRecord
            The earlier run's processes that were still alive and are now stopped.
        """
        self.check_free()
        me = os.getpid()
        with self._locked_state() as st:
            st["run"] = ProcRecord(me, start_time(me) or -1, "run").to_json()
            leftovers = [ProcRecord.from_json(p) for p in st["processes"] if p.get("role") != "emulator"]
        stale = terminate(leftovers, popen=self._popen)
        self.forget(leftovers)
        for d in self.state_dir.glob("run-*"):
            shutil.rmtree(d, ignore_errors=True)
        workdir = Path(tempfile.mkdtemp(prefix="run-", dir=self.state_dir))
        return workdir, stale

    def release_run(self, workdir: Path | None = None) -> None:
        """Give the testbed up after a run (and remove its working directory)."""
        if workdir is not None:
            shutil.rmtree(workdir, ignore_errors=True)
        if not self.state_file.exists():
            return
        with self._locked_state() as st:
            owner = st.get("run")
            if owner is not None and int(owner.get("pid", -1)) == os.getpid():
                del st["run"]

    def _create_topology(self) -> None:
        for node in NODES:
            ns = self.ns(node)
            self._note_ns(ns)
            run_ip(["netns", "add", ns])
            run_ip(["link", "set", "lo", "up"], netns=ns)
            with in_netns(ns):
                _sysctl(
                    {
                        "net.ipv6.conf.all.disable_ipv6": "1",
                        "net.ipv6.conf.default.disable_ipv6": "1",
                        "net.ipv4.ip_forward": "1" if node in ROUTERS else "0",
                        "net.ipv4.conf.all.rp_filter": "0",
                        "net.ipv4.conf.default.rp_filter": "0",
                    },
                    optional=("net.ipv6.",),
                )
        for host, (router, _) in HOSTS.items():
            h, r = self.ns(host), self.ns(router)
            rif = f"v{host}"
            run_ip(["link", "add", rif, "type", "veth", "peer", "name", "eth0", "netns", h], netns=r)
            run_ip(["addr", "add", f"{router_addr(host)}/24", "dev", rif], netns=r)
            run_ip(["addr", "add", f"{host_addr(host)}/24", "dev", "eth0"], netns=h)
            run_ip(["link", "set", rif, "up"], netns=r)
            run_ip(["link", "set", "eth0", "up"], netns=h)
            run_ip(["route", "add", "default", "via", router_addr(host)], netns=h)
        for router, peer in (("C", "D"), ("D", "C")):
            r = self.ns(router)
            run_ip(["tuntap", "add", "dev", TUN_NAME, "mode", "tun"], netns=r)
            run_ip(["addr", "add", TUN_ADDR[router], "peer", TUN_ADDR[peer], "dev", TUN_NAME], netns=r)
            run_ip(["link", "set", TUN_NAME, "up", "txqueuelen", "1000"], netns=r)
            for hr, octet in HOSTS.values():
                if hr == peer:
                    run_ip(["route", "add", f"10.70.{octet}.0/24", "dev", TUN_NAME], netns=r)

    def start_emulator(self, cfg: Config, *, timeout_s: float = 10.0, tied: bool = False) -> ProcRecord:
        """Start the link emulator on C's and D's ``tun0`` and wait until it answers (with
        ``tied``, it dies with this process)."""
        for r in self.processes():
            if r.role == "emulator":
                terminate([r], popen=self._popen)
                self.forget([r])
        conf = self.state_dir / "emulator-config.json"
        conf.write_text(json.dumps(config_to_dict(cfg)))
        with contextlib.suppress(FileNotFoundError):
            self.socket_path.unlink()
        argv = [
            sys.executable,
            "-m",
            "npcs.testbed.emulator",
            "--c-netns",
            self.ns("C"),
            "--d-netns",
            self.ns("D"),
            "--socket",
            str(self.socket_path),
            "--config",
            str(conf),
        ]
        log = self.state_dir / "emulator.log"
        p, rec = spawn(argv, role="emulator", log=log, die_with_parent=tied)
        self._popen[p.pid] = p
        self.record(rec)
        deadline = time.monotonic() + timeout_s
        while True:
            if p.poll() is not None:
                tail = log.read_text(errors="replace").strip().splitlines()[-1:] if log.exists() else []
                raise OSError(f"link emulator exited ({p.returncode}): {tail[0] if tail else 'no output'}")
            try:
                self.client().request({"cmd": "ping"}, timeout_s=0.5)
                return rec
            except OSError:
                if time.monotonic() > deadline:
                    raise OSError(f"link emulator did not answer within {timeout_s:g} s") from None
                time.sleep(0.05)

    def spawn(
        self, node: str, argv: Sequence[str], *, role: str, log: Path | None = None
    ) -> tuple[subprocess.Popen[bytes], ProcRecord]:
        """Start ``argv`` in ``node``'s namespace; it is recorded, so :meth:`down` ends it, and it
        dies with this process."""
        p, rec = spawn(argv, role=role, netns=self.ns(node), log=log, die_with_parent=True)
        self._popen[p.pid] = p
        self.record(rec)
        return p, rec

    def stop(self, recs: Sequence[ProcRecord], *, grace_s: float = 2.0) -> None:
        """End recorded processes (SIGTERM, then SIGKILL) and forget them."""
        terminate(recs, grace_s=grace_s, popen=self._popen)
        self.forget(recs)

    def _unrecorded_helpers(self) -> list[ProcRecord]:
        """Our own helpers (emulator, probes) serving this testbed from the root namespace,
        found by their command line: a fallback for when the state file is gone."""
        out = []
        mine = {self.ns(n).encode() for n in NODES}
        for d in Path("/proc").iterdir():
            if not d.name.isdigit() or int(d.name) == os.getpid():
                continue
            try:
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if any(a.startswith(b"npcs.testbed.") for a in argv) and mine.intersection(argv):
                st = start_time(int(d.name))
                if st is not None:
                    out.append(ProcRecord(int(d.name), st, "helper"))
        return out

    def down(self) -> dict[str, list[Any]]:
        """Remove everything this testbed created: its processes (by PID), namespaces (and with
        them their links and TUN devices), and its state directory. Safe to call repeatedly."""
        removed: dict[str, list[Any]] = {"processes": [], "namespaces": []}
        state = self._read_state() if self.state_file.exists() else {"namespaces": [], "processes": []}
        recorded = [ProcRecord.from_json(p) for p in state["processes"]]
        known = {(r.pid, r.start) for r in recorded}
        recs = recorded + [r for r in self._unrecorded_helpers() if (r.pid, r.start) not in known]
        removed["processes"] += [r.pid for r in terminate(recs, popen=self._popen)]
        names = set(state["namespaces"]) | set(self.existing_namespaces())
        for ns in sorted(names):
            if ns not in netns_list():
                continue
            # anything still inside one of our namespaces was started there by us
            strays = [ProcRecord(pid, start_time(pid) or -1, "stray", ns) for pid in netns_pids(ns)]
            removed["processes"] += [r.pid for r in terminate([r for r in strays if r.start >= 0])]
            run_ip(["netns", "delete", ns], check=False)
            removed["namespaces"].append(ns)
        shutil.rmtree(self.state_dir, ignore_errors=True)
        return removed
