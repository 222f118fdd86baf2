"""What the host took from a benchmark: its hypervisor's steal over the run, printed at the end.

On a shared virtual machine the hypervisor may stall the virtual CPUs (``/proc/stat``'s steal):
wall times, and real-time figures, then include what it took; CPU times and ratios against a
baseline run in the same process are less affected. Each benchmark prints the share so that
its figures can be read with it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from npcs.realtime.clock import BUSY_HOST_STEAL, cpu_steal, steal_fraction


@contextlib.contextmanager
def host_steal_report() -> Iterator[None]:
    before = cpu_steal()
    try:
        yield
    finally:
        stolen = steal_fraction(before)
        if stolen is None:
            print("\nhost: the hypervisor's steal is unknown here (no /proc/stat)")
        else:
            busy = " (a busy host: read wall times with it)" if stolen > BUSY_HOST_STEAL else ""
            print(f"\nhost: the hypervisor took {stolen:.1%} of the CPU time during this benchmark{busy}")
