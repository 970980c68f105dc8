"""Per-frame CPU cost of ``PoseEstimator.step()`` against model-only onnxruntime, optionally
against the runtime of another git revision, in one process (thread CPU time, interleaved).

    python -m bpg.bench.step_cpu MODEL.onnx [--baseline-rev REV] [--rounds 5] [--frames 600]

The stream is a 30 Hz headset + controllers sway (every frame on a model tick when the model
runs at 30 Hz). Prints p50 / mean / p90 in ms per variant and the overhead p50 (step - model).
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bpg.runtime import default_model_path


def _stream(n: int) -> list:
    out = []
    for i in range(n):
        t = i / 30
        out.append((t, np.array([0.1 * np.sin(t), 1.6, 0.0, 1.0, 0.0, 0.0, 0.0]),
                    np.array([0.3, 1.2, 0.2 * np.sin(t), 1.0, 0.0, 0.0, 0.0]),
                    np.array([-0.3, 1.2, 0.1, 1.0, 0.0, 0.0, 0.0])))
    return out


def _baseline_class(rev: str, tmp: Path):
    """PoseEstimator of ``runtime/`` at git revision ``rev``, imported as a separate package."""
    root = Path(__file__).resolve().parent.parent
    tar = subprocess.run(["git", "-C", str(root), "archive", rev, "runtime"], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
    (tmp / "runtime").rename(tmp / "bpg_baseline_runtime")
    sys.path.insert(0, str(tmp))
    return importlib.import_module("bpg_baseline_runtime.estimator").PoseEstimator


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", nargs="?", default=str(default_model_path()),
                    help="ONNX model (default: the shipped one)")
    ap.add_argument("--baseline-rev", default=None, help="git revision to compare with")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--warmup", type=int, default=100, help="steps per round not counted")
    args = ap.parse_args(argv)
    from bpg.runtime.estimator import PoseEstimator

    ests = {"step": PoseEstimator(args.model, threads=1)}
    with tempfile.TemporaryDirectory() as tmp:
        if args.baseline_rev:
            cls = _baseline_class(args.baseline_rev, Path(tmp))
            ests[f"step@{args.baseline_rev}"] = cls(args.model, threads=1)
        stream = _stream(args.frames)
        est = ests["step"]
        from bpg.runtime.posegraph import session_feeds

        x = np.zeros((1, est.window, 54), np.float32)
        x[..., 0] = x[..., 4] = 1.0  # identity rotations
        feeds, outs = session_feeds(est._session, x)[0], None
        res: dict[str, list[float]] = {"model-only": [], **{k: [] for k in ests}}
        for _ in range(args.rounds):
            for name, e in ests.items():
                e.reset()
                for i, frame in enumerate(stream):
                    c = time.thread_time()
                    e.step(*frame)
                    if i >= args.warmup:
                        res[name].append(time.thread_time() - c)
            for _ in range(args.frames - args.warmup):
                c = time.thread_time()
                est._session.run(outs, feeds)
                res["model-only"].append(time.thread_time() - c)
    model = float(np.median(res["model-only"])) * 1e3
    for name, v in res.items():
        a = np.asarray(v) * 1e3
        extra = "" if name == "model-only" else f"  overhead p50 {np.median(a) - model:.3f}"
        print(f"{name:24s} p50 {np.median(a):.3f}  mean {a.mean():.3f}  "
              f"p90 {np.percentile(a, 90):.3f} ms{extra}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
