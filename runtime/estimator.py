"""Streaming full-body pose estimation from a headset and two controllers (onnxruntime + numpy).

One small class, :class:`PoseEstimator`: load an exported BPG model, feed it one device frame
at a time with :meth:`PoseEstimator.step` (any input rate, with jitter and dropped frames), or
a whole recording with :meth:`PoseEstimator.estimate_sequence` (same causal path, batched).
Pre- and post-processing are numpy; the network runs in onnxruntime. See ``docs/runtime.md``.

Per input frame:

1. parse and check the three device poses (4x4, (pos, quat) or 7-vector), convert them from
   the chosen convention to the bpg world frame and apply the device->joint calibration;
2. tracking loss (``valid=False`` or NaN/inf in a pose): hold the last good pose relative to
   the head's heading, then decay to a neutral pose (hands hanging at the sides), then blend
   back when tracking returns;
3. resample to the model's rate: model ticks ``t0 + k / fps`` strictly before the frame are
   interpolated (lerp/slerp) and their features appended to a tick stream; the network window
   is the last ``window - 1`` tick features plus the current frame's features taken against
   the pose interpolated at ``t - 1 / fps`` (so every velocity is per model frame);
4. run the network, Gram-Schmidt decode the 6D output, FK on the rest skeleton, pin the root
   so the predicted head joint lands on the measured one (REFERENCE section 2).
"""

from __future__ import annotations

import enum
import math
import mmap
import threading
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import posegraph as pg
from .conventions import Calibration, Convention, get_convention
from .kinematics import rest_positions
from .metadata import MetadataError, ModelMetadata
from .resample import TimestampError, check_timestamps, interpolate_poses
from .rotations import (
    heading_angle,
    matrix_to_6d,
    matrix_to_quat,
    matrix_to_quat_1,
    orthonormality_error,
    quat_slerp,
    quat_slerp_1,
    quat_to_matrix,
    quat_to_matrix_1,
    sixd_to_matrix,
    yaw_matrix,
)
from .skeleton import NUM_JOINTS, SENSOR_JOINTS

__all__ = [
    "Calibration", "InputError", "ModelLoadError", "PoseEstimator", "PoseFlags", "PoseResult",
    "SequenceResult", "TimestampError", "TrackingPolicy",
]

#: |‖q‖ - 1| up to this is renormalised; beyond it the quaternion is rejected.
QUAT_TOLERANCE = 1e-2
#: orthonormality_error up to this is re-orthonormalised; beyond it the matrix is rejected.
MATRIX_TOLERANCE = 1e-2
#: Largest accepted |position| component, metres.
MAX_POSITION = 1e3
#: Largest accepted |rest offset| component (one bone), metres.
MAX_OFFSET = 2.0
#: Largest model file loaded, bytes (the shipped one is ~3 MB).
MAX_MODEL_BYTES = 1 << 30
#: Largest accepted |timestamp|, seconds: Unix time (1.8e9 s now) fits with room to spare, and
#: float64 still resolves 15 us there.
MAX_TIMESTAMP = 1e11
#: Longest recording :meth:`PoseEstimator.estimate_sequence` accepts, seconds of time span;
#: longer ones raise TimestampError. (Only the model ticks some frame's window uses are
#: computed, so memory follows the frame count, not the span.)
#: Set ``bpg.runtime.estimator.MAX_SEQUENCE_SECONDS`` (or split the recording) to change it.
MAX_SEQUENCE_SECONDS = 24 * 3600.0
#: A gap between input frames longer than this sets :attr:`PoseFlags.INPUT_GAP`.
GAP_SECONDS = 0.25
HEAD, LEFT, RIGHT = 0, 1, 2
_DEVICE_NAMES = ("head", "left", "right")


class ModelLoadError(ValueError):
    """The model file is missing, unreadable, or not a bpg model this runtime can run."""


class InputError(ValueError):
    """A device pose or argument has the wrong shape, type or values."""


class PoseFlags(enum.IntFlag):
    """Per-frame status bits of a :class:`PoseResult`."""

    NONE = 0
    #: the window still holds stream-start padding (fewer than ``window - 1`` model ticks)
    WARMING_UP = 1
    HEAD_LOST = 2
    LEFT_LOST = 4
    RIGHT_LOST = 8
    #: some sensor pose fed to the network was not measured this frame (held or decayed)
    EXTRAPOLATED = 16
    #: a controller came back and is being blended from the extrapolated pose to the measured
    RECOVERING = 32
    #: the network output was not finite: the last good local pose is returned
    OUTPUT_HELD = 64
    #: more than GAP_SECONDS since the previous input frame (bridged by interpolation)
    INPUT_GAP = 128


_LOST = (PoseFlags.HEAD_LOST, PoseFlags.LEFT_LOST, PoseFlags.RIGHT_LOST)


@dataclass
class PoseResult:
    """One estimated frame, in the estimator's convention."""

    timestamp: float
    local_quat: np.ndarray  # (22, 4) w, x, y, z; joint 0 is the global root orientation
    joints: np.ndarray  # (22, 3) world positions, metres
    root_trans: np.ndarray  # (3,): joints = FK(local, rest_offsets) + root_trans
    flags: PoseFlags

    def local_matrices(self) -> np.ndarray:
        """(22, 3, 3) local rotation matrices."""
        return quat_to_matrix(self.local_quat.astype(np.float64))


@dataclass
class SequenceResult:
    """A whole recording's estimates: the arrays of T :class:`PoseResult` frames."""

    timestamps: np.ndarray  # (T,)
    local_quat: np.ndarray  # (T, 22, 4)
    joints: np.ndarray  # (T, 22, 3)
    root_trans: np.ndarray  # (T, 3)
    flags: np.ndarray  # (T,) int32 PoseFlags bits

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> PoseResult:
        return PoseResult(float(self.timestamps[i]), self.local_quat[i], self.joints[i],
                          self.root_trans[i], PoseFlags(int(self.flags[i])))

    def local_matrices(self) -> np.ndarray:
        """(T, 22, 3, 3) local rotation matrices."""
        return quat_to_matrix(self.local_quat.astype(np.float64))


