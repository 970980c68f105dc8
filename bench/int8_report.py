"""int8 decision data: accuracy cost on the test split and model-only speed-up (onnxruntime).

    python -m bpg.bench.int8_report --fp32 runtime/assets/bpg_edge.onnx [--static]

Builds the dynamic-int8 (MatMul/Gemm) copy of the fp32 model (and, with ``--static``, a static
QDQ copy calibrated on training windows), then:

- accuracy: for every test-split sequence (up to ``--max-frames`` contiguous frames each), runs
  each variant on every causal window, poses the sequence's skeleton (head-pinned root) and
  computes :mod:`bpg.runtime.tools.metrics` per sequence, averaged over sequences; the cost is the
  int8 minus fp32 difference;
- speed: one onnxruntime session per variant, 1 intra-op thread, timed *interleaved* (rounds of
  ``--calls`` calls per variant, order alternating) in one process on the same inputs, so
  machine noise hits both alike; per-call median and p90.

Writes ``bench/results/int8.md`` and ``.json`` with the command, machine and date. The shipped
default becomes int8 only if the MPJPE cost is <= 0.1 cm (and it is faster).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bpg.bench.env import describe_run, machine_line, versions_line
from bpg.export.checks import check_model_file
from bpg.export.parity import DEFAULT_CACHE, ort_rot6d, ort_session
from bpg.runtime import default_model_path
from bpg.runtime.features import sequence_windows
from bpg.runtime.io.atomic import atomic_write_text
from bpg.runtime.posegraph import session_feeds
from bpg.runtime.rotations import sixd_to_matrix
from bpg.runtime.tools.metrics import aggregate, head_pinned, sequence_metrics

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"
MPJPE_BUDGET_CM = 0.1


def accuracy(models: dict[str, Path], seqs, window: int, max_frames: int) -> dict[str, dict]:
    """Aggregated test metrics of each model variant on the same frames."""
    sessions = {k: ort_session(p) for k, p in models.items()}
    per: dict[str, list[dict]] = {k: [] for k in models}
    for s in seqs:
        n = min(s.num_frames, max_frames) if max_frames > 0 else s.num_frames
        x = sequence_windows(s.features[:n], window).astype(np.float32)
        gt_local = s.local_rot[:n].astype(np.float64)
        gt_pos = (s.target_pos[:n] + s.root_trans[:n, None]).astype(np.float64)
        head = s.sensor_pos[:n, 0].astype(np.float64)
        for k, sess in sessions.items():
            local = sixd_to_matrix(ort_rot6d(sess, x).astype(np.float64))
            pos, _ = head_pinned(local, s.offsets.astype(np.float64), head)
            per[k].append(sequence_metrics(local, gt_local, pos, gt_pos, s.fps))
    return {k: aggregate(v) for k, v in per.items()}


def timing(models: dict[str, Path], x: np.ndarray, rounds: int, calls: int) -> dict[str, dict]:
    """Interleaved per-call latency (µs) of each variant, 1 thread, batch 1."""
    sessions = {k: ort_session(p, threads=1) for k, p in models.items()}
    feeds = {k: session_feeds(s, x) for k, s in sessions.items()}
    times: dict[str, list[float]] = {k: [] for k in models}
    order = list(models)
    for k, s in sessions.items():  # warm-up
        for i in range(20):
            s.run(None, feeds[k][i % len(x)])
    for r in range(rounds):
        for k in order if r % 2 == 0 else order[::-1]:
            s = sessions[k]
            for i in range(calls):
                inp = feeds[k][(r * calls + i) % len(x)]
                t0 = time.perf_counter()
                s.run(None, inp)
                times[k].append(time.perf_counter() - t0)
    out = {}
    for k, t in times.items():
        a = np.asarray(t) * 1e6
        out[k] = {"median_us": float(np.median(a)), "p90_us": float(np.percentile(a, 90)),
                  "mean_us": float(a.mean()), "calls": int(len(a))}
    return out


def _fmt_table(acc: dict, speed: dict, keys: list[str]) -> list[str]:
    cols = ["mpjpe", "lower_pe", "hand_pe", "mpjre_geodesic", "jitter"]
    lines = ["| variant | size MB | " + " | ".join(cols) + " | median µs | p90 µs | speed-up |",
             "|---|---:|" + "---:|" * (len(cols) + 3)]
    base = speed["fp32"]["median_us"]
    for k in keys:
        a = acc.get(k, {})
        vals = " | ".join(f"{a[c]:.3f}" if c in a else "n/a" for c in cols)
        sp = speed[k]
        lines.append(f"| {k} | {sp['size_mb']:.2f} | {vals} | {sp['median_us']:.0f} | "
                     f"{sp['p90_us']:.0f} | {base / sp['median_us']:.2f}x |")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fp32", default=str(default_model_path()))
    p.add_argument("--int8", default=None, help="existing int8 file (default: quantise now)")
    p.add_argument("--static", action="store_true", help="also evaluate static QDQ int8")
    p.add_argument("--calib", type=int, default=512, help="static calibration windows (train)")
    p.add_argument("--cache", default=str(DEFAULT_CACHE))
    p.add_argument("--max-sequences", type=int, default=0, help="0 = all test sequences")
    p.add_argument("--max-frames", type=int, default=300, help="frames per sequence (0 = all)")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--calls", type=int, default=100)
    p.add_argument("--out", default=str(RESULTS / "int8"), help="output stem (.md, .json)")
    p.add_argument("--note", default="", help="free text for the report (e.g. model provenance)")
    args = p.parse_args(argv)
    desc = describe_run(" ".join(["python -m bpg.bench.int8_report"] + sys.argv[1:]
                                 if argv is None else ["python -m bpg.bench.int8_report"] + argv))
    from bpg.export.quantize import quantize_dynamic_int8, quantize_static_qdq
    from bpg.models.dataset import WindowDataset, fixed_subsample, load_sequences

    fp32 = Path(args.fp32)
    meta = check_model_file(fp32, precision="fp32")
    tmp = Path(tempfile.mkdtemp(prefix="bpg-int8-"))
    models = {"fp32": fp32}
    models["int8_dynamic"] = (Path(args.int8) if args.int8
                              else quantize_dynamic_int8(fp32, tmp / "dynamic.onnx"))
    check_model_file(models["int8_dynamic"], precision="int8")
    if args.static:
        train = WindowDataset(load_sequences(args.cache, "train"), window=meta.window)
        calib = train.batch(fixed_subsample(len(train), args.calib, seed=7))["x"]
        models["int8_static_qdq"] = quantize_static_qdq(fp32, tmp / "qdq.onnx", calib)
        del train
    seqs = load_sequences(args.cache, "test")
    if args.max_sequences > 0:
        seqs = seqs[: args.max_sequences]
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
    result = {
        "run": desc, "model": {"fp32": str(fp32), "config": meta.config,
                               "weights_sha256": meta.weights_sha256, "metrics": meta.metrics},
        "test_split": {"sequences": len(seqs), "frames": acc["fp32"]["frames"],
                       "max_frames_per_sequence": args.max_frames},
        "accuracy": acc, "cost_vs_fp32_cm": cost, "timing": speed, "speedup": speedup,
        "mpjpe_budget_cm": MPJPE_BUDGET_CM, "decision": decision, "accuracy_seconds": acc_s,
    }
    md = [
        "# int8 vs fp32 (model only, onnxruntime CPU)", "",
        f"- command: `{desc['command']}`", f"- date: {desc['date']}, git {desc['git']}",
        f"- machine: {machine_line(desc)}", f"- software: {versions_line(desc)}",
        f"- model: `{fp32}` ({meta.config}, weights {meta.weights_sha256[:12]}, "
        f"metadata metrics {json.dumps(meta.metrics)})",
        f"- test split: {len(seqs)} sequences, {acc['fp32']['frames']} frames "
        f"(first {args.max_frames or 'all'} frames of each); "
        "metrics from bpg.runtime.tools.metrics, head-pinned root, "
        "per-sequence mean then mean over sequences (cm, deg)",
        *([f"- note: {args.note}"] if args.note else []),
        f"- timing: 1 intra-op thread, batch 1, interleaved {args.rounds} rounds x "
        f"{args.calls} calls per variant", "",
        *_fmt_table(acc, speed, keys), "",
        "MPJPE / lower-body PE / hand PE cost vs fp32 (cm): " + ", ".join(
            f"{k} {c['mpjpe']:+.3f} / {c['lower_pe']:+.3f} / {c['hand_pe']:+.3f}"
            for k, c in cost.items()), "",
        f"**Decision** (int8 only if MPJPE cost <= {MPJPE_BUDGET_CM} cm): {decision}", "",
    ]
    out = Path(args.out)
    atomic_write_text(out.with_suffix(".json"), json.dumps(result, indent=2) + "\n")
    atomic_write_text(out.with_suffix(".md"), "\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
