"""The one timer of the benchmarks: wall and CPU time of every timed call, its summary, and the
interleaved rounds that time several variants alike (docs/benchmarks.md, "Interleaving")."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

PERCENTILES = (50, 95, 99)


class Samples:
    """Wall time and CPU time (calling thread, whole process) of every timed call, in ns, and
    the median of each timed block (µs). ``capacity`` allocates (and touches) the arrays up
    front, so a memory benchmark does not see them grow."""

    def __init__(self, capacity: int = 1024) -> None:
        self._ns = np.ones((3, max(1, capacity)), dtype=np.int64)
        self.n = 0
        self.block_p50: list[float] = []

    def _reserve(self, count: int) -> None:
        if self.n + count > self._ns.shape[1]:
            grown = np.ones((3, max(2 * self._ns.shape[1], self.n + count)), dtype=np.int64)
            grown[:, :self.n] = self._ns[:, :self.n]
            self._ns = grown

    @property
    def wall(self) -> np.ndarray:
        return self._ns[0, :self.n]

    @property
    def thread_cpu(self) -> np.ndarray:
        return self._ns[1, :self.n]

    @property
    def process_cpu(self) -> np.ndarray:
        return self._ns[2, :self.n]

    def __len__(self) -> int:
        return self.n


def time_block(fn: Callable[[int], object], start: int, count: int, out: Samples) -> None:
    """Call ``fn(start + i)`` ``count`` times, recording each call's wall and CPU time."""
    pc, tt, pt = time.perf_counter_ns, time.thread_time_ns, time.process_time_ns
    out._reserve(count)
    ns, k0 = out._ns, out.n
    for k, i in enumerate(range(start, start + count), k0):
        p0 = pt()
        c0 = tt()
        w0 = pc()
        fn(i)
        w1 = pc()
        c1 = tt()
        p1 = pt()
        ns[0, k], ns[1, k], ns[2, k] = w1 - w0, c1 - c0, p1 - p0
    out.n = k0 + count
    if count:
        out.block_p50.append(float(np.median(ns[0, k0:out.n])) / 1e3)


@dataclass
class Variant:
    """One timed thing of an interleaved benchmark: ``fn(i)`` for ``frames`` calls in blocks."""

    model: str
    mode: str
    threads: int
    frames: int
    block: int
    fn: Callable[[int], object]
    before: Callable[[], None] = lambda: None
    samples: Samples = field(default_factory=Samples)
    setup_s: float | None = None

    @property
    def key(self) -> str:
        return f"{self.model}/{self.mode}/{self.threads}t"


def run_interleaved(variants: list[Variant], rounds: int, warmup: int) -> None:
    """Warm every variant up, then ``rounds`` rounds of one block per variant (rotated)."""
    for v in variants:
        v.before()
        wu = max(2, min(warmup, v.frames // 10))
        for i in range(wu):
            v.fn(i)
    done = {v.key: 0 for v in variants}
    for r in range(rounds):
        order = variants[r % len(variants):] + variants[:r % len(variants)]
        for v in order:
            count = min(v.block, v.frames - done[v.key])
            if count <= 0:
                continue
            v.before()
            time_block(v.fn, done[v.key], count, v.samples)
            done[v.key] += count


def percentiles(values, qs=(50, 90, 99)) -> dict[str, float | None]:
    """{"p50": ..., ...} of ``values`` (None for none): the one percentile summary."""
    a = np.asarray(values, dtype=np.float64)
    return {f"p{q:g}": float(np.percentile(a, q)) if len(a) else None for q in qs}


def wall_summary(wall_us: np.ndarray) -> dict[str, float]:
    """p50 / p95 / p99 / max of per-call wall times given in µs."""
    out = {f"{k}_us": v for k, v in percentiles(wall_us, PERCENTILES).items()}
    out["max_us"] = float(wall_us.max())
    return out


def summarize(s: Samples) -> dict[str, float]:
    """p50/p95/p99/max/mean wall in µs, CPU time per frame, and signs of preemption."""
    if not len(s):
        return {"frames": 0}
    w = s.wall / 1e3
    tc = s.thread_cpu / 1e3
    pc = s.process_cpu / 1e3
    out: dict[str, float] = {"frames": int(len(w)), **wall_summary(w)}
    out["mean_us"] = float(w.mean())
    out["thread_cpu_p50_us"] = float(np.median(tc))
    out["thread_cpu_mean_us"] = float(tc.mean())
    out["process_cpu_mean_us"] = float(pc.mean())
    # wall time not spent on this thread's CPU: waiting for worker threads, or preempted by
    # another process (on a 1-thread variant only the latter)
    gap = w - tc
    out["off_cpu_p50_us"] = float(np.median(gap))
    out["frames_off_cpu_over_100us"] = int((gap > 100).sum())
    if s.block_p50:
        bp = np.asarray(s.block_p50)
        out["block_p50_min_us"] = float(bp.min())
        out["block_p50_max_us"] = float(bp.max())
    return out
