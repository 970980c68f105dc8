"""``bpg eval``: causal evaluation of a checkpoint or an ONNX model on every frame of a split.

For each sequence of the split, every frame t gets the network input the streaming runtime
would build (:func:`bpg.runtime.features.sequence_windows`: the causal window ending at t,
padded at the stream start, canonicalised). Predictions are decoded from 6D, posed by FK on the
sequence's *own* rest offsets, and placed in the world by head pinning; the metrics of
:mod:`bpg.runtime.tools.metrics` are computed per sequence, then averaged over sequences.

Torch checkpoints run in batches; ``.onnx`` files run through onnxruntime with batch 1 per
frame, as the runtime does. Results: ``metrics.json`` (aggregate, per sequence, and the
provenance: command, wall time, machine, date, training budget) and ``metrics.md``.

Every report is also broken down by domain (:func:`domain_groups`): the split's dataset-1 and
dataset-2 sequences separately beside the whole split, plus the unseen-content split
(``--unseen-split``, default ``unseen_content``: motion types held out of version-2 training),
each as a per-sequence mean (the headline, as ``metrics``) and a frame mean.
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
from bpg.runtime.io.atomic import atomic_write_text
from bpg.runtime.reach import MODES as REACH_MODES
from bpg.runtime.reach import reach_pose
from bpg.runtime.rotations import sixd_to_matrix
from bpg.runtime.tools.metrics import (
    METRICS,
    aggregate,
    aggregate_frames,
    format_table,
    head_pinned,
    sequence_metrics,
)

Predictor = Callable[[np.ndarray], np.ndarray]  # windows (N, window, 54) -> (N, 22, 6)

DEFAULT_SPLIT = "test_v2"
DEFAULT_UNSEEN_SPLIT = "unseen_content"
#: Report order of the groups; other domains (e.g. ``cmu``) follow the two Bandai datasets.
GROUP_ORDER = ("all", "dataset-1", "dataset-2", "unseen_content")


def domain_groups(per_seq: list[dict], unseen: list[dict] | None = None,
                  split: str = "", unseen_split: str = "") -> dict[str, dict]:
    """Metrics of the whole split, of each domain in it, and of the unseen-content split.

    ``{"all" | "dataset-1" | "dataset-2" | ... | "unseen_content": {"split", "sequence_mean",
    "frame_mean"}}``; the per-sequence dicts carry ``name`` (the domain comes from it via
    :func:`bpg.models.splits.domain_of`).
    """
    from bpg.models.splits import domain_of

    def pack(rows: list[dict], where: str) -> dict:
        clean = [{k: v for k, v in m.items() if k not in ("name", "domain")} for m in rows]
        return {"split": where, "sequence_mean": aggregate(clean),
                "frame_mean": aggregate_frames(clean)}

    out = {"all": pack(per_seq, split)}
    by: dict[str, list[dict]] = {}
    for m in per_seq:
        by.setdefault(domain_of(m["name"]), []).append(m)
    for dom in sorted(by):
        out[dom] = pack(by[dom], f"{split} ({dom})")
    if unseen:
        out["unseen_content"] = pack(unseen, unseen_split)
    return {k: out[k] for k in sorted(out, key=lambda k: (
        GROUP_ORDER.index(k) if k in GROUP_ORDER else len(GROUP_ORDER), k))}


def load_torch_model(path: str | os.PathLike):
    """(model in eval mode, checkpoint dict) of a training checkpoint, trivial included."""
    from bpg.models.checkpoint import load_checkpoint_dict

    ckpt = load_checkpoint_dict(path)
    if ckpt.get("model_name") == "trivial":
        from bpg.models.baselines import trivial_from_checkpoint

        return trivial_from_checkpoint(ckpt), ckpt
    from bpg.models.registry import load_checkpoint

    return load_checkpoint(path)


def torch_predictor(model, device: str = "cpu", batch: int = 1024) -> Predictor:
    from bpg.models.validation import predict_rot6d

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
                "metrics": meta.metrics, "hand_reach": meta.hand_reach}

    one_graph = "rest_offsets" in {i.name for i in sess.get_inputs()}

    def predict(x: np.ndarray) -> np.ndarray:
        out = np.empty((len(x), 22, 6), dtype=np.float32)
        if one_graph:  # device windows with the same features -> the network's rot6d
            from bpg.runtime.posegraph import OUTPUT_ROT6D, session_feeds

            for i, feeds in enumerate(session_feeds(sess, x)):
                out[i] = sess.run([OUTPUT_ROT6D], feeds)[0].reshape(22, 6)
            return out
        for i in range(len(x)):
            y = sess.run([out_name], {in_name: x[i : i + 1].astype(np.float32)})[0]
            out[i] = np.asarray(y).reshape(22, 6)
        return out

    return predict, info


def evaluate_sequences(predict: Predictor, seqs, window: int = DEFAULT_WINDOW,
                       progress: bool = False, hand_reach: str = "none"
                       ) -> tuple[dict, list[dict]]:
    """Aggregate and per-sequence metrics of a predictor on precomputed sequences: the
    network's rotations, head-pinned, and with ``hand_reach`` one of the reach modes the arms
    reaching the sensed hands (``bpg.runtime.reach``, a one-graph file's optional last stage)."""
    per_seq = []
    it = seqs
    if progress:
        from tqdm import tqdm

        it = tqdm(seqs, desc="eval", unit="seq", file=sys.stderr, dynamic_ncols=True)
    for s in it:
        rot6d = predict(sequence_windows(s.features, window).astype(np.float32))
        pred_local = sixd_to_matrix(rot6d.astype(np.float64))
        offsets, head = s.offsets.astype(np.float64), s.sensor_pos[:, 0].astype(np.float64)
        if hand_reach != "none":
            pred_local, pred_pos = reach_pose(pred_local, offsets, head,
                                              s.sensor_pos[:, 1:3].astype(np.float64),
                                              hand_reach)
        else:
            pred_pos, _ = head_pinned(pred_local, offsets, head)
        gt_pos = s.target_pos.astype(np.float64) + s.root_trans.astype(np.float64)[:, None]
        m = sequence_metrics(pred_local, s.local_rot, pred_pos, gt_pos, s.fps)
        m["name"] = s.name
        per_seq.append(m)
    agg = aggregate([{k: v for k, v in m.items() if k != "name"} for m in per_seq])
    return agg, per_seq


def evaluate(model_path: str, split: str = DEFAULT_SPLIT, data: str = "cache",
             out: str | None = None, threads: int | None = None, device: str = "cpu",
             batch: int = 1024, progress: bool = True,
             unseen_split: str | None = DEFAULT_UNSEEN_SPLIT,
             hand_reach: str | None = None) -> dict:
    """Evaluate a model file; writes metrics.json and metrics.md and returns the report.

    ``unseen_split`` (None or "none": skip) is evaluated too and reported as its own group;
    if none of its files is in the cache a warning says so and the group is left out.
    ``hand_reach`` (None: what the runtime would output: an ONNX file's own ``bpg.hand_reach``,
    for a checkpoint the export default "none", the network's arms, the paper's protocol; a
    reach mode: the arms reaching the sensed hands).
    """
    from bpg.models.dataset import load_sequences
    from bpg.models.run_log import machine_info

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
        reach_default = info.get("hand_reach", "none")
    else:
        model, ckpt = load_torch_model(path)
        model = model.to(device)
        predict = torch_predictor(model, device, batch)
        kind = "torch"
        reach_default = "none"
        ckpt_info = {"model_name": ckpt.get("model_name"),
                     "window": int(ckpt.get("window", DEFAULT_WINDOW)), "fps": ckpt.get("fps"),
                     "training_data": ckpt.get("training_data", ""),
                     "samples_seen": ckpt.get("samples_seen"), "step": ckpt.get("step"),
                     "best_val_mpjpe": ckpt.get("best_val_mpjpe"),
                     "train_split": (ckpt.get("options") or {}).get("train_split")}
        try:
            from bpg.models.registry import count_parameters

            ckpt_info["parameters"] = int(count_parameters(model))
        except ImportError:
            pass
    seqs = load_sequences(data, split)
    fps = {s.fps for s in seqs}
    if ckpt_info["fps"] is not None and fps != {float(ckpt_info["fps"])}:
        raise ValueError(f"model trained at {ckpt_info['fps']} fps, split {split!r} has {fps}")
    unseen_seqs, unseen_note = [], None
    if unseen_split and unseen_split != "none" and unseen_split != split:
        try:
            unseen_seqs = load_sequences(data, unseen_split)
        except FileNotFoundError as e:
            unseen_note = f"unseen split {unseen_split!r} not evaluated: {e}"
            print(f"bpg eval: warning: {unseen_note}", file=sys.stderr)
        if unseen_seqs and ckpt_info["fps"] is not None and {
                s.fps for s in unseen_seqs} != {float(ckpt_info["fps"])}:
            raise ValueError(f"model trained at {ckpt_info['fps']} fps, split "
                             f"{unseen_split!r} has other rates")
    reach = reach_default if hand_reach is None else hand_reach
    if reach not in ("none", *REACH_MODES):
        raise ValueError(f"hand reach must be none or one of {REACH_MODES}, got {reach!r}")
    t_eval = time.time()
    agg, per_seq = evaluate_sequences(predict, seqs, ckpt_info["window"], progress, reach)
    per_unseen = []
    if unseen_seqs:
        _, per_unseen = evaluate_sequences(predict, unseen_seqs, ckpt_info["window"], progress,
                                           reach)
    eval_s = time.time() - t_eval
    groups = domain_groups(per_seq, per_unseen, split, unseen_split or "")
    frames = agg["frames"] + sum(int(m["frames"]) for m in per_unseen)
    report = {
        "model": str(path),
        "kind": kind,
        **ckpt_info,
        "budget_samples": ckpt_info.get("samples_seen"),
        "split": split,
        "data": str(data),
        "hand_reach": reach,
        "metrics": agg,
        "metrics_frame_mean": groups["all"]["frame_mean"],
        "groups": groups,
        "unseen_split": unseen_split if per_unseen else None,
        "unseen_note": unseen_note,
        "unseen_in_training": _unseen_in_training(
            ckpt_info.get("train_split") or _split_named_in(ckpt_info.get("training_data")),
            [s.name for s in unseen_seqs]),
        "per_sequence": per_seq,
        "per_sequence_unseen": per_unseen,
        "command": "bpg eval " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["eval"]
        else " ".join(sys.argv),
        "wall_s": time.time() - t0,
        "eval_frames_per_s": frames / max(eval_s, 1e-9),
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


def _split_named_in(training_data: str | None) -> str | None:
    """The training split named in a model's ``training_data`` line (``... split 'NAME': ...``,
    as `bpg train` writes it into checkpoints and the ONNX metadata), or None."""
    import re

    m = re.search(r" split '([^']+)'", training_data or "")
    return m.group(1) if m else None


def _unseen_in_training(train_split: str | None, unseen: list[str]) -> int | None:
    """How many unseen-split sequences the checkpoint's training list named (None: unknown)."""
    if not train_split or not unseen:
        return None
    from bpg.models.dataset import load_split_stems
    from bpg.models.splits import sequence_name

    try:
        stems = load_split_stems(train_split)
    except (FileNotFoundError, ValueError):
        return None
    if stems is None:  # "all"
        return len(unseen)
    listed = {sequence_name(s) for s in stems}
    return sum(sequence_name(n) in listed for n in unseen)


def groups_table(groups: dict[str, dict], kind: str = "sequence_mean") -> str:
    """Markdown: one row per metric, one column per group (all, dataset-1, dataset-2, unseen)."""
    names = list(groups)
    lines = ["| metric | unit | " + " | ".join(names) + " |",
             "|---|---|" + "---:|" * len(names)]
    for key in ("sequences", "frames"):
        lines.append(f"| {key} | | " + " | ".join(
            str(groups[g][kind].get(key, "–")) for g in names) + " |")
    keys = list(METRICS) + [k for k in groups[names[0]][kind] if k.startswith("pe_")]
    for k in keys:
        unit = METRICS[k][0] if k in METRICS else "cm"
        vals = [groups[g][kind].get(k) for g in names]
        lines.append(f"| {k} | {unit} | " + " | ".join(
            "–" if v is None else f"{v:.3f}" for v in vals) + " |")
    return "\n".join(lines) + "\n"


def markdown_report(report: dict) -> str:
    m = report["metrics"]
    budget = report.get("budget_samples")
    head = [
        f"# Evaluation of `{report['model']}` ({report.get('model_name')})",
        "",
        f"- split: {report['split']} ({m['sequences']} sequences, {m['frames']} frames, "
        "every frame, causal windows)",
        f"- hand reach: {report.get('hand_reach', 'none')} (`none`: the network's arms)",
        f"- training budget: {budget:,} samples" if budget else "- training budget: n/a",
        f"- command: `{report['command']}`",
        f"- wall time: {report['wall_s']:.1f} s; machine: {report['machine'].get('cpu')} "
        f"({report['machine'].get('cores')} cores); date: {report['date']}",
        "",
    ]
    text = "\n".join(head) + "\n" + format_table(m)
    groups = report.get("groups")
    if groups:
        text += ("\n## By domain: mean over sequences (each sequence weighs the same; the "
                 "headline)\n\n" + groups_table(groups, "sequence_mean")
                 + "\n## By domain: mean over frames (each frame weighs the same)\n\n"
                 + groups_table(groups, "frame_mean"))
        seen = report.get("unseen_in_training")
        if seen:
            text += (f"\nNote: the model's training list named {seen} of the unseen-content "
                     "sequences, so that column is not unseen for this model.\n")
    if report.get("unseen_note"):
        text += f"\nNote: {report['unseen_note']}\n"
    return text


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="a training checkpoint (.pt) or an exported .onnx file")
    p.add_argument("--split", default=DEFAULT_SPLIT,
                   help=f"split name or .txt list of stems (default {DEFAULT_SPLIT}; the "
                        "version-1 list is `test`)")
    p.add_argument("--unseen-split", default=DEFAULT_UNSEEN_SPLIT,
                   help=f"also evaluate this split as its own group (default "
                        f"{DEFAULT_UNSEEN_SPLIT}; `none` to skip)")
    p.add_argument("--data", default="cache", help="motion cache directory (default cache)")
    p.add_argument("--out", default=None, help="output directory (default beside the model)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (torch / onnxruntime)")
    p.add_argument("--device", default="cpu", help="torch device for checkpoints (cpu, cuda)")
    p.add_argument("--batch", type=int, default=1024, help="torch batch of windows")
    p.add_argument("--hand-reach", choices=("none", *REACH_MODES), default=None,
                   help="score the arms reaching the sensed hands (a one-graph file's "
                        "optional last stage, docs/model.md) or none (the network's arms, the "
                        "paper's protocol); default: an ONNX file's own setting, for a "
                        "checkpoint none")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    try:
        report = evaluate(args.model, args.split, args.data, args.out, args.threads,
                          args.device, args.batch, not args.no_progress, args.unseen_split,
                          args.hand_reach)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"bpg eval: {e}", file=sys.stderr)
        return 2
    print(markdown_report(report))
    print(f"wrote {report['out']}/metrics.json and metrics.md")
    return 0
