"""The report's figures drawn in processes of their own, side by side.

Drawing is most of the report's cost, and in the command's own process matplotlib's state and
the offscreen renderer's buffers (a few hundred MB with a software OpenGL) would stay for the
rest of the command. So :func:`draw_figures` draws in fresh interpreters that exit when they
are done (``python -m npcs.report.draw ...``), in two lanes of about equal cost:

* the axis experiments' plots (:func:`~npcs.report.figures.draw_plots`);
* the arm's 3-D paths and the controllers' figures (:func:`~npcs.report.figures.draw_arm`,
  :func:`npcs.report.controllers.draw`), then, once that process has exited, the arm's
  offscreen rendering in a process of its own (the scene solved by the first one).

With one job the lanes run one after the other. The figures are those the same functions
draw in one process (byte for byte), listed in the same order; the command's process never
imports matplotlib or MuJoCo.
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

if TYPE_CHECKING:
    from ..config import Config

__all__ = ["PARTS", "DrawError", "draw_figures", "main"]

PARTS = ("plots", "arm", "controllers")
"""The parts of the figures, in the report's order."""

_RENDER_ENV = {"LP_NUM_THREADS": "0"}
"""Mesa's software renderer (llvmpipe) draws in the calling thread: the same pixels, and a
scene of many path segments takes about half the memory it takes with a rasteriser thread
per core (which, on a 2-core machine, does not make the one frame faster either)."""


class DrawError(RuntimeError):
    """A figure process failed; the message is one line."""


def _child(args: list[str], env_defaults: dict[str, str] | None = None) -> Any:
    """Run ``python -m npcs.report.draw ARGS`` with this process's npcs; its answer (the JSON
    of its last stdout line). ``env_defaults``: environment variables set unless already set."""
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
        raise DrawError(f"npcs report: drawing {' and '.join(args[2].split(','))} failed: {lines[-1]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def draw_figures(out: Path, base: Config, *, jobs: int = 2) -> list[str]:
    """Draw every figure the results in ``out`` allow, in processes of their own, two lanes
    side by side when ``jobs`` >= 2; the file names drawn, in the report's order."""
    from ..config import config_to_toml

    with tempfile.TemporaryDirectory(prefix="npcs-report-") as tmp:
        cfg = Path(tmp) / "base.toml"
        cfg.write_text(config_to_toml(base), encoding="utf-8")

        def plots() -> dict[str, list[str]]:
            return dict(_child(["part", str(out), "plots", str(cfg), tmp]))

        def arm_and_controllers() -> dict[str, list[str]]:
            answer = dict(_child(["part", str(out), "arm,controllers", str(cfg), tmp]))
            for scene, png, width, height in answer.pop("render", []):
                _child(["render", str(out), "arm rendering", scene, png, width, height], _RENDER_ENV)
            return answer

        with ThreadPoolExecutor(max_workers=2 if jobs >= 2 else 1) as pool:
            lanes = [pool.submit(plots), pool.submit(arm_and_controllers)]
            drawn = {k: v for lane in lanes for k, v in lane.result().items()}
    return [name for part in PARTS for name in drawn.get(part, [])]


def _draw_parts(out: Path, parts: list[str], base_path: Path, tmp: Path) -> dict[str, Any]:
    """Draw ``parts`` of the figures; the names each drew, and the renderings left to do."""
    from ..config import load_config
    from ..experiments.claims import margins_of
    from ..experiments.store import read_table
    from ..result import read_trace
    from . import controllers, figures

    rows = read_table(out)

    def load(rid: str) -> dict[str, Any]:
        return read_trace(out / "traces" / f"{rid}.parquet")

    answer: dict[str, Any] = {}
    renders: list[list[str]] = []

    def later(source: Any, path_png: Path, *, tail_s: float | None = None) -> None:
        """render_arm's stand-in: solve the scene here, render it in a process of its own."""
        from .robot import solved_scene

        q, path, ref = solved_scene(source, None, tail_s)
        scene = tmp / f"scene{len(renders)}.npz"
        np.savez(scene, q=q, path=path, ref=ref)
        renders.append([str(scene), str(path_png), "960", "720"])

    for part in parts:
        if part == "plots":
            base = load_config(base_path)
            answer[part] = figures.draw_plots(
                rows, out, load, margins=margins_of(base), forgetting_factor=base.controller.forgetting_factor
            )
        elif part == "arm":
            answer[part] = figures.draw_arm(rows, out, load, render=later)
        elif part == "controllers":
            answer[part] = list(controllers.draw(figures._plt(), rows, out, load))
        else:
            raise ValueError(f"no figures part {part!r} (one of {', '.join(PARTS)})")
    if renders:
        answer["render"] = renders
    return answer


def _render(scene: Path, png: Path, width: int, height: int) -> str:
    from . import figures
    from .robot import render_scene

    with np.load(scene) as s:
        q, path, ref = s["q"], s["path"], s["ref"]
    # the report's style for the matplotlib fallback, as when drawn with the other figures
    return render_scene(q, path, ref, png, width, height, "auto", figures._plt)


def main(argv: list[str] | None = None) -> int:
    """``part OUT PARTS CONFIG TMP``: draw parts (comma-separated), print what they drew;
    ``render OUT WHAT SCENE PNG WIDTH HEIGHT``: render a solved scene, print the backend."""
    args = sys.argv[1:] if argv is None else argv
    answer: Any
    if args[:1] == ["part"] and len(args) == 5:
        answer = _draw_parts(Path(args[1]), args[2].split(","), Path(args[3]), Path(args[4]))
    elif args[:1] == ["render"] and len(args) == 7:
        answer = _render(Path(args[3]), Path(args[4]), int(args[5]), int(args[6]))
    else:
        print(
            "usage: python -m npcs.report.draw part OUT PARTS CONFIG TMP | render OUT WHAT SCENE PNG W H",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(answer))
    return 0


if __name__ == "__main__":
    sys.exit(main())
