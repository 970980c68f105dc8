"""A tiny ONNX model with the bpg model interface, for server tests and load tests.

The network features (1, window, 54) -> one MatMul + bias -> rot6d (1, 22, 6), wrapped into a
one-graph file (``bpg.export.onegraph.assemble``), with valid bpg metadata and a plausible rest
skeleton. Its outputs depend on every input value, so a wrong window
shows up in comparisons; its weights are random (seeded), so the poses mean nothing. Needs
the ``onnx`` package (train/dev side), not the runtime.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from bpg.runtime.features import DEFAULT_WINDOW, FEATURE_DIM
from bpg.runtime.metadata import ModelMetadata
from bpg.runtime.skeleton import NUM_JOINTS

from .fixtures import rest_offsets


def write_tiny_model(path: str | os.PathLike, *, window: int = DEFAULT_WINDOW, fps: float = 60.0,
                     seed: int = 0, scale: float = 0.002) -> Path:
    """Write the tiny model to ``path`` and return it."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    w = (rng.standard_normal((window * FEATURE_DIM, NUM_JOINTS * 6)) * scale).astype(np.float32)
    b = np.tile(np.array([1, 0, 0, 0, 1, 0], np.float32), NUM_JOINTS)
    meta = ModelMetadata(config="tiny-test", window=window, fps=fps,
                         rest_offsets=rest_offsets().tolist(),
                         training_data="none (random weights, tests only)")
    graph = helper.make_graph(
        [
            helper.make_node("Reshape", ["features", "flat_shape"], ["flat"]),
            helper.make_node("MatMul", ["flat", "w"], ["mm"]),
            helper.make_node("Add", ["mm", "b"], ["out"]),
            helper.make_node("Reshape", ["out", "out_shape"], ["rot6d"]),
        ],
        "bpg_tiny",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, [1, window, FEATURE_DIM])],
        [helper.make_tensor_value_info("rot6d", TensorProto.FLOAT, [1, NUM_JOINTS, 6])],
        initializer=[
            numpy_helper.from_array(np.array([1, window * FEATURE_DIM], np.int64), "flat_shape"),
            numpy_helper.from_array(np.array([1, NUM_JOINTS, 6], np.int64), "out_shape"),
            numpy_helper.from_array(w, "w"),
            numpy_helper.from_array(b, "b"),
        ],
    )
    from bpg.export.onegraph import assemble

    core = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    core.ir_version = 8
    model = assemble(core, meta)
    onnx.checker.check_model(model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, path)
    return path
