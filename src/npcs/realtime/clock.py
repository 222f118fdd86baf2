"""The wall clock of the real-time runner: absolute deadlines, sleep then spin.

Tick ``k`` is due at ``epoch + k * period`` on ``CLOCK_MONOTONIC`` (shared by every process
on the host, so a plant, a controller and a relay agree on it without synchronisation).
Deadlines are computed from the epoch, never from the previous wake-up, so lateness does not
accumulate into drift. Waiting sleeps (in a caller-supplied ``idle`` that may serve sockets)
until ``spin_s`` before the deadline and busy-waits the rest, which takes the scheduler's
wake-up jitter out of the tick start.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

__all__ = ["now", "TickClock", "percentiles", "cpu_steal", "steal_fraction", "BUSY_HOST_STEAL"]

now: Callable[[], float] = time.monotonic
"""Seconds on CLOCK_MONOTONIC."""


def cpu_steal(stat: str = "/proc/stat") -> tuple[int, int] | None:
    """The CPU time this machine's hypervisor has taken so far (steal) and the CPU time of all
    kinds, summed over CPUs, in clock ticks: the ``cpu`` line of ``/proc/stat``. None where the
    file or the field is missing (not Linux, a sandbox)."""
    try:
        with open(stat, encoding="ascii") as f:
            fields = f.readline().split()
        if fields[:1] != ["cpu"] or len(fields) < 9:
            return None
        # user nice system idle iowait irq softirq steal (guest time is inside user already)
        ticks = [int(v) for v in fields[1:9]]
    except (OSError, ValueError):
        return None
    return ticks[7], sum(ticks)


BUSY_HOST_STEAL = 0.02
"""Above this share of CPU time taken by the hypervisor, a run says that its host was busy: an
oversubscribed host stalls the virtual CPUs for milliseconds at a time, which real-time figures
(tick lateness, measured delays, the emulator's tails) include."""


def steal_fraction(since: tuple[int, int] | None, until: tuple[int, int] | None = None) -> float | None:
    """The share of CPU time the hypervisor took between two :func:`cpu_steal` readings (the
    second taken now if not given): what a virtual machine's real-time figures lose to its
    host, beside its own load. None where a reading is missing or no time passed."""
    if until is None:
        until = cpu_steal()
    if since is None or until is None or until[1] <= since[1]:
        return None
    return (until[0] - since[0]) / (until[1] - since[1])


class TickClock:
    """Absolute tick schedule.

    Parameters
    ----------
    epoch : float
        Time of tick 0 on :func:`now` [s].
    period : float
        Sample time T [s].
    spin_s : float
        Busy-wait this long before each deadline [s].
    clock : callable, optional
        The time source (tests may inject one).
    """

    def __init__(
        self, epoch: float, period: float, *, spin_s: float = 0.0003, clock: Callable[[], float] = now
    ) -> None:
        self.epoch = float(epoch)
        self.period = float(period)
        self.spin_s = float(spin_s)
        self.clock = clock

    def deadline(self, k: int) -> float:
        """When tick ``k`` is due [s]."""
        return self.epoch + k * self.period

    def wait(self, k: int, idle: Callable[[float], None] | None = None) -> float:
        """Return at the deadline of tick ``k`` (or at once if it has passed); the lateness [s].

        ``idle(timeout)`` is called while more than ``spin_s`` remains and must return within
        ``timeout`` seconds (e.g. a ``select`` on the sockets); None sleeps.
        """
        due = self.epoch + k * self.period
        wake = due - self.spin_s
        clock = self.clock
        t = clock()
        while t < wake:
            if idle is None:
                time.sleep(wake - t)
            else:
                idle(wake - t)
            t = clock()
        while t < due:
            t = clock()
        return t - due


def percentiles(values: NDArray[np.float64], qs: tuple[float, ...] = (50.0, 99.0)) -> list[float | None]:
    """Percentiles of the finite entries of ``values``; None each when there are none."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return [None for _ in qs]
    return [float(x) for x in np.percentile(v, qs)]
