"""Stage 1 of the estimator: device poses as an app passes them -> checked bpg joint poses.

An app hands ``PoseEstimator.step`` three device poses (4x4, ``(pos, quat)`` or a 7-vector,
in its API's axes) and a ``valid`` triple. This stage checks them (shape, dtype, unit
quaternion, rotation block, position range; :class:`InputError` says what is wrong and how to
fix it), maps them from the convention into the bpg frame and applies the device->joint
calibration, so the stages after it see joint poses in the frame the model was trained in.
NaN or inf in a pose is no error: it is a tracking loss, reported in the ``tracked`` mask for
the tracking filter. Nothing here keeps stream state, so a refused frame changes nothing
(docs/runtime.md, "Device poses", "World frame and conventions", "Calibration").
"""

from __future__ import annotations

import numpy as np

from .conventions import Calibration, Convention
from .frame_kernels import joint_poses_1, joint_quats_1, parse_pose_1
from .rotations import (
    matrix_to_6d,
    matrix_to_quat,
    orthonormality_error,
    quat_to_matrix,
    sixd_to_matrix,
)

#: |‖q‖ - 1| up to this is renormalised; beyond it the quaternion is rejected.
QUAT_TOLERANCE = 1e-2
#: orthonormality_error up to this is re-orthonormalised; beyond it the matrix is rejected.
MATRIX_TOLERANCE = 1e-2
#: Largest accepted |position| component, metres.
MAX_POSITION = 1e3
#: The device arguments of ``step()``, in sensor order (``skeleton.SENSOR_NAMES`` names the
#: joints they track); errors name the argument the app passed.
DEVICE_NAMES = ("head", "left", "right")

#: ``valid`` of a frame whose three devices are all tracked (``step()``'s default).
ALL_VALID = (True, True, True)

_IDENTITY_ROWS = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
_ORIGIN = [0.0, 0.0, 0.0]
_IDENTITY_QUAT = [1.0, 0.0, 0.0, 0.0]


class InputError(ValueError):
    """A device pose or argument has the wrong shape, type or values."""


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


def check_valid(valid, n: int | None) -> np.ndarray:
    """``valid`` as booleans, shape (3,) for one frame (``n=None``) or (n, 3)."""
    v = np.asarray(valid)
    shape = (3,) if n is None else (n, 3)
    if v.shape != shape or v.dtype.kind not in "biu":
        raise InputError(f"valid must be booleans of shape {shape}, got {v.shape} {v.dtype}")
    return v.astype(bool)


