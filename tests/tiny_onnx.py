"""The tests' tiny ONNX models (bench/fixtures.py's, with the tests' defaults; no torch) and a
synthetic full-body motion to derive device poses from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from bpg.bench import fixtures
from bpg.bench.fixtures import rest_offsets
from bpg.runtime.kinematics import forward_kinematics
from bpg.runtime.metadata import ModelMetadata
from bpg.runtime.rotations import axis_angle_to_matrix, matrix_to_quat
from bpg.runtime.skeleton import NUM_JOINTS, SENSOR_JOINTS

#: The rest skeleton of bench/fixtures.py (the pelvis at the root translation).
REST_OFFSETS = rest_offsets()


def tiny_metadata(window: int = 8, fps: float = 30.0, **kw) -> ModelMetadata:
    return ModelMetadata(config="tiny-test", window=window, fps=fps,
                         rest_offsets=REST_OFFSETS.tolist(), training_data="none (test)", **kw)


def tiny_model(window: int = 8, fps: float = 30.0, *, seed: int = 0, scale: float = 0.02,
               nan_above: float | None = None, metadata: bool = True) -> onnx.ModelProto:
    """The one-graph tiny model of bench/fixtures.py with the tests' defaults (an 8-frame
    window, larger weights); without bpg metadata if not ``metadata``."""
    model = fixtures.tiny_model(tiny_metadata(window, fps), seed=seed, scale=scale,
                                nan_above=nan_above)
    if not metadata:
        del model.metadata_props[:]
    return model


def tiny_core(window: int = 8, *, seed: int = 0, scale: float = 0.02,
              nan_above: float | None = None) -> onnx.ModelProto:
    """The network graph alone: features (1, W, 54) -> rot6d (1, 22, 6)."""
    return fixtures.tiny_network(window, seed=seed, scale=scale, nan_above=nan_above)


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
