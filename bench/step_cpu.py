"""``bpg bench step-cpu``: thread CPU per ``step()`` against the graph alone, optionally against
another git revision's runtime, or (``--stub``) without the graph; printed (docs/runtime.md)."""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .fixtures import synthetic_recording
from .model_under_test import graph_call, resolve_model, session
from .timing import Samples, time_block


def _baseline_class(rev: str, tmp: Path):
    """PoseEstimator of ``runtime/`` at git revision ``rev``, imported as a separate package."""
    root = Path(__file__).resolve().parent.parent
    tar = subprocess.run(["git", "-C", str(root), "archive", rev, "runtime"], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
    (tmp / "runtime").rename(tmp / "bpg_baseline_runtime")
    sys.path.insert(0, str(tmp))
    return importlib.import_module("bpg_baseline_runtime.estimator").PoseEstimator


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("model", nargs="?", default=None,
                    help="ONNX model (default: the shipped one, else a random-weight edge)")
    ap.add_argument("--baseline-rev", default=None, help="git revision to compare with")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=600, help="device frames per round")
    ap.add_argument("--rate", type=float, default=30.0, help="device rate, Hz")
    ap.add_argument("--warmup", type=int, default=100, help="steps per round not counted")
    ap.add_argument("--stub", action="store_true",
                    help="replace the graph run by returning its last outputs: the Python side "
                         "of step() alone, with warm caches (no model next to it)")


def run(args: argparse.Namespace) -> int:
    from bpg.runtime.estimator import PoseEstimator

    model, _ = resolve_model(args.model)
    ests = {"step": PoseEstimator(model, threads=1)}
    t, poses = synthetic_recording(args.frames, args.rate, 0.0)
    frames = [(float(t[i]), *poses[i].astype(np.float64)) for i in range(len(t))]
    x = np.zeros((1, ests["step"].window, 54), np.float32)
    x[..., 0] = x[..., 4] = 1.0  # a window of identity rotations
    model_only = graph_call(session(model, threads=1), x)
    with tempfile.TemporaryDirectory() as tmp:
        if args.baseline_rev:
            # two estimators a side, created step, base, base, step: in one process the
            # first-created can read slower, so each side's samples pool both positions
            cls = _baseline_class(args.baseline_rev, Path(tmp))
            base = f"step@{args.baseline_rev}"
            ests[base] = cls(model, threads=1)
            ests[base + "#2"] = cls(model, threads=1)
            ests["step#2"] = PoseEstimator(model, threads=1)
        if args.stub:
            for e in ests.values():  # the graph runner returns the outputs of one real run
                outputs = e._graph.run()
                e._graph.run = lambda outputs=outputs: outputs
        res = {"model-only": Samples(), **{k: Samples() for k in ests}}
        for _ in range(args.rounds):
            for name, e in ests.items():
                e.reset()
                for frame in frames[:args.warmup]:
                    e.step(*frame)
                time_block(lambda i, e=e: e.step(*frames[i]), args.warmup,
                           len(frames) - args.warmup, res[name])
            time_block(model_only, 0, len(frames) - args.warmup, res["model-only"])
    cpu_us: dict[str, np.ndarray] = {}
    for k, v in res.items():  # the two estimators of a side as one
        side = k.removesuffix("#2")
        cpu_us[side] = np.concatenate([cpu_us.get(side, np.zeros(0)),
                                       np.asarray(v.thread_cpu) / 1e3])
    if args.stub:
        print("--stub: step() without the graph run (its outputs returned as they are)")
    model = float(np.median(cpu_us["model-only"]))
    for name, a in cpu_us.items():
        extra = ("" if name == "model-only" or args.stub
                 else f"  overhead p50 {np.median(a) - model:.1f}")
        print(f"{name:24s} p50 {np.median(a):.1f}  mean {a.mean():.1f}  "
              f"p90 {np.percentile(a, 90):.1f} µs{extra}")
    return 0
