"""``bpg bench int8-report``: int8 against fp32, accuracy cost on the test split and model-only
speed-up; int8 ships only within ``MPJPE_BUDGET_CM`` and faster (docs/export.md)."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bpg.runtime.features import sequence_windows

from . import env
from .fixtures import DEFAULT_CACHE
from .model_under_test import graph_call, resolve_model, session
from .report import add_options, header, out_path, table, write_run
from .timing import Variant, percentiles, run_interleaved, summarize

MPJPE_BUDGET_CM = 0.1


def accuracy(models: dict[str, Path], seqs, window: int, max_frames: int) -> dict[str, dict]:
    """Aggregated test metrics of each model variant on the same frames (the first
    ``max_frames`` of each sequence; 0: all), computed as `bpg eval` computes them."""
    from dataclasses import fields, replace

    from bpg.models.evaluate import evaluate_sequences, onnx_predictor

    if max_frames > 0:
        seqs = [replace(s, **{f.name: getattr(s, f.name)[:max_frames] for f in fields(s)
                              if f.name not in ("name", "fps", "offsets")}) for s in seqs]
    return {k: evaluate_sequences(onnx_predictor(p, threads=1)[0], seqs, window)[0]
            for k, p in models.items()}


def timing(models: dict[str, Path], x: np.ndarray, rounds: int, calls: int) -> dict[str, dict]:
    """Per-call latency (µs) of each variant, 1 thread, batch 1, in interleaved rounds."""
    variants = []
    for k, path in models.items():
        variants.append(Variant(k, "ort", 1, rounds * calls, calls,
                                graph_call(session(path, threads=1), x)))
    run_interleaved(variants, rounds, warmup=20)
    out = {}
    for v in variants:
        s = summarize(v.samples)
        out[v.model] = {"median_us": s["p50_us"], "mean_us": s["mean_us"], "calls": s["frames"],
                        "p90_us": percentiles(v.samples.wall / 1e3, (90,))["p90"]}
    return out


def _fmt_table(acc: dict, speed: dict, keys: list[str]) -> list[str]:
    cols = ["mpjpe", "lower_pe", "hand_pe", "mpjre_geodesic", "jitter"]
    return table(["variant", "size MB", *cols, "median µs", "p90 µs", "speed-up"],
                 [[k, f"{speed[k]['size_mb']:.2f}",
                   *(f"{acc[k][c]:.3f}" if c in acc.get(k, {}) else "n/a" for c in cols),
                   f"{speed[k]['median_us']:.0f}", f"{speed[k]['p90_us']:.0f}",
                   f"{speed['fp32']['median_us'] / speed[k]['median_us']:.2f}x"] for k in keys],
                 "l" + "r" * (len(cols) + 4))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fp32", default=None)
    p.add_argument("--int8", default=None, help="existing int8 file (default: quantise now)")
    p.add_argument("--static", action="store_true", help="also evaluate static QDQ int8")
    p.add_argument("--calib", type=int, default=512, help="static calibration windows (train)")
    p.add_argument("--split", default="test", help="test split (name or .txt list)")
    p.add_argument("--calib-split", default="train", help="static calibration split")
    p.add_argument("--max-sequences", type=int, default=0, help="0 = all test sequences")
    p.add_argument("--max-frames", type=int, default=300, help="frames per sequence (0 = all)")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--calls", type=int, default=100)
    add_options(p, "note", cache={"default": str(DEFAULT_CACHE)})


def run(args: argparse.Namespace) -> int:
    from bpg.export.checks import check_model_file
    from bpg.export.quantize import quantize_dynamic_int8, quantize_static_qdq
    from bpg.models.dataset import WindowDataset, fixed_subsample, load_sequences

    desc = env.describe_run(args.command_line)
    fp32, info = resolve_model(args.fp32)
    meta = check_model_file(fp32, precision="fp32")
    tmp = Path(tempfile.mkdtemp(prefix="bpg-int8-"))
    models = {"fp32": fp32, "int8_dynamic": Path(args.int8) if args.int8
              else quantize_dynamic_int8(fp32, tmp / "dynamic.onnx")}
    check_model_file(models["int8_dynamic"], precision="int8")
    if args.static:
        train = WindowDataset(load_sequences(args.cache, args.calib_split), window=meta.window)
        calib = train.batch(fixed_subsample(len(train), args.calib, seed=7))["x"]
        models["int8_static_qdq"] = quantize_static_qdq(fp32, tmp / "qdq.onnx", calib)
        del train
    seqs = load_sequences(args.cache, args.split)[: max(args.max_sequences, 0) or None]
    t0 = time.time()
    acc = accuracy(models, seqs, meta.window, args.max_frames)
    acc_s = time.time() - t0
    x = np.concatenate([sequence_windows(s.features[:50], meta.window) for s in seqs[:20]])
    speed = timing(models, x.astype(np.float32), args.rounds, args.calls)
    for k, path in models.items():
        speed[k]["size_mb"] = path.stat().st_size / 1e6
    keys = list(models)
    cost = {k: {m: acc[k][m] - acc["fp32"][m] for m in ("mpjpe", "lower_pe", "hand_pe")}
            for k in keys if k != "fp32"}
    speedup = {k: speed["fp32"]["median_us"] / speed[k]["median_us"] for k in keys}
    best = min((k for k in keys if k != "fp32"), key=lambda k: cost[k]["mpjpe"])
    ship_int8 = cost[best]["mpjpe"] <= MPJPE_BUDGET_CM and speedup[best] > 1.0
    decision = (f"ship {best}" if ship_int8 else "ship fp32") + (
        f": {best} MPJPE cost {cost[best]['mpjpe']:+.3f} cm (budget {MPJPE_BUDGET_CM} cm), "
        f"speed-up {speedup[best]:.2f}x")
    rec = {
        **desc, **info, "metadata_metrics": meta.metrics,
        "test_split": {"split": args.split, "sequences": len(seqs), "frames": acc["fp32"]["frames"],
                       "max_frames_per_sequence": args.max_frames},
        "accuracy": acc, "cost_vs_fp32_cm": cost, "timing": speed, "speedup": speedup,
        "timing_rounds": args.rounds, "timing_calls": args.calls, "note": args.note,
        "mpjpe_budget_cm": MPJPE_BUDGET_CM, "decision": decision, "accuracy_seconds": acc_s,
    }
    md, _ = write_run(out_path(args.out), "int8", rec, lambda d: markdown(d["runs"][-1]))
    print(md.read_text())
    return 0


def markdown(rec: dict[str, Any]) -> str:
    """int8.md: the newest run."""
    ts, cost = rec["test_split"], rec["cost_vs_fp32_cm"]
    return "\n".join([
        "# int8 vs fp32 (model only, onnxruntime CPU)", "",
        *header(rec, f"Run {rec['date']}"),
        f"- test split: {ts['sequences']} sequences, {ts['frames']} frames (first "
        f"{ts['max_frames_per_sequence'] or 'all'} frames of each); metrics from "
        "bpg.runtime.tools.metrics, head-pinned root, per-sequence mean then mean over sequences "
        "(cm, deg)",
        *([f"- note: {rec['note']}"] if rec.get("note") else []),
        f"- metadata metrics of the fp32 file: {json.dumps(rec['metadata_metrics'])}",
        f"- timing: 1 intra-op thread, batch 1, interleaved {rec['timing_rounds']} rounds x "
        f"{rec['timing_calls']} calls per variant", "",
        *_fmt_table(rec["accuracy"], rec["timing"], list(rec["timing"])), "",
        "MPJPE / lower-body PE / hand PE cost vs fp32 (cm): " + ", ".join(
            f"{k} {c['mpjpe']:+.3f} / {c['lower_pe']:+.3f} / {c['hand_pe']:+.3f}"
            for k, c in cost.items()), "",
        f"**Decision** (int8 only if MPJPE cost <= {rec['mpjpe_budget_cm']} cm): "
        f"{rec['decision']}", ""])
