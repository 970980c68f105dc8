"""Generated BVH files of the built-in rig families, with their truth known independently.

Each family is described here from scratch (joint names and hierarchy of the real rig
family, our own bone lengths): a canonical T-pose (metres, Y up, facing +Z, left on +X),
a non-T zero pose made by known local swings (A-pose arms, a leaning spine, pitched feet,
as real rigs have), the rig's own axes (``A``: canonical -> rig) and unit. Frame 0 is the
rig's T-pose (the swings undone; an aim-less leaf keeps its zero-pose orientation), the
other frames random rotations. Joint positions come from this module's own forward
kinematics on the rotation matrices, not from the reader under test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from bpg.runtime.rotations import axis_angle_to_matrix, matrix_to_euler

Y_UP = np.eye(3)
#: canonical -> rig for a Z-up rig facing -Y (left stays +X).
Z_UP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _rot(axis: str, deg: float) -> np.ndarray:
    v = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}[axis]
    return axis_angle_to_matrix(np.deg2rad(deg) * np.asarray(v, float))


#: Canonical T-pose points (metres). Left side; right = x mirrored.
T = {
    "pelvis": (0, 0.95, 0), "spine1": (0, 1.05, 0), "spine2": (0, 1.17, 0),
    "spine3": (0, 1.29, 0), "neck": (0, 1.45, 0), "head": (0, 1.55, 0),
    "head_end": (0, 1.72, 0), "eye": (0.03, 1.62, 0.08),
    "collar": (0.03, 1.40, 0.0), "shoulder": (0.17, 1.40, 0), "elbow": (0.45, 1.40, 0),
    "wrist": (0.70, 1.40, 0), "mid": (0.80, 1.40, 0), "mid_end": (0.86, 1.40, 0),
    "thumb": (0.73, 1.38, 0.03), "thumb_end": (0.77, 1.37, 0.06),
    "buttock": (0.09, 0.98, 0.0), "hip": (0.09, 0.90, 0), "knee": (0.09, 0.50, 0),
    "ankle": (0.09, 0.08, 0), "toe": (0.09, 0.08, 0.14), "toe_end": (0.09, 0.08, 0.20),
}


def point(key: str, side: str = "") -> np.ndarray:
    p = np.asarray(T[key], dtype=np.float64)
    return p * np.array([-1.0, 1, 1]) if side == "R" else p


@dataclass
class J:
    name: str
    parent: str | None
    pos: np.ndarray  # canonical T-pose position
    role: str | None = None  # SMPL joint it is
    alpha: np.ndarray | None = None  # zero-pose local swing (canonical)
    moves: bool = True  # random rotations in the motion frames
    end: np.ndarray | None = None  # End Site canonical T position
    aimed: bool = True  # False: a leaf whose zero-pose frame is its neutral (kept in T-pose)


@dataclass
class Family:
    rig: str
    joints: list[J]
    axes: np.ndarray
    unit: str
    scale: float  # metres per unit
    fps: float
    root_channels: str
    channels: str
    synth_truth: dict  # SMPL joint -> ("mid", a, b) | ("end", a)


def _side(s: str) -> str:
    return "L" if s == "left" else "R"


def daz() -> Family:
    js = [J("hip", None, point("pelvis"), "pelvis"),
          J("abdomen", "hip", point("spine1"), "spine1", _rot("x", -4)),
          J("chest", "abdomen", point("spine2"), "spine2", _rot("x", 4)),
          J("neck", "chest", point("neck"), "neck", _rot("x", 8)),
          J("head", "neck", point("head"), "head", aimed=False),
          J("leftEye", "head", point("eye"), end=point("eye") + [0, 0, 0.02]),
          J("rightEye", "head", point("eye", "R"), end=point("eye", "R") + [0, 0, 0.02])]
    for s, c in (("left", "l"), ("right", "r")):
        k, sg = _side(s), (1 if s == "left" else -1)
        js += [J(f"{c}Collar", "chest", point("collar", k), f"{s}_collar", _rot("z", sg * 6)),
               J(f"{c}Shldr", f"{c}Collar", point("shoulder", k), f"{s}_shoulder",
                 _rot("z", -sg * 30)),
               J(f"{c}ForeArm", f"{c}Shldr", point("elbow", k), f"{s}_elbow", _rot("z", -sg * 8)),
               J(f"{c}Hand", f"{c}ForeArm", point("wrist", k), f"{s}_wrist", _rot("z", -sg * 5)),
               J(f"{c}Mid1", f"{c}Hand", point("mid", k), end=point("mid_end", k)),
               J(f"{c}Thumb1", f"{c}Hand", point("thumb", k), end=point("thumb_end", k)),
               J(f"{c}Buttock", "hip", point("buttock", k), moves=False),
               J(f"{c}Thigh", f"{c}Buttock", point("hip", k), f"{s}_hip", _rot("z", sg * 3)),
               J(f"{c}Shin", f"{c}Thigh", point("knee", k), f"{s}_knee"),
               J(f"{c}Foot", f"{c}Shin", point("ankle", k), f"{s}_ankle", _rot("x", 25),
                 end=point("toe", k))]
    synth = {"spine3": ("mid", "chest", "neck"), "left_foot": ("end", "lFoot"),
             "right_foot": ("end", "rFoot")}
    return Family("cmu-daz", js, Y_UP, "cm", 0.01, 120.0,
                  "Xposition Yposition Zposition Zrotation Yrotation Xrotation",
                  "Zrotation Xrotation Yrotation", synth)


def motionbuilder() -> Family:
    js = [J("Hips", None, point("pelvis"), "pelvis"),
          J("LowerBack", "Hips", point("pelvis"), "spine1"),
          J("Spine", "LowerBack", point("spine2"), "spine2", _rot("x", -3)),
          J("Spine1", "Spine", point("spine3"), None, _rot("x", 3)),
          J("Neck", "Spine1", point("spine3"), "spine3"),
          J("Neck1", "Neck", point("neck"), "neck", _rot("x", 6)),
          J("Head", "Neck1", point("head"), "head", aimed=False, end=point("head_end"))]
    for s in ("left", "right"):
        k, sg, S = _side(s), (1 if s == "left" else -1), s.capitalize()
        th = "LThumb" if s == "left" else "RThumb"
        js += [J(f"{k}HipJoint", "Hips", point("pelvis"), moves=False),
               J(f"{S}UpLeg", f"{k}HipJoint", point("hip", k), f"{s}_hip", _rot("z", sg * 4)),
               J(f"{S}Leg", f"{S}UpLeg", point("knee", k), f"{s}_knee"),
               J(f"{S}Foot", f"{S}Leg", point("ankle", k), f"{s}_ankle", _rot("x", 20)),
               J(f"{S}ToeBase", f"{S}Foot", point("toe", k), f"{s}_foot", aimed=False,
                 end=point("toe_end", k)),
               J(f"{S}Shoulder", "Spine1", point("spine3"), f"{s}_collar", _rot("z", sg * 15)),
               J(f"{S}Arm", f"{S}Shoulder", point("shoulder", k) * [1, 0, 1] + [0, 1.29, 0],
                 f"{s}_shoulder", _rot("z", -sg * 25)),
               J(f"{S}ForeArm", f"{S}Arm", point("elbow", k) * [1, 0, 1] + [0, 1.29, 0],
                 f"{s}_elbow"),
               J(f"{S}Hand", f"{S}ForeArm", point("wrist", k) * [1, 0, 1] + [0, 1.29, 0],
                 f"{s}_wrist"),
               J(f"{S}FingerBase", f"{S}Hand", point("wrist", k) * [1, 0, 1] + [0, 1.29, 0]),
               J(f"{S}HandIndex1", f"{S}FingerBase", point("mid", k) * [1, 0, 1] + [0, 1.29, 0],
                 end=point("mid_end", k) * [1, 0, 1] + [0, 1.29, 0]),
               J(th, f"{S}Hand", point("wrist", k) * [1, 0, 1] + [0, 1.29, 0],
                 end=point("thumb", k) * [1, 0, 1] + [0, 1.27, 0])]
    return Family("cmu-motionbuilder", js, Y_UP, "cmu", 0.0254 / 0.45, 60.0,
                  "Xposition Yposition Zposition Zrotation Yrotation Xrotation",
                  "Zrotation Yrotation Xrotation", {})


def max3ds() -> Family:
    js = [J("Hips", None, point("pelvis"), "pelvis"),
          J("Chest", "Hips", point("spine1"), "spine1", _rot("x", -3)),
          J("Chest2", "Chest", point("spine2"), "spine2", _rot("x", 3)),
          J("Chest3", "Chest2", point("spine3"), "spine3"),
          J("Neck", "Chest3", point("neck"), "neck", _rot("x", 5)),
          J("Head", "Neck", point("head"), "head", aimed=False, end=point("head_end"))]
    for s in ("left", "right"):
        k, sg, S = _side(s), (1 if s == "left" else -1), s.capitalize()
        js += [J(f"{S}Hip", "Hips", point("hip", k), f"{s}_hip", _rot("z", sg * 5)),
               J(f"{S}Knee", f"{S}Hip", point("knee", k), f"{s}_knee"),
               J(f"{S}Ankle", f"{S}Knee", point("ankle", k), f"{s}_ankle", _rot("x", 15)),
               J(f"{S}Toe", f"{S}Ankle", point("toe", k), f"{s}_foot", aimed=False,
                 end=point("toe_end", k)),
               J(f"{S}Collar", "Chest3", point("collar", k), f"{s}_collar"),
               J(f"{S}Shoulder", f"{S}Collar", point("shoulder", k), f"{s}_shoulder",
                 _rot("z", -sg * 45)),
               J(f"{S}Elbow", f"{S}Shoulder", point("elbow", k), f"{s}_elbow"),
               J(f"{S}Wrist", f"{S}Elbow", point("wrist", k), f"{s}_wrist"),
               J(f"{S}Finger2", f"{S}Wrist", point("mid", k), end=point("mid_end", k)),
               J(f"{S}Finger0", f"{S}Wrist", point("thumb", k), end=point("thumb_end", k))]
    return Family("cmu-3dsmax", js, Z_UP, "in", 0.0254, 24.0,
                  "Xposition Yposition Zposition Zrotation Xrotation Yrotation",
                  "Zrotation Xrotation Yrotation", {})


def mixamo() -> Family:
    p = "mixamorig:"
    js = [J(p + "Hips", None, point("pelvis"), "pelvis"),
          J(p + "Spine", p + "Hips", point("spine1"), "spine1"),
          J(p + "Spine1", p + "Spine", point("spine2"), "spine2"),
          J(p + "Spine2", p + "Spine1", point("spine3"), "spine3"),
          J(p + "Neck", p + "Spine2", point("neck"), "neck"),
          J(p + "Head", p + "Neck", point("head"), "head", aimed=False),
          J(p + "HeadTop_End", p + "Head", point("head_end"), end=point("head_end") + [0, .02, 0])]
    for s in ("left", "right"):
        k, S = _side(s), s.capitalize()
        js += [J(f"{p}{S}UpLeg", p + "Hips", point("hip", k), f"{s}_hip"),
               J(f"{p}{S}Leg", f"{p}{S}UpLeg", point("knee", k), f"{s}_knee"),
               J(f"{p}{S}Foot", f"{p}{S}Leg", point("ankle", k), f"{s}_ankle"),
               J(f"{p}{S}ToeBase", f"{p}{S}Foot", point("toe", k), f"{s}_foot", aimed=False),
               J(f"{p}{S}Toe_End", f"{p}{S}ToeBase", point("toe_end", k),
                 end=point("toe_end", k) + [0, 0, 0.02]),
               J(f"{p}{S}Shoulder", p + "Spine2", point("collar", k), f"{s}_collar"),
               J(f"{p}{S}Arm", f"{p}{S}Shoulder", point("shoulder", k), f"{s}_shoulder"),
               J(f"{p}{S}ForeArm", f"{p}{S}Arm", point("elbow", k), f"{s}_elbow"),
               J(f"{p}{S}Hand", f"{p}{S}ForeArm", point("wrist", k), f"{s}_wrist"),
               J(f"{p}{S}HandMiddle1", f"{p}{S}Hand", point("mid", k), end=point("mid_end", k)),
               J(f"{p}{S}HandThumb1", f"{p}{S}Hand", point("thumb", k),
                 end=point("thumb_end", k))]
    return Family("mixamo", js, Y_UP, "m", 1.0, 50.0,
                  "Xposition Yposition Zposition Xrotation Yrotation Zrotation",
                  "Xrotation Yrotation Zrotation", {})


FAMILIES = {"cmu-daz": daz, "cmu-motionbuilder": motionbuilder, "cmu-3dsmax": max3ds,
            "mixamo": mixamo}


@dataclass
class Generated:
    text: str
    family: Family
    truth: dict  # SMPL joint name -> (T, 3) positions in our world, metres
    tpose_frame: int = 0


def generate(fam: Family, frames: int = 12, seed: int = 0,
             moving: tuple[str, ...] = ()) -> Generated:
    """A BVH text of the family: frame 0 its T-pose, then ``frames`` random poses.

    Joints marked ``moves=False`` (those the real family never rotates, e.g. CMU's
    LHipJoint) stay un-rotated unless named in ``moving``. The spine swings of the zero pose
    cancel below the collars, so the arms' zero pose is a pure swing of the T-pose (the
    retarget keeps the rig's twist about each bone; a twist here would be the rig's own).
    """
    rng = np.random.default_rng(seed)
    js = fam.joints
    idx = {j.name: i for i, j in enumerate(js)}
    par = [idx[j.parent] if j.parent else -1 for j in js]
    n = len(js)
    # zero pose: world rotations Z and positions (canonical)
    z_rot = np.zeros((n, 3, 3))
    z_pos = np.zeros((n, 3))
    for i, j in enumerate(js):
        a = np.eye(3) if j.alpha is None else j.alpha
        p = par[i]
        if p < 0:
            z_rot[i], z_pos[i] = a, j.pos
        else:
            z_rot[i] = z_rot[p] @ a
            z_pos[i] = z_pos[p] + z_rot[p] @ (j.pos - js[p].pos)
    A = fam.axes
    offsets = np.zeros((n, 3))
    for i in range(n):
        offsets[i] = A @ (z_pos[i] - (z_pos[par[i]] if par[i] >= 0 else 0.0)) / fam.scale
    ends = {i: A @ (z_rot[i] @ (j.end - j.pos)) / fam.scale for i, j in enumerate(js)
            if j.end is not None}
    children = {i: [c for c in range(n) if par[c] == i] for i in range(n)}
    # frame 0: the rig's T-pose (canonical world rotations Z^-1; aim-less leaves keep I)
    w0 = np.zeros((n, 3, 3))
    for i, j in enumerate(js):
        leaf_kept = not j.aimed or (not children[i] and j.role is None)
        w0[i] = np.eye(3) if leaf_kept else z_rot[i].T
    local = np.zeros((frames + 1, n, 3, 3))
    for i in range(n):
        wr = A @ w0[i] @ A.T
        wp = A @ w0[par[i]] @ A.T if par[i] >= 0 else np.eye(3)
        local[0, i] = wp.T @ wr
    for f in range(1, frames + 1):
        for i, j in enumerate(js):
            if not j.moves and j.name not in moving:
                local[f, i] = np.eye(3)
            else:
                ax = rng.normal(size=3)
                local[f, i] = axis_angle_to_matrix(ax / np.linalg.norm(ax)
                                                   * np.deg2rad(rng.uniform(0, 70)))
    root = np.zeros((frames + 1, 3))
    root[1:] = (A @ np.array([0, 0.95, 0]) + rng.normal(size=(frames, 3)) * 0.3) / fam.scale
    root[0] = offsets[0]
    # own FK (rig units) -> truth in our world, metres
    g = np.zeros((frames + 1, n, 3, 3))
    pos = np.zeros((frames + 1, n, 3))
    for i in range(n):
        p = par[i]
        if p < 0:
            g[:, i], pos[:, i] = local[:, i], root
        else:
            g[:, i] = g[:, p] @ local[:, i]
            pos[:, i] = pos[:, p] + np.einsum("fab,b->fa", g[:, p], offsets[i])
    to_ours = A.T * fam.scale
    truth = {j.role: pos[:, i] @ to_ours.T for i, j in enumerate(js) if j.role}
    for smpl, spec in fam.synth_truth.items():
        if spec[0] == "mid":
            a, b = idx[spec[1]], idx[spec[2]]
            truth[smpl] = 0.5 * (pos[:, a] + pos[:, b]) @ to_ours.T
        else:
            a = idx[spec[1]]
            truth[smpl] = (pos[:, a] + np.einsum("fab,b->fa", g[:, a], ends[a])) @ to_ours.T
    # text
    out = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if par[i] < 0 else 'JOINT'} {js[i].name}")
        out.append(f"{ind}{{")
        o = offsets[i] if par[i] >= 0 else offsets[i]
        out.append(f"{ind}\tOFFSET {o[0]:.10f} {o[1]:.10f} {o[2]:.10f}")
        ch = fam.root_channels if par[i] < 0 else fam.channels
        out.append(f"{ind}\tCHANNELS {len(ch.split())} {ch}")
        for c in children[i]:
            emit(c, depth + 1)
        if i in ends:
            e = ends[i]
            out.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {e[0]:.10f} "
                        f"{e[1]:.10f} {e[2]:.10f}", f"{ind}\t}}"])
        out.append(f"{ind}}}")

    order: list[int] = []

    def walk(i: int) -> None:
        order.append(i)
        for c in children[i]:
            walk(c)

    emit(0, 0)
    walk(0)
    rows = []
    rot_order = "".join(c[0] for c in fam.channels.split())
    root_rot = "".join(c[0] for c in fam.root_channels.split() if c.endswith("rotation"))
    for f in range(frames + 1):
        vals = []
        for i in order:
            if par[i] < 0:
                vals += list(root[f]) + list(matrix_to_euler(local[f, i], root_rot))
            else:
                vals += list(matrix_to_euler(local[f, i], rot_order))
        rows.append(" ".join(f"{v:.10f}" for v in vals))
    out += ["MOTION", f"Frames: {frames + 1}", f"Frame Time: {1.0 / fam.fps:.10f}"]
    return Generated("\n".join(out + rows) + "\n", fam, truth)
