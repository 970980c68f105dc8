"""``bpg eval``: causal evaluation of a checkpoint or an ONNX model on every frame of a split.

For each sequence of the split, every frame t gets the network input the streaming runtime
would build (:func:`bpg.runtime.features.sequence_windows`: the causal window ending at t,
padded at the stream start, canonicalised). Predictions are decoded from 6D, posed by FK on the
sequence's *own* rest offsets, and placed in the world by head pinning; the metrics of
:mod:`bpg.runtime.metrics` are computed per sequence, then averaged over sequences.

Torch checkpoints run in batches; ``.onnx`` files run through onnxruntime with batch 1 per
frame, as the runtime does. Results: ``metrics.json`` (aggregate, per sequence, and the
provenance: command, wall time, machine, date, training budget) and ``metrics.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from bpg.runtime.features import DEFAULT_WINDOW, sequence_windows
from bpg.runtime.io_utils import atomic_write_text
from bpg.runtime.metrics import aggregate, format_table, head_pinned, sequence_metrics
from bpg.runtime.rotations import sixd_to_matrix

Predictor = Callable[[np.ndarray], np.ndarray]  # windows (N, window, 54) -> (N, 22, 6)


def load_torch_model(path: str | os.PathLike):
    """(model in eval mode, checkpoint dict) of a training checkpoint, trivial included."""
    from bpg.models.train import load_checkpoint_dict

    ckpt = load_checkpoint_dict(path)
    if ckpt.get("model_name") == "trivial":
        from bpg.models.baselines import trivial_from_checkpoint

        return trivial_from_checkpoint(ckpt), ckpt
    from bpg.models.registry import load_checkpoint

    return load_checkpoint(path)


def torch_predictor(model, device: str = "cpu", batch: int = 1024) -> Predictor:
    from bpg.models.train import predict_rot6d

    return lambda x: predict_rot6d(model, x, device, batch)


def onnx_predictor(path: str | os.PathLike, threads: int | None = None) -> tuple[Predictor, dict]:
    """Batch-1-per-frame onnxruntime predictor and the model's metadata (or {} if none)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    props = sess.get_modelmeta().custom_metadata_map or {}
    info: dict = {}
    in_name, out_name = sess.get_inputs()[0].name, sess.get_outputs()[0].name
    if "bpg.schema_version" in props:
        from bpg.runtime.metadata import ModelMetadata

        meta = ModelMetadata.from_props(props)
        in_name, out_name = meta.input_name, meta.output_name
        info = {"model_name": meta.config, "window": meta.window, "fps": meta.fps,
                "training_data": meta.training_data, "precision": meta.precision,
                "metrics": meta.metrics}

    def predict(x: np.ndarray) -> np.ndarray:
        out = np.empty((len(x), 22, 6), dtype=np.float32)
        for i in range(len(x)):
            y = sess.run([out_name], {in_name: x[i : i + 1].astype(np.float32)})[0]
            out[i] = np.asarray(y).reshape(22, 6)
        return out

    return predict, info


def evaluate_sequences(predict: Predictor, seqs, window: int = DEFAULT_WINDOW,
                       progress: bool = False) -> tuple[dict, list[dict]]:
    """Aggregate and per-sequence metrics of a predictor on precomputed sequences."""
    per_seq = []
    it = seqs
    if progress:
        from tqdm import tqdm

        it = tqdm(seqs, desc="eval", unit="seq", file=sys.stderr, dynamic_ncols=True)
    for s in it:
        rot6d = predict(sequence_windows(s.features, window).astype(np.float32))
        pred_local = sixd_to_matrix(rot6d.astype(np.float64))
        pred_pos, _ = head_pinned(pred_local, s.offsets.astype(np.float64),
                                  s.sensor_pos[:, 0].astype(np.float64))
        gt_pos = s.target_pos.astype(np.float64) + s.root_trans.astype(np.float64)[:, None]
        m = sequence_metrics(pred_local, s.local_rot, pred_pos, gt_pos, s.fps)
        m["name"] = s.name
        per_seq.append(m)
    agg = aggregate([{k: v for k, v in m.items() if k != "name"} for m in per_seq])
    return agg, per_seq


