"""The report's figures, the arm's drawn in processes of their own, beside the others.

The arm's figures are the report's costly part in memory: its offscreen rendering takes a
few hundred MB with a software OpenGL, held by the process for the rest of its life. So
:func:`draw_figures` draws the axis experiments' plots and the controllers' figures in the
command's process while, beside it, a fresh interpreter (``python -m npcs.report.draw part``)
draws the arm's 3-D paths and solves the scene of its rendering, and once that one has exited
another (``... render``) renders it; both exit when done. The two lanes cost about the same,
so on two cores the figures take about half their time in one process. With one job the arm
comes after the others. The figures are those the same functions draw in one process (byte
for byte), listed in the same order; the command's process never imports MuJoCo. The
report's analysis (:func:`analysis_aside`) runs in a third lane, started before the figures.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ..config import Config

__all__ = ["DrawError", "analysis_aside", "draw_figures", "main"]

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
        raise DrawError(f"npcs report: drawing the {args[2]} failed: {lines[-1]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def analysis_aside(base: Config, rows: Sequence[dict[str, Any]], *, full: bool) -> Future[Any]:
    """The report's analysis (:func:`npcs.report.analysis.paper_analysis`) in a process of its
    own (``python -m npcs.report.draw part - analysis TMP``), started now and running beside
    the figures: it needs no figure, and the figures leave a core idle while it would run
    after them. The future's result is what ``paper_analysis`` returns (to the bit when both
    processes run BLAS on one thread, as the command line sets)."""
    from ..config import config_to_toml
    from .analysis import analysis_rows, from_json

    keep = analysis_rows(rows)
    tmp = Path(tempfile.mkdtemp(prefix="npcs-analysis-"))
    (tmp / "base.toml").write_text(config_to_toml(base))
    (tmp / "rows.json").write_text(json.dumps({"rows": keep, "full": full}))

    def run() -> Any:
        try:
            answer = _child(["part", "-", "analysis", str(tmp)])
        finally:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
        return None if answer is None else from_json(answer)

    pool = ThreadPoolExecutor(max_workers=1)
    try:
        return pool.submit(run)
    finally:
        pool.shutdown(wait=False)  # the thread ends with its one task


def _analysis(tmp: Path) -> dict[str, Any] | None:
    from ..config import load_config
    from .analysis import paper_analysis, to_json

    data = json.loads((tmp / "rows.json").read_text())
    res = paper_analysis(load_config(tmp / "base.toml"), data["rows"], full=bool(data["full"]))
    return None if res is None else to_json(res)


def draw_figures(
    rows: Sequence[dict[str, Any]],
    out: Path,
    load_trace: Callable[[str], dict[str, Any]],
    base: Config,
    *,
    jobs: int = 2,
) -> list[str]:
    """Draw every figure ``rows`` allow into ``out``: the axis plots and the controllers'
    figures here, the arm's in processes of their own, side by side when ``jobs`` >= 2; the
    file names drawn, in the report's order."""
    from ..experiments.claims import margins_of
    from . import controllers, figures

    with tempfile.TemporaryDirectory(prefix="npcs-report-") as tmp:

        def arm() -> list[str]:
            # the arm's rows and traces handed over as JSON and .npz: the process drawing them
            # needs neither pyarrow nor pandas
            keep = [r for r in rows if r["experiment"] == "arm" and r.get("has_trace")]
            if not keep:
                return []
            for r in keep:
                np.savez(Path(tmp) / f"trace-{r['run_id']}.npz", **load_trace(r["run_id"]))
            fields = ("experiment", "has_trace", "label", "seed", "run_id")
            (Path(tmp) / "arm.json").write_text(json.dumps([{k: r[k] for k in fields} for r in keep]))
            answer = dict(_child(["part", str(out), "arm", tmp]))
            for scene, png, width, height in answer.pop("render", []):
                _child(["render", str(out), "arm rendering", scene, png, width, height], _RENDER_ENV)
            return list(answer.get("arm", []))

        with ThreadPoolExecutor(max_workers=1) as pool:
            lane = pool.submit(arm) if jobs >= 2 else None
            drawn = figures.draw_plots(
                rows,
                out,
                load_trace,
                margins=margins_of(base),
                forgetting_factor=base.controller.forgetting_factor,
            )
            later = controllers.draw(figures._plt(), rows, out, load_trace)
            drawn += lane.result() if lane is not None else arm()
    return drawn + later


def _draw_arm(out: Path, tmp: Path) -> dict[str, Any]:
    """The arm's 3-D paths from the rows and traces left in ``tmp``; the scenes of its
    renderings, solved, left for a process of their own."""
    from . import figures

    renders: list[list[str]] = []

    def load(rid: str) -> dict[str, Any]:
        with np.load(tmp / f"trace-{rid}.npz") as f:
            return {k: f[k] for k in f.files}

    def later(source: Any, path_png: Path, *, tail_s: float | None = None) -> None:
        """render_arm's stand-in (its default size): solve the scene here, render it elsewhere."""
        from .robot import solved_scene

        q, path, ref = solved_scene(source, None, tail_s)
        scene = tmp / f"scene{len(renders)}.npz"
        np.savez(scene, q=q, path=path, ref=ref)
        renders.append([str(scene), str(path_png), "960", "720"])

    rows = json.loads((tmp / "arm.json").read_text())
    return {"arm": figures.draw_arm(rows, out, load, render=later), "render": renders}


def _render(scene: Path, png: Path, width: int, height: int) -> str:
    from . import figures
    from .robot import render_scene

    with np.load(scene) as s:
        q, path, ref = s["q"], s["path"], s["ref"]
    # the report's style for the matplotlib fallback, as when drawn with the other figures
    return render_scene(q, path, ref, png, width, height, "auto", figures._plt)


def main(argv: list[str] | None = None) -> int:
    """``part OUT arm TMP``: draw the arm's paths, print what it drew and the scenes to render;
    ``part - analysis TMP``: the report's analysis of the base config and rows left in TMP;
    ``render OUT WHAT SCENE PNG WIDTH HEIGHT``: render a solved scene, print the backend."""
    args = sys.argv[1:] if argv is None else argv
    answer: Any
    if args[:3] == ["part", args[1] if len(args) > 1 else "", "arm"] and len(args) == 4:
        answer = _draw_arm(Path(args[1]), Path(args[3]))
    elif args[:1] == ["part"] and args[2:3] == ["analysis"] and len(args) == 4:
        answer = _analysis(Path(args[3]))
    elif args[:1] == ["render"] and len(args) == 7:
        answer = _render(Path(args[3]), Path(args[4]), int(args[5]), int(args[6]))
    else:
        print(
            "usage: python -m npcs.report.draw part OUT arm TMP | part - analysis TMP"
            " | render OUT WHAT SCENE PNG W H",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(answer))
    return 0


if __name__ == "__main__":
    sys.exit(main())
