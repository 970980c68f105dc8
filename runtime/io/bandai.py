"""Retarget Bandai Namco Research Motion BVH to the bpg SMPL-22 ``Motion``.

The Bandai skeleton has 22 BVH joints: ``joint_Root`` (a floor-projected root, not a body
joint) and 21 body joints, each mapping one-to-one to an SMPL joint, except that SMPL has
three spine joints (spine1-3) where Bandai has two (Spine, Chest).

How the retarget works (positions are reproduced exactly, rotations get a new rest frame):

- Bandai world rotations ``G_b`` and positions come from the BVH's own FK (joint_Root's
  transform is composed into Hips, so pelvis global = Root global o Hips local).
- SMPL world rotation of joint j: ``G'_j = G_b(j) @ C_j^T`` with a constant per-joint
  correction ``C_j``; locals ``L'_j = G'_parent^T G'_j``; rest offsets
  ``o'_j = C_parent @ t_b(j)`` (``t_b`` the Bandai local translation, metres). Any constant
  C reproduces every joint position exactly; C is chosen so the rest pose (all locals
  identity) is a T-pose facing +Z, Y up, left on +X, every joint frame world-aligned (the
  convention of :mod:`bpg.runtime.io.motion`).
- spine3 is rigid on Chest (``C_spine3 = C_chest``, identity local rotation) at the midpoint
  of the Chest->Neck segment; neck and collars hang from it with offsets that reproduce their
  Bandai positions.
- centimetres -> metres; ``root_trans`` = pelvis world position, ``offsets[0] = 0``.

``C_j`` are hard-coded below (:data:`CORRECTION_QUAT`), derived once by
:func:`derive_corrections` from a standing frame (see there); nothing depends on a particular
file being present. Regenerate with ``python -m bpg.runtime.io.bandai FILE.bvh[.gz] [FRAME]``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from ..metadata import BANDAI_ATTRIBUTION
from ..rotations import heading_angle, matrix_to_quat, quat_to_matrix, yaw_matrix
from ..skeleton import HEAD_JOINT, JOINT_NAMES, NUM_JOINTS, PARENTS
from .bvh import BVH, BVHError, read_bvh
from .motion import Motion

CM_TO_M = 0.01
SPINE3 = JOINT_NAMES.index("spine3")
_SPINE2 = JOINT_NAMES.index("spine2")

#: SMPL joint -> Bandai joint (None: spine3, synthesised from Chest).
SMPL_TO_BANDAI: dict[str, str | None] = {
    "pelvis": "Hips",
    "left_hip": "UpperLeg_L", "right_hip": "UpperLeg_R",
    "spine1": "Spine",
    "left_knee": "LowerLeg_L", "right_knee": "LowerLeg_R",
    "spine2": "Chest",
    "left_ankle": "Foot_L", "right_ankle": "Foot_R",
    "spine3": None,
    "left_foot": "Toes_L", "right_foot": "Toes_R",
    "neck": "Neck",
    "left_collar": "Shoulder_L", "right_collar": "Shoulder_R",
    "head": "Head",
    "left_shoulder": "UpperArm_L", "right_shoulder": "UpperArm_R",
    "left_elbow": "LowerArm_L", "right_elbow": "LowerArm_R",
    "left_wrist": "Hand_L", "right_wrist": "Hand_R",
}
#: The 21 SMPL joints with a Bandai counterpart (all but spine3), SMPL order.
MAPPED_JOINTS: tuple[int, ...] = tuple(
    j for j, n in enumerate(JOINT_NAMES) if SMPL_TO_BANDAI[n] is not None
)

#: Rest-pose direction of each joint's bone, and the Bandai child that defines the bone
#: (None: a leaf; its bone is its own local +-X axis, the Bandai bone-axis convention).
_BONE: dict[str, tuple[tuple[float, float, float], str | None]] = {
    "pelvis": ((0, 1, 0), "Spine"),
    "spine1": ((0, 1, 0), "Chest"),
    "spine2": ((0, 1, 0), "Neck"),
    "neck": ((0, 1, 0), "Head"),
    "head": ((0, 1, 0), None),
    "left_collar": ((1, 0, 0), "UpperArm_L"),
    "left_shoulder": ((1, 0, 0), "LowerArm_L"),
    "left_elbow": ((1, 0, 0), "Hand_L"),
    "left_wrist": ((1, 0, 0), None),
    "right_collar": ((-1, 0, 0), "UpperArm_R"),
    "right_shoulder": ((-1, 0, 0), "LowerArm_R"),
    "right_elbow": ((-1, 0, 0), "Hand_R"),
    "right_wrist": ((-1, 0, 0), None),
    "left_hip": ((0, -1, 0), "LowerLeg_L"),
    "left_knee": ((0, -1, 0), "Foot_L"),
    "left_ankle": ((0, 0, 1), "Toes_L"),
    "left_foot": ((0, 0, 1), None),
    "right_hip": ((0, -1, 0), "LowerLeg_R"),
    "right_knee": ((0, -1, 0), "Foot_R"),
    "right_ankle": ((0, 0, 1), "Toes_R"),
    "right_foot": ((0, 0, 1), None),
}

#: Reference standing frame and head twist the constants below were derived from.
REFERENCE_FRAME = ("dataset-1/data/dataset-1_guide_normal_001.bvh.gz", 80)
HEAD_TWIST_DEG = -8.37053954

#: C_j as quaternions (w, x, y, z), SMPL joint order, from
#: ``derive_corrections(read_bvh(REFERENCE_FRAME[0]), 80, head_twist_deg=HEAD_TWIST_DEG)``.
#: Frame 80 of guide_normal_001 is the dataset-1 frame that best scores "standing naturally"
#: (least spine/neck/head twist against the hips, legs nearly straight, upright trunk, arms
#: hanging, head level, symmetric feet); HEAD_TWIST_DEG = walk_head_offset(dataset-1 straight-walk
#: files ``dataset-1_walk_*``, 28 here). Regenerate (prints this table)::
#:
#:     python -m bpg.runtime.io.bandai DATA/dataset-1/data/dataset-1_guide_normal_001.bvh.gz 80 \
#:         DATA/dataset-1/data/dataset-1_walk_[a-z]*.bvh.gz
#:
#: spine3's entry equals spine2's.
CORRECTION_QUAT = np.array([
    +0.7071068696, -0.0001930461, -0.0001930709, +0.7071066401,  # pelvis
    +0.7056685926, +0.0450766316, -0.0450768629, -0.7056684852,  # left_hip
    +0.0579973341, -0.7047631181, -0.7047449886, +0.0572691682,  # right_hip
    +0.4879571285, +0.5118156288, +0.4891983723, +0.5105169492,  # spine1
    +0.7057049850, +0.0445031817, -0.0445034072, -0.7057048871,  # left_knee
    +0.0593579339, -0.7046110391, -0.7046109149, +0.0593580483,  # right_knee
    +0.5021053372, +0.4978857814, +0.4978857177, +0.5021053586,  # spine2
    +0.5113515724, -0.4883846692, -0.5113514301, -0.4883847860,  # left_ankle
    +0.4872373648, +0.5124446524, +0.4872378432, -0.5124446435,  # right_ankle
    +0.5021053372, +0.4978857814, +0.4978857177, +0.5021053586,  # spine3
    +0.5061655731, -0.4937574431, -0.5061655731, -0.4937574431,  # left_foot
    +0.4928535345, +0.5070457510, +0.4928535345, -0.5070457510,  # right_foot
    +0.4988094889, +0.5011876916, +0.5011875860, +0.4988095782,  # neck
    +0.9996582480, +0.0261416770, -0.0000000764, +0.0000006738,  # left_collar
    +0.0273149414, -0.9996268774, -0.0000001080, -0.0000003582,  # right_collar
    +0.5230914983, +0.4757891176, +0.4757891176, +0.5230914983,  # head
    +0.9919683257, -0.1264865241, +0.0000000513, -0.0000003940,  # left_shoulder
    +0.0660934323, +0.9978134386, -0.0000065955, +0.0000006152,  # right_shoulder
    +0.9481444948, -0.3178396089, +0.0000001056, -0.0000000120,  # left_elbow
    +0.2892288471, +0.9572599824, +0.0000023498, -0.0000006050,  # right_elbow
    +0.9974633598, -0.0711817810, +0.0000000000, -0.0000000000,  # left_wrist
    +0.0843004902, +0.9964403782, +0.0000000000, +0.0000000000,  # right_wrist
], dtype=np.float64).reshape(-1, 4)


class RetargetError(ValueError):
    """A BVH does not have the Bandai Namco skeleton (missing joints)."""


def _require_skeleton(bvh: BVH) -> list[int]:
    """Bandai joint index per SMPL joint (spine3 -> Chest); raise if a joint is missing."""
    idx = []
    for name in JOINT_NAMES:
        bname = SMPL_TO_BANDAI[name] or "Chest"
        if bname not in bvh.names:
            raise RetargetError(f"{bvh.path}: not a Bandai Namco skeleton (no joint {bname!r})")
        idx.append(bvh.names.index(bname))
    for bname in ("Neck", "Shoulder_L", "Shoulder_R"):
        if bvh.names[int(bvh.parents[bvh.index(bname)])] != "Chest":
            raise RetargetError(f"{bvh.path}: {bname} is not a child of Chest")
    return idx


def _bone_local_dirs(bvh: BVH, trans: np.ndarray) -> np.ndarray:
    """Each SMPL joint's bone direction in its Bandai joint's local frame (22, 3), unit."""
    d = np.zeros((NUM_JOINTS, 3))
    for j, name in enumerate(JOINT_NAMES):
        if j == SPINE3:
            continue
        child = _BONE[name][1]
        b = bvh.index(SMPL_TO_BANDAI[name])
        if child is not None:
            v = trans[bvh.index(child)]
        else:  # leaf: along its own offset's sign on local X
            v = np.array([np.sign(bvh.offsets[b, 0]) or 1.0, 0.0, 0.0])
        d[j] = v / np.linalg.norm(v)
    return d


def swing_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimal rotation taking unit vector a to unit vector b (also the rig-map
    retarget's, :mod:`.retarget`)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-9:  # opposite: rotate pi about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def derive_corrections(bvh: BVH, frame: int = 0, head_twist_deg: float = 0.0) -> np.ndarray:
    """Per-joint corrections C_j (22, 3, 3) from a natural standing frame.

    With the frame's heading removed (hips' left-right axis turned onto +X), ``W_j`` is the
    Bandai world rotation of joint j and ``v = W_j d_j`` its bone direction;
    ``C_j = swing(v -> target) @ W_j``. The rest frame is therefore the standing frame's own
    (heading-free) frame with each bone swung onto its T-pose direction: the twist about the
    bone comes from a natural pose rather than from Bandai's arbitrary bone axes.

    The head is a leaf: where the face points is not observable from joint positions, and a
    single frame's head turn would bias every head rotation (the VR headset's yaw). So its
    twist about the (vertical) rest bone is then turned by ``head_twist_deg``, measured by
    :func:`walk_head_offset` so that on straight walks the head faces the walking direction.
    """
    _require_skeleton(bvh)
    g, p = bvh.world()
    _, trans = bvh.local_transforms()
    g, p = g[frame], p[frame]
    left = p[bvh.index("UpperLeg_L")] - p[bvh.index("UpperLeg_R")]
    yaw = yaw_matrix(np.arctan2(left[2], left[0]))
    d = _bone_local_dirs(bvh, trans[frame])
    c = np.zeros((NUM_JOINTS, 3, 3))
    for j, name in enumerate(JOINT_NAMES):
        if j == SPINE3:
            continue
        w = yaw @ g[bvh.index(SMPL_TO_BANDAI[name])]
        target = np.asarray(_BONE[name][0], dtype=np.float64)
        c[j] = swing_rotation(w @ d[j], target) @ w
    c[SPINE3] = c[_SPINE2]
    c[HEAD_JOINT] = yaw_matrix(np.deg2rad(head_twist_deg)) @ c[HEAD_JOINT]
    return c


def walk_head_offset(files: list[str | os.PathLike], corr: np.ndarray) -> float:
    """Mean over straight-walk files of (head heading - walking direction), degrees.

    Walking direction = pelvis displacement from first to last frame; per file the circular
    mean over frames. With ``corr`` from ``derive_corrections(..., head_twist_deg=0)`` this
    is the ``head_twist_deg`` that makes the head face the walking direction on average.
    """
    offs = []
    for f in files:
        m = retarget(read_bvh(f), corr)
        g, p = m.global_pose()
        d = p[-1, 0] - p[0, 0]
        rel = heading_angle(g[:, HEAD_JOINT]) - np.arctan2(d[0], d[2])
        offs.append(np.angle(np.exp(1j * rel).mean()))
    if not offs:
        raise ValueError("walk_head_offset: no files")
    return float(np.degrees(np.angle(np.exp(1j * np.asarray(offs)).mean())))


def corrections() -> np.ndarray:
    """The hard-coded C_j as matrices (22, 3, 3)."""
    if CORRECTION_QUAT.shape != (NUM_JOINTS, 4):
        raise RuntimeError("bandai.CORRECTION_QUAT is not set; run python -m bpg.runtime.io.bandai")
    return quat_to_matrix(CORRECTION_QUAT)


def _snap_fps(fps: float) -> float:
    """0.0333333 s frame time -> 30.0: BVH writers round the frame time to a few digits."""
    r = round(fps)
    return float(r) if r > 0 and abs(fps - r) < 1e-3 * r else float(fps)


def retarget(
    bvh: BVH,
    corr: np.ndarray | None = None,
    name: str = "",
    source: str = "",
    licence: str = BANDAI_ATTRIBUTION,
) -> Motion:
    """A parsed Bandai BVH -> SMPL-22 ``Motion`` (metres, T-pose rest, pelvis root)."""
    idx = _require_skeleton(bvh)
    if bvh.num_frames == 0:
        raise RetargetError(f"{bvh.path}: no frames")
    c = corrections() if corr is None else np.asarray(corr, dtype=np.float64)
    g_b, p_b = bvh.world()
    _, trans = bvh.local_transforms()
    t_mean = trans.mean(axis=0) * CM_TO_M  # constant except for Root and Hips
    g_s = g_b[:, idx] @ np.swapaxes(c, -1, -2)[None]  # (T, 22, 3, 3)
    local = np.empty_like(g_s)
    local[:, 0] = g_s[:, 0]
    for j in range(1, NUM_JOINTS):
        local[:, j] = np.swapaxes(g_s[:, PARENTS[j]], -1, -2) @ g_s[:, j]
    offsets = np.zeros((NUM_JOINTS, 3))
    half_neck = 0.5 * t_mean[bvh.index("Neck")]
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        if j == SPINE3:
            t = half_neck
        elif JOINT_NAMES[j] == "neck":
            t = half_neck
        elif JOINT_NAMES[j] in ("left_collar", "right_collar"):
            t = t_mean[idx[j]] - half_neck
        else:
            t = t_mean[idx[j]]
        offsets[j] = c[p] @ t
    return Motion(
        local_quat=matrix_to_quat(local),
        root_trans=p_b[:, idx[0]] * CM_TO_M,
        offsets=offsets,
        fps=_snap_fps(bvh.fps),
        source=source,
        licence=licence,
        name=name,
    )


def bandai_positions(bvh: BVH) -> np.ndarray:
    """World positions (T, 22, 3) in metres by the BVH's own FK, SMPL order (spine3: NaN)."""
    idx = _require_skeleton(bvh)
    _, p = bvh.world()
    out = p[:, idx] * CM_TO_M
    out[:, SPINE3] = np.nan
    return out


