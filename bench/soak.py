"""``bpg bench soak``: N frames through one runtime-only PoseEstimator; memory growth and latency
drift (docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import env
from .fixtures import real_test_sequences, synthetic_sequence
from .model_under_test import resolve_model
from .reliability_report import reliability_markdown
from .report import add_options, out_path, write_run
from .timing import Samples, time_block, wall_summary

GROWTH_LIMIT_BYTES = 1 << 20
WARMUP = 2000


def soak(model_path: Path, frames: int, threads: int = 1, num_slices: int = 10,
         cache: Path | None = None) -> dict[str, Any]:
    from bpg.runtime.estimator import PoseEstimator

    seqs = real_test_sequences(cache, limit=4)
    stream = seqs[0] if seqs else synthetic_sequence(3000)
    devs = [tuple(np.ascontiguousarray(d[s]) for s in range(3)) for d in stream.devices]
    n, dt = len(devs), 1.0 / stream.fps
    timed = Samples(frames)  # touched: its pages are resident before the baseline
    gc.collect()
    rss_start = env.rss_bytes()
    t0 = time.perf_counter()
    est = PoseEstimator(model_path, threads=threads)
    load_s = time.perf_counter() - t0
    rss_load = env.rss_bytes()
    for i in range(WARMUP):
        est.step(-(WARMUP - i) * dt - 1e3, *devs[i % n])
    gc.collect()
    rss_warm = env.rss_bytes()
    est.reset()
    rss_trace = []
    check_every = max(1, frames // 50)
    for start in range(0, frames, check_every):
        count = min(check_every, frames - start)
        time_block(lambda i: est.step(i * dt, *devs[i % n]), start, count, timed)
        if count == check_every:
            rss_trace.append([start + count, env.rss_bytes()])
    gc.collect()
    rss_end = env.rss_bytes()
    wall, cpu = timed.wall, timed.thread_cpu
    bounds = np.linspace(0, frames, num_slices + 1).astype(int)
    slices = [{"frames": [int(a), int(b)], **wall_summary(wall[a:b] / 1e3),
               "thread_cpu_p50_us": float(np.median(cpu[a:b]) / 1e3)}
              for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    growth = rss_end - rss_warm
    return {
        "model": str(model_path), "frames": frames, "threads": threads,
        "stream": stream.name, "session_load_s": load_s,
        "rss_before_load": rss_start, "rss_after_load": rss_load,
        "rss_after_warmup": rss_warm, "rss_end": rss_end,
        "growth_after_warmup_bytes": growth, "growth_after_load_bytes": rss_end - rss_load,
        "growth_ok": bool(growth < GROWTH_LIMIT_BYTES),
        "rss_trace": rss_trace, "slices": slices,
        "overall": {k: v for k, v in wall_summary(wall / 1e3).items() if k != "p95_us"},
        "torch_imported": "torch" in sys.modules,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--threads", type=int, default=1)
    add_options(parser, "model", "cores")


def run(args: argparse.Namespace) -> int:
    desc = env.describe_run(args.command_line)
    env.pin(args.cores)
    desc["pinned_to"] = env.pin(None)
    model, info = resolve_model(args.model)
    t0 = time.perf_counter()
    rec = {**desc, **info, **soak(model, args.frames, args.threads)}
    rec["duration_s"] = time.perf_counter() - t0
    md, js = write_run(out_path(args.out), "reliability", rec, reliability_markdown, "soak")
    print(f"RSS growth after warm-up {rec['growth_after_warmup_bytes'] / 1024:.0f} KiB "
          f"({'ok' if rec['growth_ok'] else 'OVER 1 MB'}); wrote {md} and {js}")
    return 0 if rec["growth_ok"] else 1
