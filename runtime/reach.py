"""Hand reach: each arm bent and swung so its wrist lands on the tracked hand position (an
optional last stage of the one-graph file; ``bpg export --hand-reach``).

The network predicts every joint's rotation; after head pinning its wrists end where those
rotations put them, centimetres from the controllers the user holds (docs/model.md, "Hand
reach"). This stage moves each arm onto its controller with a two-bone reach, the closed-form
solution of the shoulder-elbow-wrist chain:

1. *bend*: the elbow's interior angle is set by the law of cosines so that the shoulder-wrist
   distance equals the shoulder-target distance (clamped to what the bones can span), turning
   the forearm within the arm's own bend plane (shoulder, elbow, wrist), so the elbow keeps
   pointing where the network put it;
2. *swing*: the whole arm turns about the shoulder by the smallest rotation that takes the
   wrist onto the target.

The shoulders' and elbows' local rotations change, and the elbows' and wrists' positions;
every other output stays the network's (the wrists' local rotations too: the hand turns with
the forearm). Bone lengths are kept. A straight or folded arm has no bend plane of its own: it bends
towards the front of its shoulder's frame. A target within a millimetre of the shoulder gives
no direction to reach in: that arm is left as it is.

``swing_arms`` is step 2 alone (the elbow keeps its angle; half the graph nodes).

Written once against the array namespace of ``bpg.runtime.posegraph`` (``ops``): numpy runs it
as the reference (:func:`reach_pose`, the evaluation's path) and the exporter on graph values
(``bpg.export.onegraph``). The arm chain comes from the skeleton's tables: the hand joints
(wrists), their parents (elbows), theirs (shoulders) and the shoulders' parents (collars),
left before right.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import kinematics, rotations
from .posegraph import NUMPY, cross
from .skeleton import HAND_JOINTS, NUM_JOINTS, PARENTS


def _arm_chain() -> tuple[tuple[int, int], ...]:
    """(collars, shoulders, elbows, wrists), each (left, right), up the parents from the hand
    joints. The stage slices the joint axis: each pair must be adjacent, and shoulders,
    elbows, wrists the last six joints (SMPL's 16-21)."""
    wrists = tuple(HAND_JOINTS)
    elbows = tuple(PARENTS[j] for j in wrists)
    shoulders = tuple(PARENTS[j] for j in elbows)
    collars = tuple(PARENTS[j] for j in shoulders)
    if (shoulders + elbows + wrists) != tuple(range(NUM_JOINTS - 6, NUM_JOINTS)):
        raise AssertionError(f"arm chain {shoulders, elbows, wrists} is not the last six joints")
    return collars, shoulders, elbows, wrists


COLLARS, SHOULDERS, ELBOWS, WRISTS = _arm_chain()
#: the first shoulder joint: shoulders, elbows and wrists are the pairs from here on
ARM = SHOULDERS[0]

#: the joints whose world rotations the reach reads: the collars (the shoulders' parents),
#: then the shoulders, left before right
FRAME_JOINTS = COLLARS + SHOULDERS
#: an arm bends in its own plane where the wrist is this far off the upper arm's line, as a
#: fraction of the forearm's length; closer to straight or folded, in the fallback plane
BENT = 1e-4
#: a swing is applied only where the target and the wrist are this far (m) from the shoulder
MIN_REACH = 1e-3
#: the values of a model file's ``bpg.hand_reach`` whose graph ends with this stage: the
#: whole two-bone reach, or its swing alone (fewer graph nodes; the wrist on the target line)
MODE, SWING = "two_bone_arms", "swing_arms"
MODES = (MODE, SWING)


def _quat_product_maps() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(4, 16), (4, 16), (16, 4): ``p * q = ((p @ A) * (q @ B)) @ S`` (Hamilton): the 16
    products p_i q_j and each one's signed place in the result (rotations.quat_multiply of
    the basis quaternions, as the product is bilinear)."""
    e = np.eye(4)
    a = np.repeat(e, 4, axis=1)  # column 4 i + j picks p_i
    b = np.tile(e, (1, 4))  # ... and q_j
    s = np.stack([rotations.quat_multiply(e[i], e[j]) for i in range(4) for j in range(4)])
    return a, b, s


QMUL_A, QMUL_B, QMUL_S = _quat_product_maps()


def quat_product(ops: Any, p, q):
    """Hamilton product on the last axis, (..., 4) x (..., 4): two constant products, one
    Mul, one constant sum (as ``rotations.quat_multiply``)."""
    return ((p @ ops.const(QMUL_A, p)) * (q @ ops.const(QMUL_B, q))) @ ops.const(QMUL_S, p)


def _turn_between(ops: Any, a, b, scale, ok):
    """The unit quaternion of the smallest rotation taking direction ``a`` to direction ``b``
    ((..., 3), both of length ``scale`` (..., 1)), ``[|a||b| + a.b, a x b]`` normalised, and
    where it is used: ``ok`` (..., 1) and not a half turn (whose axis is undefined);
    elsewhere the identity. Returns (quaternion, used)."""
    s2 = scale * scale
    real = s2 + ops.sum_last(a * b)
    used = ok & (real > 1e-6 * s2)
    turn = ops.normalize(ops.cat([real, cross(ops, a, b)], -1))
    return ops.where(used, turn, ops.const(np.array([1.0, 0.0, 0.0, 0.0]), a)), used


def reach_hands(ops: Any, quat, joints, frames_t, targets, mode: str = MODE):
    """Local quaternions (B, 22, 4) and world joint positions (B, 22, 3) -> the same with both
    arms reaching ``targets`` (B, 2, 3) (left and right hand positions, the joints' frame):
    bent and swung (``two_bone_arms``) or only swung (``swing_arms``: the elbows keep their
    angle, the wrists land on the line to the targets).

    ``frames_t`` (B, 4, 3, 3): the transposed world rotations of :data:`FRAME_JOINTS` (collars,
    then shoulders), which turn a world vector into the joint's frame."""
    if mode not in MODES:
        raise ValueError(f"reach mode must be one of {MODES}, got {mode!r}")
    shoulder, elbow, wrist = (joints[:, j:j + 2] for j in (ARM, ARM + 2, ARM + 4))
    to_target = targets - shoulder
    reach = ops.sqrt(ops.sum_sq_last(to_target))
    if mode == SWING:
        upper, to_wrist = shoulder - elbow, wrist - shoulder
        frames_t, rows = frames_t[:, 0:2], 2
    else:
        upper, to_wrist, bend = _bend(ops, shoulder, elbow, wrist, frames_t, reach)
        rows = 4
    # 2. swing about the shoulder onto the target
    wrist_dist = ops.sqrt(ops.clamp_min(ops.sum_sq_last(to_wrist), 1e-12))
    aim = to_target / ops.clamp_min(reach, 1e-12) * wrist_dist  # the target direction, scaled
    swing, _ = _turn_between(ops, to_wrist, aim, wrist_dist,
                             (reach > MIN_REACH) & (wrist_dist > MIN_REACH))
    turn = ops.quat_to_matrix(swing)  # (B, 2, 3, 3)
    moved = ops.stack([-upper, to_wrist], 2) @ ops.t(turn)  # (B, 2, 2, 3): elbow, wrist
    elbow_new, wrist_new = ops.split(moved, [1, 1], 2)
    joints_new = ops.cat([joints[:, 0:ARM + 2],
                          shoulder + ops.reshape(elbow_new, tuple(shoulder.shape)),
                          shoulder + ops.reshape(wrist_new, tuple(shoulder.shape))], 1)
    # the world turns as local ones: the swing in the collar's frame before the shoulder's
    # rotation, the bend in the (original) shoulder's frame before the elbow's
    turns = swing if mode == SWING else ops.cat([swing, bend], 1)  # (B, rows, 4)
    w, axis = ops.split(turns, [1, 3], -1)
    axis = ops.reshape(frames_t @ ops.reshape(axis, tuple(axis.shape) + (1,)),
                       tuple(axis.shape))
    q = ops.normalize(quat_product(ops, ops.cat([w, axis], -1), quat[:, ARM:ARM + rows]))
    q = ops.where(q[:, :, 0:1] < 0.0, -q, q)  # the runtime's sign convention, w >= 0
    return ops.cat([quat[:, 0:ARM], q, quat[:, ARM + rows:NUM_JOINTS]], 1), joints_new


def _bend(ops: Any, shoulder, elbow, wrist, frames_t, reach):
    """Step 1 of the two-bone reach: the forearm turned in the arm's bend plane so the
    shoulder-wrist distance is the target's (``reach``, clamped to what the bones span).
    Returns (elbow-to-shoulder vectors, shoulder-to-new-wrist vectors, the bend's world turns
    (B, 2, 4))."""
    upper, fore = shoulder - elbow, wrist - elbow  # from the elbow, (B, 2, 3)
    a = ops.sqrt(ops.clamp_min(ops.sum_sq_last(upper), 1e-12))
    b = ops.sqrt(ops.clamp_min(ops.sum_sq_last(fore), 1e-12))
    e1 = upper / a

    def across(x):  # the part of x perpendicular to the upper arm
        return x - ops.sum_last(x * e1) * e1

    # the bend plane: the arm's own; for a (nearly) straight or folded arm, the plane of the
    # upper arm and the shoulder's forward axis (its frame's z, the SMPL body's front)
    off_line = across(fore)
    off_len = ops.sqrt(ops.sum_sq_last(off_line))
    # (perpendicular to the upper arm wherever the rest skeleton's upper arm is along its x)
    forward = ops.normalize(across(frames_t[:, 2:4, 2, :]))
    e2 = ops.where(off_len > BENT * b, off_line / ops.clamp_min(off_len, 1e-12), forward)
    # the interior angle whose shoulder-wrist distance is the target's (clamped)
    lo, hi = ops.abs(a - b), a + b
    d = ops.minimum(ops.maximum(reach, lo), hi)
    two_ab = 2.0 * a * b
    cos_in = ops.minimum(ops.maximum((a * a + b * b - d * d) / two_ab, -1.0), 1.0)
    # sin from the distances to the limits (Heron's form): in float32, 1 - cos^2 near a
    # straight arm would lose the digits the elbow's position depends on
    spans = (hi - d) * (hi + d) * (d - lo) * (d + lo)
    sin_in = ops.sqrt(ops.clamp_min(spans, 0.0)) / two_ab
    fore_new = b * (cos_in * e1 + sin_in * e2)
    bend, bent = _turn_between(ops, fore, fore_new, b, reach > MIN_REACH)
    fore_new = ops.where(bent, fore_new, fore)  # the positions follow the rotation used
    return upper, fore_new - upper, bend


def reach_arms(local_rot: np.ndarray, glob: np.ndarray, joints: np.ndarray,
               hand_pos: np.ndarray, mode: str = MODE) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reach_hands` on numpy from a head-pinned body: local and global rotations
    (T, 22, 3, 3), joint positions (T, 22, 3), hand positions (T, 2, 3) -> (local rotations
    with the arms reaching, joint positions). Only the changed rotations go through
    quaternions; the others are returned as given."""
    local_rot = np.asarray(local_rot, dtype=np.float64)
    quat = rotations.matrix_to_quat(local_rot)
    frames_t = np.swapaxes(glob[:, list(FRAME_JOINTS)], -1, -2)
    quat_new, joints = reach_hands(NUMPY, quat, joints, frames_t,
                                   np.asarray(hand_pos, dtype=np.float64), mode)
    out = local_rot.copy()
    rows = 4 if mode == MODE else 2  # (the swing changes the shoulders only)
    out[:, ARM:ARM + rows] = rotations.quat_to_matrix(quat_new[:, ARM:ARM + rows])
    return out, joints


def reach_pose(local_rot: np.ndarray, offsets: np.ndarray, head_pos: np.ndarray,
               hand_pos: np.ndarray, mode: str = MODE) -> tuple[np.ndarray, np.ndarray]:
    """The numpy reference on local rotation matrices: (T, 22, 3, 3), rest offsets (22, 3),
    measured head (T, 3) and hand positions (T, 2, 3) -> (local rotations with the arms
    reaching, head-pinned joint positions (T, 22, 3))."""
    local_rot = np.asarray(local_rot, dtype=np.float64)
    glob, joints, _ = kinematics.head_pinned_kinematics(local_rot, offsets, head_pos)
    return reach_arms(local_rot, glob, joints, hand_pos, mode)
