"""Bad configs end in one short line and exit status 2, never a traceback (issue 13, item 12)."""

from __future__ import annotations

import os

import pytest

from npcs.cli import main


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ("sim.duration_s=1e9", "1.25e+11 ticks; at most 2147483648"),
        ("sim.duration_s=1e12", "ticks; at most"),
        ("sim.time_step_s=1e-9", "6e+10 ticks"),
        ("sim.time_step_s=1e-300", "ticks; at most"),
        ("controller.q=[1e308,1e308]", "the LQR has no finite solution"),
        ("controller.r=5e-324", "the LQR has no finite solution"),
        ("controller.horizon=true", "controller.horizon: expected a number, not a boolean"),
        ("sim.seed=false", "sim.seed: expected a number, not a boolean"),
        ("controller.q=[true,1]", "controller.q: expected a number, not a boolean"),
        ("network.forward.loss.rate=true", "expected a number, not a boolean"),
    ],
)
def test_bad_values_are_one_line_and_exit_2(override, words, capsys):
    """Before: MemoryError, ValueError or LinAlgError tracebacks; true read as 1."""
    assert main(["simulate", "--set", override]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err, err


def test_booleans_stay_booleans():
    from npcs.config import load_config

    assert load_config(None, ["controller.use_predictor=false"]).controller.use_predictor is False


def _one_line(args: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    return err


def test_a_deeply_nested_file_is_one_line(tmp_path, capsys):
    p = tmp_path / "deep.toml"
    p.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    assert "nested too deeply" in _one_line(["simulate", str(p)], capsys)
    assert "nested too deeply" in _one_line(["simulate", "--set", "a=" + "[" * 5000 + "]" * 5000], capsys)


def test_a_huge_delay_trace_is_refused_before_it_is_read(tmp_path, capsys):
    """Before: a 2 GB trace was read whole (4 GB of memory, half a minute), then a csv error."""
    trace = tmp_path / "big.csv"
    with trace.open("wb") as fh:
        fh.write(b"0,0.1\n")
        fh.truncate(2 * 2**30)  # sparse: no disk used
    cfg = tmp_path / "c.toml"
    cfg.write_text('[network.forward.delay]\nkind = "trace"\npath = "big.csv"\n')
    err = _one_line(["simulate", str(cfg)], capsys)
    assert "2048 MiB; at most 256 MiB" in err
    os.unlink(trace)


def test_a_huge_value_is_cut_in_the_message(tmp_path, capsys):
    """Before: a 200,000-item array was printed whole, a 1.4 MB error line."""
    p = tmp_path / "c.toml"
    p.write_text("[plant]\ninitial_state = [" + ",".join(["1.0"] * 200_000) + "]\n")
    err = _one_line(["simulate", str(p)], capsys)
    assert len(err) < 400 and "characters)" in err and "plant.initial_state" in err
    # a list of any length is read as weights (an lti plant's); the axis's check names the key
    p.write_text("[controller]\nq = [" + ",".join(["1.0"] * 200_000) + "]\n")
    err = _one_line(["simulate", str(p)], capsys)
    assert len(err) < 400 and "controller.q" in err