class DeviceInput:
    """Device poses in ``convention`` -> bpg joint poses through ``calibration``.

    ``frame`` is the per-frame path (the scalar kernels of ``frame_kernels``), ``sequence``
    the batched one; both give the same joint poses (tested). The convention and calibration
    are read at every call: replacing ``calibration`` or one of its offsets takes effect at
    the next frame.
    """

    def __init__(self, convention: Convention, calibration: Calibration) -> None:
        self.convention = convention
        self.calibration = calibration
        self._constants_of: tuple | None = None
        #: the last :meth:`frame`'s joint rotations as 12 floats (three unit quaternions,
        #: w >= 0, equal to ``matrix_to_quat`` of its rotations to about 1 ulp) where every
        #: device came as a plain 7-vector and the convention is diagonal; else None
        self.quats: list[float] | None = None

    def _refresh_constants(self) -> None:
        """The per-frame constants of the convention and calibration, rebuilt when either
        (or one of the calibration's offsets) was replaced."""
        conv, cal = self.convention, self.calibration
        key = (id(conv), id(conv.basis), id(cal), id(cal.head), id(cal.left), id(cal.right))
        if key == self._constants_of:
            return
        diagonal = conv.diagonal()
        self._general_convention = diagonal is None
        self._axis_signs = (None if diagonal is None or conv.is_identity
                            else (np.multiply.outer(diagonal, diagonal), diagonal))
        r_off, t_off = cal.stacked()
        identity = bool(np.array_equal(r_off, np.tile(np.eye(3), (3, 1, 1))) and not t_off.any())
        self._offsets = None if identity else (r_off.copy(), t_off[..., None].copy())
        # a diagonal basis B as sign flips in parse_pose_1: (w, v) -> (w, det(B) B v), p B
        self._pose_signs = (None if self._axis_signs is None else
                            (float(np.prod(diagonal)) * diagonal).tolist() + diagonal.tolist())
        # the offsets as quaternions: joint quaternions without a matrix round trip
        self._offset_quats = None if identity else matrix_to_quat(r_off).ravel().tolist()
        self._constants_of = key

    def to_joints(self, rot: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Device poses (..., 3, 3, 3) / (..., 3, 3) in the convention -> bpg joint poses."""
        rot, pos = self.convention.to_bpg(rot, pos)
        return self.calibration.apply(rot, pos)

    def frame(self, head, left, right, valid=ALL_VALID):
        """One frame -> joint rotations (3, 3, 3), positions (3, 3) and ``tracked`` (3 bools).

        Raises :class:`InputError` for a bad pose or ``valid``. A device marked invalid is not
        parsed at all (it may be None); it and a non-finite pose come back untracked."""
        if valid is ALL_VALID or (type(valid) is tuple and len(valid) == 3
                                  and all(type(b) is bool for b in valid)):
            marked = valid
        else:
            marked = tuple(check_valid(valid, None).tolist())
        self._refresh_constants()
        rotation_rows: list[float] = []
        positions: list[float] = []
        quats: list[float] | None = None if self._general_convention else []
        tracked = [False, False, False]
        for s, x in enumerate((head, left, right)):
            if not marked[s]:
                rotation_rows += _IDENTITY_ROWS
                positions += _ORIGIN
                if quats is not None:
                    quats += _IDENTITY_QUAT
                continue
            parsed = parse_pose_1(x, QUAT_TOLERANCE, MAX_POSITION, self._pose_signs)
            if parsed is None:
                r, p, finite = parse_poses(x, DEVICE_NAMES[s])
                r, p = joint_poses_1(r, p, self._axis_signs, None)  # the convention only
                rotation_rows += r[0].ravel().tolist()
                positions += p[0].tolist()
                tracked[s] = bool(finite[0])
                quats = None
                continue
            tracked[s] = True
            rotation_rows += parsed[0]
            positions += parsed[1]
            if quats is not None:
                quats = None if parsed[2] is None else quats + parsed[2]
        rot = np.array(rotation_rows).reshape(3, 3, 3)
        pos = np.array(positions).reshape(3, 3)
        if self._general_convention:
            rot, pos = self.convention.to_bpg(rot, pos)
        rot, pos = joint_poses_1(rot, pos, None, self._offsets)  # the calibration
        if quats is not None and self._offset_quats is not None:
            quats = joint_quats_1(quats, self._offset_quats)
        self.quats = quats
        return rot, pos, tracked

    def sequence(self, num: int, head, left, right, valid=None):
        """``num`` frames of (num, 4, 4) or (num, 7) arrays (None for a device never marked
        valid) and ``valid`` (num, 3) -> rotations (num, 3, 3, 3), positions (num, 3, 3) and
        ``tracked`` (num, 3), as ``num`` calls of :meth:`frame`."""
        marked = np.ones((num, 3), bool) if valid is None else check_valid(valid, num)
        rot = np.tile(np.eye(3), (num, 3, 1, 1))
        pos = np.zeros((num, 3, 3))
        tracked = marked.copy()
        for s, x in enumerate((head, left, right)):
            if x is None:
                if marked[:, s].any():
                    raise InputError(f"{DEVICE_NAMES[s]}: poses missing but marked valid")
                continue
            a = _numeric(x, DEVICE_NAMES[s]).copy()
            if a.ndim >= 1 and a.shape[0] == num:
                a[~marked[:, s]] = np.nan  # unchecked, as frame() ignores poses marked invalid
            r, p, finite = parse_poses(a, DEVICE_NAMES[s], num)
            rot[:, s], pos[:, s], tracked[:, s] = r, p, finite & marked[:, s]
        rot, pos = self.to_joints(rot, pos)
        return rot, pos, tracked
