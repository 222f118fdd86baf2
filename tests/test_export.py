"""``npcs export --mcap``: a run as a ROS 2 bag, read back with rosbags."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags is not installed (pip install 'npcs[ros]')")
from rosbags.highlevel import AnyReader

from npcs.config import load_config
from npcs.export import TOPICS, UR_JOINT_NAMES, export_mcap
from npcs.result import read_trace, write_run
from npcs.sim.offline import simulate


def _read_back(bag: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([bag]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        for conn, ts, raw in reader.messages():
            out.setdefault(conn.topic, []).append((ts, reader.deserialize(raw, conn.msgtype)))
    return out


def _run(tmp_path: Path, *overrides: str) -> Path:
    run = tmp_path / "run"
    write_run(simulate(load_config(None, ["sim.duration_s=6", "sim.eval_start_s=1", *overrides])), run)
    return run


def _pose(m: object) -> np.ndarray:
    p = m.pose.position  # type: ignore[attr-defined]
    return np.array([p.x, p.y, p.z])


def test_axis_run_round_trips(tmp_path: Path) -> None:
    run = _run(tmp_path)
    bag = export_mcap(run)
    assert (bag / "metadata.yaml").is_file() and len(list(bag.glob("*.mcap"))) == 1
    assert "storage_identifier: mcap" in (bag / "metadata.yaml").read_text()
    trace = read_trace(run / "trace.parquet")
    msgs = _read_back(bag)
    n = len(trace["t"])
    assert all(len(v) == n for v in msgs.values())
    stamps = np.array([ts for ts, _ in msgs["/npcs/joint_states"]])
    np.testing.assert_array_equal(stamps, np.round(trace["t"] * 1e9).astype(np.int64))
    js = [m for _, m in msgs["/npcs/joint_states"]]
    assert js[0].name == ["axis"]  # type: ignore[attr-defined]
    np.testing.assert_array_equal([m.position[0] for m in js], trace["x1"])  # type: ignore[attr-defined]
    np.testing.assert_array_equal([m.velocity[0] for m in js], trace["x2"])  # type: ignore[attr-defined]
    for topic, col in (
        ("/npcs/tcp_pose", "x1"),
        ("/npcs/ideal_pose", "x1_ideal"),
        ("/npcs/reference_pose", "r"),
    ):
        poses = np.array([_pose(m) for _, m in msgs[topic]])
        np.testing.assert_array_equal(poses[:, 0], trace[col])
        assert not poses[:, 1:].any()
        assert msgs[topic][0][1].header.frame_id == "base"  # type: ignore[attr-defined]


def test_arm_run_round_trips_with_joints_that_reach_the_tcp(tmp_path: Path) -> None:
    pytest.importorskip("mujoco", reason="the arm needs MuJoCo")
    from npcs.plants.ur5_model import TOOL_DOWN, forward_kinematics, geometric_jacobian, ur_model

    run = _run(tmp_path, "plant.kind=ur5", "plant.ur.model=ur10e")
    bag = export_mcap(run)
    trace = read_trace(run / "trace.parquet")
    msgs = _read_back(bag)
    tcp = np.stack([trace[f"x1_{a}"] for a in "xyz"], axis=1)
    ref = np.stack([trace[f"r_{a}"] for a in "xyz"], axis=1)
    np.testing.assert_array_equal([_pose(m) for _, m in msgs["/npcs/tcp_pose"]], tcp)
    np.testing.assert_array_equal([_pose(m) for _, m in msgs["/npcs/reference_pose"]], ref)
    model = ur_model("ur10e")
    js = [m for _, m in msgs["/npcs/joint_states"]]
    assert js[0].name == list(UR_JOINT_NAMES)  # type: ignore[attr-defined]
    vel = np.stack([trace[f"x2_{a}"] for a in "xyz"], axis=1)
    for k in range(0, len(js), 37):
        q, qd = js[k].position, js[k].velocity  # type: ignore[attr-defined]
        t = forward_kinematics(q, model)
        np.testing.assert_allclose(t[:3, 3], tcp[k], atol=1e-9)  # the model's joints reach the traced TCP
        np.testing.assert_allclose(t[:3, :3], TOOL_DOWN, atol=1e-9)
        np.testing.assert_allclose((geometric_jacobian(q, model) @ qd)[:3], vel[k], atol=1e-9)
    # the orientation is the held one, tool down
    o = msgs["/npcs/tcp_pose"][0][1].pose.orientation  # type: ignore[attr-defined]
    from scipy.spatial.transform import Rotation

    np.testing.assert_allclose(Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix(), TOOL_DOWN, atol=1e-12)


def test_cli_export_and_its_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from npcs.cli import main

    run = _run(tmp_path)
    p = subprocess.run(
        [sys.executable, "-m", "npcs.cli", "export", "--mcap", str(run), "--out", str(tmp_path / "b")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "wrote" in p.stdout and (tmp_path / "b" / "metadata.yaml").is_file()
    assert main(["export", "--mcap", str(run), "--out", str(tmp_path / "b")]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["export", "--mcap", str(run), "--out", str(tmp_path / "b"), "--force"]) == 0
    assert main(["export", "--mcap", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not a run directory" in err and "Traceback" not in err


def test_an_lti_run_is_refused_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A linear plant's rows are not joints or a TCP: one line saying where its data is."""
    from npcs.cli import main

    run = _run(tmp_path, "plant.kind=lti")
    assert main(["export", "--mcap", str(run)]) == 2
    err = capsys.readouterr().err
    assert "plant.kind 'lti'" in err and "trace.parquet" in err and len(err.strip().splitlines()) == 1
    assert not (run / "bag").exists()
