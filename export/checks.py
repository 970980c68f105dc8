"""Structural checks every exported ONNX file must pass before it is written or shipped.

A file passes if: ``onnx.checker`` (full check) accepts it; strict, type-checked shape
inference succeeds; every tensor (graph inputs, outputs, initialisers and every node output,
subgraphs included) has a fully static shape; every op is in the default ONNX domain (plus
``com.microsoft`` for int8 files, where onnxruntime's quantiser may emit contrib ops); no
data-dependent op (NonZero, ScatterND, Compress) is present; the graph inputs and outputs
are those of a one-graph file (``bpg.runtime.posegraph.graph_inputs`` / ``graph_outputs``,
float32, static); and the ``bpg.*`` metadata is present and valid.
"""

from __future__ import annotations

import os
from pathlib import Path

import onnx
from bpg.runtime import posegraph as pg
from bpg.runtime.metadata import MetadataError, ModelMetadata
from onnx import shape_inference

DEFAULT_DOMAINS = frozenset({"", "ai.onnx"})
#: Extra domain allowed in int8 files only (onnxruntime contrib quantisation ops).
INT8_EXTRA_DOMAINS = frozenset({"com.microsoft"})
#: Ops whose output shape depends on the data: never allowed in a shipped model.
FORBIDDEN_OPS = frozenset({"NonZero", "ScatterND", "Compress"})


class ExportCheckError(RuntimeError):
    """An exported model file fails a structural check; the message says which and where."""


def _iter_graphs(graph: onnx.GraphProto):
    yield graph
    for node in graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                yield from _iter_graphs(attr.g)
            elif attr.type == onnx.AttributeProto.GRAPHS:
                for g in attr.graphs:
                    yield from _iter_graphs(g)


def _static_shape(vi: onnx.ValueInfoProto) -> tuple[int, ...] | str:
    """The static shape of a value, or a string saying why it is not static."""
    t = vi.type
    if not t.HasField("tensor_type"):
        return f"non-tensor type {t.WhichOneof('value')}"
    if not t.tensor_type.HasField("shape"):
        return "unknown rank"
    dims = []
    for d in t.tensor_type.shape.dim:
        if d.HasField("dim_value") and d.dim_value > 0:
            dims.append(int(d.dim_value))
        elif d.HasField("dim_value") and d.dim_value == 0:
            dims.append(0)
        elif d.HasField("dim_param"):
            return f"symbolic dimension {d.dim_param!r}"
        else:
            return "unknown dimension"
    return tuple(dims)


def check_domains(model: onnx.ModelProto, allowed: frozenset[str]) -> None:
    for op in model.opset_import:
        if op.domain not in allowed:
            raise ExportCheckError(
                f"model imports opset domain {op.domain!r}; allowed: {sorted(allowed)}"
            )
    for g in _iter_graphs(model.graph):
        for node in g.node:
            if node.domain not in allowed:
                raise ExportCheckError(
                    f"node {node.name!r} op {node.op_type!r} is in domain {node.domain!r}, "
                    f"outside the allowed {sorted(allowed)}"
                )
    if model.functions:
        names = [f.name for f in model.functions]
        raise ExportCheckError(f"model carries local functions {names}; inline them on export")


def check_forbidden_ops(model: onnx.ModelProto) -> None:
    for g in _iter_graphs(model.graph):
        for node in g.node:
            if node.op_type in FORBIDDEN_OPS:
                raise ExportCheckError(
                    f"node {node.name!r} uses data-dependent op {node.op_type}; "
                    f"forbidden: {sorted(FORBIDDEN_OPS)}"
                )


def check_static_shapes(inferred: onnx.ModelProto) -> None:
    """Every tensor of the (shape-inferred) model has a static shape."""
    for g in _iter_graphs(inferred.graph):
        known: dict[str, onnx.ValueInfoProto] = {}
        for kind, vis in (("input", g.input), ("output", g.output), ("value", g.value_info)):
            for vi in vis:
                shape = _static_shape(vi)
                if isinstance(shape, str):
                    raise ExportCheckError(f"graph {g.name!r} {kind} {vi.name!r}: {shape}")
                known[vi.name] = vi
        inits = {i.name for i in g.initializer} | {i.values.name for i in g.sparse_initializer}
        for node in g.node:
            for out in node.output:
                if out and out not in known and out not in inits:
                    raise ExportCheckError(
                        f"shape inference could not determine the shape of {out!r} "
                        f"(output of {node.op_type} node {node.name!r}): not static"
                    )


