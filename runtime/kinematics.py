"""Forward kinematics on a rest skeleton (numpy, batched over frames).

The rest skeleton is given by per-joint offsets: ``offsets[j]`` is the position of joint j
relative to its parent, expressed in the parent's frame in the rest pose (all local rotations
identity). ``offsets[0]`` is the pelvis position relative to the root translation (0 for data
prepared by bpg-edge, where ``root_trans`` is the pelvis position itself).
"""

from __future__ import annotations

import numpy as np

from .skeleton import HEAD_JOINT, NUM_JOINTS, PARENTS


def forward_kinematics(
    local_rot: np.ndarray,
    offsets: np.ndarray,
    root_trans: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (..., 22, 3, 3) -> (global rotations, positions (..., 22, 3)).

    ``offsets`` is (22, 3) or (..., 22, 3); ``root_trans`` (..., 3) is added to every joint.
    Joint 0's local rotation is the global root orientation.
    """
    return forward_kinematics_joints(local_rot, offsets, range(NUM_JOINTS), root_trans)


def head_pinned_kinematics(local_rot: np.ndarray, offsets: np.ndarray, head_pos: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`forward_kinematics` with the root translation chosen so the head joint lands on
    ``head_pos`` (..., 3) (head pinning, docs/runtime.md): (global rotations (..., 22, 3, 3),
    positions (..., 22, 3), root translation (..., 3))."""
    glob, pos = forward_kinematics(local_rot, offsets)
    root = np.asarray(head_pos, dtype=pos.dtype) - pos[..., HEAD_JOINT, :]
    return glob, pos + root[..., None, :], root


def ancestors_closure(joints) -> tuple[int, ...]:
    """The joints and all their ancestors, sorted (parents before children)."""
    need: set[int] = set()
    for j in joints:
        j = int(j)
        while j >= 0 and j not in need:
            need.add(j)
            j = PARENTS[j]
    return tuple(sorted(need))


def forward_kinematics_joints(
    local_rot: np.ndarray,
    offsets: np.ndarray,
    joints,
    root_trans: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`forward_kinematics` of some joints only: (global rotations (..., J, 3, 3),
    positions (..., J, 3)) of ``joints``, in that order. The one FK walk of the numpy
    contract (:func:`forward_kinematics` is this with all 22 joints).

    Only the joints on their chains to the root are read from ``local_rot`` (..., 22, 3, 3)
    and ``offsets`` (22, 3) or (..., 22, 3), so the others may hold anything. For batches that
    need a few joints of many frames (the training augmentations: the three sensors).
    """
    local_rot = np.asarray(local_rot)
    if local_rot.shape[-3:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"local_rot must be (..., 22, 3, 3), got {local_rot.shape}")
    offsets = np.asarray(offsets, dtype=local_rot.dtype)
    batch = local_rot.shape[:-3]
    offsets = np.broadcast_to(offsets, batch + (NUM_JOINTS, 3))
    g: dict[int, np.ndarray] = {0: local_rot[..., 0, :, :]}
    p: dict[int, np.ndarray] = {0: offsets[..., 0, :]}
    for j in ancestors_closure(joints)[1:]:
        par = PARENTS[j]
        g[j] = g[par] @ local_rot[..., j, :, :]
        p[j] = p[par] + (g[par] @ offsets[..., j, :, None])[..., 0]
    rot = np.stack([g[int(j)] for j in joints], -3)
    pos = np.stack([p[int(j)] for j in joints], -2)
    if root_trans is not None:
        pos = pos + np.asarray(root_trans, dtype=pos.dtype)[..., None, :]
    return rot, pos


def rest_positions(offsets: np.ndarray) -> np.ndarray:
    """Joint positions of the rest pose (identity rotations), (22, 3)."""
    offsets = np.asarray(offsets, dtype=np.float64)
    pos = np.zeros((NUM_JOINTS, 3))
    pos[0] = offsets[0]
    for j in range(1, NUM_JOINTS):
        pos[j] = pos[PARENTS[j]] + offsets[j]
    return pos


def offsets_from_rest_positions(rest: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rest_positions`: (22, 3) rest joint positions -> offsets."""
    rest = np.asarray(rest, dtype=np.float64)
    off = np.zeros_like(rest)
    off[0] = rest[0]
    for j in range(1, NUM_JOINTS):
        off[j] = rest[j] - rest[PARENTS[j]]
    return off
