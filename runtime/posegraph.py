"""The per-frame maths of a one-graph model, written once for numpy and for torch.

A one-graph model file (``docs/export.md``) takes the resampled, calibrated device window
(``poses`` (1, W + 2, 3, 7): per model frame and sensor ``[px, py, pz, qw, qx, qy, qz]`` in the
bpg frame) and a rest skeleton, and returns local quaternions, joint positions and the root
translation. Everything between the device poses and the network, and between the network and
the body, is in this module: the exporter traces these functions with torch tensors into the
graph, and the numpy reference (``bpg.runtime.features``, ``bpg.runtime.rotations``,
``bpg.runtime.kinematics``) is checked against the same functions run on numpy arrays
(``tests/test_posegraph.py``). The functions take an ``ops`` namespace: :data:`NUMPY` here,
``bpg.export.onegraph.TORCH`` for tracing (the runtime never imports torch).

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

from .features import FEATURE_DIM, NUM_SENSORS
from .skeleton import NUM_JOINTS, PARENTS, SENSOR_JOINTS

POSE_DIM = 7  # px, py, pz, qw, qx, qy, qz
HEAD_JOINT = SENSOR_JOINTS[0]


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
    def argmax_onehot(x):
        """(..., k) -> (..., k) float: 1 at the first largest entry of the last axis."""
        i = np.argmax(x, axis=-1)[..., None]
        return (i == np.arange(x.shape[-1])).astype(x.dtype)

    @staticmethod
    def eps(x) -> float:
        return 1e-6 if x.dtype == np.float32 else 1e-12


NUMPY = _NumpyOps()


# ------------------------------------------------------------------------------ rotations

def _cross_form() -> np.ndarray:
    """(9, 3) constant: ``a x b = (a b^T).ravel() @ C`` (the Levi-Civita symbol)."""
    c = np.zeros((3, 3, 3))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        c[i, j, k], c[j, i, k] = 1.0, -1.0
    return c.reshape(9, 3)


CROSS_FORM = _cross_form()


def cross(ops: Any, a, b):
    """Cross product on the last axis as one product with a constant (few graph nodes)."""
    shape = tuple(np.broadcast_shapes(tuple(a.shape), tuple(b.shape))[:-1])
    outer = ops.reshape(a[..., :, None] * b[..., None, :], shape + (9,))
    return outer @ ops.const(CROSS_FORM, outer)


def _quat_forms() -> np.ndarray:
    """(16, 9) constant: the 9 entries of R(q), row-major, as quadratic forms of a unit q,
    ``R = (q q^T).ravel() @ Q`` (w^2 + x^2 - y^2 - z^2 = 1 - 2 (y^2 + z^2) etc.)."""
    quad = np.zeros((4, 4, 9))
    w, x, y, z = range(4)

    def put(k, terms):
        for c, i, j in terms:
            quad[i, j, k] += c

    put(0, [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)])
    put(1, [(2, x, y), (-2, w, z)])
    put(2, [(2, x, z), (2, w, y)])
    put(3, [(2, x, y), (2, w, z)])
    put(4, [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)])
    put(5, [(2, y, z), (-2, w, x)])
    put(6, [(2, x, z), (-2, w, y)])
    put(7, [(2, y, z), (2, w, x)])
    put(8, [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)])
    return quad.reshape(16, 9)


QUAT_FORMS = _quat_forms()


def quat_to_matrix(ops: Any, q):
    """(..., 4) (w, x, y, z) -> (..., 3, 3) as rotations.quat_to_matrix (normalised first),
    written as quadratic forms so a graph computes all nine entries in one product."""
    shape = tuple(q.shape[:-1])
    outer = (q[..., :, None] * q[..., None, :])
    flat = ops.reshape(outer, shape + (16,))
    r9 = (flat @ ops.const(QUAT_FORMS, q)) / ops.clamp_min(ops.sum_last(q * q), 1e-30)
    return ops.reshape(r9, shape + (3, 3))


def matrix_to_6d(ops: Any, m):
    """(..., 3, 3) -> (..., 6): first column then second column (the first two rows of the
    transpose, one slice and one reshape in a graph)."""
    return ops.reshape(ops.t(m)[..., 0:2, :], tuple(m.shape[:-2]) + (6,))


def sixd_to_matrix(ops: Any, d6):
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; degenerate pairs give a valid rotation
    (as rotations.sixd_to_matrix)."""
    eps = ops.eps(d6)
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    ex = ops.const([1.0, 0.0, 0.0], d6)
    ey = ops.const([0.0, 1.0, 0.0], d6)
    n1 = ops.sqrt(ops.sum_last(a1 * a1))
    b1 = ops.where(n1 > eps, a1 / ops.clamp_min(n1, eps), ex)
    a2 = a2 - ops.sum_last(b1 * a2) * b1
    n2 = ops.sqrt(ops.sum_last(a2 * a2))
    alt = cross(ops, b1, ops.where(ops.abs(b1[..., 0:1]) < 0.9, ex, ey))
    alt = alt / ops.sqrt(ops.sum_last(alt * alt))
    b2 = ops.where(n2 > eps, a2 / ops.clamp_min(n2, eps), alt)
    b3 = cross(ops, b1, b2)
    return ops.stack([b1, b2, b3], -1)