def evaluate(model_path: str, split: str = "test", data: str = "cache", out: str | None = None,
             threads: int | None = None, device: str = "cpu", batch: int = 1024,
             progress: bool = True) -> dict:
    """Evaluate a model file; writes metrics.json and metrics.md and returns the report."""
    from bpg.models.dataset import load_sequences
    from bpg.models.train import machine_info

    t0 = time.time()
    path = Path(model_path)
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} does not exist")
    if threads:
        try:
            import torch

            torch.set_num_threads(int(threads))
        except ImportError:
            pass
    if path.suffix == ".onnx":
        predict, info = onnx_predictor(path, threads)
        kind = "onnx"
        ckpt_info = {"model_name": info.get("model_name", path.stem),
                     "window": int(info.get("window", DEFAULT_WINDOW)), "fps": info.get("fps"),
                     "training_data": info.get("training_data", ""), "samples_seen": None,
                     "step": None, "precision": info.get("precision")}
    else:
        model, ckpt = load_torch_model(path)
        model = model.to(device)
        predict = torch_predictor(model, device, batch)
        kind = "torch"
        ckpt_info = {"model_name": ckpt.get("model_name"),
                     "window": int(ckpt.get("window", DEFAULT_WINDOW)), "fps": ckpt.get("fps"),
                     "training_data": ckpt.get("training_data", ""),
                     "samples_seen": ckpt.get("samples_seen"), "step": ckpt.get("step"),
                     "best_val_mpjpe": ckpt.get("best_val_mpjpe")}
        try:
            from bpg.models.registry import count_parameters

            ckpt_info["parameters"] = int(count_parameters(model))
        except ImportError:
            pass
    seqs = load_sequences(data, split)
    fps = {s.fps for s in seqs}
    if ckpt_info["fps"] is not None and fps != {float(ckpt_info["fps"])}:
        raise ValueError(f"model trained at {ckpt_info['fps']} fps, split {split!r} has {fps}")
    t_eval = time.time()
    agg, per_seq = evaluate_sequences(predict, seqs, ckpt_info["window"], progress)
    eval_s = time.time() - t_eval
    report = {
        "model": str(path),
        "kind": kind,
        **ckpt_info,
        "budget_samples": ckpt_info.get("samples_seen"),
        "split": split,
        "data": str(data),
        "metrics": agg,
        "per_sequence": per_seq,
        "command": "bpg eval " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["eval"]
        else " ".join(sys.argv),
        "wall_s": time.time() - t0,
        "eval_frames_per_s": agg["frames"] / max(eval_s, 1e-9),
        "machine": machine_info(),
        "threads": threads,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    label = Path(split).stem if split.endswith(".txt") else split
    out_dir = Path(out) if out else path.parent / f"eval-{label}-{path.stem}"
    atomic_write_text(out_dir / "metrics.json", json.dumps(report, indent=2))
    atomic_write_text(out_dir / "metrics.md", markdown_report(report))
    report["out"] = str(out_dir)
    return report


def markdown_report(report: dict) -> str:
    m = report["metrics"]
    budget = report.get("budget_samples")
    head = [
        f"# Evaluation of `{report['model']}` ({report.get('model_name')})",
        "",
        f"- split: {report['split']} ({m['sequences']} sequences, {m['frames']} frames, "
        "every frame, causal windows)",
        f"- training budget: {budget:,} samples" if budget else "- training budget: n/a",
        f"- command: `{report['command']}`",
        f"- wall time: {report['wall_s']:.1f} s; machine: {report['machine'].get('cpu')} "
        f"({report['machine'].get('cores')} cores); date: {report['date']}",
        "",
    ]
    return "\n".join(head) + "\n" + format_table(m)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="a training checkpoint (.pt) or an exported .onnx file")
    p.add_argument("--split", default="test",
                   help="split name or .txt list of stems (default test)")
    p.add_argument("--data", default="cache", help="motion cache directory (default cache)")
    p.add_argument("--out", default=None, help="output directory (default beside the model)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (torch / onnxruntime)")
    p.add_argument("--device", default="cpu", help="torch device for checkpoints (cpu, cuda)")
    p.add_argument("--batch", type=int, default=1024, help="torch batch of windows")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    try:
        report = evaluate(args.model, args.split, args.data, args.out, args.threads,
                          args.device, args.batch, not args.no_progress)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"bpg eval: {e}", file=sys.stderr)
        return 2
    print(markdown_report(report))
    print(f"wrote {report['out']}/metrics.json and metrics.md")
    return 0
