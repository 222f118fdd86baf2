"""Standalone ``npcs plant`` / ``npcs controller`` processes on loopback, for the tests that
kill, restart, replay and flood them (the way a user runs the two nodes by hand)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

_LISTEN = re.compile(r"listening on (\S+):(\d+),")


def node_env(key: bytes) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "NPCS_KEY"}
    env["NPCS_KEY"] = key.hex()
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def start_controller(
    key: bytes, *, port: int = 0, args: tuple[str, ...] = (), timeout: float = 60.0
) -> tuple[subprocess.Popen[str], int, float]:
    """A controller process; its port and when it was listening (time.monotonic)."""
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "npcs.realtime",
            "controller",
            "--listen",
            f"127.0.0.1:{port}",
            "--json",
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=node_env(key),
    )
    assert p.stderr is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        if not line:
            raise RuntimeError(f"controller exited: {p.wait()}")
        m = _LISTEN.search(line)
        if m:
            return p, int(m.group(2)), time.monotonic()
    p.kill()
    raise RuntimeError("controller did not start")


def start_plant(
    key: bytes, controller_port: int, raw: Path, *, duration: float, args: tuple[str, ...] = ()
) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            sys.executable, "-m", "npcs.realtime", "plant",
            "--listen", "127.0.0.1:0", "--controller", f"127.0.0.1:{controller_port}",
            "--duration", str(duration), "--set", "sim.eval_start_s=0.5", "--json", "--raw", str(raw), *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=node_env(key),
    )  # fmt: skip


def plant_record(raw: Path) -> Any:
    from npcs.realtime.plant_node import PlantRecord

    with np.load(raw / "plant.npz") as z:
        return PlantRecord.from_arrays(z)


def stop(p: subprocess.Popen[str], timeout: float = 10.0) -> tuple[str, str]:
    if p.poll() is None:
        p.terminate()
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
    return out, err