def _shepperd_constants() -> tuple[np.ndarray, ...]:
    """Constant maps of Shepperd's method on a row-major 3x3 (9,) (rotations.matrix_to_quat):
    CAND (9, 4) -> (tr, m00, m11, m22); ARGS (9, 4) + 1 -> the four radicands; DIFF (9, 6) ->
    (m21 - m12, m02 - m20, m10 - m01, m01 + m10, m02 + m20, m12 + m21); PICK (10, 16): from
    [s/4 (4), DIFF (6)] to the numerators of candidate k's (w, x, y, z) at [4 k, 4 k + 4)."""
    e = np.eye(9)
    m = {(i, j): e[3 * i + j] for i in range(3) for j in range(3)}
    cand = np.stack([m[0, 0] + m[1, 1] + m[2, 2], m[0, 0], m[1, 1], m[2, 2]], 1)
    args = np.stack([m[0, 0] + m[1, 1] + m[2, 2], m[0, 0] - m[1, 1] - m[2, 2],
                     -m[0, 0] + m[1, 1] - m[2, 2], -m[0, 0] - m[1, 1] + m[2, 2]], 1)
    diff = np.stack([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1],
                     m[0, 1] + m[1, 0], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1]], 1)
    # numerators per candidate: index into [s0/4, s1/4, s2/4, s3/4, d0..d5]
    rows = [(0, 4, 5, 6), (4, 1, 7, 8), (5, 7, 2, 9), (6, 8, 9, 3)]
    pick = np.zeros((10, 16))
    for k, r in enumerate(rows):
        for c, src in enumerate(r):
            pick[src, 4 * k + c] = 1.0
    return cand, args, diff, pick


SHEPPERD = _shepperd_constants()


def matrix_to_quat(ops: Any, m):
    """(..., 3, 3) -> (..., 4) unit (w, x, y, z), w >= 0: Shepperd's method with the first
    largest candidate, as rotations.matrix_to_quat, in a few products with constant maps."""
    eps = ops.eps(m)
    shape = tuple(m.shape[:-2])
    cand_m, args_m, diff_m, pick_m = (ops.const(c, m) for c in SHEPPERD)
    m9 = ops.reshape(m, shape + (9,))
    s = ops.sqrt(ops.clamp_min(m9 @ args_m + 1.0, 0.0)) * 2  # (..., 4)
    num = ops.reshape(ops.cat([0.25 * s, m9 @ diff_m], -1) @ pick_m, shape + (4, 4))
    eye = ops.const(np.eye(4), m)
    div = ops.clamp_min(s, eps)[..., :, None] * (1.0 - eye) + eye  # candidate k, own entry 1
    pick = ops.argmax_onehot(m9 @ cand_m)                           # (..., 4)
    q = ops.reshape(pick[..., None, :] @ (num / div), shape + (4,))
    q = q / ops.clamp_min(ops.sqrt(ops.sum_last(q * q)), eps)
    return ops.where(q[..., 0:1] < 0, -q, q)


# ------------------------------------------------------------------------------- features

def frame_features(ops: Any, rot, pos, prev_rot, prev_pos):
    """Per frame and sensor ``[rot6d(R), rot6d(R_prev^T R), p, p - p_prev]``: rot (..., 3, 3, 3),
    pos (..., 3, 3) -> (..., 54), the layout of :func:`bpg.runtime.features.frame_features`."""
    rot_t = ops.t(rot)
    lead = tuple(rot.shape[:-2])
    sixd = ops.reshape(rot_t[..., 0:2, :], lead + (6,))
    # rot6d(R_prev^T R) = the first two rows of its transpose R^T R_prev
    vel6d = ops.reshape((rot_t @ prev_rot)[..., 0:2, :], lead + (6,))
    per_sensor = ops.cat([sixd, vel6d, pos, pos - prev_pos], -1)  # (..., 3, 18)
    return ops.reshape(per_sensor, tuple(per_sensor.shape[:-2]) + (FEATURE_DIM,))


def _pair_selection(window: int) -> np.ndarray:
    """(2W, W + 2) 0/1: rows 0..W-1 pick each feature frame's pose, rows W..2W-1 its
    previous pose, from the window's slots (layout in the module docstring)."""
    w = window
    sel = np.zeros((2 * w, w + 2))
    cur = list(range(1, w)) + [w + 1]
    prev = list(range(0, w - 1)) + [w]
    sel[np.arange(w), cur] = 1.0
    sel[w + np.arange(w), prev] = 1.0
    return sel


