"""The results store against bad records, failures, other plans and killed sweeps (issue 13, 7-9)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from npcs.config import load_config
from npcs.experiments.store import PlanConflict, ResultStore, RunSpec, validate_record
from test_realtime_process import _group

MOTOR = Path(__file__).resolve().parent.parent / "examples" / "dc_motor.toml"
SHORT = ["--set", "sim.duration_s=2", "--set", "sim.eval_start_s=1", "--no-progress", "--jobs", "1"]


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "npcs.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def _lines(root: Path) -> list[dict]:
    return [json.loads(x) for x in (root / "runs.jsonl").read_text().splitlines() if x.strip()]


@pytest.mark.parametrize(
    ("record", "why"),
    [
        ({"id": "a", "metrics": "oops", "error": None}, "metrics is not an object"),
        ({"id": "a", "metrics": {"rss": "0.1"}, "error": None}, "metric rss is not a number"),
        ({"id": "a", "metrics": {"tick_lateness_p99_s": [1, "x"]}, "error": None}, "not a number"),
        ({"id": "a", "metrics": {"diverged": "no"}, "error": None}, "diverged is not a boolean"),
        ({"id": 5, "metrics": {}, "error": None}, "no string id"),
        ({"id": "a", "metrics": None, "error": 3}, "error is not a string"),
        ({"id": "a", "metrics": None, "error": None}, "neither metrics nor an error"),
        ([1, 2], "not an object"),
    ],
)
def test_bad_records_are_named(record, why):
    assert why in (validate_record(record) or "")


def test_good_records_pass():
    assert (
        validate_record({"id": "a", "metrics": {"rss": 0.1, "mode": "realtime", "lqr_gain": [1.0, 2.0]}})
        is None
    )
    assert validate_record({"id": "a", "metrics": None, "error": "ConfigError: x"}) is None


def test_the_newest_good_record_wins_and_failures_are_retried(tmp_path):
    root = tmp_path
    lines = [
        {"id": "r1", "metrics": None, "error": "RuntimeError: first try"},
        {"id": "r1", "metrics": {"rss": 1.0}, "error": None},
        {"id": "r1", "metrics": {"rss": 2.0}, "error": None},
        {"id": "r1", "metrics": None, "error": "RuntimeError: a later failure does not mask it"},
        {"id": "r2", "metrics": None, "error": "RuntimeError: only failures"},
        {"id": "r3", "metrics": "oops"},
    ]
    (root / "runs.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines) + '{"id": "cut')
    store = ResultStore(root)
    assert store.get("r1")["metrics"]["rss"] == 2.0
    assert "r1" in store and "r2" not in store and "r3" not in store  # r2 runs again
    assert "r2" in ResultStore(root, retry=False)
    assert store.invalid == [(6, "metrics is not an object")]  # the cut last line is not counted
    assert store.warning() is not None and "skipped 1 invalid record (line 6" in store.warning()


def test_a_sweep_over_a_store_with_bad_lines_warns_in_one_line_and_goes_on(tmp_path):
    """Before: one parseable line with the wrong types made every later sweep crash."""
    out = tmp_path / "s"
    args = ("sweep", *SHORT, "--grid", "controller.delay_margin=4", "--seeds", "1", "--out", str(out))
    assert _cli(*args).returncode == 0
    with (out / "runs.jsonl").open("a") as fh:
        fh.write(json.dumps({"id": "x" * 20, "metrics": "oops", "error": None}) + "\n")
        fh.write(json.dumps({"id": _lines(out)[0]["id"], "metrics": {"rss": "bad"}, "error": None}) + "\n")
    p = _cli(*args)
    assert p.returncode == 0, p.stderr
    warnings = [x for x in p.stderr.splitlines() if "warning" in x]
    assert len(warnings) == 1 and "skipped 2 invalid records" in warnings[0]
    assert "Traceback" not in p.stderr and "1 already done" in p.stderr


def test_failed_runs_are_retried_and_the_exit_status_says_they_remain(tmp_path):
    """Before: a resumed sweep skipped its failed run and exited 0 with it in the table."""
    out = tmp_path / "s"
    args = (
        "sweep", str(MOTOR), *SHORT, "--grid", "sim.engine=compiled", "--seeds", "1", "--out", str(out),
    )  # fmt: skip  # the compiled engine does not cover the lti plant: the run fails
    assert _cli(*args).returncode == 1
    p = _cli(*args, "--no-retry")
    assert p.returncode == 1 and "0 ran" in p.stderr and "1 failed in all" in p.stderr
    assert len(_lines(out)) == 1
    p = _cli(*args)
    assert p.returncode == 1 and "1 ran, 1 failed" in p.stderr
    assert len(_lines(out)) == 2  # tried again


def test_another_plan_is_refused_unless_forced(tmp_path):
    """Before: a second sweep into the directory silently replaced the first's table and report."""
    out = tmp_path / "s"
    first = ("sweep", *SHORT, "--grid", "controller.delay_margin=4", "--seeds", "1", "--out", str(out))
    assert _cli(*first).returncode == 0
    (out / "delay.png").write_bytes(b"a figure of a reproduce that was here")
    second = ("sweep", *SHORT, "--grid", "controller.horizon=50", "--seeds", "1", "--out", str(out))
    p = _cli(*second)
    assert p.returncode == 2 and p.stderr.count("\n") == 1
    assert "holds a sweep of controller.delay_margin" in p.stderr and "--force" in p.stderr
    assert _cli(*first).returncode == 0  # the same plan again: a resume, not a conflict
    p = _cli(*second, "--force")
    assert p.returncode == 0, p.stderr
    assert not (out / "delay.png").exists()  # no stale figure of the earlier plan
    assert len(_lines(out)) == 2  # both plans' runs kept in the store
    assert json.loads((out / "meta.json").read_text())["grid"] == ["controller.horizon"]


