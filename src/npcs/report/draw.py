"""The report's figures drawn in processes of their own, side by side.

Drawing is most of the report's cost, and in the command's own process matplotlib's state and
the offscreen renderer's buffers (a few hundred MB with a software OpenGL) would stay for the
rest of the command. So :func:`draw_figures` draws each part of the figures in a fresh
interpreter that exits when it is done (``python -m npcs.report.draw part OUT PART CONFIG``),
at most ``jobs`` at a time: the axis experiments' plots (:func:`~npcs.report.figures.draw_plots`),
the arm's (:func:`~npcs.report.figures.draw_arm`, whose rendering runs in a process of its own
again, ``python -m npcs.report.draw render``) and the controllers'
(:func:`npcs.report.controllers.draw`). The figures are those the same functions draw in one
process, listed in the same order; the command's process never imports matplotlib or MuJoCo.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from ..config import Config

__all__ = ["PARTS", "draw_figures", "render_in_process", "main"]

PARTS = ("plots", "arm", "controllers")
"""The parts of the figures, in the report's order (the most costly first)."""


class DrawError(RuntimeError):
    """A figure process failed; the message is one line."""


def _child(args: list[str], env_defaults: dict[str, str] | None = None) -> str:
    """Run ``python -m npcs.report.draw ARGS`` with this process's npcs; its last stdout line.
    ``env_defaults``: environment variables set unless already set."""
    env = {**(env_defaults or {}), **os.environ}
    here = str(Path(__file__).resolve().parents[2])  # the directory holding the npcs package
    env["PYTHONPATH"] = os.pathsep.join([here, *filter(None, [env.get("PYTHONPATH")])])
    proc = subprocess.run(
        [sys.executable, "-m", "npcs.report.draw", *args],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if proc.returncode != 0:
        lines = proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"]
        what = f"the {args[2]} figures" if args[0] == "part" else "the arm"
        raise DrawError(f"npcs report: drawing {what} failed: {lines[-1]}")
    return proc.stdout.strip().splitlines()[-1]


def draw_figures(out: Path, base: Config, *, jobs: int = 2) -> list[str]:
    """Draw every figure the results in ``out`` allow, each part in a process of its own, at
    most ``jobs`` at once; the file names drawn, in the report's order."""
    from ..config import config_to_toml

    with tempfile.TemporaryDirectory(prefix="npcs-report-") as tmp:
        cfg = Path(tmp) / "base.toml"
        cfg.write_text(config_to_toml(base), encoding="utf-8")
        with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
            parts = list(pool.map(lambda part: _child(["part", str(out), part, str(cfg)]), PARTS))
    drawn: list[str] = []
    for names in parts:
        drawn += json.loads(names)
    return drawn


_RENDER_ENV = {"LP_NUM_THREADS": "0"}
"""Mesa's software renderer (llvmpipe) draws in the calling thread: the same pixels, and a
scene of many path segments takes about half the memory it takes with a rasteriser thread
per core (which, on a 2-core machine, does not make the one frame faster either)."""


def render_in_process(
    q: NDArray[np.float64],
    path: NDArray[np.float64],
    ref: NDArray[np.float64],
    out: Path,
    width: int,
    height: int,
    backend: str,
) -> str:
    """:func:`npcs.report.robot.render_scene` in a fresh process; the backend it used."""
    with tempfile.TemporaryDirectory(prefix="npcs-render-") as tmp:
        scene = Path(tmp) / "scene.npz"
        np.savez(scene, q=q, path=path, ref=ref)
        return _child(["render", str(scene), str(out), str(width), str(height), backend], _RENDER_ENV)


def _draw_part(out: Path, part: str, base_path: Path) -> list[str]:
    from ..config import load_config
    from ..experiments.claims import margins_of
    from ..experiments.store import read_table
    from ..result import read_trace
    from . import controllers, figures

    rows = read_table(out)

    def load(rid: str) -> dict[str, Any]:
        return read_trace(out / "traces" / f"{rid}.parquet")

    if part == "plots":
        base = load_config(base_path)
        return figures.draw_plots(
            rows, out, load, margins=margins_of(base), forgetting_factor=base.controller.forgetting_factor
        )
    if part == "arm":
        return figures.draw_arm(rows, out, load, isolate=True)
    if part == "controllers":
        return list(controllers.draw(figures._plt(), rows, out, load))
    raise ValueError(f"no figures part {part!r} (one of {', '.join(PARTS)})")


def main(argv: list[str] | None = None) -> int:
    """``part OUT PART CONFIG``: draw a part, print the names drawn (JSON);
    ``render SCENE PNG WIDTH HEIGHT BACKEND``: render a scene, print the backend used."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["part"] and len(args) == 4:
        print(json.dumps(_draw_part(Path(args[1]), args[2], Path(args[3]))))
        return 0
    if args[:1] == ["render"] and len(args) == 6:
        from . import figures
        from .robot import render_scene

        with np.load(args[1]) as scene:
            q, path, ref = scene["q"], scene["path"], scene["ref"]
        backend: Any = args[5]
        # the report's style for the matplotlib fallback, as when drawn with the other figures
        print(render_scene(q, path, ref, Path(args[2]), int(args[3]), int(args[4]), backend, figures._plt))
        return 0
    print(
        "usage: python -m npcs.report.draw part OUT PART CONFIG | render SCENE PNG WIDTH HEIGHT BACKEND",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main())
