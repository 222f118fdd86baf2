"""One-way delay functions ``d(t)``: constant, the paper's sum of sines, or a measured trace.

Delays are evaluated at the send time ``t`` and are never negative.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DelayFunction",
    "ConstantDelay",
    "SumOfSinesDelay",
    "TraceDelay",
    "TraceError",
    "sines_normalisation",
]

FloatArray = NDArray[np.float64]


class DelayFunction:
    """``at(t)`` for one send time, ``at_array(t)`` for many; both in seconds."""

    def at(self, t: float) -> float:  # pragma: no cover - interface
        raise NotImplementedError

    def lost_at(self, t: float) -> bool:
        """Whether a packet sent at ``t`` is lost by the delay's own record (a trace's
        ``lost`` column); independent of the channel's loss model."""
        return False

    def at_array(self, t: FloatArray) -> FloatArray:
        return np.array([self.at(float(x)) for x in np.asarray(t, dtype=float)])

    @property
    def mean_s(self) -> float:  # pragma: no cover - interface
        """The nominal mean delay."""
        raise NotImplementedError


class ConstantDelay(DelayFunction):
    def __init__(self, delay_s: float) -> None:
        if not (delay_s >= 0 and math.isfinite(delay_s)):
            raise ValueError(f"delay must be finite and >= 0, got {delay_s}")
        self.delay = float(delay_s)

    def at(self, t: float) -> float:
        return self.delay

    def at_array(self, t: FloatArray) -> FloatArray:
        return np.full(np.shape(t), self.delay)

    @property
    def mean_s(self) -> float:
        return self.delay


def sines_normalisation(variation_s: float, n_freqs: int) -> float:
    """``c = d * 1.77 / sum_{i<n} 1.2^-i``: brings the peak deviation from ``a0`` to about ``d``."""
    return variation_s * 1.77 / sum(1.2**-i for i in range(n_freqs))


class SumOfSinesDelay(DelayFunction):
    """``d(t) = a0 + sum_{i<n} sin(1.2^i f0 2 pi t + phi_i) c / 1.2^i``, clipped at 0.

    Parameters
    ----------
    base_s : float            a0 [s]
    variation_s : float       d, the desired peak deviation [s]
    base_freq_hz : float      f0 [Hz]
    n_freqs : int             n
    rng : numpy.random.Generator
        Source of the phases phi_i, uniform on [0, 2 pi).
    """

    def __init__(
        self,
        base_s: float,
        variation_s: float,
        base_freq_hz: float,
        n_freqs: int,
        rng: np.random.Generator,
    ) -> None:
        self.base = float(base_s)
        self.variation = float(variation_s)
        c = sines_normalisation(variation_s, n_freqs)
        i = np.arange(n_freqs, dtype=np.float64)
        self.omegas: FloatArray = np.asarray(2.0 * np.pi * base_freq_hz * 1.2**i, dtype=np.float64)
        self.amplitudes: FloatArray = np.asarray(c / 1.2**i, dtype=np.float64)
        self.phases: FloatArray = rng.uniform(0.0, 2.0 * np.pi, n_freqs)
        self._terms = list(
            zip(self.omegas.tolist(), self.phases.tolist(), self.amplitudes.tolist(), strict=True)
        )

    @property
    def bound_s(self) -> float:
        """Hard bound on ``|d(t) - a0|``: the sum of the amplitudes, 1.77 d."""
        return float(self.amplitudes.sum())

    def at(self, t: float) -> float:
        sin = math.sin
        d = self.base
        for w, p, a in self._terms:
            d += a * sin(w * t + p)
        return d if d > 0.0 else 0.0

    def at_array(self, t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=float)
        d = self.base + np.sin(np.multiply.outer(t, self.omegas) + self.phases) @ self.amplitudes
        return np.maximum(d, 0.0)

    @property
    def mean_s(self) -> float:
        return self.base


class TraceError(ValueError):
    """A delay trace file that cannot be used."""