def test_claim_records_the_plan(tmp_path):
    cfg = load_config(None, ["sim.duration_s=2", "sim.eval_start_s=1"])
    a = [RunSpec("sweep", "k", 1, 0, cfg)]
    b = [RunSpec("sweep", "k", 2, 0, cfg)]
    store = ResultStore(tmp_path)
    assert store.claim("sweep", a, describe="plan a") is False
    assert ResultStore(tmp_path).claim("sweep", a, describe="plan a") is False
    with pytest.raises(PlanConflict, match="holds plan a"):
        ResultStore(tmp_path).claim("sweep", b, describe="plan b")
    assert ResultStore(tmp_path).claim("sweep", b, describe="plan b", force=True) is True


def _alive(pgid: int) -> list[str]:
    return [cmd for _, cmd in _group(pgid)]


def test_pool_workers_end_with_a_killed_sweep(tmp_path):
    """Before: after a SIGKILL of the sweep, two loky workers and their resource trackers
    (about 420 MB) lived on for 5-6 minutes."""
    out = tmp_path / "s"
    p = subprocess.Popen(
        [
            sys.executable, "-m", "npcs.cli", "sweep", "--set", "sim.duration_s=30", "--set", "sim.eval_start_s=1",
            "--set", "sim.engine=objects", "--grid", "controller.delay_margin=2,4,8", "--seeds", "2",
            "--jobs", "2", "--no-progress", "--out", str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(_alive(p.pid)) < 3:  # the sweep and two workers
            time.sleep(0.1)
        assert len(_alive(p.pid)) >= 3, _alive(p.pid)
        time.sleep(1.0)  # the workers are in their runs
        os.kill(p.pid, signal.SIGKILL)  # the sweep alone, as the OOM killer or kill -9 would
        p.wait()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10 and _alive(p.pid):
            time.sleep(0.1)
        left = _alive(p.pid)
        assert left == [], left
        assert time.monotonic() - t0 < 5
    finally:
        if _alive(p.pid):
            os.killpg(p.pid, signal.SIGKILL)
