"""Training augmentations that keep the sensors and the targets one consistent motion.

``--augment`` takes a comma-separated list of :data:`AUGMENTATIONS` (or ``none``; default
``yaw``). ``yaw`` alone uses the precomputed sensor poses (models/dataset.py). Any of the
others switches a batch to the motion path below: the window's local rotations and root
translation are taken from the sequence, changed, posed by forward kinematics
(:func:`bpg.runtime.kinematics.forward_kinematics`), and the features are computed from the
resulting sensor poses by :func:`bpg.runtime.features.frame_features` (the one feature code);
the targets (local rotations, root-relative joint positions, rest offsets) come from the same
changed motion, so the network never sees sensors that disagree with its targets.

Per sample (a window and its target frame), ranges in :data:`RANGES` (docs/training.md):

- ``speed``: playback speed ``s`` log-uniform in [0.8, 1.25]. The window frames are the
  sequence at times ``t - k s`` (k = 0..39, t the target frame, so the target itself is a real
  frame), local rotations interpolated linearly in 6D then Gram-Schmidt (adjacent frames differ
  by a few degrees), root translation linearly; the stream starts at the earliest time >= 0 and
  is padded there exactly as a stream that starts there (previous frame = itself).
- ``mirror``: with probability 1/2 the motion's left/right mirror image (x -> -x):
  ``R_j -> M R_{perm j} M``, offsets ``o_j -> M o_{perm j}``, root ``M r``
  (:data:`bpg.runtime.skeleton.MIRROR_JOINTS`), so the left controller becomes the right one.
- ``proportions``: the sequence's rest offsets scaled by three factors drawn independently in
  [0.85, 1.25]: trunk (hips' width, spine, neck, head, collars, shoulders' width), arms (upper
  arms and forearms), legs (thighs, shins, feet); the root translation is scaled by the leg
  factor (pelvis height and stride follow the legs).
- ``mounting``: each device sits a fixed, per-sample offset from its joint: a rotation by an
  angle uniform in [0, 5] deg about a random axis and a translation uniform in +-3 cm per axis,
  both in the joint's frame (``R -> R Rm``, ``p -> p + R tm``), plus per-frame tracking noise
  (Gaussian, 2 mm per axis, 0.5 deg per rotation axis). The targets are the true joints.
- ``hold``: with probability 0.1 the body stops at the target frame: the last ``h`` of the
  W + 1 positions (h uniform in 2..W+1; W+1: the whole window and its previous frame) are the
  target frame, the ones before lead up to it as recorded. Inputs are then still (zero
  velocity) while the pose is whatever the motion was doing, e.g. mid-stride: what the runtime
  feeds when a user stops, and what its tracking-loss policy feeds when it holds a pose.
- ``still``: with probability 0.05 the whole window (and its previous frame) is the target
  frame: a user standing still in whatever pose the motion was in, e.g. a stride's double
  support with the head lower than when standing upright (the body-fit test's held-still
  case). With ``hold`` on too, a still sample replaces that sample's hold.
- ``yaw``: with the others, the rotation about +Y is applied to the root orientation and root
  translation before FK (same angles as the yaw-only path).

Every parameter is a pure function of (seed, epoch, position, rank) of the batch (its own
generator stream, separate from the yaw angles), drawn in a fixed order whichever
augmentations are on, so no state is saved and a resumed run sees the same values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from bpg.runtime.features import canonicalize_window, frame_features
from bpg.runtime.kinematics import (
    ancestors_closure,
    forward_kinematics,
    forward_kinematics_joints,
)
from bpg.runtime.rotations import (
    axis_angle_to_matrix,
    matrix_to_6d,
    sixd_to_matrix,
    sixd_to_matrix_n,
    yaw_matrix,
)
from bpg.runtime.skeleton import MIRROR_JOINTS, MIRROR_REFLECTION, SENSOR_JOINTS

#: Known augmentations in canonical order.
AUGMENTATIONS: tuple[str, ...] = ("yaw", "mirror", "proportions", "mounting", "speed", "hold",
                                   "still")
#: The ones that need the motion (FK) path.
MOTION_AUGMENTATIONS: tuple[str, ...] = ("mirror", "proportions", "mounting", "speed", "hold",
                                         "still")

#: Bones (by child joint) each proportion factor scales.
TRUNK_BONES: tuple[int, ...] = (1, 2, 3, 6, 9, 12, 13, 14, 15, 16, 17)
ARM_BONES: tuple[int, ...] = (18, 19, 20, 21)
LEG_BONES: tuple[int, ...] = (4, 5, 7, 8, 10, 11)


@dataclass(frozen=True)
class Ranges:
    """The augmentation ranges (docs/training.md, "Augmentations")."""

    speed: tuple[float, float] = (0.8, 1.25)  # log-uniform
    proportions: tuple[float, float] = (0.85, 1.25)  # uniform, per segment group
    mirror_probability: float = 0.5
    mount_pos_m: float = 0.03  # uniform in +-this per axis
    mount_rot_deg: float = 5.0  # angle uniform in [0, this] about a random axis
    noise_pos_m: float = 0.002  # Gaussian sigma per axis, per frame
    noise_rot_deg: float = 0.5  # Gaussian sigma per rotation-vector axis, per frame
    hold_probability: float = 0.1  # a sample's body stops at its target frame
    still_probability: float = 0.05  # a sample's whole window is its target frame


RANGES = Ranges()


def normalise_augment(value: str | bool | None) -> str:
    """Canonical comma-separated form; True/False (checkpoints before 2026-12-16) = yaw/none."""
    if value is True:
        return "yaw"
    if value is False or value is None:
        return "none"
    names = {v.strip() for v in str(value).split(",") if v.strip()}
    names.discard("none")
    known = [a for a in AUGMENTATIONS if a in names]
    unknown = sorted(names - set(AUGMENTATIONS))
    return ",".join(known + unknown) or "none"


def check_augment(value: str) -> tuple[str, ...]:
    """The augmentations of a normalised spec; ValueError naming any unknown one."""
    names = tuple(v for v in normalise_augment(value).split(",") if v != "none")
    unknown = [n for n in names if n not in AUGMENTATIONS]
    if unknown:
        raise ValueError(f"--augment: unknown {unknown}; choose from {list(AUGMENTATIONS)} "
                         "or none")
    return names


@dataclass
class Draw:
    """Per-sample augmentation parameters of one batch (identity where an augmentation is off)."""

    speed: np.ndarray  # (B,)
    mirror: np.ndarray  # (B,) bool
    scale: np.ndarray  # (B, 3): trunk, arms, legs
    mount_rot: np.ndarray | None  # (B, 3, 3, 3) per sensor
    mount_pos: np.ndarray | None  # (B, 3, 3) per sensor, metres, joint frame
    noise_rot: np.ndarray | None  # (B, window + 1, 3, 3) rotation vectors per time step
    noise_pos: np.ndarray | None  # (B, window + 1, 3, 3)
    hold: np.ndarray | None = None  # (B,) int: window positions that repeat the target frame

    @classmethod
    def identity(cls, n: int) -> Draw:
        return cls(np.ones(n), np.zeros(n, bool), np.ones((n, 3)), None, None, None, None)


def draw(names: tuple[str, ...] | str, seed: int, epoch: int, position: int, rank: int, n: int,
         window: int, ranges: Ranges = RANGES) -> Draw | None:
    """The batch's parameters, or None when no motion augmentation is on (yaw-only path)."""
    names = check_augment(names) if isinstance(names, str) else tuple(names)
    on = set(names) & set(MOTION_AUGMENTATIONS)
    if not on:
        return None
    rng = np.random.default_rng([int(seed), 0xA06A, int(epoch), int(position), int(rank)])
    lo, hi = np.log(ranges.speed[0]), np.log(ranges.speed[1])
    speed = np.exp(rng.uniform(lo, hi, n))
    mirror = rng.random(n) < ranges.mirror_probability
    scale = rng.uniform(*ranges.proportions, size=(n, 3))
    axis = rng.normal(size=(n, 3, 3))
    axis /= np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    angle = rng.uniform(0.0, np.radians(ranges.mount_rot_deg), size=(n, 3, 1))
    mount_pos = rng.uniform(-ranges.mount_pos_m, ranges.mount_pos_m, size=(n, 3, 3))
    noise_rot = rng.normal(0.0, np.radians(ranges.noise_rot_deg), size=(n, window + 1, 3, 3))
    noise_pos = rng.normal(0.0, ranges.noise_pos_m, size=(n, window + 1, 3, 3))
    # drawn last, so adding it left every earlier stream's values as they were
    hold = np.where(rng.random(n) < ranges.hold_probability, rng.integers(2, window + 2, n), 0)
    still = rng.random(n) < ranges.still_probability  # after hold, for the same reason
    d = Draw.identity(n)
    if "speed" in on:
        d.speed = speed
    if "mirror" in on:
        d.mirror = mirror
    if "proportions" in on:
        d.scale = scale
    if "mounting" in on:
        d.mount_rot = axis_angle_to_matrix(axis * angle)
        d.mount_pos = mount_pos
        d.noise_rot, d.noise_pos = noise_rot, noise_pos
    if "hold" in on:
        d.hold = hold
    if "still" in on:  # a still sample is a hold of the whole window and its previous frame
        d.hold = np.where(still, window + 1, d.hold if d.hold is not None else 0)
    return d