def window_features(ops: Any, poses, window: int):
    """Device window (B, W + 2, 3, 7) -> network input (B, W, 54), canonicalised (the last
    frame's horizontal head position subtracted from every position, as
    :func:`bpg.runtime.features.canonicalize_window`)."""
    w = window
    b = tuple(poses.shape[:1])
    flat = ops.reshape(poses, b + (w + 2, 21))
    pairs = ops.reshape(ops.const(_pair_selection(w), poses) @ flat, b + (2 * w, 3, 7))
    rot = quat_to_matrix(ops, pairs[..., 3:7])                  # current and previous at once
    head = poses[:, w + 1:w + 2, 0:1, 0:3]                     # current head position
    shift = head * ops.const([1.0, 0.0, 1.0], poses)           # its x and z only
    pos = pairs[..., 0:3] - shift
    return frame_features(ops, rot[:, 0:w], pos[:, 0:w], rot[:, w:2 * w], pos[:, w:2 * w])


# -------------------------------------------------------------------- forward kinematics

def _ancestors() -> np.ndarray:
    """(22, 21) 0/1: ANC[j, a - 1] = 1 when joint a >= 1 is j or one of its ancestors."""
    anc = np.zeros((NUM_JOINTS, NUM_JOINTS - 1))
    for j in range(1, NUM_JOINTS):
        a = j
        while a > 0:
            anc[j, a - 1] = 1.0
            a = PARENTS[a]
    return anc


ANCESTORS = _ancestors()


def _doubling_steps() -> list[list[int]]:
    """Ancestor indices of FK by pointer doubling over 23 slots (22 joints + an identity
    slot 22 above the root): step k maps slot j to its 2^k-th ancestor (22 past the root)."""
    up = [PARENTS[j] if j > 0 else NUM_JOINTS for j in range(NUM_JOINTS)] + [NUM_JOINTS]
    depth = max(len(_path(j)) for j in range(NUM_JOINTS))
    steps = []
    while (1 << len(steps)) < depth:
        steps.append(up)
        up = [up[u] for u in up]
    return steps


def _path(j: int) -> list[int]:
    out = [j]
    while out[-1] != 0:
        out.append(PARENTS[out[-1]])
    return out


DOUBLING = _doubling_steps()


def forward_kinematics(ops: Any, local_rot, offsets):
    """Local rotations (B, 22, 3, 3), rest offsets (22, 3) -> global rotations (B, 22, 3, 3)
    and positions (B, 22, 3) with the pelvis at ``offsets[0]`` (as
    :func:`bpg.runtime.kinematics.forward_kinematics`). Global rotations by pointer doubling
    (``G_j <- G_{a(j)} G_j`` with a(j) the 2^k-th ancestor: 3 batched products for SMPL's
    depth 8, an identity slot above the root), then every bone vector ``G_parent @ offset``
    at once, summed along the ancestors by one constant product."""
    eye = ops.broadcast_to(ops.const(np.eye(3)[None, None], local_rot),
                           tuple(local_rot.shape[:1]) + (1, 3, 3))
    g = ops.cat([local_rot, eye], 1)                             # (B, 23, 3, 3)
    for up in DOUBLING:
        g = ops.take(g, up, 1) @ g
    g_par = ops.take(g, list(PARENTS[1:]), 1)                  # (B, 21, 3, 3)
    bones = (g_par @ offsets[None, 1:, :, None])[..., 0]        # (B, 21, 3)
    pos = ops.const(ANCESTORS, bones) @ bones + offsets[None, 0:1]
    return g[:, 0:NUM_JOINTS], pos


def body_outputs(ops: Any, rot6d, offsets, head_pos):
    """Network 6D (B, 22, 6) -> local quaternions (B, 22, 4), joint positions (B, 22, 3) with
    the root pinned so the predicted head joint lands on ``head_pos`` (B, 3) (REFERENCE
    section 2), and the root translation (B, 3): joints = FK(local, offsets) + root."""
    local = sixd_to_matrix(ops, rot6d)
    _, pos = forward_kinematics(ops, local, offsets)
    root = head_pos - pos[:, HEAD_JOINT]
    joints = pos + root[:, None, :]
    return matrix_to_quat(ops, local), joints, root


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
    rot = _np_sixd(per[..., 0:6])
    rotvel = _np_sixd(per[..., 6:12])
    pos = per[..., 12:15]
    prev_rot = rot @ np.swapaxes(rotvel, -1, -2)
    prev_pos = pos - per[..., 15:18]
    quat, prev_quat = matrix_to_quat(NUMPY, rot), matrix_to_quat(NUMPY, prev_rot)
    cur = np.concatenate([pos, quat], -1)
    prev = np.concatenate([prev_pos, prev_quat], -1)
    out = np.concatenate([prev, prev[:, -1:], cur[:, -1:]], 1)
    return out.astype(np.float32)


def _np_sixd(d6):
    return sixd_to_matrix(NUMPY, d6)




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
