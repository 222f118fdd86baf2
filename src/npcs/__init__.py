"""npcs: networked predictive control of robot arms.

The core (``config``, ``model``, ``control``, ``network``, the compiled ``rules``) is pure and
clock-free; the runners (``sim`` offline, ``realtime`` over UDP, ``testbed`` in network
namespaces) drive the same rules.

The names below are loaded on first use, so ``npcs.cli`` (and a command that needs none of
them) starts without the config's validators.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .config import Config, ConfigError, load_config
    from .result import RunResult
    from .sim.offline import simulate

__all__ = ["Config", "ConfigError", "load_config", "simulate", "RunResult", "__version__"]

__version__ = "0.1.0"

_LAZY = {
    "Config": ".config",
    "ConfigError": ".config",
    "load_config": ".config",
    "RunResult": ".result",
    "simulate": ".sim.offline",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'npcs' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
