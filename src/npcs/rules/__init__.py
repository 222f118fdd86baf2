"""The rules of the loop, compiled once, driven by every runner.

``npcs.rules._rules`` is a C extension built (Cython) from the ``.pyx``/``.pxi`` files in this
directory when the package is installed. Where those sources are present (a source checkout,
an editable install), this module checks before importing it that the extension was built
from exactly them, and rebuilds it in place if not, so an edited rule can never run stale in
any engine. An installed wheel carries no sources and is taken as built.
"""

from __future__ import annotations

import sys
from pathlib import Path

from . import build as _build

__all__ = [
    "ArmArrays",
    "ArmEngine",
    "AxisEngine",
    "AxisState",
    "ChannelCore",
    "CompensatorCore",
    "ControllerCore",
    "EstimatorCore",
    "EventHeap",
    "MetricsCore",
    "PlantSide",
    "ReferenceWindow",
    "UniformStream",
    "axis_coefficients",
    "axis_rollout",
    "kalman_observe",
    "servo_input",
    "servo_integrate",
    "IdealLaw",
    "plan",
    "rls_step",
    "DELAY_KINDS",
    "LOSS_KINDS",
    "SOURCE_HASH",
]

DELAY_KINDS = {"constant": 0, "sines": 1, "trace": 2, "drawn": 3, "callable": 4}
"""``ChannelCore(delay_kind=...)`` codes; 'drawn' takes per-packet values from a source."""
LOSS_KINDS = {"none": 0, "bernoulli": 1, "gilbert": 2, "drawn": 3}
"""``ChannelCore(loss_kind=...)`` codes; 'drawn' takes per-packet losses from a source."""


class RulesUnavailable(ImportError):
    """The compiled rules cannot be loaded (not built, or stale and not rebuildable)."""


def _ensure_built() -> None:
    here = Path(__file__).resolve().parent
    if not (here / "_rules.pyx").is_file():
        return  # an installed wheel: built from its own sources
    current = _build.source_hash(here)
    marker = here / _build.HASH_FILE
    built = marker.read_text(encoding="ascii").strip() if marker.is_file() else None
    if built == current and (any(here.glob("_rules*.so")) or any(here.glob("_rules*.pyd"))):
        return
    reason = "missing" if built is None else "older than their sources"
    print(f"npcs: the compiled rules are {reason}; building them (once, about a minute)", file=sys.stderr)
    try:
        _build.rebuild_in_subprocess(here)
    except (RuntimeError, OSError) as err:
        hint = (
            "rebuilding edited rules needs Cython: pip install Cython, or reinstall with pip install -e ."
            if "Cython" in str(err)
            else "reinstall with pip install -e ."
        )
        raise RulesUnavailable(f"npcs: cannot build the compiled rules ({err}); {hint}") from None


_ensure_built()

from ._rules import (  # noqa: E402
    SOURCE_HASH,
    ArmArrays,
    ArmEngine,
    AxisEngine,
    AxisState,
    ChannelCore,
    CompensatorCore,
    ControllerCore,
    EstimatorCore,
    EventHeap,
    IdealLaw,
    MetricsCore,
    PlantSide,
    ReferenceWindow,
    UniformStream,
    axis_coefficients,
    axis_rollout,
    kalman_observe,
    plan,
    rls_step,
    servo_input,
    servo_integrate,
)