@dataclass
class TrackingPolicy:
    """What a lost controller does: hold ``hold_s``, decay to neutral over ``decay_s``,
    and blend back over ``recover_s`` once tracking returns. A lost head holds its last pose."""

    hold_s: float = 0.5
    decay_s: float = 1.0
    recover_s: float = 0.25

    def __post_init__(self) -> None:
        for k in ("hold_s", "decay_s", "recover_s"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"TrackingPolicy.{k} must be in [0, 60] s, got {v!r}")
            setattr(self, k, v)


# ---------------------------------------------------------------------------- input parsing

def _numeric(x, what: str) -> np.ndarray:
    try:
        a = np.asarray(x)
    except (ValueError, TypeError) as e:
        raise InputError(f"{what}: not a numeric array ({e})") from e
    if a.dtype.kind not in "fiu":
        raise InputError(f"{what}: expected a float array, got dtype {a.dtype}")
    return a.astype(np.float64)


def _check_quat(q: np.ndarray, what: str, ok: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N, 3, 3); rows not ``ok`` (non-finite) are skipped and left identity."""
    n = np.linalg.norm(q, axis=-1)
    bad = ok & (np.abs(n - 1.0) > QUAT_TOLERANCE)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(
            f"{what}: quaternion (w, x, y, z) {q[i].tolist()} has norm {n[i]:.6g}; expected unit "
            f"(within {QUAT_TOLERANCE}) — are the components in (w, x, y, z) order?"
        )
    q = np.where(ok[:, None], q, [1.0, 0.0, 0.0, 0.0])
    return quat_to_matrix(q)


def _check_matrix(m: np.ndarray, what: str, ok: np.ndarray) -> np.ndarray:
    """(N, 4, 4) -> (N, 3, 3) re-orthonormalised rotations; position checked elsewhere."""
    last = np.abs(m[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(-1)
    bad = ok & (last > 1e-4)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{what}: 4x4 pose's last row is {m[i, 3].tolist()}, not [0, 0, 0, 1]"
                         " (matrices act on column vectors, translation in the last column)")
    r = np.where(ok[:, None, None], m[:, :3, :3], np.eye(3))
    err = orthonormality_error(r)
    bad = ok & (err > MATRIX_TOLERANCE)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{what}: rotation block is not a rotation (orthonormality/det error "
                         f"{err[i]:.3g} > {MATRIX_TOLERANCE}); scaled or mirrored transform?")
    return sixd_to_matrix(matrix_to_6d(r))


def parse_poses(x, what: str, num: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Device poses -> rotations (N, 3, 3), positions (N, 3), finite mask (N,).

    ``num=None`` parses one pose (4x4, (pos, quat) or 7-vector) as N = 1; otherwise arrays of
    ``num`` poses, (num, 4, 4) or (num, 7). Non-finite poses are reported in the mask (a
    tracking loss), every other defect raises :class:`InputError`.
    """
    if num is None and isinstance(x, (tuple, list)) and len(x) == 2:
        pos = _numeric(x[0], what + " position")
        quat = _numeric(x[1], what + " quaternion")
        if pos.shape != (3,) or quat.shape != (4,):
            raise InputError(f"{what}: (pos, quat) must be shapes (3,) and (4,), "
                             f"got {pos.shape} and {quat.shape}")
        a = np.concatenate([pos, quat])[None]
    else:
        a = _numeric(x, what)
        if num is None:
            if a.shape not in ((4, 4), (7,)):
                raise InputError(f"{what}: pose must be a 4x4 matrix, a 7-vector "
                                 f"[px,py,pz,qw,qx,qy,qz] or (pos, quat); got shape {a.shape}")
            a = a[None]
        elif a.shape not in ((num, 4, 4), (num, 7)):
            raise InputError(f"{what}: expected ({num}, 4, 4) or ({num}, 7), got {a.shape}")
    ok = np.isfinite(a.reshape(len(a), -1)).all(-1)
    if a.shape[1:] == (4, 4):
        pos = a[:, :3, 3]
        rot = _check_matrix(a, what, ok)
    else:
        pos = a[:, :3]
        rot = _check_quat(a[:, 3:], what, ok)
    pos = np.where(ok[:, None], pos, 0.0)
    big = np.abs(pos).max(-1) > MAX_POSITION
    if big.any():
        i = int(np.argmax(big))
        raise InputError(f"{what}: position {pos[i].tolist()} is beyond {MAX_POSITION:g} m "
                         "(units must be metres)")
    return rot, pos, ok


def _parse_fast(x) -> tuple[list[float], list[float]] | None:
    """The common case of :func:`parse_poses` for one pose, in Python floats: a finite,
    in-range, near-unit 7-vector (float ndarray or list of floats) -> (9 rotation floats
    row-major, 3 position floats). None for anything else (parse_poses then decides)."""
    if type(x) is np.ndarray:
        if x.shape != (7,) or x.dtype.kind != "f":
            return None
        v = x.tolist()
    elif type(x) is list and len(x) == 7 and all(type(e) is float for e in x):
        v = x
    else:
        return None
    px, py, pz, w, qx, qy, qz = v
    if not math.isfinite(px + py + pz + w + qx + qy + qz):
        return None  # non-finite (or overflowing): the general path
    if abs(math.sqrt(w * w + (qx * qx + qy * qy + qz * qz)) - 1.0) > QUAT_TOLERANCE * 0.5:
        return None  # far from unit: the general path checks (and raises) exactly
    if max(abs(px), abs(py), abs(pz)) > MAX_POSITION:
        return None
    return quat_to_matrix_1(w, qx, qy, qz), [px, py, pz]


_EYE9 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]


