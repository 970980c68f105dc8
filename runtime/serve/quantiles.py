"""Running latency quantiles in O(1) per sample: a log-bucketed histogram.

The server answers STATS from these instead of sorting a window of samples (the v1 server ran
``np.percentile`` over 65 536 samples per STATS request, a sort a client could make the server
repeat hundreds of times per read). Buckets grow by 2 % from 1 us to 100 s, so a quantile is
reported to within 1 % (the bucket's geometric centre); the maximum is exact. Histograms of
several workers merge exactly by adding their counts.
"""

from __future__ import annotations

import math

import numpy as np

from .wire import LatencyStats

_SMALLEST_US = 1.0  # us; smaller samples go to the first bucket
_RATIO = 1.02
_LOG_RATIO = math.log(_RATIO)
NUM_BUCKETS = int(math.ceil(math.log(1e8 / _SMALLEST_US) / _LOG_RATIO)) + 1  # up to 100 s (~932)


class LatencyHistogram:
    """Counts of latencies (microseconds) in log buckets, since creation (or ``clear``)."""

    __slots__ = ("counts", "count", "max")

    def __init__(self) -> None:
        self.counts = np.zeros(NUM_BUCKETS, dtype=np.int64)
        self.count = 0
        self.max = math.nan

    def add(self, us: float) -> None:
        if not us >= 0.0:  # NaN or negative: not a latency
            return
        i = int(math.log(us / _SMALLEST_US) / _LOG_RATIO) + 1 if us >= _SMALLEST_US else 0
        self.counts[min(i, NUM_BUCKETS - 1)] += 1
        self.count += 1
        if not self.max >= us:
            self.max = us

    @staticmethod
    def bucket_value(i: int) -> float:
        """A representative value of bucket ``i`` (geometric centre; 0 for the first)."""
        if i <= 0:
            return 0.5 * _SMALLEST_US
        return _SMALLEST_US * _RATIO ** (i - 0.5)

    def quantiles(self, qs: tuple[float, ...]) -> list[float]:
        if self.count == 0:
            return [math.nan] * len(qs)
        cum = np.cumsum(self.counts)
        out = []
        for q in qs:
            rank = max(1, int(math.ceil(q * self.count)))
            i = int(np.searchsorted(cum, rank))
            out.append(min(self.bucket_value(i), self.max))
        return out

    def stats(self) -> LatencyStats:
        if self.count == 0:
            return LatencyStats()
        p50, p90, p99 = self.quantiles((0.5, 0.9, 0.99))
        return LatencyStats(p50, p90, p99, self.max)

    def merge(self, other: LatencyHistogram) -> None:
        self.counts += other.counts
        self.count += other.count
        if other.count and not self.max >= other.max:
            self.max = other.max

    def to_dict(self) -> dict:
        """Sparse plain data: {"n", "max", "buckets": {index: count}} (for worker reports)."""
        nonzero = np.nonzero(self.counts)[0]
        return {"n": self.count, "max": None if math.isnan(self.max) else self.max,
                "buckets": {int(i): int(self.counts[i]) for i in nonzero}}

    @classmethod
    def from_dict(cls, d: dict) -> LatencyHistogram:
        h = cls()
        for i, c in d.get("buckets", {}).items():
            h.counts[min(max(int(i), 0), NUM_BUCKETS - 1)] += int(c)
        h.count = int(h.counts.sum())
        h.max = math.nan if d.get("max") is None else float(d["max"])
        return h
