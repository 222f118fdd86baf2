"""Pictures of the arm: 3-D paths, offscreen rendering (or its fallback), animation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco", reason="the UR arm needs MuJoCo (the [robot] extra)")
from PIL import Image

from npcs.config import load_config
from npcs.plants.ur5_model import forward_kinematics
from npcs.report import robot
from npcs.report.robot import animate_arm, arm_joint_path, plot_paths_3d, render_arm
from npcs.sim.offline import simulate


@pytest.fixture(scope="module")
def arm_trace() -> dict[str, np.ndarray]:
    return simulate(load_config(None, ["plant.kind=ur5", "sim.duration_s=4", "sim.eval_start_s=1"])).trace


def _image(path: Path) -> np.ndarray:
    img = np.asarray(Image.open(path).convert("RGB"), dtype=float)
    assert img.std() > 5.0  # not a blank canvas
    return img


def test_paths_figure(arm_trace: dict[str, np.ndarray], tmp_path: Path) -> None:
    out = plot_paths_3d(arm_trace, tmp_path / "paths.png", title="UR5")
    assert out.stat().st_size > 10_000
    _image(out)
    one_axis = simulate(load_config(None, ["sim.duration_s=2", "sim.eval_start_s=1"])).trace
    with pytest.raises(ValueError, match="3-axis"):
        plot_paths_3d(one_axis, tmp_path / "no.png")


def test_joint_path_reproduces_the_traced_tcp(arm_trace: dict[str, np.ndarray]) -> None:
    pts = np.stack([arm_trace[f"x1_{a}"] for a in "xyz"], axis=1)[::50]
    qs = arm_joint_path(pts)
    for p, q in zip(pts, qs, strict=True):
        np.testing.assert_allclose(forward_kinematics(q)[:3, 3], p, atol=1e-9)


def test_render_arm_offscreen_or_fallback(arm_trace: dict[str, np.ndarray], tmp_path: Path) -> None:
    used = render_arm(arm_trace, tmp_path / "arm.png", width=320, height=240)
    assert used.startswith("mujoco:") or used == "matplotlib"
    assert _image(tmp_path / "arm.png").shape == (240, 320, 3)
    # a config stands for its path and start pose; the fallback always works
    assert render_arm(
        load_config(None, ["plant.kind=ur5"]), tmp_path / "chain.png", backend="matplotlib"
    ) == ("matplotlib")
    _image(tmp_path / "chain.png")


def test_without_opengl_the_pictures_fall_back(
    arm_trace: dict[str, np.ndarray], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_gl(width: int, height: int) -> None:
        raise RuntimeError("no OpenGL context: test")

    monkeypatch.setattr(robot, "gl_context", no_gl)
    assert render_arm(arm_trace, tmp_path / "arm.png", width=320, height=240) == "matplotlib"
    assert _image(tmp_path / "arm.png").shape == (240, 320, 3)
    with pytest.raises(RuntimeError, match="OpenGL"):
        render_arm(arm_trace, tmp_path / "arm2.png", backend="mujoco")
    assert (
        animate_arm(
            arm_trace, tmp_path / "arm.gif", start_s=1.0, duration_s=0.2, fps=10, width=160, height=120
        )
        == 2
    )


def test_animation(arm_trace: dict[str, np.ndarray], tmp_path: Path) -> None:
    n = animate_arm(
        arm_trace, tmp_path / "arm.gif", start_s=1.0, duration_s=0.3, fps=10, width=160, height=120
    )
    assert n == 3
    gif = Image.open(tmp_path / "arm.gif")
    assert gif.n_frames == 3 and gif.size == (160, 120)
    with pytest.raises(ValueError, match="span"):
        animate_arm(arm_trace, tmp_path / "none.gif", start_s=100.0)


@pytest.mark.parametrize("points", [401, 626, 1000])
def test_a_rendered_path_has_at_most_max_segments(points: int) -> None:
    """Each path is drawn as at most ``MAX_SEGMENTS`` capsules, its last point kept (626
    points, one turn of the report's path, used to give 625: the render took twice as long)."""
    try:
        view = robot._MujocoView(160, 120)
    except RuntimeError as err:
        pytest.skip(f"no OpenGL context here: {err}")
    try:
        q = np.zeros(view.model.nq)
        view.frame(q, [])
        arm_geoms = view.scene.ngeom
        t = np.linspace(0.0, 2.0 * np.pi, points)
        pts = np.stack([0.3 + 0.1 * np.cos(t), 0.1 * np.sin(t), 0.3 + 0.0 * t], axis=1)
        view.frame(q, [(pts, (0.1, 0.4, 0.85, 1.0))])
        drawn = view.scene.ngeom - arm_geoms
        assert robot.MAX_SEGMENTS // 2 <= drawn <= robot.MAX_SEGMENTS
        # the path still ends at its last point: the last capsule's centre within a step of it
        step = -(-points // robot.MAX_SEGMENTS)
        spacing = float(np.linalg.norm(pts[1] - pts[0]))
        assert np.linalg.norm(view.scene.geoms[arm_geoms + drawn - 1].pos - pts[-1]) <= step * spacing
    finally:
        view.close()
