"""Pictures of the arm: its 3-D paths, an offscreen rendering, a short animation.

``plot_paths_3d`` draws the actual, ideal and reference TCP paths of a run's trace with
matplotlib. ``render_arm`` and ``animate_arm`` render the MuJoCo arm offscreen following the
trace's path (the joint angles are solved back from the traced TCP positions, the orientation
held as on the plant); with no OpenGL backend they fall back to a matplotlib drawing of the
kinematic chain. The OpenGL context is made here (EGL, then OSMesa, or what ``MUJOCO_GL``
names), so rendering works headless even after MuJoCo was imported for simulation.

A trace is the dict of per-tick arrays of :func:`npcs.simulate` (columns ``t``, ``x1_x``,
``x1_ideal_x``, ``r_x`` and so on); a config stands for its reference path and start pose.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..config import Config
from ..plants.ur5_model import arm_joint_path

__all__ = [
    "plot_paths_3d",
    "render_arm",
    "render_scene",
    "solved_scene",
    "animate_arm",
    "arm_joint_path",
    "gl_context",
]

FloatArray = NDArray[np.float64]
Source = Config | dict[str, FloatArray]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _xyz(trace: dict[str, FloatArray], name: str) -> FloatArray:
    return np.stack([np.asarray(trace[f"{name}_{a}"], dtype=float) for a in "xyz"], axis=1)


def _has_arm_trace(trace: dict[str, FloatArray]) -> bool:
    return all(f"x1_{a}" in trace for a in "xyz")


def _reference_path(cfg: Config, n: int = 241) -> FloatArray:
    from ..reference import make_reference

    f = cfg.reference.frequency_hz
    t = np.linspace(0.0, 1.0 / f if f > 0 else 1.0, n)
    return make_reference(cfg).at(t)[:, :, 0].T


def plot_paths_3d(
    trace: dict[str, FloatArray],
    path_png: str | Path,
    *,
    start_s: float = 0.0,
    title: str | None = None,
) -> Path:
    """The TCP paths of an arm run in 3-D: actual, ideal and reference, with their x-y-z views.

    Parameters
    ----------
    trace : dict of ndarray
        A 3-axis trace (``x1_x`` ... ``r_z``) [m].
    path_png : path
        Where the PNG goes.
    start_s : float
        Draw from this time on [s].
    """
    if not _has_arm_trace(trace):
        raise ValueError("plot_paths_3d needs a 3-axis trace (plant.kind 'ur5')")
    plt = _plt()
    sel = np.asarray(trace["t"]) >= start_s
    x, xi, r = (_xyz(trace, n)[sel] for n in ("x1", "x1_ideal", "r"))
    fig = plt.figure(figsize=(10.5, 4.6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    styles = (
        (xi, "ideal (local, no delay)", {"color": "tab:green", "lw": 1.0, "alpha": 0.85}),
        (x, "actual (networked)", {"color": "tab:blue", "lw": 1.0, "alpha": 0.85}),
        (r, "reference", {"color": "black", "lw": 1.6, "ls": "--", "zorder": 5}),
    )
    for p, label, kw in styles:
        ax.plot(p[:, 0], p[:, 1], p[:, 2], label=label, **kw)
    ax.scatter(*x[0], color="tab:blue", s=12)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    span = np.ptp(np.vstack([x, xi, r]), axis=0).max() / 2 + 0.01
    mid = np.vstack([x, xi, r]).mean(axis=0)
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), mid, strict=True):
        setter(c - span, c + span)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("TCP paths, base frame")
    t = np.asarray(trace["t"])[sel]
    err = np.linalg.norm(x - xi, axis=1)
    ref_err = np.linalg.norm(x - r, axis=1)
    ax2 = fig.add_subplot(1, 2, 2)
    ax2.plot(t, err * 1e3, color="tab:blue", lw=0.9, label="|actual - ideal|")
    ax2.plot(t, np.linalg.norm(xi - r, axis=1) * 1e3, color="tab:green", lw=0.8, label="|ideal - reference|")
    ax2.plot(t, ref_err * 1e3, color="tab:red", lw=0.6, alpha=0.7, label="|actual - reference|")
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("3-D distance [mm]")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    ax2.set_title("Tracking error in 3-D")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(path_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# --------------------------------------------------------------------------- the arm


def _scene_of(
    source: Source, at_s: float | None, tail_s: float | None = None
) -> tuple[Config | None, FloatArray, FloatArray, FloatArray]:
    """(config, path to draw (n, 3), reference path (m, 3), TCP position of the pose (3,)).

    ``tail_s``: draw only the last ``tail_s`` seconds of the paths before the pose."""
    if isinstance(source, Config):
        ref = _reference_path(source)
        return source, ref, ref, ref[0]
    if not _has_arm_trace(source):
        raise ValueError("render_arm needs a 3-axis trace (plant.kind 'ur5') or a config")
    t = np.asarray(source["t"])
    k = len(t) - 1 if at_s is None else int(np.clip(np.searchsorted(t, at_s), 0, len(t) - 1))
    k0 = 0 if tail_s is None else int(np.searchsorted(t, t[k] - tail_s))
    x = _xyz(source, "x1")
    return None, x[k0 : k + 1], _xyz(source, "r")[k0 : k + 1], x[k]


_GL_FAILED: list[str] = []
"""Set once no OpenGL context could be made: the backends are not tried again in this process."""


def gl_context(width: int, height: int) -> tuple[Any, str]:
    """An offscreen OpenGL context, made current, and its backend's name.

    The backend ``MUJOCO_GL`` names, or else EGL, then OSMesa (then GLFW when there is a
    display). MuJoCo's ``Renderer`` fixes its backend when MuJoCo is first imported; making
    the context here lets a process that has simulated already still render headless.

    Raises
    ------
    RuntimeError
        When no backend works (the reasons joined).
    """
    if _GL_FAILED:
        raise RuntimeError(f"no OpenGL context: {_GL_FAILED[0]}")
    env = os.environ.get("MUJOCO_GL", "").strip().lower()
    order = [env] if env else ["egl", "osmesa", *(["glfw"] if os.environ.get("DISPLAY") else [])]
    errors = []
    for name in order:
        try:
            if name == "egl":
                from mujoco.egl import GLContext
            elif name == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                from mujoco.glfw import GLContext
            ctx = GLContext(width, height)
            ctx.make_current()
        except Exception as err:
            errors.append(f"{name}: {type(err).__name__}: {err}")
            continue
        return ctx, name
    _GL_FAILED.append("; ".join(errors) or "no backend")
    raise RuntimeError(f"no OpenGL context: {_GL_FAILED[0]}")


class _MujocoView:
    """An offscreen MuJoCo view of the arm with path polylines drawn into the scene."""

    def __init__(self, width: int, height: int) -> None:
        import mujoco

        from ..plants.ur5_model import ur5_mjcf

        self.mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_string(ur5_mjcf())
        off = self.model.vis.global_
        if width > off.offwidth or height > off.offheight:
            raise ValueError(f"image larger than {off.offwidth} x {off.offheight}")
        # the offscreen buffers no larger than the picture (the same pixels, less memory)
        off.offwidth, off.offheight = width, height
        self.data = mujoco.MjData(self.model)
        self.width, self.height = width, height
        self.ctx, self.backend = gl_context(width, height)
        self.scene = mujoco.MjvScene(self.model, maxgeom=4000)
        self.con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.option = mujoco.MjvOption()
        self.perturb = mujoco.MjvPerturb()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE

    def aim(self, lookat: FloatArray) -> None:
        cam = self.camera
        cam.lookat[:] = lookat
        cam.distance = 1.6
        cam.azimuth = 120.0
        cam.elevation = -25.0

    def frame(
        self, q: FloatArray, lines: list[tuple[FloatArray, tuple[float, float, float, float]]]
    ) -> NDArray[np.uint8]:
        mj = self.mujoco
        self.data.qpos[:] = q
        mj.mj_forward(self.model, self.data)
        scene = self.scene
        mj.mjv_updateScene(
            self.model, self.data, self.option, self.perturb, self.camera, mj.mjtCatBit.mjCAT_ALL, scene
        )
        for pts, rgba in lines:
            step = max(1, -(-len(pts) // MAX_SEGMENTS))  # rounded up: at most MAX_SEGMENTS
            pts = np.vstack([pts[::step], pts[-1:]])
            for a, b in itertools.pairwise(pts):
                if scene.ngeom >= scene.maxgeom:
                    break
                g = scene.geoms[scene.ngeom]
                mj.mjv_initGeom(
                    g, mj.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.zeros(9), np.asarray(rgba)
                )
                mj.mjv_connector(g, mj.mjtGeom.mjGEOM_CAPSULE, 0.004, a, b)
                scene.ngeom += 1
        viewport = mj.MjrRect(0, 0, self.width, self.height)
        self.ctx.make_current()
        mj.mjr_render(viewport, scene, self.con)
        rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mj.mjr_readPixels(rgb, None, viewport, self.con)
        return np.ascontiguousarray(rgb[::-1])

    def close(self) -> None:
        self.con.free()
        self.ctx.free()


MAX_SEGMENTS = 400
"""A drawn path has at most this many segments (each one capsule in the scene)."""
_REF_RGBA = (0.35, 0.35, 0.35, 0.55)
_PATH_RGBA = (0.10, 0.40, 0.85, 1.0)
_LOOKAT = np.array([-0.3, -0.05, 0.3])
"""Camera target [m]: between the base and the default path."""


def _with_legend(
    img: NDArray[Any], entries: list[tuple[str, tuple[float, float, float, float]]]
) -> NDArray[Any]:
    """The rendering with a legend box in its upper left corner: a line of each colour and its name."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(np.asarray(img, dtype=np.uint8)).convert("RGB")
    draw = ImageDraw.Draw(im)
    scale = max(1, im.width // 480)
    line_h = 14 * scale
    box_w = 170 * scale
    draw.rectangle(
        (8, 8, 8 + box_w, 8 + line_h * len(entries) + 8), fill=(255, 255, 255), outline=(90, 90, 90)
    )
    for i, (label, rgba) in enumerate(entries):
        y = 8 + 4 + i * line_h + line_h // 2
        colour = tuple(int(255 * c) for c in rgba[:3])
        draw.line((16, y, 16 + 24 * scale, y), fill=colour, width=3 * scale)
        draw.text((24 + 26 * scale, y - 5 * scale), label, fill=(20, 20, 20), font_size=11 * scale)
    return np.asarray(im)


def _save_png(img: NDArray[Any], path: Path) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(path)


def _chain_figure(q: FloatArray, path: FloatArray, ref: FloatArray, title: str, size: tuple[int, int]) -> Any:
    """Fallback: the kinematic chain (DH frame origins) and the paths, drawn with matplotlib."""
    from ..plants.ur5_model import link_frames

    plt = _plt()
    dpi = 100
    fig = plt.figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    ax = fig.add_subplot(projection="3d")
    joints = link_frames(q)[:, :3, 3]
    ax.plot(*joints.T, "-o", color="0.25", lw=4, ms=6, label="arm (DH frames)")
    ax.plot(*ref.T, "--", color="0.5", lw=1, label="reference")
    ax.plot(*path.T, color="tab:blue", lw=1.2, label="TCP path")
    ax.set_xlim(-0.9, 0.3)
    ax.set_ylim(-0.6, 0.6)
    ax.set_zlim(0.0, 1.0)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.view_init(elev=25, azim=-60)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def _chain_image(
    q: FloatArray, path: FloatArray, ref: FloatArray, size: tuple[int, int]
) -> NDArray[np.uint8]:
    plt = _plt()
    fig = _chain_figure(q, path, ref, "UR5 following the path", size)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    plt.close(fig)
    return img


def render_arm(
    source: Source,
    path_png: str | Path,
    *,
    at_s: float | None = None,
    tail_s: float | None = None,
    width: int = 960,
    height: int = 720,
    backend: Literal["auto", "mujoco", "matplotlib"] = "auto",
) -> str:
    """A picture of the arm following its path: the arm at ``at_s`` and the TCP path up to it.

    Parameters
    ----------
    source : Config or trace dict
        A run's 3-axis trace, or a config (its reference path and start pose).
    path_png : path
    at_s : float, optional
        Time of the pose [s]; the trace's last tick by default.
    tail_s : float, optional
        Draw only the paths' last ``tail_s`` seconds before the pose (one turn, say); all of
        them by default.
    backend : {'auto', 'mujoco', 'matplotlib'}
        'auto' renders with MuJoCo offscreen and falls back to matplotlib when no OpenGL
        context can be made.

    Returns
    -------
    str
        The backend used: 'mujoco:<gl>' or 'matplotlib'.
    """
    q, path, ref = solved_scene(source, at_s, tail_s)
    return render_scene(q, path, ref, Path(path_png), width, height, backend)


def solved_scene(
    source: Source, at_s: float | None = None, tail_s: float | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """What :func:`render_arm` draws: the joint angles of the pose [rad], the TCP path and
    the reference path (shape (n, 3) [m])."""
    cfg, path, ref, p = _scene_of(source, at_s, tail_s)
    return arm_joint_path(p[None, :], cfg)[0], path, ref


def render_scene(
    q: FloatArray,
    path: FloatArray,
    ref: FloatArray,
    out: Path,
    width: int,
    height: int,
    backend: Literal["auto", "mujoco", "matplotlib"] = "auto",
    style: Callable[[], Any] | None = None,
) -> str:
    """:func:`render_arm` of a solved scene: the arm at joint angles ``q`` [rad], the TCP
    path ``path`` and the reference ``ref`` (shape (n, 3) [m]) into the PNG ``out``;
    ``style`` is called before the matplotlib fallback draws (to set its style)."""
    if backend != "matplotlib":
        try:
            view = _MujocoView(width, height)
        except Exception:
            if backend == "mujoco":
                raise
        else:
            try:
                view.aim(_LOOKAT)
                img = view.frame(q, [(ref, _REF_RGBA), (path, _PATH_RGBA)])
            finally:
                view.close()
            _save_png(_with_legend(img, [("actual TCP path", _PATH_RGBA), ("reference", _REF_RGBA)]), out)
            return f"mujoco:{view.backend}"
    if style is not None:
        style()
    _save_png(_chain_image(q, path, ref, (width, height)), out)
    return "matplotlib"


def animate_arm(
    trace: dict[str, FloatArray],
    path_gif: str | Path,
    *,
    start_s: float = 0.0,
    duration_s: float = 4.0,
    fps: int = 10,
    width: int = 400,
    height: int = 300,
) -> int:
    """A short GIF of the arm following the trace's path, rendered offscreen with MuJoCo
    (matplotlib frames of the kinematic chain when no OpenGL context can be made).

    Returns
    -------
    int
        Number of frames written.
    """
    from PIL import Image

    t = np.asarray(trace["t"])
    times = start_s + np.arange(int(duration_s * fps)) / fps
    times = times[times <= t[-1]]
    if not _has_arm_trace(trace) or times.size == 0:
        raise ValueError("animate_arm needs a 3-axis trace covering the requested span")
    x, ref = _xyz(trace, "x1"), _xyz(trace, "r")
    ks = np.clip(np.searchsorted(t, times), 0, len(t) - 1)
    qs = arm_joint_path(x[ks])
    k0 = int(np.searchsorted(t, start_s))
    images: list[NDArray[np.uint8]] = []
    try:
        view = _MujocoView(width, height)
    except Exception:
        images = [_chain_image(q, x[k0 : k + 1], ref, (width, height)) for k, q in zip(ks, qs, strict=True)]
    else:
        try:
            view.aim(_LOOKAT)
            images = [
                view.frame(q, [(ref, _REF_RGBA), (x[k0 : k + 1], _PATH_RGBA)])
                for k, q in zip(ks, qs, strict=True)
            ]
        finally:
            view.close()
    frames = [Image.fromarray(np.asarray(img, dtype=np.uint8)) for img in images]
    out = Path(path_gif)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=round(1000 / fps), loop=0)
    return len(frames)
