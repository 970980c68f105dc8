"""The networks a benchmark runs: torch modules and their ONNX files, same weights in both.

Source of each model, in order of preference:

1. ``bpg.models.registry.build_model(name)`` (BPG-edge, BPG-paper, AvatarPoser), random
   weights from a fixed seed unless a checkpoint is given; exported with
   ``bpg.export.onnx_export.export_model`` and quantised with ``bpg.export.quantize`` (or
   onnxruntime's dynamic quantiser) for int8;
2. if the registry is not importable yet: bench-local stand-ins with the same interface
   (``StandInPoseNet`` for edge, an AvatarPoser-shaped Transformer, and a BPG-paper-shaped
   network whose cost is dominated by the six large edge MLPs). Results then say
   ``source = "stand-in"``; they test the harness, not the real networks.

Latency does not depend on the weight values (no data-dependent ops, no sparsity), so random
weights time the same as trained ones; accuracy figures (tracking loss) need the real files.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bpg.runtime import default_model_path
from bpg.runtime.features import DEFAULT_WINDOW, FEATURE_DIM
from bpg.runtime.skeleton import NUM_JOINTS

log = logging.getLogger("bpg.bench")

#: ``edge-nolean``: the edge network exported without the lean rewrite (bpg export --no-lean),
#: for the lean-vs-plain comparison of the one-graph file.
MODEL_NAMES = ("edge", "edge-int8", "edge-nolean", "paper", "avatarposer", "shipped",
               "shipped-int8")
SHIPPED_FP32 = default_model_path()
SHIPPED_INT8 = SHIPPED_FP32.with_name("bpg_edge_int8.onnx")

def default_rest_offsets() -> np.ndarray:
    """(22, 3) offsets of the bench's one rest skeleton (:data:`bpg.bench.fixtures.REST_POSITIONS`),
    the FK skeleton of random-weight models; offsets[0] is zero (pelvis at root)."""
    from .fixtures import rest_offsets

    return rest_offsets()


@dataclass
class BenchModel:
    """One benchmarked network: its torch module (None for int8), its ONNX file, provenance."""

    name: str
    onnx_path: Path
    torch_module: object | None
    source: str  # "registry", "stand-in", "shipped"
    precision: str
    params: int
    export_s: float

    @property
    def file_bytes(self) -> int:
        return os.path.getsize(self.onnx_path)


def onnx_params(path: Path) -> int:
    """Number of weight values stored in an ONNX file (its initialisers)."""
    import onnx

    return int(sum(int(np.prod(i.dims)) for i in onnx.load(str(path)).graph.initializer))


def default_model_names() -> list[str]:
    """The four compared networks, plus the shipped file(s) when present."""
    names = ["edge", "edge-int8", "paper", "avatarposer"]
    names += [n for n, p in (("shipped", SHIPPED_FP32), ("shipped-int8", SHIPPED_INT8))
              if p.is_file()]
    return names


def registry_available() -> bool:
    try:
        import bpg.models.registry  # noqa: F401
    except ImportError:
        return False
    return True


# ---------------------------------------------------------------- stand-ins (torch, lazy)


def _standin(name: str, seed: int = 0):
    """A stand-in torch module for ``name`` (edge / paper / avatarposer), eval mode."""
    import torch
    from torch import nn

    torch.manual_seed(seed)
    name = name.removesuffix("-nolean")
    if name == "edge":
        from bpg.export.standin import standin_model

        return standin_model(seed)

    class AvatarPoserLike(nn.Module):
        """Linear 54->256, 3-layer Transformer encoder (8 heads, ff 2048), last token,
        two MLP heads (REFERENCE section 6: about 4.1 M parameters)."""

        def __init__(self) -> None:
            super().__init__()
            self.embed = nn.Linear(FEATURE_DIM, 256)
            layer = nn.TransformerEncoderLayer(256, 8, 2048, dropout=0.0, batch_first=True)
            self.encoder = nn.TransformerEncoder(layer, 3, enable_nested_tensor=False)
            self.root_head = nn.Sequential(nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 6))
            self.body_head = nn.Sequential(nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 126))

        def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
            h = self.encoder(self.embed(x))[:, -1]
            rot = torch.cat([self.root_head(h), self.body_head(h)], dim=-1)
            return {"rot6d": rot.reshape(x.shape[0], NUM_JOINTS, 6)}

    class PaperLike(nn.Module):
        """Cost-shaped like BPG-paper: temporal convs to 22 nodes of width 192, then three
        graph layers whose 22x22 adjacency comes from two edge MLPs each
        (4224 -> 2112 -> 43 and 4224 -> 2112 -> 210; REFERENCE section 5)."""

        def __init__(self, width: int = 192) -> None:
            super().__init__()
            self.width = width
            self.conv1 = nn.Conv1d(FEATURE_DIM, 256, 5, padding=2)
            self.conv2 = nn.Conv1d(256, 256, 3, padding=1)
            self.pool = nn.AvgPool1d(DEFAULT_WINDOW // 4)
            self.to_nodes = nn.Linear(256 * 4, NUM_JOINTS * width)
            n = NUM_JOINTS * width
            self.bone_mlps = nn.ModuleList(
                nn.Sequential(nn.Linear(n, n // 2), nn.ReLU(), nn.Linear(n // 2, 43))
                for _ in range(3))
            self.latent_mlps = nn.ModuleList(
                nn.Sequential(nn.Linear(n, n // 2), nn.ReLU(), nn.Linear(n // 2, 210))
                for _ in range(3))
            self.self_w = nn.ModuleList(nn.Linear(width, width) for _ in range(3))
            self.nbr_w = nn.ModuleList(nn.Linear(width, width) for _ in range(3))
            # upper-triangular values -> 22x22 through a constant 0/1 matrix (static shapes)
            iu = torch.triu_indices(NUM_JOINTS, NUM_JOINTS)
            scatter = torch.zeros(iu.shape[1], NUM_JOINTS * NUM_JOINTS)
            scatter[torch.arange(iu.shape[1]), iu[0] * NUM_JOINTS + iu[1]] = 1.0
            self.register_buffer("scatter", scatter)
            self.out = nn.Linear(width, 6)

        def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
            b = x.shape[0]
            h = torch.relu(self.conv2(torch.relu(self.conv1(x.transpose(1, 2)))))
            h = self.pool(h)
            nodes = self.to_nodes(h.reshape(b, -1)).reshape(b, NUM_JOINTS, self.width)
            for k in range(3):
                flat = nodes.reshape(b, -1)
                vals = torch.cat([self.bone_mlps[k](flat), self.latent_mlps[k](flat)], dim=-1)
                adj = (vals @ self.scatter).reshape(b, NUM_JOINTS, NUM_JOINTS)
                adj = torch.softmax(adj + adj.transpose(1, 2), dim=-1)
                nodes = nodes + torch.relu(self.self_w[k](nodes) + adj @ self.nbr_w[k](nodes))
            return {"rot6d": self.out(nodes)}

    module = {"avatarposer": AvatarPoserLike, "paper": PaperLike}[name]()
    return module.eval()


# ---------------------------------------------------------------- building and exporting


def _metadata(config: str, precision: str = "fp32"):
    from bpg.runtime.metadata import ModelMetadata

    return ModelMetadata(config=config, window=DEFAULT_WINDOW, fps=30.0,
                         rest_offsets=default_rest_offsets().tolist(),
                         training_data="random weights (benchmark)", precision=precision)


def _attach_metadata(path: Path, meta) -> None:
    import onnx

    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for k, v in meta.to_props().items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(path))


def export_onnx(module, config: str, path: Path, lean: bool = True) -> Path:
    """Export ``module`` with the project exporter if present, else plain torch.onnx."""
    import torch

    meta = _metadata(config)
    try:
        from bpg.export.onnx_export import export_model

        return export_model(module, meta, path, lean=lean)
    except ImportError:
        pass
    except Exception as e:  # the project exporter rejected a stand-in: fall back, say so
        log.warning("export_model failed for %s (%s); using torch.onnx.export", config, e)

    class Wrap(torch.nn.Module):
        def __init__(self, m) -> None:
            super().__init__()
            self.m = m

        def forward(self, x):
            out = self.m(x)
            return out["rot6d"] if isinstance(out, dict) else out

    import onnx
    from bpg.export.onegraph import assemble

    with torch.no_grad():
        torch.onnx.export(Wrap(module).eval(), (torch.zeros(meta.feature_shape),), str(path),
                          input_names=["features"], output_names=["rot6d"],
                          opset_version=18, dynamo=False)
    onnx.save(assemble(onnx.load(str(path)), meta), str(path))
    return path


def quantize_int8(fp32_path: Path, out_path: Path) -> Path:
    """Dynamic int8 copy: the project's quantiser if present, else onnxruntime's."""
    try:
        from bpg.export.quantize import quantize_dynamic_int8

        return Path(quantize_dynamic_int8(fp32_path, out_path))
    except ImportError:
        pass
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(fp32_path), str(out_path), weight_type=QuantType.QInt8)
    import onnx
    from bpg.runtime.metadata import ModelMetadata  # precision flag in the metadata

    props = {p.key: p.value for p in onnx.load(str(out_path)).metadata_props}
    if "bpg.precision" in props:
        meta = ModelMetadata.from_props(props)
        meta.precision = "int8"
        _attach_metadata(out_path, meta)
    return out_path


def build_torch(name: str, seed: int = 0) -> tuple[object, str]:
    """(eval-mode torch module, source) for a base model name (edge, paper, avatarposer)."""
    if registry_available():
        import torch
        from bpg.models.registry import build_model

        torch.manual_seed(seed)
        return build_model(name.removesuffix("-nolean")).eval(), "registry"
    return _standin(name, seed), "stand-in"


def prepare_models(names: list[str], workdir: Path, seed: int = 0,
                   force_standin: bool = False, reuse: bool = False) -> dict[str, BenchModel]:
    """Build, export and (for ``*-int8``) quantise every requested model into ``workdir``.

    ``reuse``: keep ONNX files already in ``workdir`` (exported by an earlier run with the
    same seed) instead of exporting again; the torch module is rebuilt with the same seed.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    out: dict[str, BenchModel] = {}
    for name, path in (("shipped", SHIPPED_FP32), ("shipped-int8", SHIPPED_INT8)):
        if name in names:
            if not path.is_file():
                raise FileNotFoundError(f"{path}: no shipped model to benchmark")
            out[name] = BenchModel(name, path, None, "shipped",
                                   "int8" if name.endswith("int8") else "fp32",
                                   onnx_params(path), 0.0)
    names_built = [n for n in names if not n.startswith("shipped")]
    bases = sorted({n.removesuffix("-int8") for n in names_built}, key=MODEL_NAMES.index)
    for base in bases:
        t0 = time.perf_counter()
        if force_standin:
            module, source = _standin(base, seed), "stand-in"
        else:
            module, source = build_torch(base, seed)
        path = workdir / f"{base}.onnx"
        if not (reuse and path.is_file()):
            path = export_onnx(module, base.removesuffix("-nolean"), path,
                               lean=not base.endswith("-nolean"))
        params = sum(p.numel() for p in module.parameters())
        out[base] = BenchModel(base, path, module, source, "fp32", params,
                               time.perf_counter() - t0)
        if f"{base}-int8" in names:
            t0 = time.perf_counter()
            q = workdir / f"{base}-int8.onnx"
            if not (reuse and q.is_file()):
                q = quantize_int8(path, q)
            out[f"{base}-int8"] = BenchModel(f"{base}-int8", q, None, source, "int8", params,
                                             time.perf_counter() - t0)
    return {n: out[n] for n in names if n in out}


