"""Per-frame timing primitives shared by the latency and soak benchmarks."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

PERCENTILES = (50, 95, 99)


@dataclass
class Samples:
    """Wall time and CPU time (calling thread, whole process) of every timed frame, in ns."""

    wall: list[int] = field(default_factory=list)
    thread_cpu: list[int] = field(default_factory=list)
    process_cpu: list[int] = field(default_factory=list)
    block_p50: list[float] = field(default_factory=list)

    def extend(self, other: Samples) -> None:
        self.wall += other.wall
        self.thread_cpu += other.thread_cpu
        self.process_cpu += other.process_cpu

    def __len__(self) -> int:
        return len(self.wall)


def time_block(fn: Callable[[int], object], start: int, count: int, out: Samples) -> None:
    """Call ``fn(start + i)`` ``count`` times, recording each call's wall and CPU time."""
    pc, tt, pt = time.perf_counter_ns, time.thread_time_ns, time.process_time_ns
    wall, tcpu, pcpu = [], [], []
    for i in range(start, start + count):
        p0 = pt()
        c0 = tt()
        w0 = pc()
        fn(i)
        w1 = pc()
        c1 = tt()
        p1 = pt()
        wall.append(w1 - w0)
        tcpu.append(c1 - c0)
        pcpu.append(p1 - p0)
    out.wall += wall
    out.thread_cpu += tcpu
    out.process_cpu += pcpu
    if wall:
        out.block_p50.append(float(np.median(wall)) / 1e3)


def wall_summary(wall_us: np.ndarray) -> dict[str, float]:
    """p50 / p95 / p99 / max of per-call wall times given in µs."""
    out = {f"p{p}_us": float(np.percentile(wall_us, p)) for p in PERCENTILES}
    out["max_us"] = float(wall_us.max())
    return out


def summarize(s: Samples) -> dict[str, float]:
    """p50/p95/p99/max/mean wall in µs, CPU time per frame, and signs of preemption."""
    if not len(s):
        return {"frames": 0}
    w = np.asarray(s.wall, dtype=np.float64) / 1e3
    tc = np.asarray(s.thread_cpu, dtype=np.float64) / 1e3
    pc = np.asarray(s.process_cpu, dtype=np.float64) / 1e3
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
