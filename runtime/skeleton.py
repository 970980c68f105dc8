"""The SMPL 22-joint body graph: the one skeleton every part of bpg-edge speaks.

Joint order, parents and joint sets follow the SMPL body model (first 22 joints) and the
BPG paper (AAAI 2024, Methods: trunk and limb nodes; Ablation: lower-body set); the symmetric
bone pairs are those of the BPG authors' public code (the bone loss of docs/model.md).
"""

from __future__ import annotations

import numpy as np

NUM_JOINTS = 22

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)

PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19,
)

#: Tracked joints, in the order the features and the runtime use: head, left, right controller.
SENSOR_JOINTS: tuple[int, ...] = (15, 20, 21)
#: The trio's names in a model file (``bpg.sensors``, the ``bpg.feature_layout`` columns);
#: the devices that track them are ``device_input.DEVICE_NAMES`` (``step()``'s arguments).
SENSOR_NAMES: tuple[str, ...] = ("head", "left_hand", "right_hand")
#: Position of the headset in that trio (device arguments, features, ``valid`` masks) ...
HEAD_SENSOR = 0
#: ... and the SMPL joint it tracks (15, ``head``): the joint head pinning anchors.
HEAD_JOINT: int = SENSOR_JOINTS[HEAD_SENSOR]

#: BPG paper, Node Spatial Property: trunk nodes and limb nodes.
TRUNK_JOINTS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 9, 12, 13, 14)
LIMB_JOINTS: tuple[int, ...] = (7, 8, 10, 11, 15, 16, 17, 18, 19, 20, 21)

#: BPG paper, Ablation Study: "MPJPE on joints 1, 2, 4, 5, 7, 8, 10, 11".
LOWER_JOINTS: tuple[int, ...] = (1, 2, 4, 5, 7, 8, 10, 11)
#: Everything not in the paper's lower-body set (pelvis included here, as AvatarJLM does).
UPPER_JOINTS: tuple[int, ...] = tuple(j for j in range(NUM_JOINTS) if j not in LOWER_JOINTS)
HAND_JOINTS: tuple[int, ...] = (20, 21)

#: Bone-symmetry pairs ((right bone), (left bone)), each bone as (parent, child).
SYMMETRIC_BONES: tuple[tuple[tuple[int, int], tuple[int, int]], ...] = (
    ((9, 14), (9, 13)),
    ((14, 17), (13, 16)),
    ((17, 19), (16, 18)),
    ((19, 21), (18, 20)),
    ((0, 2), (0, 1)),
    ((2, 5), (1, 4)),
    ((5, 8), (4, 7)),
    ((8, 11), (7, 10)),
)

#: Left/right mirror image of each joint (a left joint's partner is the right one; the spine,
#: neck and head are their own). With the reflection x -> -x of the world (the body's left is
#: on +X), a pose's mirror image has local rotations ``M R_{MIRROR_JOINTS[j]} M`` and rest
#: offsets ``M o_{MIRROR_JOINTS[j]}``, ``M = diag(-1, 1, 1)`` (tested).
MIRROR_JOINTS: tuple[int, ...] = (
    0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20,
)
#: The reflection that mirrors the world left/right (the sagittal plane is x = 0).
MIRROR_REFLECTION: tuple[float, float, float] = (-1.0, 1.0, 1.0)

#: Bones as (parent, child) for the 21 non-root joints.
BONES: tuple[tuple[int, int], ...] = tuple((PARENTS[j], j) for j in range(1, NUM_JOINTS))


def adjacency(self_loops: bool = True) -> np.ndarray:
    """Static 22x22 skeleton adjacency (symmetric 0/1), optionally with self loops."""
    a = np.zeros((NUM_JOINTS, NUM_JOINTS), dtype=np.float32)
    for p, c in BONES:
        a[p, c] = a[c, p] = 1.0
    if self_loops:
        a += np.eye(NUM_JOINTS, dtype=np.float32)
    return a
