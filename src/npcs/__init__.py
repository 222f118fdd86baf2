"""npcs: networked predictive control of robot arms.

The core (``config``, ``model``, ``control``, ``network``, the compiled ``rules``) is pure and
clock-free; the runners (``sim`` offline, ``realtime`` over UDP, ``testbed`` in network
namespaces) drive the same rules.
"""

from .config import Config, ConfigError, load_config
from .result import RunResult
from .sim.offline import simulate

__all__ = ["Config", "ConfigError", "load_config", "simulate", "RunResult", "__version__"]

__version__ = "0.1.0"