class TraceDelay(DelayFunction):
    """A measured delay: linear interpolation in a CSV of ``send_time_s, delay_s[, lost]`` rows.

    Before the first and after the last received row the end values hold. A header row is
    allowed (and names the columns: ``send_time_s``, ``delay_s``, ``lost``). The optional
    ``lost`` column (0/1, or true/false) marks probes that never arrived; their delay may be
    empty. A packet sent at ``t`` is lost when the newest row at or before ``t`` (the first
    row before it) is a lost one: a loss lasts until the next probe that arrived.
    """

    def __init__(
        self,
        times: FloatArray,
        delays: FloatArray,
        source: str = "trace",
        lost: NDArray[np.bool_] | None = None,
    ) -> None:
        times = np.asarray(times, dtype=float)
        delays = np.asarray(delays, dtype=float)
        lost_rows = np.zeros(times.shape, dtype=bool) if lost is None else np.asarray(lost, dtype=bool)
        if times.size == 0:
            raise TraceError(f"{source}: no rows")
        if lost_rows.shape != times.shape or delays.shape != times.shape:
            raise TraceError(f"{source}: columns of different lengths")
        if not np.isfinite(times).all():
            raise TraceError(f"{source}: non-finite send time")
        if (np.diff(times) <= 0).any():
            raise TraceError(f"{source}: send times must increase strictly")
        got = ~lost_rows
        if not got.any():
            raise TraceError(f"{source}: every probe is lost; no delay to use")
        if not np.isfinite(delays[got]).all():
            raise TraceError(
                f"{source}: non-finite value at row {int(np.argmax(got & ~np.isfinite(delays))) + 1}"
            )
        if (delays[got] < 0).any():
            raise TraceError(f"{source}: negative delay at row {int(np.argmax(got & (delays < 0))) + 1}")
        self.row_times = times
        """Send time of every row, lost ones included [s]."""
        self.lost = lost_rows
        """Per row: the probe was lost."""
        self.times = times[got]
        """Send times of the received rows [s]."""
        self.delays = delays[got]
        """Delays of the received rows [s]."""

    @property
    def has_loss(self) -> bool:
        return bool(self.lost.any())

    @classmethod
    def from_csv(cls, path: str | Path) -> TraceDelay:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as err:
            raise TraceError(f"{p}: {err.strerror or err}") from None
        except UnicodeDecodeError:
            raise TraceError(f"{p}: not a text file") from None
        times: list[float] = []
        delays: list[float] = []
        lost: list[bool] = []
        cols = (0, 1, 2)
        for n, row in enumerate(csv.reader(text.splitlines()), start=1):
            if not row or all(not c.strip() for c in row):
                continue
            if not times and not lost and n == 1 and not _is_number(row[0]):
                names = [c.strip().lower() for c in row]
                cols = (
                    names.index("send_time_s") if "send_time_s" in names else 0,
                    names.index("delay_s") if "delay_s" in names else 1,
                    names.index("lost") if "lost" in names else (2 if len(names) > 2 else -1),
                )
                continue  # header
            if len(row) < 2:
                raise TraceError(f"{p}:{n}: expected two columns, send_time_s and delay_s")
            is_lost = False
            if cols[2] >= 0 and cols[2] < len(row) and row[cols[2]].strip():
                flag = row[cols[2]].strip().lower()
                if flag not in _FLAGS:
                    raise TraceError(f"{p}:{n}: lost must be 0 or 1 (got {row[cols[2]]!r})")
                is_lost = _FLAGS[flag]
            try:
                t = float(row[cols[0]])
                raw = row[cols[1]].strip()
                d = float("nan") if is_lost and raw in ("", "nan", "NaN") else float(raw)
            except (ValueError, IndexError):
                raise TraceError(f"{p}:{n}: not a number: {row[:3]}") from None
            times.append(t)
            delays.append(d)
            lost.append(is_lost)
        return cls(np.array(times), np.array(delays), source=str(p), lost=np.array(lost, dtype=bool))

    def at(self, t: float) -> float:
        return float(np.interp(t, self.times, self.delays))

    def at_array(self, t: FloatArray) -> FloatArray:
        return np.interp(np.asarray(t, dtype=float), self.times, self.delays)

    def lost_at(self, t: float) -> bool:
        if not self.has_loss:
            return False
        i = int(np.searchsorted(self.row_times, t, side="right")) - 1
        return bool(self.lost[max(i, 0)])

    @property
    def mean_s(self) -> float:
        return float(self.delays.mean())


_FLAGS = {"0": False, "1": True, "false": False, "true": True}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
