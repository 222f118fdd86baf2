"""The command line as a newcomer meets it: suggestions, refusals, pipes, words, paths."""

from __future__ import annotations

import importlib
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from npcs.cli import main
from npcs.clikit import print_summary as _print_summary
from npcs.config import ConfigError, config_to_toml, did_you_mean, load_config

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "npcs.cli", *args], capture_output=True, text=True, timeout=120, **kw
    )


# ------------------------------------------------------------------ pandas and the README query


def test_pandas_is_a_dependency_not_an_extra() -> None:
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(re.match(r"pandas\b", d) for d in deps), deps
    importlib.import_module("pandas")


def test_readme_pandas_query_reads_a_sweep(tmp_path: Path) -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    query = next(b for b in blocks if "read_parquet" in b)
    store = tmp_path / "margin-loss"
    p = _run(
        "sweep", "--grid", "controller.delay_margin=2,8", "--grid", "network.forward.loss.rate=0,0.2",
        "--set", "network.forward.loss.kind=bernoulli", "--set", "sim.duration_s=6",
        "--seeds", "1", "--jobs", "1", "--no-progress", "--out", str(store),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert f"report: {store / 'report.html'}" in p.stdout
    q = subprocess.run(
        [sys.executable, "-c", query.replace("runs/margin-loss", str(store))],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert q.returncode == 0, q.stderr
    import pyarrow.parquet as pq

    rows = pq.read_table(store / "results.parquet").to_pylist()
    assert len(rows) == 4
    for r in rows:  # one seed per point: the median is the run's own value
        assert f"{r['rss']:.6f}"[:6] in q.stdout
    assert "controller_bytes_per_s" in q.stdout


# ------------------------------------------------------------------ unknown keys


@pytest.mark.parametrize(
    ("override", "suggestion"),
    [
        ("controller.delay_margn=8", "controller.delay_margin"),
        ("sim.delay_margin=8", "controller.delay_margin"),
        ("delay_margin=8", "controller.delay_margin"),
        ("controler.horizon=3", "controller"),
        ("network.fwd.loss.kind=bernoulli", "network.forward"),
        ("network.forward.los.rate=0.1", "network.forward.loss"),
    ],
)
def test_unknown_key_suggests_the_nearest(override: str, suggestion: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(None, [override])
    assert f"(did you mean {suggestion}?)" in str(err.value)
    assert override.startswith(str(err.value).split(":")[0])  # the unknown part, as typed


def test_no_suggestion_for_a_far_name() -> None:
    with pytest.raises(ConfigError) as err:
        load_config(None, ["controller.zzzzqqq=1"])
    assert str(err.value) == "controller.zzzzqqq: unknown key"
    assert did_you_mean(("zzzzqqq",)) is None


def test_unknown_table_in_a_file_names_the_file(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text("[controler]\nhorizon = 10\n")
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert str(err.value) == f"{f}: controler: unknown table (did you mean controller?)"
    # a bad value in the file names the file too; one from --set does not
    f.write_text("[controller]\nhorizon = 0\n")
    with pytest.raises(ConfigError, match=re.escape(f"{f}: controller.horizon:")):
        load_config(f)
    with pytest.raises(ConfigError) as err:
        load_config(f, ["controller.horizon=-3"])
    assert str(err.value).startswith("controller.horizon:")


# ------------------------------------------------------------------ keys that would change nothing


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["network.forward.loss.rate=0.25"], "network.forward.loss.rate"),
        (["network.feedback.loss.mean_burst=8"], "network.feedback.loss.mean_burst"),
        (["network.feedback.loss.seed=3"], "network.feedback.loss.seed"),
        (
            ["network.forward.loss.kind=bernoulli", "network.forward.loss.mean_burst=8"],
            "network.forward.loss.mean_burst",
        ),
        (["testbed.forward.loss.rate=0.1"], "testbed.forward.loss.rate"),
    ],
)
def test_loss_keys_without_their_kind_are_refused(overrides: list[str], key: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(None, overrides)
    assert str(err.value).startswith(f"{key}: set to ")
    assert "does not use it" in str(err.value)


def test_loss_keys_with_their_kind_load_and_round_trip(tmp_path: Path) -> None:
    cfg = load_config(
        None,
        [
            "network.forward.loss.kind=gilbert", "network.forward.loss.rate=0.2",
            "network.forward.loss.mean_burst=3", "network.feedback.loss.kind=bernoulli",
            "network.feedback.loss.rate=0.1",
        ],
    )  # fmt: skip
    assert cfg.network.forward.loss.mean_burst == 3.0
    f = tmp_path / "resolved.toml"
    f.write_text(config_to_toml(cfg))
    assert load_config(f) == cfg


def test_cli_refuses_the_rate_with_exit_2() -> None:
    p = _run("simulate", "--set", "network.forward.loss.rate=0.25")
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.startswith("npcs simulate: error: network.forward.loss.rate: set to 0.25")
    assert len(p.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------ --duration, --out, pipes


def test_simulate_duration_option(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--duration", "7", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["sim_time_s"] == pytest.approx(7.0)


def test_a_number_as_config_hints_at_duration(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    p = _run("simulate", "10")
    assert p.returncode == 2
    assert (
        p.stderr.strip() == "npcs simulate: error: config file not found: 10 (for a 10 s run: --duration 10)"
    )


@pytest.mark.parametrize("command", ["simulate", "reproduce", "sweep"])
def test_unwritable_out_is_refused_before_running(command: str) -> None:
    args = [command, "--out", "/proc/npcs-x"]
    if command == "sweep":
        args += ["--grid", "controller.delay_margin=1,2"]
    t0 = time.monotonic()
    p = _run(*args)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.startswith(f"npcs {command}: error: --out /proc/npcs-x: cannot write there: ")
    assert len(p.stderr.strip().splitlines()) == 1
    assert time.monotonic() - t0 < 30  # refused up front, not after the runs


def test_closed_pipe_exits_quietly() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "npcs.cli", "simulate", "--duration", "6"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # `| head -0`: the reader has gone before the first line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 128 + 13
    assert err == ""


def test_head_of_the_summary() -> None:
    p = subprocess.run(
        f"{sys.executable} -m npcs.cli simulate --duration 6 | head -1; exit ${{PIPESTATUS[0]}}",
        shell=True, executable="/bin/bash", capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.stdout.startswith("RSS") and p.stdout.count("\n") == 1
    assert p.stderr == "" and p.returncode in (0, 141)


# ------------------------------------------------------------------ words, not dicts


def test_one_ended_counts_in_words(capsys: pytest.CaptureFixture[str]) -> None:
    _print_summary(
        {
            "state_packets_sent": 750, "state_packets_delivered": None,
            "control_packets_sent": None, "control_packets_delivered": 749,
        }
    )  # fmt: skip
    out = capsys.readouterr().out
    assert "750 sent (the receiver counts the deliveries)" in out
    assert "749 received (the sender counts what it sent)" in out
    assert "n/a/" not in out and "/n/a" not in out


def test_controller_summary_in_words() -> None:
    from npcs.network.auth import REJECT_REASONS
    from npcs.realtime.cli import format_controller_summary

    summary = {
        "state_packets_valid": 740, "control_packets_sent": 738, "control_bytes": 150_000,
        "send_errors": 0, "compute_time_p50_s": 2e-4, "compute_time_p99_s": 5e-4,
        "compute_time_max_s": 1e-3, "sessions": 1, "old_states": 2, "horizon_overruns": 0,
        "log_overflow": 0, "packets_rejected": {r: 0 for r in REJECT_REASONS} | {"auth": 3},
    }  # fmt: skip
    text = format_controller_summary(summary)
    assert "{" not in text and "None" not in text
    assert "740 valid received" in text and "738 sent, 150000 bytes" in text
    assert "0.200 / 0.500 / 1.000 ms" in text
    assert re.search(r"rejected\s+auth 3$", text, flags=re.M)


def test_standalone_nodes_print_words(tmp_path: Path) -> None:
    from npcs.realtime.udp import open_socket

    with open_socket("127.0.0.1:0") as s1, open_socket("127.0.0.1:0") as s2:
        plant_port, ctl_port = s1.getsockname()[1], s2.getsockname()[1]
    ctl = subprocess.Popen(
        [sys.executable, "-m", "npcs.cli", "controller", "--listen", f"127.0.0.1:{ctl_port}", "--insecure"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        time.sleep(1.0)
        plant = _run(
            "plant", "--listen", f"127.0.0.1:{plant_port}", "--controller", f"127.0.0.1:{ctl_port}",
            "--insecure", "--duration", "6", "--set", "sim.eval_start_s=1",
        )  # fmt: skip
    finally:
        ctl.send_signal(2)
        out, _ = ctl.communicate(timeout=30)
    assert plant.returncode == 0, plant.stderr
    assert re.search(r"state packets\s+750 sent \(the receiver counts", plant.stdout)
    assert re.search(r"control packets\s+\d+ received", plant.stdout)
    assert "n/a/" not in plant.stdout
    assert "{" not in out and re.search(r"state packets\s+\d+ valid received", out), out


# ------------------------------------------------------------------ report paths, claims


def test_claims_summary_ends_at_a_word_with_an_ellipsis(capsys: pytest.CaptureFixture[str]) -> None:
    from npcs.report.cli import _print_claims

    long = "RSS grows with delay " + "steadily and then steeply at the high end " * 5
    claims = [SimpleNamespace(key="delay", verdict="reproduced", evidence=long)]
    _print_claims(claims)
    line = capsys.readouterr().out.rstrip("\n")
    evidence = line.split("reproduced", 1)[1].strip()
    assert evidence.endswith(" …") and len(evidence) <= 110
    assert long.startswith(evidence[:-2]) and long[len(evidence) - 2] == " "


def test_plot_prints_where_the_report_is(tmp_path: Path) -> None:
    store = tmp_path / "s"
    p = _run(
        "sweep", "--grid", "controller.delay_margin=1,4", "--set", "sim.duration_s=6",
        "--seeds", "1", "--jobs", "1", "--no-progress", "--out", str(store),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    again = _run("plot", str(store))
    assert again.returncode == 0, again.stderr
    assert f"report: {store / 'report.html'}" in again.stdout
    assert (store / "report.html").is_file()


# ------------------------------------------------------------------ runs/ is ignored


def test_readme_output_directories_are_gitignored() -> None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    outs = sorted(set(re.findall(r"--out ((?:runs|results)/[\w./-]+)", readme)) | {"results/report.html"})
    assert any(o.startswith("runs/") for o in outs)
    p = subprocess.run(["git", "-C", str(ROOT), "check-ignore", *outs], capture_output=True, text=True)
    assert sorted(p.stdout.split()) == outs
