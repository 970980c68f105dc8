"""Tiny ONNX models with valid bpg metadata, built with ``onnx.helper`` (no torch), for tests.

The network is ``features (1, W, 54) -> rot6d (1, 22, 6)``: a fixed random linear map of the
window added to the identity 6D, so outputs are valid rotations that depend on every input
value; :func:`tiny_model` wraps it into a one-graph file (``bpg.export.onegraph.assemble``:
device window + rest skeleton in, body out). With ``nan_above`` the output becomes NaN
whenever the last frame's head height exceeds it.
Also a synthetic full-body motion to derive device poses from.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from bpg.bench.fixtures import rest_offsets
from bpg.runtime.features import FEATURE_DIM
from bpg.runtime.kinematics import forward_kinematics
from bpg.runtime.metadata import ModelMetadata
from bpg.runtime.rotations import axis_angle_to_matrix, matrix_to_quat
from bpg.runtime.skeleton import NUM_JOINTS, SENSOR_JOINTS
from onnx import TensorProto, helper, numpy_helper

#: The rest skeleton of bench/fixtures.py (the pelvis at the root translation).
REST_OFFSETS = rest_offsets()


def tiny_metadata(window: int = 8, fps: float = 30.0, **kw) -> ModelMetadata:
    return ModelMetadata(config="tiny-test", window=window, fps=fps,
                         rest_offsets=REST_OFFSETS.tolist(), training_data="none (test)", **kw)


def tiny_model(window: int = 8, fps: float = 30.0, *, seed: int = 0, scale: float = 0.02,
               nan_above: float | None = None, metadata: bool = True) -> onnx.ModelProto:
    """The one-graph file of :func:`tiny_core` (without bpg metadata if not ``metadata``)."""
    from bpg.export.onegraph import assemble

    model = assemble(tiny_core(window, seed=seed, scale=scale, nan_above=nan_above),
                     tiny_metadata(window, fps))
    if not metadata:
        del model.metadata_props[:]
    onnx.checker.check_model(model)
    return model


def tiny_core(window: int = 8, *, seed: int = 0, scale: float = 0.02,
              nan_above: float | None = None) -> onnx.ModelProto:
    """The network graph alone: features (1, W, 54) -> rot6d (1, 22, 6)."""
    rng = np.random.default_rng(seed)
    w = (rng.standard_normal((window * FEATURE_DIM, NUM_JOINTS * 6)) * scale).astype(np.float32)
    bias = np.tile(np.array([1, 0, 0, 0, 1, 0], np.float32), NUM_JOINTS)
    inits = [
        numpy_helper.from_array(np.array([1, window * FEATURE_DIM], np.int64), "shape_in"),
        numpy_helper.from_array(np.array([1, NUM_JOINTS, 6], np.int64), "shape_out"),
        numpy_helper.from_array(w, "W"),
        numpy_helper.from_array(bias, "b"),
    ]
    nodes = [
        helper.make_node("Reshape", ["features", "shape_in"], ["flat"]),
        helper.make_node("MatMul", ["flat", "W"], ["mm"]),
        helper.make_node("Add", ["mm", "b"], ["lin"]),
    ]
    if nan_above is None:
        nodes.append(helper.make_node("Reshape", ["lin", "shape_out"], ["rot6d"]))
    else:
        inits += [
            numpy_helper.from_array(np.array([window - 1, 13], np.int64), "st"),
            numpy_helper.from_array(np.array([window, 14], np.int64), "en"),
            numpy_helper.from_array(np.array([1, 2], np.int64), "ax"),
            numpy_helper.from_array(np.array(nan_above, np.float32), "thr"),
            numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
        ]
        nodes += [
            helper.make_node("Reshape", ["lin", "shape_out"], ["r0"]),
            helper.make_node("Slice", ["features", "st", "en", "ax"], ["hy"]),
            helper.make_node("Sub", ["thr", "hy"], ["d"]),
            helper.make_node("Sqrt", ["d"], ["sq"]),
            helper.make_node("Mul", ["sq", "zero"], ["z"]),
            helper.make_node("Add", ["r0", "z"], ["rot6d"]),
        ]
    graph = helper.make_graph(
        nodes, "tiny_bpg",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, [1, window, FEATURE_DIM])],
        [helper.make_tensor_value_info("rot6d", TensorProto.FLOAT, [1, NUM_JOINTS, 6])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def save_tiny_model(path: str | Path, **kw) -> Path:
    path = Path(path)
    onnx.save(tiny_model(**kw), str(path))
    return path


def synthetic_body(timestamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A smooth walking-ish full-body motion at the given times: (T, 22, 3, 3), (T, 22, 3)."""
    t = np.asarray(timestamps, dtype=np.float64)
    n = len(t)
    aa = np.zeros((n, NUM_JOINTS, 3))
    ph = 2 * np.pi * 1.1 * t
    aa[:, 0, 1] = 0.3 * np.sin(0.5 * ph)  # turning
    aa[:, 1, 0] = 0.5 * np.sin(ph)
    aa[:, 2, 0] = -0.5 * np.sin(ph)
    aa[:, 4, 0] = 0.4 * (1 + np.sin(ph + 1))
    aa[:, 5, 0] = 0.4 * (1 - np.sin(ph + 1))
    aa[:, 15, 0] = 0.2 * np.sin(0.7 * ph)
    aa[:, 16, 2] = -1.1 + 0.2 * np.sin(ph)
    aa[:, 17, 2] = 1.1 + 0.2 * np.sin(ph)
    aa[:, 18, 1] = 0.6 + 0.3 * np.sin(ph)
    aa[:, 19, 1] = -0.6 - 0.3 * np.sin(ph)
    root = np.stack([0.3 * np.sin(0.3 * ph), 0.95 + 0.02 * np.sin(2 * ph), 0.8 * t], -1)
    return forward_kinematics(axis_angle_to_matrix(aa), REST_OFFSETS, root)


def device_poses(timestamps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, 7) [p, q(w,x,y,z)] head, left, right poses of :func:`synthetic_body`."""
    g, p = synthetic_body(timestamps)
    out = []
    for j in SENSOR_JOINTS:
        out.append(np.concatenate([p[:, j], matrix_to_quat(g[:, j])], -1))
    return tuple(out)
