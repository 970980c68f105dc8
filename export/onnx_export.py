"""``bpg export``: a trained checkpoint -> one self-contained, static-shape ONNX file.

The file is one graph (``bpg.export.onegraph``): the device window ``poses`` (1, W + 2, 3, 7)
and the rest skeleton ``rest_offsets`` (22, 3) in; ``local_quat``, ``joints``, ``root_trans``
and the network's ``rot6d`` out. The network part (``features`` (1, W, 54) -> ``rot6d``; the
auxiliary position head is dropped) is first rewritten into a lean inference form
(``bpg.export.lean``, exact, checked) and exported with torch's recommended exporter,
``torch.onnx.export(..., dynamo=True)`` (the default in torch 2.13), at a pinned opset
(:data:`DEFAULT_OPSET`); if that fails for a model we log the reason and fall back to the
TorchScript exporter (``dynamo=False``). Every file passes :func:`bpg.export.checks.check_model`
and an equivalence check against the training forward before it is written, atomically,
under its final name.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import hashlib
import io
import json
import logging
import os
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from bpg.runtime.io.atomic import atomic_write_bytes
from bpg.runtime.metadata import HAND_REACH_MODES, ModelMetadata, licence_for
from torch import nn

from .checks import ExportCheckError, check_model

log = logging.getLogger("bpg.export")

#: Pinned ONNX opset of shipped files (onnxruntime >= 1.17 runs it; the dynamo exporter's
#: native opset in torch 2.13 is 18, so no version conversion pass is involved).
DEFAULT_OPSET = 18
REPO_ROOT = Path(__file__).resolve().parent.parent


class Rot6dOnly(nn.Module):
    """Wrap a BPG model so the exported graph returns only the ``rot6d`` tensor."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        out = self.model(features)
        return out["rot6d"] if isinstance(out, dict) else out


