"""What benchmarks and tests run on: the rest skeleton, synthetic motions and device streams, a
tiny ONNX model, and the benchmarks' inputs from the test split when a motion cache is at hand,
built before any timing (numpy + runtime; onnx only to build the model)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bpg.runtime.features import (
    DEFAULT_WINDOW,
    FEATURE_DIM,
    sequence_features,
    sequence_windows,
)
from bpg.runtime.kinematics import forward_kinematics, offsets_from_rest_positions
from bpg.runtime.metadata import ModelMetadata
from bpg.runtime.rotations import axis_angle_to_matrix, matrix_to_quat
from bpg.runtime.skeleton import NUM_JOINTS, SENSOR_JOINTS

from .env import REPO_ROOT

#: An approximate SMPL-like rest skeleton: world joint positions in metres (Y up, facing +Z,
#: left on +X), round numbers of adult proportions. The FK skeleton of random-weight models
#: and of the synthetic streams; it means nothing anatomically precise.
REST_POSITIONS = np.array([
    [0.00, 0.93, 0.00], [0.07, 0.85, 0.00], [-0.07, 0.85, 0.00], [0.00, 1.04, -0.01],
    [0.09, 0.47, 0.00], [-0.09, 0.47, 0.00], [0.00, 1.17, 0.00], [0.08, 0.07, -0.02],
    [-0.08, 0.07, -0.02], [0.00, 1.23, 0.02], [0.09, 0.02, 0.10], [-0.09, 0.02, 0.10],
    [0.00, 1.44, 0.00], [0.07, 1.36, 0.00], [-0.07, 1.36, 0.00], [0.00, 1.58, 0.03],
    [0.17, 1.39, -0.01], [-0.17, 1.39, -0.01], [0.43, 1.38, -0.03], [-0.43, 1.38, -0.03],
    [0.69, 1.39, -0.02], [-0.69, 1.39, -0.02],
])


#: (22, 3) parent-relative offsets of :data:`REST_POSITIONS` (read-only); offsets[0] is zero
#: (the pelvis at the root translation)
REST_OFFSETS = offsets_from_rest_positions(REST_POSITIONS)
REST_OFFSETS[0] = 0.0
REST_OFFSETS.flags.writeable = False


# --------------------------------------------------------------------------- motion streams


@dataclass
class TrackedMotion:
    """One motion: ground-truth joints and the three device poses per frame."""

    name: str
    fps: float
    joints: np.ndarray  # (T, 22, 3) world positions, metres
    devices: np.ndarray  # (T, 3, 7) [px, py, pz, qw, qx, qy, qz] for head, left, right
    sensor_rot: np.ndarray  # (T, 3, 3, 3)
    sensor_pos: np.ndarray  # (T, 3, 3)

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    def windows(self, window: int = DEFAULT_WINDOW) -> np.ndarray:
        """All causal network inputs (T, window, 54) float32, as the runtime builds them."""
        feats = sequence_features(self.sensor_rot, self.sensor_pos)
        return sequence_windows(feats, window).astype(np.float32)


def tracked_motion(name: str, fps: float, g_rot: np.ndarray, pos: np.ndarray) -> TrackedMotion:
    """A motion's world joint rotations (T, 22, 3, 3) and positions (T, 22, 3) as the devices
    on the head and both wrists would report them."""
    idx = list(SENSOR_JOINTS)
    s_rot, s_pos = g_rot[:, idx], pos[:, idx]
    dev = np.concatenate([s_pos, matrix_to_quat(s_rot)], axis=-1)
    return TrackedMotion(name, fps, pos.astype(np.float32), dev.astype(np.float64),
                         s_rot.astype(np.float64), s_pos.astype(np.float64))


def synthetic_body(timestamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A smooth walking-ish full-body motion at the given times: world rotations (T, 22, 3, 3)
    and positions (T, 22, 3) on :data:`REST_OFFSETS`."""
    t = np.asarray(timestamps, dtype=np.float64)
    aa = np.zeros((len(t), NUM_JOINTS, 3))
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
    return tuple(np.concatenate([p[:, j], matrix_to_quat(g[:, j])], -1) for j in SENSOR_JOINTS)


def synthetic_sequence(num_frames: int = 3000, fps: float = 30.0, seed: int = 0) -> TrackedMotion:
    """:func:`synthetic_body` from t = ``seed`` s as a tracked motion (joints and devices): the
    benchmarks' motion where no test split is at hand."""
    t = np.arange(num_frames) / fps + seed
    return tracked_motion(f"synthetic-{seed}", fps, *synthetic_body(t))