def mirror_motion(local: np.ndarray, root: np.ndarray, offsets: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Left/right mirror image: local rotations (..., 22, 3, 3), root translations (..., 3),
    rest offsets (..., 22, 3) -> the same of the reflected motion (an involution)."""
    m = np.asarray(MIRROR_REFLECTION, dtype=local.dtype)
    perm = list(MIRROR_JOINTS)
    return (local[..., perm, :, :] * (m[:, None] * m[None, :]), root * m,
            offsets[..., perm, :] * m)


def _bone_scale(scale: np.ndarray) -> np.ndarray:
    """(B, 3) trunk/arm/leg factors -> (B, 22) per-joint offset factors (root offset 1)."""
    out = np.ones((len(scale), 22))
    for col, bones in enumerate((TRUNK_BONES, ARM_BONES, LEG_BONES)):
        out[:, list(bones)] = scale[:, col : col + 1]
    return out


def motion_window(ds, idx: np.ndarray, yaw: np.ndarray | None, d: Draw) -> dict[str, np.ndarray]:
    """The changed motion of each sample's window: sensors and targets, before the features.

    Returns float32 arrays: ``sensor_rot`` (B, W+1, 3, 3, 3) and ``sensor_pos`` (B, W+1, 3, 3)
    (position 0 is the previous frame of the window's first frame, W the target frame),
    ``local`` (B, W+1, 22, 3, 3; before position W only the sensors' chains are filled, the
    other joints are 0), ``root`` (B, W+1, 3), ``positions`` (B, 22, 3) world joint positions
    of the target frame, ``offsets`` (B, 22, 3) and ``step`` (B, W+1) the time-step index k of
    each position (noise index).
    """
    idx = np.asarray(idx, dtype=np.int64)
    n, w = len(idx), ds.window
    seq = ds.seq_of_frame[idx]
    start = ds.starts[seq]
    t0 = (idx - start).astype(np.float64)
    s = np.asarray(d.speed, dtype=np.float64)
    k_max = np.floor(t0 / s + 1e-9)  # the earliest stream frame t0 - K s >= 0
    k = np.arange(w, -1, -1, dtype=np.float64)[None, :]  # positions 0..W <-> k = W..0
    if d.hold is not None:  # the last ``hold`` positions are the target frame (k = 0)
        k = np.maximum(k - np.asarray(d.hold, dtype=np.float64)[:, None] + 1, 0.0)
    k_eff = np.minimum(k, k_max[:, None])
    times = np.maximum(t0[:, None] - k_eff * s[:, None], 0.0)
    f = np.floor(times + 1e-9)
    frac = (times - f).astype(np.float32)[..., None]
    lo = start[:, None] + f.astype(np.int64)
    hi = np.minimum(lo + 1, idx[:, None])
    # window frames: only the joints on the sensors' chains; the target frame (position W,
    # k = 0, an exact frame): every joint
    need = list(_SENSOR_CHAINS)
    r6 = (ds.target_rot6d[lo[..., None], need] * (1 - frac[..., None])
          + ds.target_rot6d[hi[..., None], need] * frac[..., None])
    target6 = ds.target_rot6d[idx]
    root = ds.root_trans[lo] * (1 - frac) + ds.root_trans[hi] * frac  # (B, W+1, 3)
    offsets = ds.seq_offsets[seq].astype(np.float32)
    if d.mirror.any():  # mirror_motion, done on the 6D values (M R M keeps 6D's form)
        sel = np.flatnonzero(d.mirror)
        m = np.asarray(MIRROR_REFLECTION, dtype=np.float32)
        r6[sel] = r6[sel][:, :, _NEED_MIRROR] * _MIRROR_6D
        target6 = target6.copy()
        target6[sel] = target6[sel][:, list(MIRROR_JOINTS)] * _MIRROR_6D
        root[sel] = root[sel] * m
        offsets[sel] = offsets[sel][:, list(MIRROR_JOINTS)] * m
    local = np.zeros((n, w + 1, 22, 3, 3), dtype=np.float32)
    local[:, :, need] = _sixd_to_matrix(r6.reshape(-1, 6)).reshape(n, w + 1, len(need), 3, 3)
    local[:, -1] = _sixd_to_matrix(target6.reshape(-1, 6)).reshape(n, 22, 3, 3)
    scale = _bone_scale(np.asarray(d.scale)).astype(np.float32)
    offsets = offsets * scale[..., None]
    root = root * np.asarray(d.scale, dtype=np.float32)[:, None, 2:3]  # the leg factor
    if yaw is not None:
        y = yaw_matrix(np.asarray(yaw, dtype=np.float64)).astype(np.float32)[:, None]
        local[:, :, 0] = y @ local[:, :, 0]
        root = (y @ root[..., None])[..., 0]
    s_rot, s_pos = forward_kinematics_joints(local, offsets[:, None], SENSOR_JOINTS, root)
    _, pos = forward_kinematics(local[:, -1], offsets, root[:, -1])  # the target frame
    step = k_eff.astype(np.int64)
    if d.mount_rot is not None:
        mr = d.mount_rot.astype(np.float32)[:, None]  # (B, 1, 3, 3, 3)
        s_pos = s_pos + (s_rot @ d.mount_pos.astype(np.float32)[:, None, :, :, None])[..., 0]
        s_rot = s_rot @ mr
        b = np.arange(n)[:, None]
        nr = axis_angle_to_matrix(d.noise_rot[b, step]).astype(np.float32)
        s_rot = s_rot @ nr
        s_pos = s_pos + d.noise_pos[b, step].astype(np.float32)
    return {"sensor_rot": s_rot, "sensor_pos": s_pos, "local": local, "root": root,
            "positions": pos, "offsets": offsets, "step": step}


_SENSOR_CHAINS = ancestors_closure(SENSOR_JOINTS)
#: mirror_motion in 6D: the first two columns of M R M are (R00, -R10, -R20), (-R01, R11, R21)
_MIRROR_6D = np.array([1, -1, -1, -1, 1, 1], dtype=np.float32)
#: positions in _SENSOR_CHAINS of each chain joint's mirror joint (the chains are symmetric)
_NEED_MIRROR = [_SENSOR_CHAINS.index(MIRROR_JOINTS[j]) for j in _SENSOR_CHAINS]


def _sixd_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(N, 6) -> (N, 3, 3) float32: the runtime's fast path, the general one if degenerate."""
    out = sixd_to_matrix_n(d6, np.empty((len(d6), 3, 3), dtype=np.float32))
    return out if out is not None else sixd_to_matrix(d6).astype(np.float32)


def motion_batch(ds, idx: np.ndarray, yaw: np.ndarray | None, d: Draw) -> dict[str, np.ndarray]:
    """A training batch (the keys of ``WindowDataset.batch``) from the changed motion."""
    mw = motion_window(ds, idx, yaw, d)
    r, p = mw["sensor_rot"], mw["sensor_pos"]
    x = frame_features(r[:, 1:], p[:, 1:], r[:, :-1], p[:, :-1])
    x = canonicalize_window(x).astype(np.float32, copy=False)
    pos = (mw["positions"] - mw["root"][:, -1, None, :]).astype(np.float32)
    return {
        "x": x,
        "rot6d": matrix_to_6d(mw["local"][:, -1]).astype(np.float32),
        "pos": pos,
        "offsets": mw["offsets"].astype(np.float32),
        "head_pos": pos[:, SENSOR_JOINTS[0]],
    }
