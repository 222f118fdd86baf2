"""Sweeps, the results store (resume, no loss, no duplicates, failures), Dask, reproduce."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from npcs.config import load_config
from npcs.experiments.claims import evaluate_claims, summarise
from npcs.experiments.runner import execute
from npcs.experiments.stats import FULL_SEEDS, INCONCLUSIVE, NOT, REPRODUCED, VERDICTS, combine, one_sided
from npcs.experiments.store import ResultStore, RunSpec

SHORT = ["sim.duration_s=6", "sim.eval_start_s=2"]
MOTOR = Path(__file__).resolve().parent.parent / "examples" / "dc_motor.toml"


def _specs(n_seeds: int = 3, margins: tuple[int, ...] = (4, 8)) -> list[RunSpec]:
    return [
        RunSpec(
            "margin",
            "delay_margin",
            m,
            s,
            load_config(None, [*SHORT, f"controller.delay_margin={m}", f"sim.seed={s}"]),
        )
        for m in margins
        for s in range(n_seeds)
    ]


def _lines(root: Path) -> list[dict]:
    return [json.loads(x) for x in (root / "runs.jsonl").read_text().splitlines() if x.strip()]


def test_execute_then_resume_skips_everything(tmp_path: Path) -> None:
    specs = _specs()
    s1 = execute(specs, ResultStore(tmp_path), jobs=1, progress=False)
    assert (s1.ran, s1.skipped, s1.failed) == (6, 0, 0)
    s2 = execute(specs, ResultStore(tmp_path), jobs=2, progress=False)
    assert (s2.ran, s2.skipped) == (0, 6)
    assert len(_lines(tmp_path)) == 6


def test_same_run_in_two_experiments_is_computed_once(tmp_path: Path) -> None:
    cfg = load_config(None, SHORT)
    specs = [RunSpec("a", "x", 1, 0, cfg), RunSpec("b", "y", 2, 0, cfg)]
    s = execute(specs, ResultStore(tmp_path), progress=False)
    assert (s.planned, s.unique, s.ran) == (2, 1, 1)
    rows = ResultStore(tmp_path).table(specs)
    assert [r["experiment"] for r in rows] == ["a", "b"] and rows[0]["rss"] == rows[1]["rss"]


def test_interrupted_sweep_resumes_without_loss_or_duplicates(tmp_path: Path) -> None:
    specs = _specs(n_seeds=4)
    seen: list[str] = []

    def stop_after_three(rec: dict) -> None:
        seen.append(rec["id"])
        if len(seen) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        execute(specs, ResultStore(tmp_path), jobs=1, progress=False, on_result=stop_after_three)
    assert len(_lines(tmp_path)) == 3
    s = execute(specs, ResultStore(tmp_path), jobs=1, progress=False)
    assert (s.skipped, s.ran) == (3, 5)
    ids = [r["id"] for r in _lines(tmp_path)]
    assert len(ids) == len(set(ids)) == 8 and set(ids) == {sp.id for sp in specs}


def test_killed_process_resumes(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    cmd = [
        sys.executable, "-m", "npcs.cli", "sweep", "--set", "sim.duration_s=6", "--set", "sim.eval_start_s=2",
        "--set", "sim.engine=objects", "--grid", "controller.delay_margin=2,4,8,16", "--seeds", "5",
        "--jobs", "1", "--no-progress", "--out", str(out),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs = out / "runs.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if runs.exists() and len(runs.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len([x for x in runs.read_text().splitlines() if x.strip()])
    assert 2 <= done_before < 20
    # a line cut in half by the kill must not hide the next one
    with runs.open("ab") as fh:
        fh.write(b'{"id": "trunc')
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    records = [
        r
        for r in (json.loads(x) for x in runs.read_text().splitlines() if x.strip() and x.endswith("}"))
        if "id" in r
    ]
    ids = [r["id"] for r in records]
    assert len(set(ids)) == 20 == len(ids)
    assert pq.read_table(out / "results.parquet").num_rows == 20


def test_failing_run_is_recorded_and_the_sweep_goes_on(tmp_path: Path) -> None:
    good = _specs(n_seeds=1, margins=(4,))
    # the compiled engine does not cover the lti plant: this run fails
    bad = RunSpec("x", "p", 0, 0, load_config(MOTOR, [*SHORT, "sim.engine=compiled"]))
    s = execute([*good, bad], ResultStore(tmp_path), progress=False)
    assert (s.ran, s.failed) == (2, 1)
    rows = {r["experiment"]: r for r in ResultStore(tmp_path).table([*good, bad])}
    assert "ConfigError" in rows["x"]["error"] and rows["margin"]["error"] is None


def test_dask_local_cluster_gives_the_same_results(tmp_path: Path) -> None:
    specs = _specs(n_seeds=2)
    execute(specs, ResultStore(tmp_path / "loky"), jobs=1, progress=False)
    s = execute(specs, ResultStore(tmp_path / "dask"), jobs=2, backend="dask", progress=False)
    assert (s.ran, s.failed) == (4, 0)
    a = {r["run_id"]: r["rss"] for r in ResultStore(tmp_path / "loky").table(specs)}
    b = {r["run_id"]: r["rss"] for r in ResultStore(tmp_path / "dask").table(specs)}
    assert a == b


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "npcs.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_sweep_and_plot_cli(tmp_path: Path) -> None:
    out = tmp_path / "s"
    p = _cli(
        "sweep", "--set", "sim.duration_s=6", "--set", "sim.eval_start_s=2",
        "--grid", "controller.delay_margin=4,8", "--grid", "controller.use_estimator=true,false",
        "--seeds", "2", "--out", str(out), "--no-progress",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    table = pq.read_table(out / "results.parquet").to_pylist()
    assert len(table) == 8
    assert {(r["controller.delay_margin"], r["controller.use_estimator"]) for r in table} == {
        (4, "true"),
        (4, "false"),
        (8, "true"),
        (8, "false"),
    }
    assert "controller.delay_margin" in p.stdout.splitlines()[0]  # summary table
    assert (out / "sweep.png").stat().st_size > 0
    os.remove(out / "sweep.png")
    q = _cli("plot", str(out))
    assert q.returncode == 0 and (out / "sweep.png").exists()


@pytest.mark.parametrize(
    "args",
    [
        ("sweep", "--grid", "controller.nope=1,2", "--out", "/tmp/npcs-never"),
        ("sweep", "--grid", "controller.delay_margin", "--out", "/tmp/npcs-never"),
        ("sweep", "--out", "/tmp/npcs-never"),
        ("sweep", "--grid", "controller.delay_margin=4", "--seeds", "0"),
        ("reproduce", "--jobs", "0"),
        ("reproduce", "--scheduler", "tcp://x:1"),
        ("plot", "/tmp/npcs-no-such-dir"),
    ],
)
def test_bad_sweep_input_is_one_line(args: tuple[str, ...]) -> None:
    p = _cli(*args)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_reproduce_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "r"
    p = _cli("reproduce", "--quick", "--seeds", "1", "--out", str(out), "--no-progress")
    assert p.returncode == 0, p.stderr
    for f in ("report.md", "report.html", "results.parquet", "estimator.png", "predictor.png", "no_predictor.png",
              "delay.png", "bandwidth.png", "margin.png", "loss.png", "features.png", "lambda.png",
              "estimators.png", "gap.png", "analysis.png", "controllers.png", "base_config.toml"):  # fmt: skip
        assert (out / f).stat().st_size > 0, f
    rows = pq.read_table(out / "results.parquet").to_pylist()
    from npcs.experiments.paper import ARM, BEYOND, EXPERIMENTS

    md = (out / "report.md").read_text()
    assert "## Analysis beside the simulations" in md and "47 ticks = 376 ms" in md
    if importlib.util.find_spec("mujoco") is None:  # the arm's runs are left out, and said so
        from npcs.experiments.paper import QUICK, paper_plan

        assert {r["experiment"] for r in rows} == {s.experiment for s in paper_plan(QUICK, arm=False)}
        assert ARM not in {r["experiment"] for r in rows} and "MuJoCo" in p.stderr
        return
    assert {r["experiment"] for r in rows} == {*EXPERIMENTS, *BEYOND, ARM}
    for f in ("arm.png", "arm_paths.png", "arm_paths_long.png", "controllers_arm.png"):
        assert (out / f).stat().st_size > 0, f
    # the controllers section: every controller of the quick plan, the targets judged or "not run"
    section = md.split("## Controllers that follow the path", 1)[1].split("\n## ", 1)[0]
    for label in ("lqr (paper)", "lqr servo", "servo + kalman"):
        assert f"| axis | {label} |" in section, label
    assert "| arm | servo + kalman |" in section
    targets = section.split("### Targets", 1)[1]
    assert targets.count("| met |") + targets.count("| missed |") >= 4
    assert "| not run |" in targets  # the quick plan leaves the MPC to the full one
    for claim in ("estimator", "predictor", "delay", "bandwidth", "margin", "loss", "features", "lambda"):
        assert claim in md
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html
    assert "`" not in html.split("<body>", 1)[1]  # inline code is rendered, not shown as backticks
    assert "docs/design.md" in md and "DESIGN.md section" not in md
    # the claims are recomputed from the stored table alone
    claims = evaluate_claims(rows)
    assert all(c.verdict in VERDICTS for c in claims)
    assert {c.key for c in claims} >= {"margin", "margin-every", "margin-bursty"}
    bw = next(c for c in claims if c.key == "bandwidth")
    assert (
        bw.verdict == "reproduced" and abs(bw.numbers["slope"] - 8 * 125) < 30
    )  # 8 bytes a value, 125 packets/s
    # every figure a report links exists
    for name in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (out / name).is_file(), name
    # a redraw from the store alone gives the same verdicts
    q = _cli("plot", str(out))
    assert q.returncode == 0, q.stderr
    assert "report" in q.stdout


def test_summary_statistics() -> None:
    s = summarise([1.0, 2.0, 3.0, 4.0, 100.0])
    assert s.median == 3.0 and s.q25 == 2.0 and s.q75 == 4.0 and s.ci_low <= 3.0 <= s.ci_high
    assert summarise([]).n == 0
    assert "IQR" not in summarise([5.0]).text() and "n=1" in summarise([5.0]).text()


def test_verdicts_need_the_effect_outside_the_spread() -> None:
    # quick form (fewer than FULL_SEEDS seeds): every seed must agree
    assert one_sided([1.2, 1.1, 1.3], threshold=1.0, claimed="above").verdict == REPRODUCED
    assert one_sided([1.003, 0.999, 1.052], threshold=1.0, claimed="above").verdict == INCONCLUSIVE
    assert one_sided([0.9, 0.8, 0.95], threshold=1.0, claimed="above").verdict == NOT
    # full form: the bootstrap 95 % interval of the median must exclude the threshold
    rng = np.random.default_rng(1)
    clear = 1.1 + 0.01 * rng.standard_normal(20)
    noisy = 1.003 + 0.05 * rng.standard_normal(20)  # a 0.3 % effect inside a 5 % spread
    assert len(clear) >= FULL_SEEDS
    t = one_sided(clear, threshold=1.0, claimed="above")
    assert t.verdict == REPRODUCED and t.ci_low > 1.0
    t = one_sided(noisy, threshold=1.0, claimed="above")
    assert t.verdict == INCONCLUSIVE and t.ci_low < 1.0 < t.ci_high
    assert one_sided(2.0 - clear, threshold=1.0, claimed="above").verdict == NOT
    # a claim made of parts
    assert combine([REPRODUCED, REPRODUCED]) == REPRODUCED
    assert combine([REPRODUCED, INCONCLUSIVE]) == "partly"
    assert combine([INCONCLUSIVE, NOT]) == INCONCLUSIVE
    assert combine([NOT, NOT]) == NOT


def test_paired_verdict_is_judged_on_ratios_not_on_pooled_spreads(tmp_path: Path) -> None:
    # a feature whose off/on ratio is 1.02 in every seed is reproduced, although the RSS of the
    # seeds spreads over a factor of ten: the pairing removes the spread between seeds
    rows = []
    for seed in range(3):
        base = 10.0 ** (-6 + seed)
        for label, rss in (("all on", base), ("no integrator", base * 1.02), ("no old control", base * 1.5),
                           ("no estimator", base * (1.1 if seed else 0.95))):  # fmt: skip
            rows.append({"experiment": "features", "value": None, "label": label, "seed": seed, "rss": rss})
    claim = next(c for c in evaluate_claims(rows) if c.key == "features")
    assert claim.numbers["no integrator"]["verdict"] == REPRODUCED
    assert claim.numbers["no estimator"]["verdict"] == INCONCLUSIVE
    assert claim.verdict == "partly"


def test_realtime_reproduce_without_a_testbed_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    import npcs.testbed.run  # noqa: F401  (imported before the patch, so it keeps the real check)
    from npcs.cli import main
    from npcs.testbed import linux

    def unavailable() -> None:
        raise linux.TestbedUnavailable("the testbed needs root (network namespaces and TUN devices)")

    monkeypatch.setattr(linux, "check_available", unavailable)
    rc = main(["reproduce", "--quick", "--realtime", "--out", str(tmp_path / "r"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "needs root" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r" / "runs.jsonl").exists()  # refused before running anything


def test_realtime_plan_is_the_papers() -> None:
    from npcs.experiments.paper import RT_FULL, realtime_plan

    specs = realtime_plan(RT_FULL)
    assert {s.runner for s in specs} == {"testbed"}
    delays = sorted({s.config.testbed.forward.delay.base_s for s in specs if s.experiment == "rt-delay"})
    assert delays == [0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2]
    loss = sorted({s.config.testbed.feedback.loss.rate for s in specs if s.experiment == "rt-loss"})
    assert loss[0] == 0.0 and loss[-1] == 0.25
    base = next(s for s in specs if s.experiment == "rt-margin" and s.value == 16).config
    assert (
        base.testbed.capacity_bps,
        base.testbed.forward.delay.base_s,
        base.testbed.forward.delay.kind,
    ) == (25e6, 0.125, "constant")
    # an offline run and a testbed run of the same config are different runs
    offline = RunSpec("x", "p", 0, 0, base)
    assert offline.id != next(s for s in specs if s.config == base).id


@pytest.mark.root(cross=True)
def test_realtime_runs_go_through_the_store(tmp_path: Path) -> None:
    from npcs.experiments.paper import RealtimeScale, realtime_plan
    from npcs.report.cli import _run_realtime
    from npcs.testbed.topology import Testbed

    specs = realtime_plan(RealtimeScale(10.0, (0.05,), (), ()), overrides=["testbed.cross.load=0.1"])
    store = ResultStore(tmp_path)
    s = _run_realtime(specs, store, progress=False)
    assert (s.ran, s.failed) == (1, 0), (store.get(specs[0].id) or {}).get("error")
    row = store.table(specs)[0]
    assert row["runner"] == "testbed" and row["rss"] is not None
    assert 0.5 < row["rss_ratio"] < 3, row
    assert not Testbed("npcs-tb").is_up()  # brought down again