def synthetic_recording(n: int, rate: float, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """(t (n,), poses (n, 3, 7) float32) from t = 1 s: the devices of :func:`synthetic_body`
    ``phase`` s later (the server benchmarks' client streams, one phase per client)."""
    t = np.arange(n) / rate + 1.0
    return t, np.stack(device_poses(t + phase), 1).astype(np.float32)


# --------------------------------------------------------------------------- tiny ONNX model


def tiny_network(window: int = 8, *, seed: int = 0, scale: float = 0.02,
                 nan_above: float | None = None):
    """``features (1, window, 54) -> rot6d (1, 22, 6)``: identity 6D plus a seeded random linear
    map of the window (valid rotations that depend on every input; a wrong window shows); with
    ``nan_above``, NaN when the last frame's head is higher (tests of non-finite outputs)."""
    import onnx
    from bpg.export.onnx_ops import Builder

    rng = np.random.default_rng(seed)
    w = (rng.standard_normal((window * FEATURE_DIM, NUM_JOINTS * 6)) * scale).astype(np.float32)
    b = Builder("tiny")
    x = b.input("features", (1, window, FEATURE_DIM))
    lin = b.ops.reshape(x, (1, window * FEATURE_DIM)) @ b.const(w) + b.const(
        np.tile(np.array([1, 0, 0, 0, 1, 0], np.float32), NUM_JOINTS))
    y = b.ops.reshape(lin, (1, NUM_JOINTS, 6))
    if nan_above is not None:  # + 0 * sqrt(nan_above - head height of the last frame)
        y = y + b.ops.sqrt(nan_above - x[:, window - 1:, 13:14]) * 0.0
    b.nodes[-1].output[0] = "rot6d"
    model = onnx_model("tiny_bpg", b.nodes, {"features": [1, window, FEATURE_DIM]},
                       {"rot6d": [1, NUM_JOINTS, 6]}, b.inits)
    onnx.checker.check_model(model)
    return model


def onnx_model(name: str, nodes: list, inputs: dict, outputs: dict, inits: list):
    """An opset-18 ModelProto of ``nodes`` with float tensors ``inputs`` and ``outputs`` (name ->
    shape): the small graphs the benchmarks and tests write by hand."""
    from onnx import TensorProto, helper

    graph = helper.make_graph(
        nodes, name, [helper.make_tensor_value_info(k, TensorProto.FLOAT, v)
                      for k, v in inputs.items()],
        [helper.make_tensor_value_info(k, TensorProto.FLOAT, v) for k, v in outputs.items()],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    return model


def bench_metadata(config: str, window: int, fps: float, training_data: str,
                   **kw) -> ModelMetadata:
    """Valid metadata on :data:`REST_OFFSETS`: what a random-weight model file carries."""
    return ModelMetadata(config=config, window=window, fps=fps,
                         rest_offsets=REST_OFFSETS.tolist(), training_data=training_data, **kw)


def tiny_metadata(window: int = 8, fps: float = 30.0, **kw) -> ModelMetadata:
    """:func:`bench_metadata` of a tiny model."""
    return bench_metadata("tiny-test", window, fps, "none (random weights, tests only)", **kw)


def tiny_model(window: int = 8, fps: float = 30.0, *, seed: int = 0, scale: float = 0.02,
               nan_above: float | None = None, metadata: bool = True, hand_reach: str = "none"):
    """The one-graph file of :func:`tiny_network` (``bpg.export.onegraph.assemble``: device
    window + rest skeleton in, body out; ``hand_reach`` its last stage) with
    :func:`tiny_metadata` as its ``bpg.*`` properties (none if not ``metadata``)."""
    import onnx
    from bpg.export.onegraph import assemble

    model = assemble(tiny_network(window, seed=seed, scale=scale, nan_above=nan_above),
                     tiny_metadata(window, fps, hand_reach=hand_reach))
    onnx.checker.check_model(model)
    if not metadata:
        del model.metadata_props[:]
    return model


def save_tiny_model(path: str | os.PathLike, **kw) -> Path:
    """Write :func:`tiny_model` (keyword arguments as there) to ``path``."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(tiny_model(**kw), str(path))
    return path


def write_tiny_model(path: str | os.PathLike) -> Path:
    """The tiny model at the real model's window and rate (40 frames, 60 Hz) with small
    weights: what the server and soak benchmarks run when no trained model is at hand."""
    return save_tiny_model(path, window=DEFAULT_WINDOW, fps=60.0, scale=0.002)


# --------------------------------------------------------------------------- benchmark inputs


DEFAULT_CACHE = REPO_ROOT / "cache"
TEST_SPLIT = REPO_ROOT / "models" / "data_split" / "bandai_test.txt"


def real_test_sequences(cache: Path | str | None = None, limit: int | None = None,
                        min_frames: int = 200, split: Path = TEST_SPLIT) -> list[TrackedMotion]:
    """Test-split sequences from the cache (default ./cache), or [] if it or the split is absent."""
    from bpg.models.dataset import find_motion_files, load_split_stems  # numpy + runtime only
    from bpg.runtime.io.motion import Motion

    cache = Path(cache or DEFAULT_CACHE)
    if not Path(split).is_file() or not cache.is_dir():
        return []
    try:
        files = find_motion_files(cache, load_split_stems(str(split)))
    except FileNotFoundError:
        return []
    out = []
    for f in files:
        m = Motion.load(f)
        if m.num_frames >= min_frames:
            g_rot, pos = m.global_pose(np.float64)
            out.append(tracked_motion(f"{f.parent.name}/{f.stem}", float(m.fps), g_rot, pos))
        if limit is not None and len(out) >= limit:
            break
    return out


def benchmark_inputs(cache: Path = DEFAULT_CACHE, pool: int = 2048, seed: int = 0,
                     window: int = DEFAULT_WINDOW) -> tuple[str, np.ndarray, TrackedMotion]:
    """(description, window pool (pool, 1, window, 54) float32, a stream sequence)."""
    seqs = real_test_sequences(cache, limit=8)
    if seqs:
        wins = np.concatenate([s.windows(window) for s in seqs])
        desc = f"real test windows ({len(seqs)} test sequences from {cache})"
        stream = max(seqs, key=lambda s: s.num_frames)
    else:
        stream = synthetic_sequence(seed=seed)
        wins = stream.windows(window)
        desc = "synthetic motion (no motion cache/test split found)"
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(wins), size=min(pool, len(wins)), replace=False)
    return desc, np.ascontiguousarray(wins[pick][:, None]), stream
