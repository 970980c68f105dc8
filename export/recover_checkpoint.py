"""Rebuild the torch weights of an exported BPG model from its ONNX file, bit for bit.

``python -m bpg.export.recover_checkpoint MODEL.onnx --out CKPT.pt --steps N``

Why: training checkpoints live in run directories that do not outlive a machine, while the
ONNX file is committed. The exporter keeps most parameters under their state-dict names
(prefixed ``model.``). The rest it stores under generated names: Linear weights transposed
(MatMul operands) and the graph convolutions' modulation ``m`` folded into ``m.repeat(1, 2)``.
BatchNorm's ``num_batches_tracked`` is not stored at all: it is the training step count
(``--steps``). Each missing tensor is matched among the unnamed initializers by shape (and, for
a folded repeat, equal halves); where several fit, every assignment is tried and the one whose
state dict hashes to the file's ``bpg.weights_sha256`` (written at export from the original
checkpoint) is kept. No match means no output: the result is exactly the exported weights or an
error.

A one-graph file (schema 2, ``bpg.export.onegraph``) holds the weights rewritten into the
lean inference form (``export/lean.py``), which is not inverted here: for it the schema-1 file
with the same ``bpg.weights_sha256`` is taken from git history (:data:`LEGACY_FILES`) and
recovered instead.

The checkpoint holds the weights and the model's metadata (window, fps, rest offsets, training
data, metrics), not the optimiser state: enough for ``bpg export``, ``bpg eval`` and the
parity tests, not for ``bpg train --resume``.
"""

from __future__ import annotations

import argparse
import io
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch
from bpg.export.onnx_export import weights_sha256
from bpg.runtime.io.atomic import atomic_write_bytes

MAX_ASSIGNMENTS = 100_000
REPO_ROOT = Path(__file__).resolve().parent.parent
#: Schema-1 files in git history, by bpg.weights_sha256: (commit, path).
LEGACY_FILES = {
    "1303b640dfd367ef0dda60ddd91b9d88a955d49cd28bb2b9d73568812d1cd3be":
        ("eafd9d9f267502c3c67e6d1ff62a41c5a7cde57b", "runtime/assets/bpg_edge.onnx"),
}


class RecoveryError(RuntimeError):
    """The ONNX file's weights cannot be mapped back to the registry model exactly."""


def _read(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    return ({i.name: numpy_helper.to_array(i) for i in model.graph.initializer},
            {p.key: p.value for p in model.metadata_props})


def _candidates(shape: tuple[int, ...], unnamed: dict[str, np.ndarray]) -> list[np.ndarray]:
    """Unnamed initializers that can hold a tensor of ``shape``: transposed, or repeated
    twice along the last axis."""
    out = []
    for v in unnamed.values():
        if len(shape) == 2 and v.shape == shape[::-1]:
            out.append(np.ascontiguousarray(v.T))
        elif (len(shape) == 2 and v.shape == (shape[0], 2 * shape[1])
              and np.array_equal(v[:, :shape[1]], v[:, shape[1]:])):
            out.append(np.ascontiguousarray(v[:, :shape[1]]))
    return out


def recover(path: Path, steps: int) -> dict:
    """The checkpoint dict (registry format) whose weights the ONNX file was exported from."""
    from bpg.models.registry import build_model, model_spec

    inits, props = _read(path)
    if "bpg.config" not in props or "bpg.weights_sha256" not in props:
        raise RecoveryError(f"{path}: no bpg.config / bpg.weights_sha256 metadata")
    if props.get("bpg.schema_version") != "1":
        import tempfile

        with tempfile.TemporaryDirectory(prefix="bpg-recover-") as tmp:
            legacy = legacy_file(props["bpg.weights_sha256"], Path(tmp) / "legacy.onnx")
            return recover(legacy, steps)
    model = build_model(props["bpg.config"]).eval()
    state = model.state_dict()
    named = {k[len("model."):]: v for k, v in inits.items() if k.startswith("model.")}
    unnamed = {k: v for k, v in inits.items() if not k.startswith("model.")}
    fixed: dict[str, torch.Tensor] = {}
    options: dict[str, list[np.ndarray]] = {}
    for key, ref in state.items():
        shape = tuple(ref.shape)
        if key.endswith("num_batches_tracked"):
            fixed[key] = torch.tensor(steps, dtype=ref.dtype)
        elif key in named and named[key].shape == shape:
            fixed[key] = torch.from_numpy(named[key].copy()).to(ref.dtype)
        else:
            options[key] = _candidates(shape, unnamed)
            if not options[key]:
                raise RecoveryError(f"{path}: no initializer can be {key} {shape}")
    n_assign = int(np.prod([len(c) for c in options.values()])) if options else 1
    if n_assign > MAX_ASSIGNMENTS:
        raise RecoveryError(f"{path}: {n_assign} possible weight assignments; too ambiguous")
    target = props["bpg.weights_sha256"]
    keys = list(options)
    for choice in itertools.product(*(range(len(options[k])) for k in keys)):
        trial = dict(fixed)
        for k, i in zip(keys, choice, strict=True):
            trial[k] = torch.from_numpy(options[k][i]).to(state[k].dtype)
        ordered = {k: trial[k] for k in state}
        if weights_sha256(ordered) == target:
            model.load_state_dict(ordered)
            return {
                **model_spec(model),
                "model_state": ordered,
                "window": int(props.get("bpg.window", 40)),
                "fps": float(props.get("bpg.fps", 30.0)),
                "rest_offsets": torch.tensor(json.loads(props["bpg.rest_offsets"])),
                "training_data": props.get("bpg.training_data", ""),
                "metrics": json.loads(props.get("bpg.metrics", "{}")),
                "step": steps,
                "recovered_from": f"{path.name} (bpg.weights_sha256 {target})",
            }
    raise RecoveryError(f"{path}: no assignment of the unnamed initializers reproduces "
                        f"bpg.weights_sha256 (is --steps {steps} the training step count?)")


def legacy_file(weights_sha: str, out: Path) -> Path:
    """The schema-1 file with these weights, written to ``out`` from git history."""
    import subprocess

    if weights_sha not in LEGACY_FILES:
        raise RecoveryError(f"a one-graph file's lean weights cannot be mapped back, and no "
                            f"schema-1 file with bpg.weights_sha256 {weights_sha} is known")
    rev, rel = LEGACY_FILES[weights_sha]
    try:
        res = subprocess.run(["git", "show", f"{rev}:{rel}"], cwd=REPO_ROOT,
                             capture_output=True, timeout=60)
    except (OSError, subprocess.SubprocessError) as e:
        raise RecoveryError(f"git show {rev}:{rel} failed ({e})") from e
    if res.returncode != 0:
        raise RecoveryError(f"git show {rev}:{rel} failed (no git history here?): "
                            f"{res.stderr.decode(errors='replace').strip()[:200]}")
    out.write_bytes(res.stdout)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bpg.export.recover_checkpoint",
                                description=__doc__.splitlines()[0])
    p.add_argument("model", type=Path, help="an ONNX file written by `bpg export`")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (.pt)")
    p.add_argument("--steps", type=int, required=True,
                   help="training steps of the exported checkpoint (BatchNorm's "
                        "num_batches_tracked; part of the weights hash)")
    args = p.parse_args(argv)
    try:
        ckpt = recover(args.model, args.steps)
    except (RecoveryError, OSError, KeyError, ValueError) as e:
        print(f"recover_checkpoint: {e}", file=sys.stderr)
        return 1
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic_write_bytes(args.out, buf.getvalue())
    print(f"wrote {args.out}: {ckpt['recovered_from']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
