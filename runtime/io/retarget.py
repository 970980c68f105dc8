"""Any common BVH rig -> SMPL-22 :class:`~bpg.runtime.io.motion.Motion`, driven by a rig map.

A *rig map* (``runtime/io/rigs/*.json``, or a user's file; format in docs/own-mocap.md) says
which BVH joint is which SMPL joint, how to place the SMPL joints the rig lacks (e.g. spine3
rigid on the chest halfway up to the neck, the toe at the foot's End Site), which joint a
leaf bone (wrist) aims at, and which joints are dropped (fingers, eyes, twist bones). The
retarget itself is the same for every rig:

- rig frame: from the rig's zero pose (every channel 0), up = pelvis -> head and left =
  right hip -> left hip, snapped to the nearest axis-aligned frame (``R0``: rig world -> our
  world, Y up, facing +Z, left on +X). A map can name the axes instead.
- units: from the zero pose's body size (leg + pelvis-to-head), the candidate unit
  (m, cm, mm, inch, the CMU ASF unit of 1/0.45 inch) that makes it closest to an adult's;
  a map or the caller can fix it.
- per-bone rest correction ``C_j = swing(R0 v_j -> t_j) @ R0``: ``v_j`` the joint's bone in
  the zero pose (towards its SMPL child, or its aim joint), ``t_j`` that bone's direction in
  the SMPL T-pose. The minimal swing keeps the rig's own twist about the bone. Leaves
  without an aim keep the rig's zero-pose frame (``C_j = R0``).
- per frame: SMPL global ``G'_j = R0 G_b(j) C_j^T``, locals ``G'_parent^T G'_j``, positions
  ``R0 p_b(j) * unit``; each rest offset is the mean over frames of the child's position in
  its SMPL parent's frame, so any constant correction reproduces every mapped joint exactly
  when the joints between two mapped ones do not rotate (:func:`retarget_error` measures
  it, :attr:`RetargetInfo.moving_unmapped` lists those that do).

The Bandai Namco rig keeps its exact, separately derived corrections (:mod:`.bandai`): its
map says ``"corrections": "bandai"`` and the retarget calls :func:`bpg.runtime.io.bandai.retarget`.
"""

from __future__ import annotations

import fnmatch
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..resample import interpolate_poses, resample_times
from ..rotations import geodesic_angle, matrix_to_quat, quat_to_matrix
from ..skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, SENSOR_JOINTS
from .bandai import RetargetError, swing_rotation
from .bvh import BVH
from .motion import Motion

RIG_DIR = Path(__file__).resolve().parent / "rigs"
DOCS_HINT = "docs/own-mocap.md (\"Writing a rig map\")"

#: Length units a BVH may use, metres per unit. "cmu" = the CMU ASF unit (1/0.45 inch) that
#: the CMU MotionBuilder- and 3dsMax-friendly BVH conversions keep.
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "cmu": 0.0254 / 0.45}
#: Body size used to detect units: mean leg (hip -> knee -> ankle) + pelvis-to-head distance
#: of an adult, metres (Bandai's retargeted rest skeleton: 0.80 + 0.48).
REFERENCE_SIZE_M = 1.30
#: A detected size outside this factor of the reference is refused (pass the units).
SIZE_TOLERANCE = 2.0

#: SMPL T-pose direction of each joint's bone (the convention of :mod:`.motion`; the same
#: targets as the Bandai retarget): spine up, arms along +-X, legs down, feet forward.
TPOSE_DIRECTION: dict[str, tuple[float, float, float]] = {
    "pelvis": (0, 1, 0), "spine1": (0, 1, 0), "spine2": (0, 1, 0), "spine3": (0, 1, 0),
    "neck": (0, 1, 0), "head": (0, 1, 0),
    "left_collar": (1, 0, 0), "left_shoulder": (1, 0, 0), "left_elbow": (1, 0, 0),
    "left_wrist": (1, 0, 0),
    "right_collar": (-1, 0, 0), "right_shoulder": (-1, 0, 0), "right_elbow": (-1, 0, 0),
    "right_wrist": (-1, 0, 0),
    "left_hip": (0, -1, 0), "left_knee": (0, -1, 0), "left_ankle": (0, 0, 1),
    "left_foot": (0, 0, 1),
    "right_hip": (0, -1, 0), "right_knee": (0, -1, 0), "right_ankle": (0, 0, 1),
    "right_foot": (0, 0, 1),
}
#: SMPL joints whose position defines a joint's bone, tried in order (the first at a
#: non-zero distance wins: a rig may put two joints at one point). Leaves have none; their
#: bone comes from the map's "aim" joints, else there is no swing.
BONE_CHAIN: dict[str, tuple[str, ...]] = {
    "pelvis": ("spine1", "spine2", "spine3", "neck"),
    "spine1": ("spine2", "spine3", "neck"),
    "spine2": ("spine3", "neck", "head"),
    "spine3": ("neck", "head"),
    "neck": ("head",),
    **{f"{s}_collar": (f"{s}_shoulder",) for s in ("left", "right")},
    **{f"{s}_shoulder": (f"{s}_elbow",) for s in ("left", "right")},
    **{f"{s}_elbow": (f"{s}_wrist",) for s in ("left", "right")},
    **{f"{s}_hip": (f"{s}_knee",) for s in ("left", "right")},
    **{f"{s}_knee": (f"{s}_ankle",) for s in ("left", "right")},
    **{f"{s}_ankle": (f"{s}_foot",) for s in ("left", "right")},
}
_JOINT_INDEX = {n: i for i, n in enumerate(JOINT_NAMES)}
_AXES = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0),
         "+Z": (0, 0, 1), "-Z": (0, 0, -1)}