def tiny_onnx_model(path: Path, seed: int = 0) -> Path:
    """A very small valid bpg model built with onnx.helper (no torch): flatten the window,
    one Gemm to 132 values, reshape to (1, 22, 6), plus an identity-6D bias. For tests."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    n_in = DEFAULT_WINDOW * FEATURE_DIM
    w = (rng.standard_normal((n_in, NUM_JOINTS * 6)) * 0.01).astype(np.float32)
    b = np.tile(np.array([1, 0, 0, 0, 1, 0], np.float32), NUM_JOINTS)
    meta = _metadata("tiny")
    nodes = [
        helper.make_node("Flatten", ["features"], ["flat"], axis=1),
        helper.make_node("Gemm", ["flat", "w", "b"], ["y"]),
        helper.make_node("Reshape", ["y", "shape"], ["rot6d"]),
    ]
    graph = helper.make_graph(
        nodes, "tiny",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, list(meta.feature_shape))],
        [helper.make_tensor_value_info("rot6d", TensorProto.FLOAT, [1, NUM_JOINTS, 6])],
        initializer=[numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b"),
                     numpy_helper.from_array(np.array([1, NUM_JOINTS, 6], np.int64), "shape")])
    from bpg.export.onegraph import assemble

    core = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    core.ir_version = 9
    onnx.save(assemble(core, meta), str(path))
    return path
