"""``bpg bench soak``: stream N frames through one PoseEstimator; memory growth and drift.

The process imports only the runtime (numpy + onnxruntime; a random-weight model, if no
shipped one exists, is exported in a child process so torch never enters this one). RSS is
read from ``/proc/self/status`` (VmRSS) after loading, after a warm-up of 2000 frames, and at
the end; the per-frame wall / thread-CPU arrays are allocated and touched before the first
reading, so they do not count as growth. Growth is judged from the post-warm-up reading
(allocator pools and onnxruntime's arena settle in the first frames); both are reported.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import env
from .timing import wall_summary

GROWTH_LIMIT_BYTES = 1 << 20
WARMUP = 2000


def rss_bytes() -> int:
    """Resident set size of this process (VmRSS), bytes."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("VmRSS not found in /proc/self/status")


def soak(model_path: Path, frames: int, threads: int = 1, num_slices: int = 10,
         cache: Path | None = None) -> dict[str, Any]:
    from bpg.runtime.estimator import PoseEstimator

    from .data import DEFAULT_CACHE, real_test_sequences
    from .fixtures import synthetic_sequence

    seqs = real_test_sequences(cache or DEFAULT_CACHE, limit=4)
    stream = seqs[0] if seqs else synthetic_sequence(3000)
    devs = [tuple(np.ascontiguousarray(d[s]) for s in range(3)) for d in stream.devices]
    dt = 1.0 / stream.fps
    wall = np.ones(frames, dtype=np.int64)  # touched: pages are resident before the baseline
    cpu = np.ones(frames, dtype=np.int64)
    gc.collect()
    rss_start = rss_bytes()
    t0 = time.perf_counter()
    est = PoseEstimator(model_path, threads=threads)
    load_s = time.perf_counter() - t0
    rss_load = rss_bytes()
    pc, tt = time.perf_counter_ns, time.thread_time_ns
    n = len(devs)
    for i in range(WARMUP):
        h, left, right = devs[i % n]
        est.step(-(WARMUP - i) * dt - 1e3, h, left, right)
    gc.collect()
    rss_warm = rss_bytes()
    est.reset()
    rss_trace = []
    check_every = max(1, frames // 50)
    for i in range(frames):
        h, left, right = devs[i % n]
        c0 = tt()
        w0 = pc()
        est.step(i * dt, h, left, right)
        w1 = pc()
        c1 = tt()
        wall[i] = w1 - w0
        cpu[i] = c1 - c0
        if (i + 1) % check_every == 0:
            rss_trace.append([i + 1, rss_bytes()])
    gc.collect()
    rss_end = rss_bytes()
    bounds = np.linspace(0, frames, num_slices + 1).astype(int)
    slices = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        slices.append({"frames": [int(a), int(b)], **wall_summary(wall[a:b] / 1e3),
                   "thread_cpu_p50_us": float(np.median(cpu[a:b]) / 1e3)})
    growth = rss_end - rss_warm
    return {
        "model": str(model_path), "frames": frames, "threads": threads,
        "stream": stream.name, "session_load_s": load_s,
        "rss_before_load": rss_start, "rss_after_load": rss_load,
        "rss_after_warmup": rss_warm, "rss_end": rss_end,
        "growth_after_warmup_bytes": growth, "growth_after_load_bytes": rss_end - rss_load,
        "growth_ok": bool(growth < GROWTH_LIMIT_BYTES),
        "rss_trace": rss_trace, "slices": slices,
        "overall": {"p50_us": float(np.percentile(wall, 50) / 1e3),
                    "p99_us": float(np.percentile(wall, 99) / 1e3),
                    "max_us": float(wall.max() / 1e3)},
        "torch_imported": "torch" in __import__("sys").modules,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--model", default=None, help="ONNX model (default: shipped, else a "
                        "random-weight edge exported in a child process)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--cores", default="0", help="cores to pin to")
    parser.add_argument("--out", default="bench/results")


def run(args: argparse.Namespace) -> int:
    from .model_under_test import describe_model, resolve_model
    from .reliability_report import write_reliability

    desc = env.describe_run()
    env.pin(env.parse_cores(args.cores))
    desc["pinned_to"] = env.pin(None)
    model, src = resolve_model(args.model, Path(tempfile.mkdtemp(prefix="bpg-soak-")))
    t0 = time.perf_counter()
    rec = {**desc, "model_source": src, "model_meta": describe_model(model),
           **soak(model, args.frames, args.threads)}
    rec["duration_s"] = time.perf_counter() - t0
    rec["loadavg_after"] = env.load_average()
    md, js = write_reliability("soak", rec, Path(args.out))
    print(f"RSS growth after warm-up {rec['growth_after_warmup_bytes'] / 1024:.0f} KiB "
          f"({'ok' if rec['growth_ok'] else 'OVER 1 MB'}); wrote {md} and {js}")
    return 0 if rec["growth_ok"] else 1