def _as_valid(valid, n: int | None) -> np.ndarray:
    v = np.asarray(valid)
    shape = (3,) if n is None else (n, 3)
    if v.shape != shape or v.dtype.kind not in "biu":
        raise InputError(f"valid must be booleans of shape {shape}, got {v.shape} {v.dtype}")
    return v.astype(bool)


# ------------------------------------------------------------------------- tracking filter

def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _blend(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], w: float):
    qa, qb = matrix_to_quat(a[0]), matrix_to_quat(b[0])
    return quat_to_matrix(quat_slerp(qa, qb, w)), a[1] * (1.0 - w) + b[1] * w


class _TrackingFilter:
    """Per-frame tracking-loss policy in bpg joint space (see :class:`TrackingPolicy`)."""

    def __init__(self, offsets: np.ndarray, policy: TrackingPolicy) -> None:
        self.policy = policy
        self.set_offsets(offsets)
        self.reset()

    def set_offsets(self, offsets: np.ndarray) -> None:
        """Default head and neutral arm poses of the rest skeleton ``offsets``."""
        rest = rest_positions(offsets)
        head = rest[SENSOR_JOINTS[HEAD]]
        self.default_head = (np.eye(3), np.array([0.0, head[1] - rest[:, 1].min(), 0.0]))
        self.neutral = {}
        for side, (sh, el, wr), angle in ((LEFT, (16, 18, 20), -0.5 * np.pi),
                                          (RIGHT, (17, 19, 21), 0.5 * np.pi)):
            arm = np.linalg.norm(rest[el] - rest[sh]) + np.linalg.norm(rest[wr] - rest[el])
            pos = rest[sh] - head + np.array([0.0, -arm, 0.0])
            c, s = np.cos(angle), np.sin(angle)  # hanging arm: the T-pose arm turned about Z
            self.neutral[side] = (np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), pos)

    def reset(self) -> None:
        self.last_head: tuple[np.ndarray, np.ndarray] | None = None
        self.lost_since: dict[int, float | None] = {LEFT: None, RIGHT: None}
        self.held: dict[int, tuple | None] = {LEFT: None, RIGHT: None}
        self.last_rel: dict[int, tuple | None] = {LEFT: None, RIGHT: None}
        self.recover: dict[int, tuple | None] = {LEFT: None, RIGHT: None}
        self._last_world: tuple[np.ndarray, np.ndarray] | None = None

    def apply(self, t: float, rot: np.ndarray, pos: np.ndarray, ok: np.ndarray):
        """Fill lost sensors of one frame in place; returns (rot, pos, flags)."""
        flags = PoseFlags.NONE
        if ok[HEAD]:
            self.last_head = (rot[HEAD].copy(), pos[HEAD].copy())
        else:
            flags |= PoseFlags.HEAD_LOST | PoseFlags.EXTRAPOLATED
            rot[HEAD], pos[HEAD] = self.last_head or self.default_head
        if ok[LEFT] and ok[RIGHT] and self.recover[LEFT] is None and (
                self.recover[RIGHT] is None and self.lost_since[LEFT] is None
                and self.lost_since[RIGHT] is None):
            # fast path, every frame while tracking is good: relative poses computed lazily
            self._last_world = (rot.copy(), pos.copy())
            self.last_rel = {LEFT: None, RIGHT: None}
            return rot, pos, flags
        yaw = yaw_matrix(heading_angle(rot[HEAD]))
        p_head = pos[HEAD]
        pol = self.policy
        for s in (LEFT, RIGHT):
            if ok[s]:
                rel = (yaw.T @ rot[s], yaw.T @ (pos[s] - p_head))
                if self.lost_since[s] is not None:  # tracking just came back
                    self.lost_since[s] = None
                    self.recover[s] = (self._rel(s), t)
                rec = self.recover[s]
                if rec is not None and rec[0] is not None and t - rec[1] < pol.recover_s:
                    rel = _blend(rec[0], rel, _smoothstep((t - rec[1]) / pol.recover_s))
                    rot[s], pos[s] = yaw @ rel[0], p_head + yaw @ rel[1]
                    flags |= PoseFlags.RECOVERING
                else:
                    self.recover[s] = None
                self.last_rel[s] = rel
                continue
            flags |= _LOST[s] | PoseFlags.EXTRAPOLATED
            if self.lost_since[s] is None:
                self.lost_since[s] = t
                self.held[s] = self._rel(s)
                self.recover[s] = None
            held, neutral = self.held[s], self.neutral[s]
            elapsed = t - self.lost_since[s]
            if held is None or elapsed >= pol.hold_s + pol.decay_s:
                rel = neutral
            elif elapsed <= pol.hold_s:
                rel = held
            else:
                rel = _blend(held, neutral, _smoothstep((elapsed - pol.hold_s) / pol.decay_s))
            self.last_rel[s] = rel
            rot[s], pos[s] = yaw @ rel[0], p_head + yaw @ rel[1]
        self._last_world = None
        return rot, pos, flags

    def _rel(self, s: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Last output pose of hand ``s`` relative to the head's heading frame, if any."""
        if self.last_rel[s] is None and self._last_world is not None:
            rot, pos = self._last_world
            yaw = yaw_matrix(heading_angle(rot[HEAD]))
            self.last_rel[s] = (yaw.T @ rot[s], yaw.T @ (pos[s] - pos[HEAD]))
        return self.last_rel[s]


# ------------------------------------------------------------------------------ estimator

def _ticks_before(t: np.ndarray, t0: float, fps: float) -> np.ndarray:
    """Number of model ticks ``t0 + k / fps`` strictly before each time in ``t``."""
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    k = np.maximum(np.ceil((t - t0) * fps).astype(np.int64), 0)
    k = np.where((k > 0) & (t0 + (k - 1) / fps >= t), k - 1, k)
    return np.where(t0 + k / fps < t, k + 1, k)


def _ticks_before_1(t: float, t0: float, fps: float) -> int:
    """:func:`_ticks_before` of one time, in Python floats (the same expressions)."""
    k = max(math.ceil((t - t0) * fps), 0)
    if k > 0 and t0 + (k - 1) / fps >= t:
        k -= 1
    return k + 1 if t0 + k / fps < t else k


def _check_rest_offsets(offsets) -> np.ndarray:
    try:
        off = np.asarray(offsets, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"rest_offsets must be a (22, 3) array of numbers ({e})") from None
    if off.shape != (NUM_JOINTS, 3) or not np.isfinite(off).all():
        raise ValueError(f"rest_offsets must be finite (22, 3), got shape {off.shape}")
    if np.abs(off).max() > MAX_OFFSET:
        raise ValueError(f"rest_offsets beyond {MAX_OFFSET:g} m per bone: units must be metres")
    return off


def check_timestamp_array(timestamps, fps: float) -> np.ndarray:
    """A recording's timestamps as float64 seconds, checked: numbers (not strings), 1-D,
    finite, within +-MAX_TIMESTAMP, strictly increasing, a time span of at most
    MAX_SEQUENCE_SECONDS (the model ticks it needs are allocated), raising TimestampError."""
    try:
        a = np.asarray(timestamps)
    except (TypeError, ValueError, OverflowError) as e:
        raise TimestampError(f"timestamps must be numbers ({e})") from None
    if a.dtype.kind not in "fiu":
        raise TimestampError(f"timestamps must be numbers of seconds, got dtype {a.dtype}")
    t = check_timestamps(a.astype(np.float64))
    if np.abs(t).max() > MAX_TIMESTAMP:
        raise TimestampError(f"timestamps beyond +-{MAX_TIMESTAMP:g} s")
    span = float(t[-1] - t[0])
    if span > MAX_SEQUENCE_SECONDS:
        raise TimestampError(f"recording spans {span:.6g} s, more than MAX_SEQUENCE_SECONDS = "
                             f"{MAX_SEQUENCE_SECONDS:g} s: split it, or raise the limit")
    return t


def _feature_scale(offsets: np.ndarray, model_offsets) -> float:
    """Factor on device positions before the network: the model's rest head-to-feet over the
    skeleton's, so a fitted (taller or shorter) body is shown to the network at the size it
    was trained on; the output is FK on the fitted skeleton pinned to the *measured* head.
    1.0 when either skeleton has no head above its feet (no body size to normalise)."""
    from .body import BodyFitError, head_to_feet

    try:
        return float(head_to_feet(model_offsets) / head_to_feet(offsets))
    except BodyFitError:
        return 1.0


#: Graph ops whose run time the input or the file can make unbounded; a model using one is
#: refused at load (the BPG export is a static, loop-free graph).
UNBOUNDED_OPS = ("Loop", "Scan")
#: The load-time test inference is stopped (and the model refused) after this many seconds.
LOAD_RUN_TIMEOUT_S = 10.0


def _check_no_loops(path: Path) -> None:
    """Refuse a model with a Loop or Scan node (or function) without parsing it: a NodeProto's
    ``op_type`` is protobuf field 4, so the op name appears as the bytes 0x22, length, name."""
    try:
        size = path.stat().st_size
        if size > MAX_MODEL_BYTES:
            raise ModelLoadError(f"{path}: {size} bytes, more than MAX_MODEL_BYTES = "
                                 f"{MAX_MODEL_BYTES}")
        if size == 0:
            return  # onnxruntime reports the empty file
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            found = [op for op in UNBOUNDED_OPS
                     if data.find(b"\x22" + bytes([len(op)]) + op.encode()) >= 0]
    except (OSError, ValueError) as e:
        raise ModelLoadError(f"{path}: cannot read ({e})") from None
    if found:
        raise ModelLoadError(f"{path}: the graph uses {found[0]!r}, whose run time is "
                             "unbounded; this runtime runs static loop-free graphs only")


def _load_session(path: Path, threads: int, spinning: bool):
    import onnxruntime as ort

    if not path.is_file():
        raise ModelLoadError(f"{path}: no such model file")
    _check_no_loops(path)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts,
                                    providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for bad files
        raise ModelLoadError(f"{path}: not a loadable ONNX model "
                             f"({type(e).__name__}: {str(e).strip()[:300]})") from e
    try:
        props = dict(sess.get_modelmeta().custom_metadata_map)
    except UnicodeDecodeError as e:  # a corrupted file can hold metadata that is not UTF-8
        raise ModelLoadError(f"{path}: model metadata is not valid UTF-8 (corrupt file?)") from e
    try:
        meta = ModelMetadata.from_props(props)
    except MetadataError as e:
        raise ModelLoadError(f"{path}: {e}") from e
    ins = {i.name: i for i in sess.get_inputs()}
    outs = {o.name: o for o in sess.get_outputs()}
    want_in = pg.graph_inputs(int(meta.window))
    if set(ins) != set(want_in):
        raise ModelLoadError(f"{path}: graph inputs {sorted(ins)} != {sorted(want_in)}")
    want_out = pg.graph_outputs()
    missing = sorted(set(want_out) - set(outs))
    if missing:
        raise ModelLoadError(f"{path}: graph lacks the outputs {missing} ({sorted(outs)})")
    for name, got, want in ([(n, ins[n].shape, s) for n, s in want_in.items()]
                            + [(n, outs[n].shape, s) for n, s in want_out.items()]):
        mismatch = len(got) != len(want) or any(
            not isinstance(g, int) or g != w for g, w in zip(got, want, strict=False))
        if mismatch:
            raise ModelLoadError(f"{path}: {name!r} has shape {got}, expected {list(want)}")
    # one inference at load: a file whose weights are corrupt but still parse fails here,
    # with a typed error, instead of inside the first step(); it also warms the session up
    feeds = {pg.INPUT_POSES: np.zeros(want_in[pg.INPUT_POSES], np.float32),
             pg.INPUT_REST: np.asarray(meta.rest_offsets, np.float32)}
    feeds[pg.INPUT_POSES][..., 3] = 1.0
    ro = ort.RunOptions()
    timer = threading.Timer(LOAD_RUN_TIMEOUT_S, lambda: setattr(ro, "terminate", True))
    timer.daemon = True
    timer.start()
    try:
        out = sess.run(list(want_out), feeds, ro)
    except Exception as e:  # onnxruntime's own exception types
        if ro.terminate:
            raise ModelLoadError(f"{path}: one inference did not finish within "
                                 f"{LOAD_RUN_TIMEOUT_S:g} s (LOAD_RUN_TIMEOUT_S); not a "
                                 "real-time model") from None
        raise ModelLoadError(f"{path}: the model does not run "
                             f"({type(e).__name__}: {str(e).strip()[:300]})") from e
    finally:
        timer.cancel()
    for name, arr in zip(want_out, out, strict=True):
        if np.shape(arr) != want_out[name]:
            raise ModelLoadError(f"{path}: output {name!r} has shape {np.shape(arr)}, "
                                 f"expected {want_out[name]}")
    return sess, meta


#: Largest accepted distance of a timestamp from the stream start, in model ticks (~1000
#: years at 30 fps): beyond it tick arithmetic loses integer precision.
MAX_TICKS = 2**50


class PoseEstimator:
    """Full-body pose from head + two controllers, one frame at a time. Not thread-safe."""

    def __init__(self, model_path: str | Path | None = None, *, threads: int = 1,
                 spinning: bool = False,
                 convention: str | Convention = "bpg", calibration: Calibration | None = None,
                 rest_offsets: np.ndarray | None = None,
                 tracking: TrackingPolicy | None = None, io_binding: bool = True) -> None:
        if not (isinstance(threads, int) and 1 <= threads <= 256):
            raise ValueError(f"threads must be an int in [1, 256], got {threads!r}")
        if model_path is None:
            from . import default_model_path

            model_path = default_model_path()
        self.model_path = Path(model_path)
        self._session, self.metadata = _load_session(self.model_path, threads, spinning)
        self.convention = get_convention(convention)
        self.calibration = calibration or Calibration.for_convention(self.convention)
        self.tracking = tracking or TrackingPolicy()
        self.fps = float(self.metadata.fps)
        self.window = int(self.metadata.window)
        w = self.window
        # the graph's input and output buffers, preallocated; slots 0..W-1 of _in are the
        # model-tick buffer (shifted in place per tick), W the pose at t - 1/fps, W+1 now
        self._in = np.zeros(pg.graph_inputs(w)[pg.INPUT_POSES], dtype=np.float32)
        self._ticks = self._in[0, :w]
        self._rest32 = np.zeros((NUM_JOINTS, 3), dtype=np.float32)
        # rot6d too: the decode in the graph turns a non-finite network output into some
        # valid rotation, so the hold below checks the network's own output
        self._outs = {n: np.zeros(s, dtype=np.float32) for n, s in pg.graph_outputs().items()}
        self._out_names = list(self._outs)
        self._binding = None
        if io_binding:
            self._bind()
        self._filter: _TrackingFilter | None = None
        self._fast_key: tuple | None = None
        self.rest_offsets = self.metadata.rest_offsets if rest_offsets is None else rest_offsets
        self.reset()

    def _bind(self) -> None:
        """IOBinding: the graph reads _in/_rest32 and writes the output arrays in place."""
        import onnxruntime as ort

        b = self._session.io_binding()
        for name, arr in ((pg.INPUT_POSES, self._in), (pg.INPUT_REST, self._rest32)):
            b.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(arr))
        for name, arr in self._outs.items():
            b.bind_ortvalue_output(name, ort.OrtValue.ortvalue_from_numpy(arr))
        self._binding = b

    # ------------------------------------------------------------------ state
    @property
    def rest_offsets(self) -> np.ndarray:
        """(22, 3) rest skeleton of the output body (metres, joint relative to its parent in
        the parent's rest frame); settable, e.g. to the user's own body."""
        return self._rest

    @rest_offsets.setter
    def rest_offsets(self, value) -> None:
        off = _check_rest_offsets(value).copy()
        self._rest = off
        self._feat_scale = _feature_scale(off, self.metadata.rest_offsets)
        self._rest32[:] = off
        rest = rest_positions(off)
        self._rest_head = rest[SENSOR_JOINTS[HEAD]]
        self._rest_rel = rest - self._rest_head  # rest pose, head at the origin
        if self._filter is None:
            self._filter = _TrackingFilter(off, self.tracking)
        else:
            self._filter.set_offsets(off)

    def reset(self) -> None:
        """Forget the stream: the next step() starts a new one (padding, t0, tracking)."""
        self._filter.reset()
        self._t0: float | None = None
        self._t_last: float | None = None
        # (t, quat (3, 4), pos (3, 3), the same as 12 and 9 Python floats)
        self._hist: list[tuple[float, np.ndarray, np.ndarray, list, list]] = []
        self._hist_t: list[float] = []  # the times of _hist
        self._next_tick = 0
        self._tick_count = 0
        # last good output, bpg frame: local quats, joints and root relative to the head
        self._last_good: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ body fit
    def set_rest_offsets(self, offsets: np.ndarray) -> None:
        """Use ``offsets`` (22, 3) as the rest skeleton from now on; starts a new stream
        (the tracking filter's neutral poses derive from the skeleton)."""
        self.rest_offsets = offsets  # checked; the graph's rest_offsets input and the filter
        self._fast_key = None
        self.reset()

    def fit_body(self, height_m: float, arm_span_m: float | None = None) -> None:
        """Fit the model's rest skeleton to a user ``height_m`` tall (standing height, metres),
        optionally with the fingertip ``arm_span_m``, so the feet reach the floor
        (:func:`bpg.runtime.body.fit_rest_offsets`). Starts a new stream."""
        from .body import fit_rest_offsets

        self.set_rest_offsets(fit_rest_offsets(self.metadata.rest_offsets, height_m, arm_span_m))

    def calibrate_body(self, head, left=None, right=None, *, pose: str = "sides",
                       floor_y: float = 0.0) -> None:
        """Fit the rest skeleton to a short standing capture: ``head`` (and the controllers
        ``left``/``right``, arms at the ``pose`` "sides" or "tpose") as sequences of N device
        poses in this estimator's convention, floor at height ``floor_y`` (its up axis).
        The poses go through the convention and device->joint calibration, then
        :func:`bpg.runtime.body.fit_from_standing`. Starts a new stream."""
        from .body import BodyFitError, fit_from_standing

        joints = []
        for s, x in enumerate((head, left, right)):
            if x is None:
                joints.append(None)
                continue
            try:
                seq = list(x) if not isinstance(x, np.ndarray) or x.ndim > 1 else [x]
            except TypeError:
                raise BodyFitError(f"{_DEVICE_NAMES[s]}: a sequence of poses expected") from None
            if not 1 <= len(seq) <= 10000:
                raise BodyFitError(f"{_DEVICE_NAMES[s]}: 1 to 10000 poses expected, "
                                   f"got {len(seq)}")
            parsed = [parse_poses(p, _DEVICE_NAMES[s]) for p in seq]
            if not all(bool(f[0]) for _, _, f in parsed):
                raise BodyFitError(f"{_DEVICE_NAMES[s]}: a pose of the capture is not finite "
                                   "(tracking lost?)")
            rot = np.stack([r[0] for r, _, _ in parsed])
            pos = np.stack([p[0] for _, p, _ in parsed])
            rot3 = np.tile(np.eye(3), (len(seq), 3, 1, 1))
            pos3 = np.zeros((len(seq), 3, 3))
            rot3[:, s], pos3[:, s] = rot, pos
            _, jpos = self._joint_poses(rot3, pos3)
            joints.append(jpos[:, s])
        _, floor = self.convention.to_bpg(None, np.array([0.0, float(floor_y), 0.0]))
        self.set_rest_offsets(fit_from_standing(self.metadata.rest_offsets, joints[0],
                                                joints[1], joints[2], pose=pose,
                                                floor_y=float(floor[1])))

    # ------------------------------------------------------------------ helpers
    def _joint_poses(self, rot: np.ndarray, pos: np.ndarray):
        """Device poses in the convention (..., 3, 3, 3)/(..., 3, 3) -> bpg joint poses."""
        rot, pos = self.convention.to_bpg(rot, pos)
        return self.calibration.apply(rot, pos)

    def _fast_setup(self) -> None:
        """Per-frame constants, rebuilt if the convention or calibration object was replaced."""
        conv, cal = self.convention, self.calibration
        key = (id(conv), id(conv.basis), id(cal), id(cal.head), id(cal.left), id(cal.right))
        if key == self._fast_key:
            return
        b = np.asarray(conv.basis, dtype=np.float64)
        diag = np.diag(b).copy()
        self._conv_diag = diag if np.array_equal(b, np.diag(diag)) else None
        self._conv_identity = bool(np.array_equal(b, np.eye(3)))
        self._conv_signs = np.outer(diag, diag)
        if self._conv_diag is not None:  # B R B of a quaternion (w, v): (w, det(B) B v)
            self._quat_signs = np.concatenate([[1.0], np.prod(diag) * diag])
        r_off, t_off = cal.stacked()
        self._cal = (r_off.copy(), t_off[..., None].copy())
        self._cal_identity = bool(np.array_equal(r_off, np.tile(np.eye(3), (3, 1, 1)))
                                  and not t_off.any())
        self._fast_key = key

    def _joint_poses_1(self, rot: np.ndarray, pos: np.ndarray):
        """:meth:`_joint_poses` of one frame (3, 3, 3) / (3, 3) with the cached constants."""
        if not self._conv_identity:
            if self._conv_diag is None:
                rot, pos = self.convention.to_bpg(rot, pos)
            else:  # B R B and p B for a diagonal +-1 B: exact sign flips
                rot, pos = rot * self._conv_signs, pos * self._conv_diag
        if self._cal_identity:
            return rot, pos
        r_off, t_off = self._cal
        return rot @ r_off, pos + (rot @ t_off)[..., 0]

    def _interp_1(self, tq: float) -> tuple[list[float], list[float]]:
        """:func:`interpolate_poses` of the history at one time: 12 quaternion floats (three
        sensors) and 9 position floats."""
        ht, hist = self._hist_t, self._hist
        n = len(ht)
        if n == 1:
            return hist[0][3], hist[0][4]
        i1 = min(max(bisect_right(ht, tq), 1), n - 1)
        i0 = i1 - 1
        w = min(max((tq - ht[i0]) / (ht[i1] - ht[i0]), 0.0), 1.0)
        qa, qb = hist[i0][3], hist[i1][3]
        pa, pb = hist[i0][4], hist[i1][4]
        wa = 1 - w
        p = [a * wa + b * w for a, b in zip(pa, pb, strict=True)]
        q = (quat_slerp_1(qa[0:4], qb[0:4], w) + quat_slerp_1(qa[4:8], qb[4:8], w)
             + quat_slerp_1(qa[8:12], qb[8:12], w))
        return q, p

    @staticmethod
    def _pose7(q12: list[float], p9: list[float]) -> list[float]:
        """Three sensors' (pos, quat) as the graph's (3, 7) rows, flattened."""
        return (p9[0:3] + q12[0:4] + p9[3:6] + q12[4:8] + p9[6:9] + q12[8:12])

    def _push_ticks(self, k0: int, n: int) -> None:
        """Poses of model ticks k0..n-1 (interpolated on the history) into the tick buffer."""
        w = self.window
        t0, fps = self._t0, self.fps
        ks = range(max(k0, n - w), n)
        m = len(ks)
        buf = self._ticks
        if m < w:
            buf[:w - m] = buf[m:].copy()
        rows = [self._pose7(*self._interp_1(t0 + k / fps)) for k in ks]
        buf[w - m:] = np.array(rows, dtype=np.float32).reshape(m, 3, 7)
        self._tick_count += n - k0
        c = self._tick_count
        if c < w:  # stream start: slots before the first tick repeat it
            buf[:w - c] = buf[w - c]

    def _run(self) -> dict[str, np.ndarray]:
        """One session run on the prepared input buffers; returns the output arrays."""
        if self._binding is not None:
            self._session.run_with_iobinding(self._binding)
            return self._outs
        res = self._session.run(self._out_names, {pg.INPUT_POSES: self._in,
                                                  pg.INPUT_REST: self._rest32})
        return dict(zip(self._out_names, res, strict=True))

    def _guard(self, out: dict[str, np.ndarray], p_head: np.ndarray, fed_head: np.ndarray):
        """Outputs (bpg frame) of one frame, with the non-finite-output hold; returns
        (local_quat (22, 4), joints (22, 3), root (3,), held). The graph pins the body to the
        head it was fed (``fed_head``, scaled by fit_body's feature scale); the output is
        pinned to the measured ``p_head``."""
        q = out[pg.OUTPUT_QUAT][0]
        j = out[pg.OUTPUT_JOINTS][0]
        r = out[pg.OUTPUT_ROOT][0]
        total = float(q.sum()) + float(j.sum()) + float(r.sum()) + float(out[pg.OUTPUT_ROT6D].sum())
        if math.isfinite(total):
            q, j, r = q.copy(), j.copy(), r.copy()
            if self._feat_scale != 1.0:
                delta = (p_head - fed_head).astype(np.float32)
                j += delta
                r += delta
            self._last_good = (q, j - j[SENSOR_JOINTS[HEAD]], r - j[SENSOR_JOINTS[HEAD]])
            return q, j, r, False
        if self._last_good is None:  # the rest pose, pinned to the head
            q = np.zeros((NUM_JOINTS, 4), np.float32)
            q[:, 0] = 1.0
            j_rel, r_rel = self._rest_rel, -self._rest_head
        else:
            q, j_rel, r_rel = self._last_good
            q = q.copy()
        return (q, (j_rel + p_head).astype(np.float32), (r_rel + p_head).astype(np.float32),
                True)

    def _to_convention(self, q: np.ndarray, j: np.ndarray, r: np.ndarray):
        """bpg-frame outputs -> the estimator's convention (float32)."""
        if self._conv_identity:
            return q, j, r
        if self._conv_diag is not None:
            s = self._quat_signs
            d = self._conv_diag
            return ((q * s).astype(np.float32), (j * d).astype(np.float32),
                    (r * d).astype(np.float32))
        local, joints = self.convention.from_bpg(quat_to_matrix(q.astype(np.float64)), j)
        _, root = self.convention.from_bpg(None, r)
        return (matrix_to_quat(local).astype(np.float32), joints.astype(np.float32),
                root.astype(np.float32))

    # ------------------------------------------------------------------ streaming
    def _check_time(self, timestamp) -> tuple[float, int]:
        """The timestamp as a float and the number of model ticks strictly before it; raises
        TimestampError (and changes nothing) for anything unusable."""
        if isinstance(timestamp, (str, bytes, bool)) or (
                isinstance(timestamp, np.ndarray) and timestamp.dtype.kind not in "fiu"):
            raise TimestampError(f"timestamp must be a number of seconds, got {timestamp!r}")
        try:
            t = float(timestamp)
        except (TypeError, ValueError, OverflowError) as e:
            raise TimestampError(f"timestamp must be a number, got {timestamp!r:.60}") from e
        if not (math.isfinite(t) and abs(t) <= MAX_TIMESTAMP):
            raise TimestampError(f"timestamp must be finite seconds within +-{MAX_TIMESTAMP:g}, "
                                 f"got {t!r}")
        if self._t_last is not None and t <= self._t_last:
            raise TimestampError(f"timestamps must strictly increase: got {t!r} after "
                                 f"{self._t_last!r} (duplicate or out-of-order frame)")
        if self._t0 is None:
            return t, 0
        span = (t - self._t0) * self.fps
        if not (math.isfinite(span) and span < MAX_TICKS):
            raise TimestampError(f"timestamp {t!r} is too far from the stream start "
                                 f"{self._t0!r} (reset() to start a new stream)")
        return t, _ticks_before_1(t, self._t0, self.fps)

    def step(self, timestamp: float, head, left, right, *,
             valid: Sequence[bool] = (True, True, True)) -> PoseResult:
        """Estimate the pose at ``timestamp`` (seconds, strictly increasing) from one frame.

        Transactional: a call that raises (TimestampError, InputError) leaves the stream
        exactly as it was, so the next good frame continues it."""
        t, n = self._check_time(timestamp)
        if type(valid) is tuple and len(valid) == 3 and all(type(b) is bool for b in valid):
            v = valid
        else:
            v = tuple(_as_valid(valid, None).tolist())
        self._fast_setup()
        rots: list[float] = []
        poss: list[float] = []
        oks = [False, False, False]
        for s, x in enumerate((head, left, right)):
            if v[s]:
                f = _parse_fast(x)
                if f is None:
                    r, p, fin = parse_poses(x, _DEVICE_NAMES[s])
                    f = r[0].ravel().tolist(), p[0].tolist()
                    oks[s] = bool(fin[0])
                else:
                    oks[s] = True
                rots += f[0]
                poss += f[1]
            else:
                rots += _EYE9
                poss += (0.0, 0.0, 0.0)
        # ---- input accepted: from here on the state changes (nothing below raises)
        rot, pos = self._joint_poses_1(np.array(rots).reshape(3, 3, 3),
                                       np.array(poss).reshape(3, 3))
        rot, pos, flags = self._filter.apply(t, rot, pos, np.array(oks))
        rl = rot.ravel().tolist()
        q12 = matrix_to_quat_1(rl[0:9]) + matrix_to_quat_1(rl[9:18]) + matrix_to_quat_1(rl[18:27])
        p_head = pos[HEAD].copy()
        if self._feat_scale != 1.0:  # features of the body at the model's size (fit_body)
            pos = pos * self._feat_scale
        p9 = pos.ravel().tolist()
        if self._t0 is None:
            self._t0 = t
        elif t - self._t_last > GAP_SECONDS:
            flags |= PoseFlags.INPUT_GAP
        self._hist.append((t, np.array(q12).reshape(3, 4), pos, q12, p9))
        self._hist_t.append(t)
        if n > self._next_tick:
            self._push_ticks(self._next_tick, n)
            self._next_tick = n
        w = self.window
        cur = np.array(self._pose7(q12, p9), dtype=np.float32).reshape(3, 7)
        if self._tick_count == 0:
            self._ticks[:] = cur
        self._in[0, w] = np.array(self._pose7(*self._interp_1(t - 1.0 / self.fps)),
                                  dtype=np.float32).reshape(3, 7)
        self._in[0, w + 1] = cur
        if self._tick_count < w - 1:
            flags |= PoseFlags.WARMING_UP
        # prune history: keep the last frame at or before t - dt and everything after it
        j = bisect_right(self._hist_t, t - 1.0 / self.fps) - 1
        if j > 0:
            del self._hist[:j]
            del self._hist_t[:j]
        self._t_last = t
        q, jo, r, held = self._guard(self._run(), p_head, pos[HEAD])
        if held:
            flags |= PoseFlags.OUTPUT_HELD
        q, jo, r = self._to_convention(q, jo, r)
        return PoseResult(t, q, jo, r, flags)

    # ------------------------------------------------------------------ offline
    def estimate_sequence(self, timestamps, head, left, right,
                          valid=None) -> SequenceResult:
        """A whole recording through the causal path of :meth:`step`, batched.

        ``head``/``left``/``right`` are (T, 4, 4) or (T, 7) arrays, ``valid`` (T, 3) booleans.
        Runs as a fresh stream and leaves the streaming state of :meth:`step` untouched; the
        result equals a loop of :meth:`step` calls after :meth:`reset`.
        """
        t = check_timestamp_array(timestamps, self.fps)
        num = len(t)
        v = np.ones((num, 3), bool) if valid is None else _as_valid(valid, num)
        rot = np.tile(np.eye(3), (num, 3, 1, 1))
        pos = np.zeros((num, 3, 3))
        ok = v.copy()
        for s, x in enumerate((head, left, right)):
            if x is None:
                if v[:, s].any():
                    raise InputError(f"{_DEVICE_NAMES[s]}: poses missing but marked valid")
                continue
            a = _numeric(x, _DEVICE_NAMES[s]).copy()
            if a.ndim >= 1 and a.shape[0] == num:
                a[~v[:, s]] = np.nan  # unchecked, as step() ignores poses marked invalid
            r, p, fin = parse_poses(a, _DEVICE_NAMES[s], num)
            rot[:, s], pos[:, s], ok[:, s] = r, p, fin & v[:, s]
        self._fast_setup()
        rot, pos = self._joint_poses(rot, pos)
        filt = _TrackingFilter(self._rest, self.tracking)
        flags = np.zeros(num, dtype=np.int64)
        for i in range(num):
            rot[i], pos[i], f = filt.apply(float(t[i]), rot[i], pos[i], ok[i])
            flags[i] = int(f)
        quat = matrix_to_quat(rot)
        p_head = pos[:, HEAD].copy()
        if self._feat_scale != 1.0:  # as step(): features of the body at the model's size
            pos = pos * self._feat_scale
        flags[1:][np.diff(t) > GAP_SECONDS] |= int(PoseFlags.INPUT_GAP)
        fps, w = self.fps, self.window
        t0 = float(t[0])
        n_i = _ticks_before(t, t0, fps)
        flags[n_i < w - 1] |= int(PoseFlags.WARMING_UP)
        cur = np.concatenate([pos, quat], -1)  # (T, 3, 7)
        offs = np.arange(-w, 0)
        # only the model ticks some window uses (a long gap or a sparse recording needs at
        # most `window` per frame, not one per 1/fps of the time span)
        used = [np.unique(np.maximum(n_i[a:a + 4096, None] + offs[None], 0)[
            n_i[a:a + 4096] > 0]) for a in range(0, num, 4096)]
        ks = np.unique(np.concatenate(used)) if used else np.zeros(0, np.int64)
        if len(ks):
            tp, tq = interpolate_poses(t, pos, quat, t0 + ks / fps)
            ticks = np.concatenate([tp, tq], -1)
        else:
            ticks = cur[:1]
        pp, pq = interpolate_poses(t, pos, quat, t - 1.0 / fps)
        prev = np.concatenate([pp, pq], -1)
        q_out = np.empty((num, NUM_JOINTS, 4), np.float32)
        j_out = np.empty((num, NUM_JOINTS, 3), np.float32)
        r_out = np.empty((num, 3), np.float32)
        saved = self._last_good, self._in.copy()
        self._last_good = None
        try:
            for i in range(num):
                if n_i[i] == 0:
                    self._in[0, :w] = cur[i]
                else:
                    idx = np.searchsorted(ks, np.maximum(n_i[i] + offs, 0))
                    self._in[0, :w] = ticks[idx]
                self._in[0, w] = prev[i]
                self._in[0, w + 1] = cur[i]
                q, jo, r, held = self._guard(self._run(), p_head[i], pos[i, HEAD])
                if held:
                    flags[i] |= int(PoseFlags.OUTPUT_HELD)
                q_out[i], j_out[i], r_out[i] = self._to_convention(q, jo, r)
        finally:  # the stream of step() continues as if this call had not happened
            self._last_good = saved[0]
            self._in[:] = saved[1]
        return SequenceResult(t.copy(), q_out, j_out, r_out, flags.astype(np.int32))