class RigError(RetargetError):
    """A rig map is malformed, or a BVH file does not fit the rig asked for (a ValueError)."""


class UnknownRigError(RigError):
    """No known rig map fits a BVH file (the message lists the known rigs)."""


class UnitError(RigError):
    """The file's length unit cannot be told from its bone lengths (pass it explicitly)."""


def norm_name(name: str) -> str:
    """Joint name as matched against a rig map: namespace dropped, case folded.

    ``mixamorig:LeftArm``, ``mixamorig1:LeftArm``, ``Armature|LeftArm`` -> ``leftarm``.
    """
    return name.rsplit(":", 1)[-1].rsplit("|", 1)[-1].strip().casefold()


@dataclass(frozen=True)
class Synth:
    """A SMPL joint the rig lacks: rigid on ``rigid_on`` (a SMPL joint), placed at
    ``a + at * (b - a)`` (BVH joints; ``b = None``: ``a``'s End Site)."""

    rigid_on: str
    a: str
    b: str | None
    at: float


@dataclass(frozen=True)
class RigMap:
    """One rig family's map from BVH joints to SMPL-22 (see docs/own-mocap.md)."""

    name: str
    title: str
    joints: dict[str, tuple[str, ...]]
    synthesize: dict[str, Synth] = field(default_factory=dict)
    aim: dict[str, tuple[str, ...]] = field(default_factory=dict)
    ignore: tuple[str, ...] = ()
    corrections: str = "zero-pose"
    units: str | None = None
    axes: tuple[str, str] | None = None
    path: str = ""

    @classmethod
    def from_dict(cls, d: dict, path: str = "<dict>") -> RigMap:
        def bad(msg: str) -> RigError:
            return RigError(f"{path}: {msg} (see {DOCS_HINT})")

        if not isinstance(d, dict):
            raise bad("a rig map is a JSON object")
        unknown = set(d) - {"name", "title", "joints", "synthesize", "aim", "ignore",
                            "corrections", "units", "axes", "notes"}
        if unknown:
            raise bad(f"unknown keys {sorted(unknown)}")
        name = d.get("name")
        if not isinstance(name, str) or not name:
            raise bad("'name' (a non-empty string) is required")

        def names(v: object, what: str) -> tuple[str, ...]:
            if isinstance(v, str):
                return (v,)
            if isinstance(v, list) and v and all(isinstance(x, str) for x in v):
                return tuple(v)
            raise bad(f"{what}: a joint name or a list of candidate names")

        raw = d.get("joints")
        if not isinstance(raw, dict):
            raise bad("'joints' (SMPL joint -> BVH joint name) is required")
        joints = {}
        for k, v in raw.items():
            if k not in _JOINT_INDEX:
                raise bad(f"'joints': {k!r} is not a SMPL-22 joint ({', '.join(JOINT_NAMES)})")
            if v is not None:
                joints[k] = names(v, f"joints.{k}")
        synth = {}
        for k, v in (d.get("synthesize") or {}).items():
            if k not in _JOINT_INDEX or not isinstance(v, dict):
                raise bad(f"'synthesize': {k!r} must be a SMPL joint with an object")
            try:
                seg = v["between"]
                rigid = v["rigid_on"]
                if rigid not in _JOINT_INDEX or not (isinstance(seg, list) and len(seg) == 2):
                    raise TypeError
                at = float(v.get("at", 0.5))
            except (KeyError, TypeError, ValueError):
                raise bad(f"'synthesize.{k}' needs rigid_on (SMPL joint), between "
                          "[BVH joint, BVH joint or \"end\"] and at (a number)") from None
            synth[k] = Synth(rigid, str(seg[0]), None if seg[1] == "end" else str(seg[1]), at)
        missing = [n for n in JOINT_NAMES if n not in joints and n not in synth]
        if missing:
            raise bad(f"SMPL joints neither mapped nor synthesized: {missing}")
        aim = {k: names(v, f"aim.{k}") for k, v in (d.get("aim") or {}).items()}
        if any(k not in _JOINT_INDEX for k in aim):
            raise bad("'aim' keys must be SMPL joints")
        corr = d.get("corrections", "zero-pose")
        if corr not in ("zero-pose", "bandai"):
            raise bad("'corrections' is \"zero-pose\" (default) or \"bandai\"")
        units = d.get("units")
        if units is not None and units not in UNITS:
            raise bad(f"'units' must be one of {sorted(UNITS)}")
        axes = d.get("axes")
        if axes is not None:
            if not (isinstance(axes, dict) and axes.get("up") in _AXES
                    and axes.get("forward") in _AXES):
                raise bad("'axes' is {\"up\": \"+Y\", \"forward\": \"+Z\"} (signed axes)")
            axes = (axes["up"], axes["forward"])
        ignore = d.get("ignore") or []
        if not (isinstance(ignore, list) and all(isinstance(x, str) for x in ignore)):
            raise bad("'ignore' is a list of joint-name patterns")
        return cls(name=name, title=str(d.get("title", name)), joints=joints, synthesize=synth,
                   aim=aim, ignore=tuple(ignore), corrections=corr, units=units, axes=axes,
                   path=path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> RigMap:
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise RigError(f"{path}: no such rig map file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RigError(f"{path}: not a readable JSON rig map ({e})") from e
        return cls.from_dict(d, str(path))


def builtin_rigs() -> dict[str, RigMap]:
    """The rig maps shipped in ``runtime/io/rigs/``, by name."""
    rigs = {}
    for f in sorted(RIG_DIR.glob("*.json")):
        r = RigMap.load(f)
        rigs[r.name] = r
    return rigs


def get_rig(rig: str | os.PathLike | RigMap) -> RigMap:
    """A rig by built-in name, or from a map file (a path or a name ending in .json)."""
    if isinstance(rig, RigMap):
        return rig
    known = builtin_rigs()
    if str(rig) in known:
        return known[str(rig)]
    if str(rig).endswith(".json") or Path(rig).is_file():
        return RigMap.load(rig)
    raise RigError(f"unknown rig {str(rig)!r}: built-in rigs are {', '.join(known)}; "
                   f"or pass a rig map file (see {DOCS_HINT})")


# ------------------------------------------------------------------------------ resolving

@dataclass
class _Plan:
    """A rig map bound to one file's joints."""

    rig: RigMap
    idx: list[int]  # BVH joint per SMPL joint; -1 = synthesized
    synth: dict[int, tuple[int, int, int | None, float]]  # j -> (rigid_on j, a, b, at)
    aim: dict[int, list[int]]
    dropped: list[str]  # BVH joints neither mapped, used, nor ignored (reported)


def _bind(rig: RigMap, bvh: BVH) -> _Plan:
    """Bind a rig map to a file; RigError naming the missing joints if it does not fit."""
    by_name: dict[str, list[int]] = {}
    for i, n in enumerate(bvh.names):
        by_name.setdefault(norm_name(n), []).append(i)

    def find(cands: tuple[str, ...]) -> int | None:
        for c in cands:
            hit = by_name.get(norm_name(c), [])
            if len(hit) > 1:
                raise RigError(f"{bvh.path}: joint name {c!r} matches several joints "
                               f"{[bvh.names[i] for i in hit]}")
            if hit:
                return hit[0]
        return None

    idx, missing = [], []
    for name in JOINT_NAMES:
        if name in rig.joints:
            i = find(rig.joints[name])
            if i is None and name not in rig.synthesize:
                missing.append("|".join(rig.joints[name]))
            idx.append(-1 if i is None else i)
        else:
            idx.append(-1)
    synth = {}
    for name, s in rig.synthesize.items():
        j = _JOINT_INDEX[name]
        if idx[j] >= 0:
            continue  # the rig has it after all (a candidate name matched)
        a = find((s.a,))
        b = None if s.b is None else find((s.b,))
        if a is None or (s.b is not None and b is None):
            missing.append(s.a if a is None else str(s.b))
            continue
        if idx[_JOINT_INDEX[s.rigid_on]] < 0:
            raise RigError(f"{rig.path}: synthesize.{name}.rigid_on {s.rigid_on!r} must be "
                           "a mapped joint")
        synth[j] = (_JOINT_INDEX[s.rigid_on], a, b, s.at)
    if missing:
        raise RigError(f"{bvh.path}: not a {rig.name} rig (no joint "
                       + ", ".join(repr(m) for m in missing) + ")")
    aim = {}
    for name, cands in rig.aim.items():
        found = [i for i in (find((c,)) for c in cands) if i is not None]
        if found:
            aim[_JOINT_INDEX[name]] = found
    used = set(idx) | {v for s in synth.values() for v in s[1:3] if v is not None}
    used |= {i for v in aim.values() for i in v}
    dropped = [n for i, n in enumerate(bvh.names) if i not in used
               and not any(fnmatch.fnmatchcase(norm_name(n), norm_name(p)) for p in rig.ignore)]
    return _Plan(rig, idx, synth, aim, dropped)


def detect_rig(bvh: BVH, rigs: dict[str, RigMap] | None = None) -> RigMap:
    """The built-in rig whose joints the file has; if several fit, the one that accounts
    for most of the file's joints (fewest unmapped, un-ignored ones)."""
    rigs = builtin_rigs() if rigs is None else rigs
    fits = []
    for r in rigs.values():
        try:
            plan = _bind(r, bvh)
        except RigError:
            continue
        fits.append((bvh.num_joints - len(plan.dropped), r))
    if not fits:
        shown = ", ".join(n[:24] for n in bvh.names[:6]) + (", ..." if bvh.num_joints > 6
                                                            else "")
        raise UnknownRigError(
            f"{bvh.path}: unknown BVH rig. Known rigs: {', '.join(rigs)}. Write a rig map "
            f"for it and pass --rig FILE.json: see {DOCS_HINT}. Its joints: {shown}")
    fits.sort(key=lambda x: -x[0])
    return fits[0][1]


# ------------------------------------------------------------------------------ geometry

def zero_pose(bvh: BVH) -> np.ndarray:
    """World joint positions (J, 3) of the rig's zero pose (all rotations identity,
    translations = OFFSETs), BVH units."""
    z = np.zeros((bvh.num_joints, 3))
    for j in range(bvh.num_joints):
        p = int(bvh.parents[j])
        z[j] = bvh.offsets[j] + (z[p] if p >= 0 else 0.0)
    return z


def _end(bvh: BVH, a: int) -> np.ndarray:
    es = (bvh.end_sites or {}).get(a)
    if es is None:
        raise RigError(f"{bvh.path}: joint {bvh.names[a]!r} has no End Site")
    return np.asarray(es, dtype=np.float64)


def _rig_frame(plan: _Plan, bvh: BVH, z: np.ndarray) -> np.ndarray:
    """R0: rig world -> our world (rows = rig's left, up, forward), axis-aligned."""
    if plan.rig.axes is not None:
        up = np.array(_AXES[plan.rig.axes[0]], float)
        fwd = np.array(_AXES[plan.rig.axes[1]], float)
        if abs(up @ fwd) > 0.5:
            raise RigError(f"{plan.rig.path}: axes up and forward must differ")
        return np.stack([np.cross(up, fwd), up, fwd])
    i = plan.idx
    up = z[i[_JOINT_INDEX["head"]]] - z[i[_JOINT_INDEX["pelvis"]]]
    left = z[i[_JOINT_INDEX["left_hip"]]] - z[i[_JOINT_INDEX["right_hip"]]]
    if np.linalg.norm(up) < 1e-9 or np.linalg.norm(left) < 1e-9:
        raise RigError(f"{bvh.path}: zero pose has the head on the pelvis or the hips on "
                       "one point; give the rig map \"axes\"")
    up = up / np.linalg.norm(up)
    side = left - (left @ up) * up
    if np.linalg.norm(side) < 1e-3 * np.linalg.norm(left):
        raise RigError(f"{bvh.path}: zero pose has the hips in line with the spine; give the "
                       "rig map \"axes\"")
    left = side / np.linalg.norm(side)
    r = np.stack([left, up, np.cross(left, up)])
    # snap to the nearest signed permutation with det +1 (rig axes are axis-aligned)
    snapped = np.zeros((3, 3))
    for row in range(3):
        k = int(np.argmax(np.abs(r[row])))
        snapped[row, k] = np.sign(r[row, k])
    if not abs(np.linalg.det(snapped) - 1.0) < 1e-9:
        raise RigError(f"{bvh.path}: cannot tell the rig's up and left axes from its zero "
                       "pose; give the rig map \"axes\"")
    return snapped


def body_size(plan: _Plan, z: np.ndarray) -> float:
    """Leg (hip -> knee -> ankle, mean of both) + pelvis-to-head distance, BVH units."""
    i = plan.idx

    def d(a: str, b: str) -> float:
        return float(np.linalg.norm(z[i[_JOINT_INDEX[a]]] - z[i[_JOINT_INDEX[b]]]))

    leg = 0.5 * sum(d(f"{s}_hip", f"{s}_knee") + d(f"{s}_knee", f"{s}_ankle")
                    for s in ("left", "right"))
    return leg + d("pelvis", "head")


def detect_units(size: float, path: str = "") -> str:
    """The unit that makes a body ``size`` (BVH units) closest to an adult's."""
    best = min(UNITS, key=lambda u: abs(np.log(max(size, 1e-30) * UNITS[u] / REFERENCE_SIZE_M)))
    ratio = size * UNITS[best] / REFERENCE_SIZE_M
    if not (1.0 / SIZE_TOLERANCE <= ratio <= SIZE_TOLERANCE):
        raise UnitError(f"{path}: body size (leg + pelvis-to-head) is {size:.4g} file units; "
                        f"no unit of {sorted(UNITS)} makes it human-sized. Pass --units")
    return best


# ------------------------------------------------------------------------------ retarget

@dataclass
class RetargetInfo:
    """How a file was retargeted: what the checks and reports need."""

    rig: str
    units: str
    scale: float  # metres per file unit
    size_m: float  # body size (leg + pelvis-to-head) in metres
    r0: np.ndarray  # (3, 3) rig world -> our world
    fps: float  # the file's frame rate (the Motion keeps it; resample with resample_motion)
    bvh_index: list[int]  # BVH joint per SMPL joint, -1 = synthesized
    corrections: np.ndarray  # (22, 3, 3) C_j
    mapped: dict[str, str]  # SMPL joint -> BVH joint name
    synthesized: list[str]
    dropped: list[str]  # BVH joints not used and not in the map's ignore list
    moving_unmapped: dict[str, float]  # unused joints between mapped ones that rotate: max deg
    offset_spread_m: float  # largest frame-to-frame change of a rest offset (0 if exact)
    rig_map: RigMap | None = None
    bind_frames: int = 0  # leading frames in the zero pose (see trim_bind_pose)

    @property
    def mapped_joints(self) -> list[int]:
        return [j for j in range(NUM_JOINTS) if self.bvh_index[j] >= 0]


def _moving_unmapped(bvh: BVH, plan: _Plan, rot: np.ndarray) -> dict[str, float]:
    """Unused joints on a path between two mapped joints that rotate (max angle, degrees)."""
    used = {i for i in plan.idx if i >= 0}
    z = zero_pose(bvh)
    tiny = 1e-6 * max(float(np.abs(z).max()), 1e-9)
    on_path: set[int] = set()
    for i in used:
        k = int(bvh.parents[i])
        chain = []
        while k >= 0 and k not in used:
            if np.linalg.norm(z[i] - z[k]) > tiny:  # k's rotation moves joint i
                chain.append(k)
            k = int(bvh.parents[k])
        if k >= 0:
            on_path.update(chain)
    out = {}
    for k in sorted(on_path):
        ang = float(np.degrees(geodesic_angle(rot[:, k], np.eye(3)).max())) if len(rot) else 0.0
        if ang > 1e-3:
            out[bvh.names[k]] = round(ang, 3)
    return out


def retarget_bvh(bvh: BVH, rig: str | os.PathLike | RigMap = "auto",
                 units: str | None = None, name: str = "", source: str = "",
                 licence: str = "") -> tuple[Motion, RetargetInfo]:
    """A parsed BVH of any mapped rig -> SMPL-22 Motion (metres, T-pose rest, file fps)."""
    rig_map = detect_rig(bvh) if str(rig) == "auto" else get_rig(rig)
    plan = _bind(rig_map, bvh)
    if bvh.num_frames == 0:
        raise RigError(f"{bvh.path}: no frames")
    if units is not None and units not in UNITS:
        raise RigError(f"unknown units {units!r}; choose from {sorted(UNITS)}")
    z = zero_pose(bvh)
    rot, _ = bvh.local_transforms()
    if rig_map.corrections == "bandai":
        return _bandai(bvh, plan, units, name, source, licence, rot)
    r0 = _rig_frame(plan, bvh, z)
    size = body_size(plan, z)
    unit = units or rig_map.units or detect_units(size, bvh.path)
    u = UNITS[unit]

    def synth_point(j: int, pos: np.ndarray, grot: np.ndarray | None) -> np.ndarray:
        _, a, b, at = plan.synth[j]
        if b is None:
            e = _end(bvh, a)
            tip = pos[..., a, :] + (e if grot is None else grot[:, a] @ e)
        else:
            tip = pos[..., b, :]
        return pos[..., a, :] + at * (tip - pos[..., a, :])

    # zero-pose SMPL positions (our world, metres) -> corrections
    zp = np.zeros((NUM_JOINTS, 3))
    for j in range(NUM_JOINTS):
        zp[j] = r0 @ (z[plan.idx[j]] if plan.idx[j] >= 0 else synth_point(j, z, None)) * u
    tiny = 1e-3 * size * u
    corr = np.zeros((NUM_JOINTS, 3, 3))
    for j, jn in enumerate(JOINT_NAMES):
        if plan.idx[j] < 0:
            continue
        targets = [zp[_JOINT_INDEX[c]] for c in BONE_CHAIN.get(jn, ())]
        targets += [r0 @ z[a] * u for a in plan.aim.get(j, [])]
        v = next((t - zp[j] for t in targets if np.linalg.norm(t - zp[j]) > tiny), None)
        if v is None:
            corr[j] = r0
        else:
            tgt = np.asarray(TPOSE_DIRECTION[jn], dtype=np.float64)
            corr[j] = swing_rotation(v / np.linalg.norm(v), tgt) @ r0
    for j, (r, *_rest) in plan.synth.items():
        corr[j] = corr[r]

    g, p = bvh.world()
    t = bvh.num_frames
    gs = np.empty((t, NUM_JOINTS, 3, 3))
    ps = np.empty((t, NUM_JOINTS, 3))
    for j in range(NUM_JOINTS):
        if plan.idx[j] >= 0:
            gs[:, j] = r0 @ g[:, plan.idx[j]] @ corr[j].T
            ps[:, j] = p[:, plan.idx[j]] @ r0.T * u
    for j, (r, *_rest) in plan.synth.items():
        gs[:, j] = gs[:, r]
        ps[:, j] = synth_point(j, p, g) @ r0.T * u
    motion, spread = _assemble(gs, ps, bvh.fps, name, source, licence)
    info = RetargetInfo(
        rig=rig_map.name, units=unit, scale=u, size_m=size * u, r0=r0, fps=motion.fps,
        bvh_index=list(plan.idx), corrections=corr,
        mapped={JOINT_NAMES[j]: bvh.names[i] for j, i in enumerate(plan.idx) if i >= 0},
        synthesized=[JOINT_NAMES[j] for j in sorted(plan.synth)], dropped=plan.dropped,
        moving_unmapped=_moving_unmapped(bvh, plan, rot), offset_spread_m=spread,
        rig_map=rig_map, bind_frames=_bind_frames(plan, rot))
    return motion, info


def _assemble(gs: np.ndarray, ps: np.ndarray, fps: float, name: str, source: str,
              licence: str) -> tuple[Motion, float]:
    """SMPL globals and positions per frame -> Motion (mean rest offsets) + offset spread."""
    from .bandai import _snap_fps

    local = np.empty_like(gs)
    local[:, 0] = gs[:, 0]
    par = list(PARENTS[1:])
    local[:, 1:] = np.swapaxes(gs[:, par], -1, -2) @ gs[:, 1:]
    rel = np.einsum("tjba,tjb->tja", gs[:, par], ps[:, 1:] - ps[:, par])
    off = np.zeros((NUM_JOINTS, 3))
    off[1:] = rel.mean(axis=0)
    spread = float(np.linalg.norm(rel - off[None, 1:], axis=-1).max())
    m = Motion(local_quat=matrix_to_quat(local), root_trans=ps[:, 0], offsets=off,
               fps=_snap_fps(fps), source=source, licence=licence, name=name)
    return m, spread


def _bandai(bvh: BVH, plan: _Plan, units: str | None, name: str, source: str,
            licence: str, rot: np.ndarray) -> tuple[Motion, RetargetInfo]:
    """The Bandai rig: the exact path of :func:`bpg.runtime.io.bandai.retarget`."""
    from ..metadata import BANDAI_ATTRIBUTION
    from . import bandai

    if units not in (None, "cm"):
        raise RigError(f"{bvh.path}: the {plan.rig.name} rig is in centimetres (units={units!r})")
    m = bandai.retarget(bvh, name=name, source=source, licence=licence or BANDAI_ATTRIBUTION)
    z = zero_pose(bvh)
    info = RetargetInfo(
        rig=plan.rig.name, units="cm", scale=bandai.CM_TO_M,
        size_m=body_size(plan, z) * bandai.CM_TO_M, r0=np.eye(3), fps=m.fps,
        bvh_index=list(plan.idx), corrections=bandai.corrections(),
        mapped={JOINT_NAMES[j]: bvh.names[i] for j, i in enumerate(plan.idx) if i >= 0},
        synthesized=[JOINT_NAMES[j] for j in sorted(plan.synth)], dropped=plan.dropped,
        moving_unmapped=_moving_unmapped(bvh, plan, rot), offset_spread_m=0.0,
        rig_map=plan.rig, bind_frames=_bind_frames(plan, rot))
    return m, info


# ------------------------------------------------------------------------------ checks

def reference_positions(bvh: BVH, info: RetargetInfo) -> np.ndarray:
    """The file's own joint positions (T, 22, 3) in our world and metres (synthesized: NaN)."""
    _, p = bvh.world()
    out = np.full((bvh.num_frames, NUM_JOINTS, 3), np.nan)
    for j in info.mapped_joints:
        out[:, j] = p[:, info.bvh_index[j]] @ info.r0.T * info.scale
    return out


def retarget_error(bvh: BVH, motion: Motion, info: RetargetInfo) -> tuple[float, str, int]:
    """Worst distance (m) over mapped joints and frames between the Motion's FK and the
    file's own FK, with the joint and frame where it occurs."""
    ref = reference_positions(bvh, info)
    _, pos = motion.global_pose(np.float64)
    js = info.mapped_joints
    err = np.linalg.norm(pos[:, js] - ref[:, js], axis=-1)
    f, k = np.unravel_index(int(np.argmax(err)), err.shape)
    return float(err[f, k]), JOINT_NAMES[js[k]], int(f)


def tpose_bvh(bvh: BVH, info: RetargetInfo) -> BVH:
    """A one-frame copy of the file posed in the rig's T-pose, written as channel values.

    Each mapped joint gets the world rotation ``R0^T C_j`` (its bone swung onto the SMPL
    T-pose direction, the rig's own twist kept), every other joint moves rigidly with its
    parent; the root sits at its OFFSET. The pose goes through the file's own Euler channel
    orders, so retargeting it checks the whole path, channels included.
    """
    from ..rotations import matrix_to_euler

    nj = bvh.num_joints
    world = np.zeros((nj, 3, 3))
    for i in range(nj):
        p = int(bvh.parents[i])
        world[i] = world[p] if p >= 0 else np.eye(3)
        if i in info.bvh_index:
            world[i] = info.r0.T @ info.corrections[info.bvh_index.index(i)]
    row = np.zeros(int(sum(len(c) for c in bvh.channels)))
    for i, chans in enumerate(bvh.channels):
        p = int(bvh.parents[i])
        local = world[i] if p < 0 else world[p].T @ world[i]
        base = int(bvh.channel_index[i])
        rot_axes = "".join(c[0] for c in chans if c.endswith("rotation"))
        if rot_axes:
            if len(rot_axes) != 3 or len(set(rot_axes)) != 3:
                raise RigError(f"{bvh.path}: joint {bvh.names[i]!r} has rotation channels "
                               f"{rot_axes}; the T-pose check needs three distinct axes")
            eul = matrix_to_euler(local, rot_axes)
        k = 0
        for c_i, ch in enumerate(chans):
            if ch.endswith("position"):
                row[base + c_i] = bvh.offsets[i, "XYZ".index(ch[0])]
            else:
                row[base + c_i] = eul[k]
                k += 1
    return BVH(names=bvh.names, parents=bvh.parents, offsets=bvh.offsets,
               channels=bvh.channels, channel_index=bvh.channel_index, frames=row[None],
               frame_time=bvh.frame_time, path=f"{bvh.path} (T-pose)", end_sites=bvh.end_sites)


@dataclass
class TPoseCheck:
    """Angles (degrees) in the rig's T-pose: device rotations from identity, and each
    mapped bone (file FK) from its SMPL T-pose direction."""

    device_deg: dict[str, float]
    worst_bone_deg: float
    worst_bone: str
    zero_pose_deg: dict[str, float] = field(default_factory=dict)  # device swing zero -> T


def tpose_check(bvh: BVH, info: RetargetInfo) -> TPoseCheck:
    """Pose the file in its rig's T-pose (:func:`tpose_bvh`), retarget that frame with the
    same rig and units (``info`` from :func:`retarget_bvh` of this file), measure."""
    tp = tpose_bvh(bvh, info)
    m, tinfo = retarget_bvh(tp, info.rig_map or info.rig, units=info.units)
    g, _ = m.global_pose(np.float64)
    dev = {JOINT_NAMES[j]: float(np.degrees(geodesic_angle(g[0, j], np.eye(3))))
           for j in SENSOR_JOINTS}
    ref = reference_positions(tp, tinfo)[0]
    worst, wname = 0.0, ""
    for j in tinfo.mapped_joints:
        for c in BONE_CHAIN.get(JOINT_NAMES[j], ()):
            if tinfo.bvh_index[_JOINT_INDEX[c]] < 0:
                continue
            v = ref[_JOINT_INDEX[c]] - ref[j]
            if np.linalg.norm(v) < 1e-3 * tinfo.size_m:
                continue
            tgt = np.asarray(TPOSE_DIRECTION[JOINT_NAMES[j]], float)
            a = float(np.degrees(np.arccos(np.clip(v @ tgt / np.linalg.norm(v), -1, 1))))
            if a > worst:
                worst, wname = a, f"{JOINT_NAMES[j]}->{c}"
            break
    zero = {JOINT_NAMES[j]: float(np.degrees(geodesic_angle(info.corrections[j] @ info.r0.T,
                                                              np.eye(3))))
            for j in SENSOR_JOINTS}
    return TPoseCheck(dev, worst, wname, zero)


# ------------------------------------------------------------------------------ loading

def resample_motion(motion: Motion, fps: float) -> Motion:
    """The motion at ``fps`` (rotations by slerp, root by lerp, :mod:`.resample`)."""
    if abs(float(motion.fps) - float(fps)) < 1e-9 or motion.num_frames < 2:
        return motion if abs(float(motion.fps) - float(fps)) < 1e-9 else Motion(
            motion.local_quat, motion.root_trans, motion.offsets, fps, motion.source,
            motion.licence, motion.name)
    t_src = np.arange(motion.num_frames) / float(motion.fps)
    t_dst = resample_times(0.0, float(t_src[-1]), float(fps))
    pos, quat = interpolate_poses(t_src, motion.root_trans.astype(np.float64),
                                  motion.local_quat.astype(np.float64), t_dst)
    return Motion(quat, pos, motion.offsets, float(fps), motion.source, motion.licence,
                  motion.name)


#: A leading frame is a bind pose when every mapped joint is within this many degrees of
#: the rig's zero pose (a T-pose-like rest no motion passes through).
BIND_POSE_DEG = 10.0
#: After a bind pose, leading frames that step (worst joint) more than
#: max(TRANSIENT_MIN_DEG, TRANSIENT_FACTOR x the clip's 99th-percentile step), within the
#: first TRIM_WINDOW_S, are the settling transient of the export and are dropped too.
TRANSIENT_MIN_DEG = 10.0
TRANSIENT_FACTOR = 2.0
TRIM_WINDOW_S = 0.5


def trim_bind_pose(motion: Motion, info: RetargetInfo) -> tuple[Motion, int]:
    """Drop leading bind-pose frames (:attr:`RetargetInfo.bind_frames`) and the transient
    after them; returns (motion, frames dropped). Every CMU clip of
    ../shared/data/cmu-acrnn starts with one rest frame, then 3-8 frames of 15-35 deg steps
    at 120 fps. A clip without a bind pose is returned whole."""
    n = int(info.bind_frames)
    if n == 0 or motion.num_frames - n < 8:
        return motion, 0
    r = quat_to_matrix(motion.local_quat[n:].astype(np.float64))
    step = np.degrees(geodesic_angle(r[1:], r[:-1]).max(axis=1))  # (T-n-1,) worst joint
    window = max(1, int(TRIM_WINDOW_S * float(motion.fps)))
    tail = step[window:] if len(step) > 2 * window else step
    limit = max(TRANSIENT_MIN_DEG, TRANSIENT_FACTOR * float(np.percentile(tail, 99)))
    big = np.nonzero(step[:window] > limit)[0]
    n += 0 if len(big) == 0 else int(big.max()) + 1
    return Motion(motion.local_quat[n:], motion.root_trans[n:], motion.offsets, motion.fps,
                  motion.source, motion.licence, motion.name), n


def _bind_frames(plan: _Plan, rot: np.ndarray, max_frames: int = 5) -> int:
    """Leading frames with every mapped joint within BIND_POSE_DEG of the zero pose."""
    js = [i for i in plan.idx if i >= 0]
    n = 0
    for k in range(min(max_frames, len(rot) - 1)):
        ang = np.degrees(geodesic_angle(rot[k, js], np.eye(3)).max())
        if ang > BIND_POSE_DEG:
            break
        n = k + 1
    return n


def describe(info: RetargetInfo) -> str:
    """One line on how a file was read (rig, units, size, fps, what was dropped)."""
    k = int(np.argmax(np.abs(info.r0[1])))
    up = ("+" if info.r0[1, k] > 0 else "-") + "XYZ"[k]
    s = (f"rig {info.rig}, units {info.units} (body size {info.size_m:.2f} m), "
         f"up {up}, {info.fps:g} fps")
    if info.synthesized:
        s += f", synthesized {', '.join(info.synthesized)}"
    if info.dropped:
        s += f", dropped unmapped joints {', '.join(info.dropped)}"
    if info.moving_unmapped:
        s += ("; WARNING rotating joints between mapped ones (positions not exact): "
              + ", ".join(f"{k} {v:.1f} deg" for k, v in info.moving_unmapped.items()))
    return s