def retarget_error(bvh: BVH, motion: Motion) -> tuple[float, str, int]:
    """Worst distance (m) over mapped joints and frames between Motion FK and BVH FK,
    with the joint name and frame where it occurs."""
    ref = bandai_positions(bvh)
    _, pos = motion.global_pose(np.float64)
    err = np.linalg.norm(pos - ref, axis=-1)[:, list(MAPPED_JOINTS)]
    f, k = np.unravel_index(int(np.argmax(err)), err.shape)
    return float(err[f, k]), JOINT_NAMES[MAPPED_JOINTS[k]], int(f)


def source_name(path: str | os.PathLike) -> tuple[str, str]:
    """(dataset folder, stem) of a Bandai file: ``.../dataset-1/data/x.bvh.gz`` ->
    ("dataset-1", "x"). The dataset is the nearest ancestor named ``dataset-*``."""
    path = Path(path)
    stem = path.name
    for suf in (".gz", ".bvh"):
        if stem.lower().endswith(suf):
            stem = stem[: -len(suf)]
    dataset = next((p.name for p in path.parents if p.name.startswith("dataset-")), "unknown")
    return dataset, stem


def load_bandai(path: str | os.PathLike) -> Motion:
    """Read and retarget one Bandai file (``.bvh`` or ``.bvh.gz``)."""
    bvh = read_bvh(path)
    dataset, stem = source_name(path)
    return retarget(
        bvh, name=stem, source=f"bandai-namco/{dataset}/{Path(path).name}"
    )


def _main(argv: list[str]) -> int:
    """Print CORRECTION_QUAT derived from FILE at FRAME, head twist from the WALK files."""
    if len(argv) < 2:
        print("usage: python -m bpg.runtime.io.bandai REF.bvh[.gz] FRAME [WALK.bvh[.gz] ...]",
              file=sys.stderr)
        return 2
    try:
        bvh = read_bvh(argv[0])
        c = derive_corrections(bvh, int(argv[1]))
        twist = walk_head_offset(argv[2:], c) if argv[2:] else 0.0
    except (BVHError, RetargetError) as e:
        print(e, file=sys.stderr)
        return 1
    q = matrix_to_quat(derive_corrections(bvh, int(argv[1]), head_twist_deg=twist))
    print(f"    # reference {Path(argv[0]).name} frame {argv[1]}; head twist {twist:+.8f} deg "
          f"from {len(argv) - 2} walk files")
    for j, name in enumerate(JOINT_NAMES):
        print("    " + ", ".join(f"{v:+.10f}" for v in q[j]) + f",  # {name}")
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
