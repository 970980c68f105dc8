"""The model a benchmark runs and what its file says about itself (``ModelMetadata``), so every
run names the weights it measured; latency's registry networks; the bench's onnxruntime session."""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpg.runtime import default_model_path
from bpg.runtime.features import DEFAULT_WINDOW
from bpg.runtime.metadata import ModelMetadata

SHIPPED = {"shipped": default_model_path(),
           "shipped-int8": default_model_path().with_name("bpg_edge_int8.onnx")}
#: registry networks (``edge-nolean``: edge exported without the lean rewrite, `bpg export
#: --no-lean`), each also as ``NAME-int8``; and the shipped files
BUILT = ("edge", "edge-nolean", "paper", "avatarposer")
MODEL_NAMES = ("edge", "edge-int8", "edge-nolean", "paper", "avatarposer", *SHIPPED)
#: What a results row quotes of the model's metadata (each value cut at 200 characters).
DESCRIBED_KEYS = ("config", "precision", "training_data", "weights_sha256", "export_date")
TINY_SOURCE = "tiny test model (no shipped model)"


def session(model: str | Path | bytes, threads: int = 1, profile_prefix: str | None = None,
            spinning: bool = False):
    """An onnxruntime session with the runtime's options (``inference.session_options``: no
    spinning unless asked; the GEMM peak spins), profiling into ``profile_prefix`` if given."""
    import onnxruntime as ort
    from bpg.runtime.inference import session_options

    so = session_options(threads, spinning)
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    src = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])


def graph_call(sess, pool) -> Callable[[int], object]:
    """``call(i)``: one run of the one-graph session ``sess`` on window ``i`` of ``pool`` (a
    feature-window pool made device windows by ``posegraph.session_feeds``; cycled)."""
    from bpg.runtime.posegraph import session_feeds

    feeds = session_feeds(sess, pool)
    return lambda i: sess.run(None, feeds[i % len(feeds)])


def model_metadata(path: str | Path) -> ModelMetadata:
    """The model file's ``bpg.*`` metadata, read as the runtime reads it."""
    return ModelMetadata.from_props(dict(session(path).get_modelmeta().custom_metadata_map))


def describe_model(path: str | Path) -> dict[str, str]:
    """What the model file's ``bpg.*`` metadata says (as the runtime reads it); ``{"error":
    ...}`` for one that cannot be read."""
    try:
        meta = model_metadata(path)
    except Exception as e:  # noqa: BLE001 - a description, never a failure
        return {"error": repr(e)[:200]}
    return {k: str(getattr(meta, k))[:200] for k in DESCRIBED_KEYS}


def model_record(path: str | Path, source: str) -> dict[str, Any]:
    """The model fields of a results record: path, where it came from, sha256, metadata."""
    return {"model": str(path), "model_source": source,
            "model_sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
            "model_meta": describe_model(path)}


def resolve_model(model: str | Path | None) -> tuple[Path, dict]:
    """(model file, its :func:`model_record`): the one given, else the shipped one, else (an
    installed copy without it) the tiny test model, labelled :data:`TINY_SOURCE`."""
    if model:
        path, source = Path(model), "given"
    elif SHIPPED["shipped"].is_file():
        path, source = SHIPPED["shipped"], "shipped"
    else:
        from .fixtures import write_tiny_model

        path = write_tiny_model(Path(tempfile.mkdtemp(prefix="bpg-bench-")) / "tiny.onnx")
        source = TINY_SOURCE
    return path, model_record(path, source)


@dataclass
class BenchModel:
    """One benchmarked network: its ONNX file and, when built here, its torch module."""

    name: str
    onnx_path: Path
    torch_module: object | None
    source: str  # "registry", "shipped" or "file"
    precision: str
    params: int
    export_s: float

    @property
    def file_bytes(self) -> int:
        return os.path.getsize(self.onnx_path)


def default_model_names() -> list[str]:
    """The four compared networks, plus the shipped file(s) when present."""
    return ["edge", "edge-int8", "paper", "avatarposer"] + [
        n for n, p in SHIPPED.items() if p.is_file()]


def _file_model(name: str, path: Path, source: str, precision: str = "fp32") -> BenchModel:
    """A benchmarked ONNX file not built here (no torch module; parameters: its weights)."""
    import numpy as np
    import onnx

    params = sum(int(np.prod(i.dims)) for i in onnx.load(str(path)).graph.initializer)
    return BenchModel(name, path, None, source, precision, params, 0.0)


def file_models(specs: list[str]) -> dict[str, BenchModel]:
    """``NAME=PATH`` model files to time beside the built ones (e.g. a candidate before it
    ships, or the same weights from two writers), source "file"."""
    out: dict[str, BenchModel] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--file {spec!r}: expected NAME=PATH")
        if name in MODEL_NAMES or name in out or "/" in name:
            raise SystemExit(f"--file {spec!r}: name {name!r} is taken or has a '/'")
        p = Path(path).expanduser()
        if not p.is_file():
            raise SystemExit(f"--file {spec!r}: no such file {p}")
        out[name] = _file_model(name, p, "file")
    return out


def build_models(names: list[str], workdir: Path, seed: int = 0,
                 reuse: bool = False) -> dict[str, BenchModel]:
    """Build, export and (for ``*-int8``) quantise every requested model into ``workdir``;
    ``reuse`` keeps ONNX files an earlier run with the same seed exported there."""
    import torch
    from bpg.export.onnx_export import export_model
    from bpg.export.quantize import quantize_dynamic_int8
    from bpg.models.registry import build_model

    from .fixtures import bench_metadata

    workdir.mkdir(parents=True, exist_ok=True)
    out: dict[str, BenchModel] = {}
    for name in names:
        if name in SHIPPED:
            path = SHIPPED[name]
            if not path.is_file():
                raise FileNotFoundError(f"{path}: no shipped model to benchmark")
            out[name] = _file_model(name, path, "shipped",
                                    "int8" if name.endswith("int8") else "fp32")
    built = [n for n in names if n not in SHIPPED]
    for base in [b for b in BUILT if b in {n.removesuffix("-int8") for n in built}]:
        t0 = time.perf_counter()
        torch.manual_seed(seed)
        module = build_model(base.removesuffix("-nolean")).eval()
        path = workdir / f"{base}.onnx"
        if not (reuse and path.is_file()):
            meta = bench_metadata(base.removesuffix("-nolean"), DEFAULT_WINDOW, 30.0,
                                  "random weights (benchmark)")
            export_model(module, meta, path, lean=not base.endswith("-nolean"))
        params = sum(p.numel() for p in module.parameters())
        out[base] = BenchModel(base, path, module, "registry", "fp32", params,
                               time.perf_counter() - t0)
        if f"{base}-int8" in names:
            t0 = time.perf_counter()
            q = workdir / f"{base}-int8.onnx"
            if not (reuse and q.is_file()):
                quantize_dynamic_int8(path, q)
            out[f"{base}-int8"] = BenchModel(f"{base}-int8", q, None, "registry", "int8",
                                             params, time.perf_counter() - t0)
    return {n: out[n] for n in names if n in out}
