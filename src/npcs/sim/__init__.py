"""The offline discrete-event runner: two engines over the same rules."""

from .offline import simulate

__all__ = ["simulate"]
