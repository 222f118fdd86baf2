"""Plants behind one interface: ``measure(k)``, ``step(k, u)``, ``state``, ``theta_at(k)``.

:func:`make_plants` is the registry: the kind's module is imported only when that kind is
asked for (MuJoCo for the arm, ur_rtde for a real robot).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .base import Plant

if TYPE_CHECKING:
    from ..config import Config
    from ..reference import Reference

__all__ = ["Plant", "make_plants", "HARDWARE_KINDS"]

HARDWARE_KINDS = frozenset({"ur5_rtde"})
"""Plant kinds that drive a real machine."""


def make_plants(cfg: Config, n_ticks: int | None = None) -> tuple[Plant, Plant, Reference]:
    """The networked plant, its ideal twin (same schedule, same noise) and the reference.

    ``n_ticks``: the ticks the plants' shared tables must cover (the arm's are made whole);
    the run's length by default.
    """
    n = (cfg.n_ticks if n_ticks is None else n_ticks) + 1
    kind = cfg.plant.kind
    if kind == "axis":
        from .axis import make_axis_plants

        return make_axis_plants(cfg)
    if kind == "lti":
        from .lti import make_lti_plants

        return make_lti_plants(cfg)
    if kind == "ur5_rtde":
        from .rtde import make_rtde_plants

        return make_rtde_plants(cfg, n)
    from .ur import make_ur_plants

    return make_ur_plants(cfg, n)
