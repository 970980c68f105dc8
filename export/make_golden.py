"""Golden files: a few device windows and the shipped model's expected outputs, as .npy.

``tests/golden/`` holds ``poses.npy`` (K, window + 2, 3, 7) float32 and ``rest_offsets.npy``
(22, 3) float32 (the graph's two inputs; the model's own rest skeleton), one
``expected_<output>.npy`` per graph output (``local_quat`` (K, 22, 4), ``joints`` (K, 22, 3),
``root_trans`` (K, 3), ``rot6d`` (K, 22, 6); onnxruntime, one window at a time) and
``manifest.json`` naming the ONNX file they came from and its sha256, so runtimes can check a
model without torch: ``tests/test_golden.py`` (Python) and ``tests/node/golden.mjs``
(onnxruntime-node).

    python -m bpg.export.make_golden                   # from runtime/assets/bpg_edge.onnx
    python -m bpg.export.make_golden --random          # a tiny random-weight stand-in model

``--random`` exports the stand-in network (export/standin.py) to ``<out>/random_model.onnx``
and records that file, so the mechanism is exercised before a trained model exists; re-run
without it once the shipped model is in place (the stand-in file is then removed).
Windows come from the cache's test split if present, else from :func:`random_windows`.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
from pathlib import Path

import numpy as np
from bpg.runtime import default_model_path
from bpg.runtime.io.atomic import atomic_write_bytes, atomic_write_text

from .parity import DEFAULT_CACHE, cache_available, random_pose_windows, real_pose_windows

REPO_ROOT = Path(__file__).resolve().parent.parent
GOLDEN_DIR = REPO_ROOT / "tests" / "golden"
RANDOM_MODEL_NAME = "random_model.onnx"
#: Tolerance a model file must reproduce its golden outputs to.
GOLDEN_TOL = 1e-5


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _save_npy(path: Path, arr: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def _rel(path: Path) -> str:
    try:
        return path.resolve().relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return str(path.resolve())


def make_golden(
    onnx_path: str | os.PathLike, out_dir: str | os.PathLike, poses: np.ndarray, source: str
) -> Path:
    """Write inputs, onnxruntime outputs and the manifest for ``onnx_path`` into ``out_dir``."""
    from bpg.runtime import posegraph as pg

    from .checks import check_model_file
    from .onegraph import run_onegraph
    from .parity import ort_session

    onnx_path, out_dir = Path(onnx_path), Path(out_dir)
    meta = check_model_file(onnx_path)
    poses = np.ascontiguousarray(poses, dtype=np.float32)
    rest = np.asarray(meta.rest_offsets, dtype=np.float32)
    outs = run_onegraph(ort_session(onnx_path), poses, rest)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("inputs.npy",):  # schema-1 golden files
        if (out_dir / stale).exists():
            (out_dir / stale).unlink()
    _save_npy(out_dir / "poses.npy", poses)
    _save_npy(out_dir / "rest_offsets.npy", rest)
    for name, arr in outs.items():
        _save_npy(out_dir / f"expected_{name}.npy", arr.astype(np.float32))
    manifest = {
        "onnx_file": _rel(onnx_path),
        "onnx_sha256": file_sha256(onnx_path),
        "num_windows": int(len(poses)),
        "window_source": source,
        "inputs": {pg.INPUT_POSES: "poses.npy", pg.INPUT_REST: "rest_offsets.npy"},
        "outputs": {name: f"expected_{name}.npy" for name in outs},
        "tolerance": GOLDEN_TOL,
        "generator": "python -m bpg.export.make_golden",
    }
    atomic_write_text(out_dir / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return out_dir / "manifest.json"


def golden_windows(n: int, window: int, cache_dir: Path = DEFAULT_CACHE) -> tuple[np.ndarray, str]:
    """``n`` test-split device windows if the cache exists, else seeded random ones."""
    if cache_available(cache_dir):
        try:
            poses, _ = real_pose_windows(n, "test", cache_dir, window, seed=1234)
            return poses, "bandai test split"
        except (FileNotFoundError, ImportError) as e:
            print(f"cache unusable ({e}); using random windows", file=sys.stderr)
    return random_pose_windows(n, window, seed=1234), "random_pose_windows(seed=1234)"


def export_random_model(path: Path) -> Path:
    """Export the tiny random-weight stand-in network (fp32) to ``path``."""
    from bpg.runtime.metadata import BANDAI_LICENCE, ModelMetadata

    from .onnx_export import export_model, weights_sha256
    from .standin import standin_model

    model = standin_model(seed=0)
    rest = np.zeros((22, 3))
    rest[1:, 1] = -0.1  # any finite skeleton will do for a random model
    meta = ModelMetadata(
        config="standin-random", window=model.window, fps=30.0, rest_offsets=rest.tolist(),
        training_data="none (random weights, golden-file mechanism test)",
        licence=BANDAI_LICENCE, weights_sha256=weights_sha256(model.state_dict()),
        git_commit="unknown", export_date="", precision="fp32",
    )
    return export_model(model, meta, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(default_model_path()),
                   help="ONNX model (default: shipped)")
    p.add_argument("--random", action="store_true", help="use a random-weight stand-in model")
    p.add_argument("--out", default=str(GOLDEN_DIR), help="golden directory")
    p.add_argument("--n", type=int, default=8, help="number of windows (default 8)")
    p.add_argument("--cache", default=str(DEFAULT_CACHE),
                   help="motion cache with the test split (default: ./cache)")
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.random:
        model = export_random_model(out / RANDOM_MODEL_NAME)
    else:
        model = Path(args.model)
        if not model.is_file():
            print(f"error: {model} not found (export it, or use --random)", file=sys.stderr)
            return 1
    from .checks import check_model_file

    meta = check_model_file(model)
    windows, source = golden_windows(args.n, meta.window, Path(args.cache))
    manifest = make_golden(model, out, windows, source)
    stale = out / RANDOM_MODEL_NAME
    if not args.random and stale.exists():
        stale.unlink()
    print(f"wrote {manifest} ({args.n} windows from {source}, model {model})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
