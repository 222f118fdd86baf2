"""Process management of ``npcs realtime``: Ctrl-C stops everything, nothing is left behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def _group(pgid: int) -> list[tuple[int, str]]:
    """Live (non-zombie) processes of process group ``pgid``: pid and command line."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        state, pgrp = fields[0], int(fields[2])
        if pgrp == pgid and state != "Z":
            out.append((int(d.name), cmd))
    return out


def test_ctrl_c_stops_plant_controller_and_supervisor_and_keeps_the_partial_run(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NPCS_KEY"}
    own_tmp = tmp_path / "tmp"  # its own temporary directory: other runs on the machine don't count
    own_tmp.mkdir()
    env["TMPDIR"] = str(own_tmp)
    p = subprocess.Popen(
        [sys.executable, "-m", "npcs.realtime", "realtime", "--json", "--duration", "30"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,  # its own process group, as a terminal's foreground job
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        assert p.stderr is not None
        first = p.stderr.readline()  # printed once both nodes are ready and tick 0 is set
        assert first.startswith("npcs realtime: running 30 s"), first
        assert {"plant", "controller"} <= {w for _, cmd in _group(p.pid) for w in cmd.split()}
        time.sleep(1.5)  # let it tick for a while
        os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
        t0 = time.monotonic()
        out, err = p.communicate(timeout=20)
        stopped_in = time.monotonic() - t0
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130
    assert err.strip().splitlines() == ["npcs realtime: interrupted"]
    assert stopped_in < 5.0
    m = json.loads(out)  # the partial run is still reported
    assert m["interrupted"] is True and m["stopped_early"] is True
    assert 0 < m["sim_time_s"] < 30 and m["plant_exit"] == 0 and m["controller_exit"] == 0
    time.sleep(0.2)
    assert _group(p.pid) == []  # no orphans
    assert list(own_tmp.glob("npcs-rt-*")) == []  # and no leftover working directory
