"""The grid's figures: a stability map and a cost map (one or two keys)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["draw_maps"]


def draw_maps(table: Mapping[str, Sequence[Any]], keys: list[str], out: Path) -> None:
    """``stability_map.png`` (mean-square stable or not, and the spectral radius) and
    ``cost_map.png`` (log10 of the expected RSS) over the grid's keys, from the table's
    columns by name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rss = np.array(
        [v if v is not None and math.isfinite(v) else np.nan for v in table["expected_rss"]], dtype=float
    )
    stable = np.array([bool(v) for v in table["ms_stable"]])
    if len(keys) == 1:
        x = np.asarray(table[keys[0]], dtype=float)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(
            x, np.asarray(table["spectral_radius"], dtype=float), "o-", label="spectral radius (constant RTT)"
        )
        ax.scatter(
            x[~stable], np.ones((~stable).sum()), color="red", marker="x", label="not mean-square stable"
        )
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.set_xlabel(keys[0])
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "stability_map.png", dpi=120)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.semilogy(x, rss, "o-")
        ax.set_xlabel(keys[0])
        ax.set_ylabel("expected RSS [m^2]")
        fig.tight_layout()
        fig.savefig(out / "cost_map.png", dpi=120)
        plt.close(fig)
        return
    xs = sorted(set(np.asarray(table[keys[0]], dtype=float)))
    ys = sorted(set(np.asarray(table[keys[1]], dtype=float)))
    ix = {v: i for i, v in enumerate(xs)}
    iy = {v: i for i, v in enumerate(ys)}
    grid_s = np.full((len(ys), len(xs)), np.nan)
    grid_c = np.full((len(ys), len(xs)), np.nan)
    for a, b, s, c in zip(table[keys[0]], table[keys[1]], stable, rss, strict=True):
        grid_s[iy[float(b)], ix[float(a)]] = 1.0 if s else 0.0
        grid_c[iy[float(b)], ix[float(a)]] = np.log10(c) if s and c > 0 else np.nan
    extent = None
    if len(xs) > 1 and len(ys) > 1:  # cells centred on the grid's values
        hx, hy = 0.5 * (xs[1] - xs[0]), 0.5 * (ys[1] - ys[0])
        extent = (xs[0] - hx, xs[-1] + hx, ys[0] - hy, ys[-1] + hy)
    for name, data, label, cmap in (
        ("stability_map.png", grid_s, "mean-square stable (1) or not (0)", "RdYlGn"),
        ("cost_map.png", grid_c, "log10 expected RSS [m^2]", "viridis"),
    ):
        fig, ax = plt.subplots(figsize=(6, 4.5))
        im = ax.imshow(data, origin="lower", aspect="auto", extent=extent, cmap=cmap, interpolation="nearest")
        fig.colorbar(im, ax=ax, label=label)
        ax.set_xlabel(keys[0])
        ax.set_ylabel(keys[1])
        fig.tight_layout()
        fig.savefig(out / name, dpi=120)
        plt.close(fig)