def _expect_io(vi: onnx.ValueInfoProto, name: str, shape: tuple[int, ...], kind: str) -> None:
    if vi.name != name:
        raise ExportCheckError(f"graph {kind} is named {vi.name!r}, metadata says {name!r}")
    got = _static_shape(vi)
    if got != shape:
        raise ExportCheckError(f"graph {kind} {name!r} has shape {got}, expected {shape}")
    if vi.type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
        raise ExportCheckError(f"graph {kind} {name!r} is not float32")


def read_metadata(model: onnx.ModelProto) -> ModelMetadata:
    props = {p.key: p.value for p in model.metadata_props}
    try:
        return ModelMetadata.from_props(props)
    except MetadataError as e:
        raise ExportCheckError(f"metadata invalid: {e}") from e


def check_model(
    model: onnx.ModelProto, *, precision: str | None = None
) -> ModelMetadata:
    """Run every check on an in-memory model; return its metadata or raise ExportCheckError.

    ``precision`` ("fp32"/"int8"), if given, must match the metadata. ``com.microsoft`` ops are
    allowed only when the metadata says int8.
    """
    try:
        onnx.checker.check_model(model, full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as e:
        raise ExportCheckError(f"onnx.checker rejected the model: {e}") from e
    try:
        inferred = shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
    except (onnx.shape_inference.InferenceError, onnx.checker.ValidationError) as e:
        raise ExportCheckError(f"strict shape inference failed: {e}") from e
    meta = read_metadata(model)
    if precision is not None and meta.precision != precision:
        raise ExportCheckError(f"metadata precision {meta.precision!r}, expected {precision!r}")
    if meta.precision not in ("fp32", "int8"):
        raise ExportCheckError(f"unknown precision {meta.precision!r}")
    allowed = DEFAULT_DOMAINS | (INT8_EXTRA_DOMAINS if meta.precision == "int8" else frozenset())
    check_domains(model, allowed)
    check_forbidden_ops(model)
    check_static_shapes(inferred)
    g = model.graph
    init_names = {i.name for i in g.initializer}
    real_inputs = [i for i in g.input if i.name not in init_names]
    want_in = pg.graph_inputs(int(meta.window))
    want_out = pg.graph_outputs()
    if [i.name for i in real_inputs] != list(want_in):
        raise ExportCheckError(f"graph inputs {[i.name for i in real_inputs]}, a one-graph "
                               f"file has {list(want_in)}")
    if [o.name for o in g.output] != list(want_out):
        raise ExportCheckError(f"graph outputs {[o.name for o in g.output]}, a one-graph "
                               f"file has {list(want_out)}")
    for vi in real_inputs:
        _expect_io(vi, vi.name, want_in[vi.name], "input")
    for vi in g.output:
        _expect_io(vi, vi.name, want_out[vi.name], "output")
    if meta.input_name != pg.INPUT_POSES or meta.output_name != pg.OUTPUT_QUAT:
        raise ExportCheckError(f"metadata names input {meta.input_name!r} / output "
                               f"{meta.output_name!r}, the graph has {pg.INPUT_POSES!r} / "
                               f"{pg.OUTPUT_QUAT!r}")
    return meta


def check_model_file(path: str | os.PathLike, *, precision: str | None = None) -> ModelMetadata:
    """Load ``path`` (it must be self-contained: no external data) and :func:`check_model` it."""
    path = Path(path)
    if not path.is_file():
        raise ExportCheckError(f"{path}: no such model file")
    model = onnx.load(str(path), load_external_data=False)
    for init in model.graph.initializer:
        if init.data_location == onnx.TensorProto.EXTERNAL:
            raise ExportCheckError(
                f"{path}: initializer {init.name!r} is stored as external data; "
                "the shipped file must be self-contained"
            )
    return check_model(model, precision=precision)
