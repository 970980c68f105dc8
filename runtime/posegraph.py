"""The one-graph model's input and output contract, and its numpy reference.

A one-graph model file (``docs/export.md``) takes the resampled, calibrated device window
(``poses`` (1, W + 2, 3, 7): per model frame and sensor ``[px, py, pz, qw, qx, qy, qz]`` in the
bpg frame) and a rest skeleton, and returns local quaternions, joint positions and the root
translation. This module holds that contract: the window layout, the graph's inputs and
outputs, the device window -> network input step (:func:`window_features`, written once
against a tiny array namespace ``ops`` and run both on numpy (:data:`NUMPY`) and on graph
values by the exporter; the per-frame formula is :func:`frame_features`, which
``bpg.runtime.features`` and so the training data use) and the numpy reference of the body
outputs (:func:`body_outputs`). The conversions and FK themselves are the one implementation
in ``bpg.runtime.rotations`` and ``bpg.runtime.kinematics``; the graph computes the same
values in a form with few ONNX nodes (``bpg.export.graph_maths``), tested against them
(``tests/test_posegraph.py``). The runtime never imports torch or the exporter.

Window layout (``W`` = the model's window): slots ``0 .. W-1`` hold the last ``W`` model ticks,
oldest first (at the start of a stream the missing ones repeat the first tick), slot ``W`` the
pose one model frame before the current input frame (``t - 1/fps``, interpolated) and slot
``W + 1`` the current pose. Feature frame ``i < W - 1`` is tick ``i + 1`` against tick ``i``;
the last feature frame is the current pose against slot ``W``: the same windows as
:func:`bpg.runtime.features.sequence_windows` at the model's rate, and at any other rate the
windows of the streaming runtime (docs/runtime.md "Rates and resampling").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import kinematics, rotations
from .features import FEATURE_DIM, NUM_SENSORS
from .skeleton import NUM_JOINTS

POSE_DIM = 7  # px, py, pz, qw, qx, qy, qz


# ------------------------------------------------------------------ vector maths for any ops

def _roll_maps() -> tuple[np.ndarray, np.ndarray]:
    """(3, 6) and (6, 3): ``a x b = ((a @ A) * (b @ B)) @ D`` with A = [yzx | zxy],
    B = [zxy | yzx], D = [I; -I] (a_y b_z - a_z b_y, ...)."""
    e = np.eye(3)
    yzx, zxy = e[:, [1, 2, 0]], e[:, [2, 0, 1]]
    return np.concatenate([yzx, zxy], 1), np.concatenate([zxy, yzx], 1)


ROLL_A, ROLL_B = _roll_maps()
ROLL_D = np.concatenate([np.eye(3), -np.eye(3)], 0)


def cross(ops: Any, a, b):
    """Cross product on the last axis: two constant products, one Mul, one constant sum
    (the graph's form; on numpy the same numbers as ``np.cross``)."""
    return ((a @ ops.const(ROLL_A, a)) * (b @ ops.const(ROLL_B, b))) @ ops.const(ROLL_D, a)


class _NumpyOps:
    """The handful of array functions the maths below needs, for numpy arrays."""

    @staticmethod
    def cat(xs, axis: int):
        return np.concatenate(xs, axis=axis)

    @staticmethod
    def stack(xs, axis: int):
        return np.stack(xs, axis=axis)

    sqrt = staticmethod(np.sqrt)
    where = staticmethod(np.where)
    abs = staticmethod(np.abs)

    @staticmethod
    def clamp_min(x, lo: float):
        return np.maximum(x, lo)

    maximum = staticmethod(np.maximum)  # elementwise, arrays or numbers
    minimum = staticmethod(np.minimum)

    @staticmethod
    def sum_last(x):
        return np.sum(x, axis=-1, keepdims=True)

    @staticmethod
    def t(x):  # swap the last two axes
        return np.swapaxes(x, -1, -2)

    @staticmethod
    def const(values, like):
        return np.asarray(values, dtype=like.dtype)

    @staticmethod
    def reshape(x, shape):
        return np.reshape(x, shape)

    @staticmethod
    def broadcast_to(x, shape):
        return np.broadcast_to(x, shape)

    @staticmethod
    def take(x, idx, axis: int):
        return np.take(x, idx, axis=axis)

    @staticmethod
    def split(x, sizes, axis: int):
        return np.split(x, np.cumsum(sizes)[:-1], axis=axis)

    @staticmethod
    def sum_sq_last(x):
        return np.sum(x * x, axis=-1, keepdims=True)

    sign = staticmethod(np.sign)

    @staticmethod
    def any_false(mask) -> bool:
        return not bool(np.all(mask))

    @staticmethod
    def cond(pred: bool, then_fn, else_value):
        """``then_fn(ops)`` where ``pred``, else ``else_value`` (the graph's If)."""
        return then_fn(NUMPY) if pred else else_value

    @staticmethod
    def as_float(mask, like):
        """A boolean mask as 0/1 numbers of ``like``'s dtype."""
        return mask.astype(like.dtype)

    @staticmethod
    def normalize(x):
        """Unit vectors on the last axis, ``x / max(|x|, eps)`` (the graph's LpNormalization
        is ``x / |x|``: the same wherever the graph maths uses it, where |x| > eps)."""
        n = np.sqrt(np.sum(x * x, axis=-1, keepdims=True))
        return x / np.maximum(n, _NumpyOps.eps(x))

    @staticmethod
    def first_max_mask(x, repeat: int):
        """(..., k) -> (..., k * repeat) bool: block i true where entry i is the first
        largest."""
        i = np.argmax(x, axis=-1)[..., None]
        return i == np.repeat(np.arange(x.shape[-1]), repeat)

    @staticmethod
    def eps(x) -> float:
        return 1e-6 if x.dtype == np.float32 else 1e-12

    @staticmethod
    def rotation_pair_features(q):
        """(B, 2, N, 4) current and previous quaternions -> (B, 1, N, 12)
        ``[rot6d(R) | rot6d(R_prev^T R)]`` by the one conversion (the graph's own form:
        ``bpg.export.graph_maths.rotation_pair_features``)."""
        rot = rotations.quat_to_matrix(q)
        return rotation_features(_NumpyOps, rot[:, 0:1], rot[:, 1:2])

    # the conversions themselves: the numpy reference (one implementation)
    quat_to_matrix = staticmethod(rotations.quat_to_matrix)


NUMPY = _NumpyOps()


# ------------------------------------------------------------------------------- features

def rotation_features(ops: Any, rot, prev_rot):
    """``[rot6d(R), rot6d(R_prev^T R)]``: (..., 3, 3) twice -> (..., 12)."""
    rot_t = ops.t(rot)
    lead = tuple(rot.shape[:-2])
    sixd = ops.reshape(rot_t[..., 0:2, :], lead + (6,))
    # rot6d(R_prev^T R) = the first two rows of its transpose R^T R_prev
    vel6d = ops.reshape((rot_t @ prev_rot)[..., 0:2, :], lead + (6,))
    return ops.cat([sixd, vel6d], -1)


def frame_features(ops: Any, rot, pos, prev_rot, prev_pos):
    """Per frame and sensor ``[rot6d(R), rot6d(R_prev^T R), p, p - p_prev]``: rot (..., 3, 3, 3),
    pos (..., 3, 3) -> (..., 54), the layout of :func:`bpg.runtime.features.frame_features`."""
    per_sensor = ops.cat([rotation_features(ops, rot, prev_rot), pos, pos - prev_pos], -1)
    return ops.reshape(per_sensor, tuple(per_sensor.shape[:-2]) + (FEATURE_DIM,))


def _pair_slots(window: int) -> list[int]:
    """2W window slots: each feature frame's pose (W), then its previous pose (W) (layout in
    the module docstring)."""
    w = window
    return list(range(1, w)) + [w + 1] + list(range(0, w - 1)) + [w]


#: (3, 3): the head's (x, z) of a position (y zeroed)
_HEAD_XZ = np.diag([1.0, 0.0, 1.0])


def window_features(ops: Any, poses, window: int):
    """Device window (B, W + 2, 3, 7) -> network input (B, W, 54), canonicalised (the last
    frame's horizontal head position subtracted from every position feature, after the
    velocities, as :func:`bpg.runtime.features.canonicalize_window` does to the training
    windows). Written once for numpy and the graph: each frame's pose and previous pose
    gathered as whole rows into one (B, 2, 3W, 7) tensor, the rotation part by
    ``ops.rotation_pair_features``, the head's x/z (one (3, 3) product) subtracted from the
    positions alone."""
    w = window
    b = tuple(poses.shape[:1])
    head_xz = poses[:, w + 1:w + 2, 0:1, 0:3] @ ops.const(_HEAD_XZ, poses)  # (B, 1, 1, 3)
    flat = ops.reshape(poses, b + (w + 2, 21))
    pairs = ops.reshape(ops.take(flat, _pair_slots(w), 1), b + (2, 3 * w, 7))
    rot = ops.rotation_pair_features(pairs[..., 3:7])          # (B, 1, 3W, 12)
    p_cur, p_prev = ops.split(pairs[..., 0:3], [1, 1], 1)
    per_sensor = ops.cat([rot, p_cur - head_xz, p_cur - p_prev], -1)  # (B, 1, 3W, 18)
    return ops.reshape(per_sensor, b + (w, FEATURE_DIM))


# ------------------------------------------------------------------------------- the body

def body_outputs(rot6d, offsets, head_pos, hands=None, reach_mode: str = "two_bone_arms"):
    """Network 6D (B, 22, 6) -> local quaternions (B, 22, 4), joint positions (B, 22, 3) with
    the root pinned so the predicted head joint lands on ``head_pos`` (B, 3) (docs/runtime.md,
    head pinning), and the root translation (B, 3): joints = FK(local, offsets) + root; with
    ``hands`` (B, 2, 3) the arms then reach the hand positions in ``reach_mode``
    (``bpg.runtime.reach``). The
    numpy reference of the graph's outputs (the graph's own form: ``export/graph_maths.py``)."""
    from .reach import reach_arms  # (reach is written on this module's ops)

    local = rotations.sixd_to_matrix(rot6d)
    glob, joints, root = kinematics.head_pinned_kinematics(local, offsets, head_pos)
    if hands is not None:
        local, joints = reach_arms(local, glob, joints, hands, reach_mode)
    return rotations.matrix_to_quat(local), joints, root


def window_slots(frames, starts, window: int) -> np.ndarray:
    """Frame indices (N, W + 2) of the device windows whose current frame is ``frames`` (N,)
    of a model-rate recording whose sequences start at ``starts`` (N,) (padding repeats the
    first frame, as :func:`bpg.runtime.features.window_indices`)."""
    frames = np.asarray(frames, dtype=np.int64)[:, None]
    starts = np.asarray(starts, dtype=np.int64)[:, None]
    ticks = np.maximum(frames + np.arange(-window, 0)[None], starts)
    return np.concatenate([ticks, np.maximum(frames - 1, starts), frames], 1)


def sequence_pose_windows(quat, pos, window: int) -> np.ndarray:
    """Every device window of a model-rate recording: quat (T, 3, 4), pos (T, 3, 3) ->
    (T, W + 2, 3, 7) float32, the inputs whose features are
    ``sequence_windows(sequence_features(...))``."""
    quat, pos = np.asarray(quat), np.asarray(pos)
    t = len(quat)
    slots = window_slots(np.arange(t), np.zeros(t, np.int64), window)
    return np.concatenate([pos, quat], -1)[slots].astype(np.float32)


def poses_from_feature_windows(x) -> np.ndarray:
    """Feature windows (N, W, 54) (the training input) -> device windows (N, W + 2, 3, 7)
    with those features, to rounding: each feature frame holds its pose and, through the
    velocities, the previous one. For feeding training-path windows to a one-graph file."""
    x = np.asarray(x, dtype=np.float64)
    n, w = x.shape[:2]
    per = x.reshape(n, w, NUM_SENSORS, 18)
    rot = rotations.sixd_to_matrix(per[..., 0:6])
    rotvel = rotations.sixd_to_matrix(per[..., 6:12])
    pos = per[..., 12:15]
    prev_rot = rot @ np.swapaxes(rotvel, -1, -2)
    prev_pos = pos - per[..., 15:18]
    quat, prev_quat = rotations.matrix_to_quat(rot), rotations.matrix_to_quat(prev_rot)
    cur = np.concatenate([pos, quat], -1)
    prev = np.concatenate([prev_pos, prev_quat], -1)
    out = np.concatenate([prev, prev[:, -1:], cur[:, -1:]], 1)
    return out.astype(np.float32)


# ------------------------------------------------------------------------- the graph's I/O

INPUT_POSES = "poses"
INPUT_REST = "rest_offsets"
OUTPUT_QUAT = "local_quat"
OUTPUT_JOINTS = "joints"
OUTPUT_ROOT = "root_trans"
OUTPUT_ROT6D = "rot6d"
OUTPUTS = (OUTPUT_QUAT, OUTPUT_JOINTS, OUTPUT_ROOT, OUTPUT_ROT6D)


def graph_inputs(window: int) -> dict[str, tuple[int, ...]]:
    """Name -> static shape of a one-graph model's inputs (float32)."""
    return {INPUT_POSES: (1, window + 2, NUM_SENSORS, POSE_DIM), INPUT_REST: (NUM_JOINTS, 3)}


def graph_outputs() -> dict[str, tuple[int, ...]]:
    """Name -> static shape of a one-graph model's outputs (float32), in graph order."""
    return {OUTPUT_QUAT: (1, NUM_JOINTS, 4), OUTPUT_JOINTS: (1, NUM_JOINTS, 3),
            OUTPUT_ROOT: (1, 3), OUTPUT_ROT6D: (1, NUM_JOINTS, 6)}


def session_feeds(session, windows) -> list[dict[str, np.ndarray]]:
    """Batch-1 feeds of a one-graph onnxruntime session, one per window: device windows
    (N, W + 2, 3, 7), or feature windows (N, W, 54) / (N, 1, W, 54) turned into the device
    windows with those features; with the model's own rest skeleton (its metadata)."""
    from .metadata import ModelMetadata

    meta = ModelMetadata.from_props(dict(session.get_modelmeta().custom_metadata_map))
    rest = np.asarray(meta.rest_offsets, dtype=np.float32)
    w = np.asarray(windows)
    if w.ndim == 4 and w.shape[1] == 1:
        w = w[:, 0]
    if w.ndim == 3:
        w = poses_from_feature_windows(w)
    w = np.ascontiguousarray(w, dtype=np.float32)
    return [{INPUT_POSES: w[i:i + 1], INPUT_REST: rest} for i in range(len(w))]
