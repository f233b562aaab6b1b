"""Timing statistics of the loop: fixed-bin histograms, O(1) memory however long a run lasts.

The daemon's ring-reader thread feeds each batch of cycle records to a `LoopStats` (one for
the whole life of the daemon, one per run) and reports cycles, missed deadlines, and lateness
and compute-time percentiles.
"""

from __future__ import annotations

import math

import numpy as np

QUANTILES = {"p50": 0.5, "p99": 0.99, "p999": 0.999}


class Histogram:
    """Durations in microseconds, in log-spaced bins 2 % wide from 1 us to 100 s.

    Bin 0 holds values below 1 us; bin i >= 1 holds [R**(i-1), R**i) us, R = 1.02; the last
    bin also takes anything larger. A quantile is reported as the upper edge of its bin (at
    most 2 % high) capped by the exact maximum.
    """

    RATIO = 1.02
    TOP_US = 1e8
    NBINS = 2 + math.ceil(math.log(TOP_US) / math.log(RATIO))

    def __init__(self) -> None:
        self.counts = np.zeros(self.NBINS, dtype=np.int64)
        self.count = 0
        self.max = 0.0

    def add(self, values_us: np.ndarray) -> None:
        """Count a batch of durations (us)."""
        v = np.asarray(values_us, dtype=np.float64).ravel()
        if v.size == 0:
            return
        with np.errstate(divide="ignore", invalid="ignore"):
            idx = np.floor(np.log(np.maximum(v, 1.0)) / math.log(self.RATIO)) + 1
        idx = np.where(v < 1.0, 0, np.minimum(idx, self.NBINS - 1)).astype(np.int64)
        self.counts += np.bincount(idx, minlength=self.NBINS)
        self.count += v.size
        self.max = max(self.max, float(v.max()))

    def quantile(self, p: float) -> float:
        """The value below which a fraction p of the durations lie (us); 0 when empty."""
        if self.count == 0:
            return 0.0
        rank = max(1, math.ceil(p * self.count))
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        edge = self.RATIO**i if i < self.NBINS - 1 else math.inf  # the last bin is open
        return min(edge, self.max)

    def summary(self) -> dict[str, float]:
        """{p50, p99, p999, max} in microseconds."""
        out = {name: self.quantile(p) for name, p in QUANTILES.items()}
        out["max"] = self.max
        return out


class LoopStats:
    """Cycle count, missed deadlines, and lateness/compute histograms of a stream of records."""

    def __init__(self) -> None:
        self.cycles = 0
        self.overruns = 0
        self.late = Histogram()
        self.compute = Histogram()

    def add(self, records: np.ndarray) -> None:
        """Account a batch of the ring's cycle records (fields late_ns, compute_ns, missed)."""
        if len(records) == 0:
            return
        self.cycles += len(records)
        self.overruns += int(records["missed"].sum())
        self.late.add(records["late_ns"] * 1e-3)
        self.compute.add(records["compute_ns"] * 1e-3)

    def summary(self) -> dict[str, object]:
        """{cycles, overruns, late_us {p50,p99,p999,max}, compute_us {...}}."""
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "late_us": self.late.summary(),
            "compute_us": self.compute.summary(),
        }
