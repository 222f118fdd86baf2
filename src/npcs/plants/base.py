"""What every runner needs of a plant; ``u`` and states are per axis."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
from numpy.typing import NDArray

__all__ = ["Plant"]

FloatArray = NDArray[np.float64]


class Plant(ABC):
    """``measure(k)`` gives the sensor reading (n_axes, 2) at tick ``k``; ``step(k, u)`` holds
    ``u`` (n_axes,) over tick ``k``; ``state`` is the true (n_axes, 2) state."""

    n_axes: int = 1
    time_step: float
    drives_hardware: bool = False
    """True for a plant that moves a real machine: only a paced (real-time) runner may drive it."""

    @property
    @abstractmethod
    def state(self) -> FloatArray: ...

    @abstractmethod
    def measure(self, k: int) -> FloatArray: ...

    @abstractmethod
    def step(self, k: int, u: FloatArray) -> None: ...

    @abstractmethod
    def theta_at(self, k: int) -> FloatArray: ...

    braking: bool = False
    """True while the plant's own limits make it brake instead of following the command."""
    applied: FloatArray
    """The input it actually held over the last tick (n_axes,): the command, or its brake."""

    def counters(self) -> dict[str, int]:
        """Counts the plant keeps itself (refused commands and the like), merged into metrics."""
        return {}

    def connect(self) -> object:
        """Get ready before tick 0 (a real robot: connect, set its watchdog, check the start).

        Runners call it before their clock starts so that no tick pays for it."""
        return None

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release what the plant holds (a robot connection, a simulator)."""