def weights_sha256(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over (name, dtype, shape, float bytes) of every tensor, in sorted name order."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(json.dumps(list(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def git_commit(cwd: str | os.PathLike = REPO_ROOT) -> str:
    """``git rev-parse HEAD`` of the source tree, or "unknown" (with a "-dirty" mark if so)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10
        )
        if head.returncode != 0:
            return "unknown"
        return head.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def metadata_from_checkpoint(
    model: nn.Module,
    ckpt: dict[str, Any],
    *,
    metrics: dict | None = None,
    precision: str = "fp32",
    hand_reach: str = "none",
) -> ModelMetadata:
    """Fill every :class:`ModelMetadata` field from a checkpoint dict and its model;
    ``hand_reach`` (``bpg.runtime.reach.MODES``) ends the graph with that reach stage."""
    for key in ("model_name", "rest_offsets", "fps", "window"):
        if key not in ckpt:
            raise ValueError(f"checkpoint lacks {key!r}; cannot write the model metadata")
    rest = np.asarray(
        ckpt["rest_offsets"].cpu().numpy() if torch.is_tensor(ckpt["rest_offsets"])
        else ckpt["rest_offsets"], dtype=np.float64,
    )
    training = ckpt.get("training_data") or ""
    if not isinstance(training, str):
        training = json.dumps(training, sort_keys=True)
    if metrics is None:
        metrics = dict(ckpt.get("metrics") or {})
    meta = ModelMetadata(
        config=str(ckpt["model_name"]),
        window=int(ckpt["window"]),
        fps=float(ckpt["fps"]),
        rest_offsets=rest.tolist(),
        training_data=training,
        licence=licence_for(training),
        metrics=_jsonable(metrics),
        normalization=_jsonable(ckpt.get("normalization") or {}),
        weights_sha256=weights_sha256(model.state_dict()),
        git_commit=git_commit(),
        export_date=utc_now(),
        precision=precision,
        hand_reach=hand_reach,
    )
    meta.validate()
    return meta


def _jsonable(obj: Any) -> Any:
    """Round-trip through JSON so numpy scalars/arrays in checkpoints become plain values."""

    def default(o: Any) -> Any:
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if torch.is_tensor(o):
            return o.tolist()
        raise TypeError(f"metadata value {o!r} of type {type(o).__name__} is not JSON")

    return json.loads(json.dumps(obj, default=default))


def _torch_export(
    wrapped: nn.Module, dummy: torch.Tensor, path: Path, opset: int, exporter: str
) -> str:
    """Export to ``path``; return the exporter used ("dynamo" or "torchscript")."""
    common = dict(input_names=["features"], output_names=["rot6d"], opset_version=opset)
    if exporter in ("auto", "dynamo"):
        try:
            with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
                warnings.simplefilter("ignore")
                torch.onnx.export(
                    wrapped, (dummy,), str(path), dynamo=True, external_data=False,
                    optimize=True, **common,
                )
            return "dynamo"
        except Exception as e:  # the exporter raises many types; all mean "not exportable"
            if exporter == "dynamo":
                raise
            log.warning(
                "dynamo ONNX exporter failed (%s: %s); falling back to torch.onnx.export("
                "dynamo=False)", type(e).__name__, str(e).splitlines()[0] if str(e) else ""
            )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapped, (dummy,), str(path), dynamo=False, do_constant_folding=True, **common
        )
    return "torchscript"


#: Export-time equivalence of the written file with the training forward (max |Δ 6D|), on
#: EQUIV_WINDOWS windows of real motion (``parity.sample_clip_pose_windows``): random windows
#: lie outside the data a model was trained on, where a longer-trained model amplifies float32
#: rounding past any fixed tolerance (docs/decisions.md, 2026-12-16, fifth session).
EQUIV_TOL = 1e-5
EQUIV_WINDOWS = 32


def export_model(
    model: nn.Module,
    meta: ModelMetadata,
    out_path: str | os.PathLike,
    opset: int = DEFAULT_OPSET,
    exporter: str = "auto",
    lean: bool = True,
) -> Path:
    """Export ``model`` (forward -> {"rot6d", ...}) with ``meta``; return the written path.

    ``exporter``: "auto" (a BPG structure that ``export/bpg_graph.py`` knows is written op by
    op from its weights; any other network goes through dynamo, falling back to TorchScript),
    "dynamo" or "torchscript" (always the torch path);
    ``lean``: the lean inference form (``export/bpg_graph.py``, else ``export/lean.py``).
    The file is checked (structure, then ``rot6d`` of onnxruntime against the training
    forward on :data:`EQUIV_WINDOWS` windows of real motion, <= :data:`EQUIV_TOL`) before it
    replaces ``out_path``; a failed check raises :class:`bpg.export.checks.ExportCheckError`
    and leaves any previous file untouched.
    """
    from .bpg_graph import network_graph
    from .lean import lean_network
    from .onegraph import assemble, node_counts, ort_node_counts
    from .parity import sample_clip_windows

    if exporter not in ("auto", "dynamo", "torchscript"):
        raise ValueError(f"unknown exporter {exporter!r}")
    meta.validate()
    out_path = Path(out_path)
    model = model.eval()
    wrapped = Rot6dOnly(model).eval()
    dummy = torch.zeros(meta.feature_shape, dtype=torch.float32)
    with torch.no_grad():
        ref = wrapped(dummy)
    if tuple(ref.shape) != (1, 22, 6):
        raise ValueError(f"model rot6d output has shape {tuple(ref.shape)}, expected (1, 22, 6)")
    # supported BPG structures are written op by op (export/bpg_graph.py); an explicitly
    # named exporter, or any other network, goes through the torch lean form and torch
    direct = network_graph(model) if lean and exporter == "auto" else None
    core = wrapped if not lean else (None if direct is not None else lean_network(
        model, torch.from_numpy(sample_clip_windows(EQUIV_WINDOWS, meta.window, meta.fps))))
    with tempfile.TemporaryDirectory(prefix="bpg-export-") as tmp:
        if direct is not None:  # written op by op from the weights (export/bpg_graph.py)
            net, used = direct, "direct"
        else:
            raw = Path(tmp) / "raw.onnx"
            with torch.no_grad():
                used = _torch_export(core, dummy, raw, opset, exporter)
            net = onnx.load(str(raw), load_external_data=True)  # inline any sidecar data
        for init in net.graph.initializer:
            if init.data_location == onnx.TensorProto.EXTERNAL:
                raise RuntimeError(f"initializer {init.name!r} still external after loading")
        got_opset = {o.domain: o.version for o in net.opset_import}.get("", None)
        if got_opset != opset:
            raise RuntimeError(f"exporter wrote opset {got_opset}, requested {opset}")
        proto = assemble(net, meta)
        check_model(proto, precision=meta.precision)
        err, noise = equivalence_error(proto, model, meta)
        if not err <= EQUIV_TOL:
            raise ExportCheckError(f"exported graph differs from the training forward: max "
                                   f"|d rot6d| {err:.3g} > {EQUIV_TOL:g} on {EQUIV_WINDOWS} "
                                   f"windows of real motion (the training forward's own "
                                   f"change with float32 features: {noise:.3g})")
        counts = node_counts(proto)
        opt = Path(tmp) / "check.onnx"
        opt.write_bytes(proto.SerializeToString())
        ort_counts = ort_node_counts(opt)
    log.info("exported %s with the %s exporter, opset %d%s; max |d rot6d| vs the training "
             "forward %.2g (tolerance %.2g; the model's float32 feature noise %.2g)", out_path,
             used, opset, ", lean network" if lean else "", err, EQUIV_TOL, noise)
    log.info("network: %d nodes", sum(1 for n in proto.graph.node if n.name.startswith("net/")))
    log.info("nodes: %d in the file (%s); %d after onnxruntime's fusions (%s)",
             sum(counts.values()), _top(counts), sum(ort_counts.values()), _top(ort_counts))
    atomic_write_bytes(out_path, proto.SerializeToString())
    return out_path


def _top(counts: dict[str, int], k: int = 8) -> str:
    return ", ".join(f"{op} {n}" for op, n in list(counts.items())[:k])


def equivalence_error(proto: onnx.ModelProto, model: nn.Module, meta: ModelMetadata,
                      n: int = EQUIV_WINDOWS) -> tuple[float, float]:
    """(max |rot6d(file) - rot6d(training forward)|, the training forward's own change when
    its features are computed in float32 instead of float64) on ``n`` device windows of real
    motion turned to random headings (``parity.sample_clip_pose_windows``)."""
    import onnxruntime as ort
    from bpg.runtime.posegraph import NUMPY, window_features

    from .onegraph import run_onegraph
    from .parity import sample_clip_pose_windows, torch_rot6d

    poses = sample_clip_pose_windows(n, meta.window, meta.fps, seed=7)
    sess = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    got = run_onegraph(sess, poses, np.asarray(meta.rest_offsets))["rot6d"]
    feats = window_features(NUMPY, poses.astype(np.float64), meta.window)
    want = torch_rot6d(model, feats.astype(np.float32))
    feats32 = window_features(NUMPY, poses.astype(np.float32), meta.window)
    noise = np.abs(torch_rot6d(model, feats32.astype(np.float32)) - want).max()
    return float(np.abs(got - want).max()), float(noise)


def restage_file(path: str | os.PathLike, out_path: str | os.PathLike,
                 hand_reach: str) -> Path:
    """An exported one-graph file rewritten with another last stage (``onegraph.restage``),
    checked like an export (structure; ``rot6d`` equal to the original file's on
    :data:`EQUIV_WINDOWS` windows of real motion, <= :data:`EQUIV_TOL`) and written
    atomically to ``out_path``."""
    import onnxruntime as ort

    from .onegraph import node_counts, restage, run_onegraph
    from .parity import sample_clip_pose_windows

    original = onnx.load(str(path))
    proto = restage(original, hand_reach)
    meta = ModelMetadata.from_props({p.key: p.value for p in proto.metadata_props})
    meta.git_commit, meta.export_date = git_commit(), utc_now()
    before = ModelMetadata.from_props({p.key: p.value for p in original.metadata_props})
    if meta.metrics:  # the test metrics were measured with the first file's last stage
        meta.metrics = {"measured_with_hand_reach": before.hand_reach, **meta.metrics}
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, meta.to_props())
    check_model(proto, precision=meta.precision)
    poses = sample_clip_pose_windows(EQUIV_WINDOWS, meta.window, meta.fps, seed=7)
    rest = np.asarray(meta.rest_offsets)
    rot6d = [run_onegraph(ort.InferenceSession(p.SerializeToString(),
                                               providers=["CPUExecutionProvider"]),
                          poses, rest)["rot6d"] for p in (original, proto)]
    err = float(np.abs(rot6d[0] - rot6d[1]).max())
    if not err <= EQUIV_TOL:
        raise ExportCheckError(f"restaged graph's rot6d differs from the original file's by "
                               f"{err:.3g} > {EQUIV_TOL:g}")
    log.info("restaged %s -> %s with hand reach %s; max |d rot6d| vs the original %.2g",
             path, out_path, hand_reach, err)
    counts = node_counts(proto)
    log.info("nodes: %d in the file (%s)", sum(counts.values()), _top(counts))
    atomic_write_bytes(Path(out_path), proto.SerializeToString())
    return Path(out_path)


def load_metrics_file(path: str | os.PathLike) -> dict:
    """Test metrics from an eval JSON: its "metrics" object if present, else the whole object."""
    with open(path, encoding="utf-8") as f:
        data = json.load(f)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object of metrics")
    return data.get("metrics", data) if isinstance(data.get("metrics", data), dict) else data


def export_checkpoint(
    checkpoint: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    opset: int = DEFAULT_OPSET,
    metrics_file: str | os.PathLike | None = None,
    int8: bool = False,
    exporter: str = "auto",
    lean: bool = True,
    hand_reach: str = "none",
) -> list[Path]:
    """Checkpoint -> fp32 ONNX at ``out_path`` (+ ``<stem>.int8.onnx`` if ``int8``)."""
    from bpg.models.registry import load_checkpoint

    model, ckpt = load_checkpoint(checkpoint)
    metrics = load_metrics_file(metrics_file) if metrics_file else None
    meta = metadata_from_checkpoint(model, ckpt, metrics=metrics, hand_reach=hand_reach)
    written = [export_model(model, meta, out_path, opset=opset, exporter=exporter, lean=lean)]
    if int8:
        from .quantize import quantize_dynamic_int8

        q_path = Path(out_path).with_suffix(".int8.onnx")
        written.append(quantize_dynamic_int8(out_path, q_path))
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="trained checkpoint (.pt) from `bpg train`, or an "
                        "exported .onnx file to rewrite with another --hand-reach")
    parser.add_argument("--out", required=True, help="output .onnx path")
    parser.add_argument("--int8", action="store_true",
                        help="also write a dynamic-int8 (MatMul/Gemm) copy as <out>.int8.onnx")
    parser.add_argument("--opset", type=int, default=DEFAULT_OPSET,
                        help=f"ONNX opset (default {DEFAULT_OPSET})")
    parser.add_argument("--metrics", default=None,
                        help="eval JSON whose metrics go into the metadata "
                             "(default: the checkpoint's 'metrics')")
    parser.add_argument("--exporter", choices=("auto", "dynamo", "torchscript"), default="auto",
                        help="auto = dynamo, falling back to TorchScript with a log line")
    parser.add_argument("--no-lean", action="store_true",
                        help="export the training network as it is (no lean rewrite)")
    parser.add_argument("--hand-reach", choices=HAND_REACH_MODES, default="none",
                        help="end the graph with the arms reaching the tracked hands "
                             "(two_bone_arms: bent and swung, ~140 graph nodes; swing_arms: "
                             "swung only, ~70; docs/model.md) or not (none, the default)")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)  # our progress lines; the exporter's own INFO chatter stays off
    try:
        if str(args.checkpoint).endswith(".onnx"):
            if args.int8 or args.metrics or args.no_lean or args.exporter != "auto":
                raise ValueError("an .onnx input takes only --out and --hand-reach")
            paths = [restage_file(args.checkpoint, args.out, args.hand_reach)]
        else:
            paths = export_checkpoint(
                args.checkpoint, args.out, opset=args.opset, metrics_file=args.metrics,
                int8=args.int8, exporter=args.exporter, lean=not args.no_lean,
                hand_reach=args.hand_reach,
            )
    except (ExportCheckError, FileNotFoundError, ValueError) as e:
        log.error("export failed: %s", e)
        return 1
    for p in paths:
        print(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
    return 0
