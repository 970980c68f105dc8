"""Coordinate conventions of device APIs and the device-to-joint calibration.

The runtime works in the **bpg world frame**: right-handed, metres, +Y up, the body's rest
pose facing +Z with its left on +X (the SMPL/AMASS frame the model was trained in). A joint's
local frame has the same axes as the world in the rest pose.

A :class:`Convention` is an orthogonal basis change ``B`` (here diagonal, ``B = B^T = B^-1``)
that maps a device API's axes onto bpg axes, for the world *and* for a device's own local
frame, which each of these APIs defines with the same axes as its world (a device at identity
looks along the API's forward):

========  =============================================  ==================
name      frame                                          ``B``
========  =============================================  ==================
bpg       right-handed, Y up, metres, forward +Z          ``I``
openxr    right-handed, Y up, metres, forward -Z          ``diag(-1, 1, -1)``
unity     left-handed, Y up, metres, forward +Z           ``diag(-1, 1, 1)``
========  =============================================  ==================

In: ``p_bpg = B p``, ``R_bpg = B R B``. Out (joints, root, local joint rotations): the same
map, it is its own inverse. For Unity the mirror (det ``B`` = -1) turns a left-handed rotation
into a right-handed one; a Unity ``Quaternion`` is (x, y, z, w): pass it through
:func:`xyzw_to_wxyz` first (the runtime takes (w, x, y, z)).

A :class:`Calibration` then maps each device pose (in bpg axes) to its joint's pose:
``R_joint = R_dev @ R_off``, ``p_joint = p_dev + R_dev @ t_off`` (offset in the device's frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .rotations import orthonormality_error, quat_to_matrix

_BASES: dict[str, np.ndarray] = {
    "bpg": np.eye(3),
    "openxr": np.diag([-1.0, 1.0, -1.0]),
    "unity": np.diag([-1.0, 1.0, 1.0]),
}
CONVENTIONS: tuple[str, ...] = tuple(_BASES)


@dataclass(frozen=True)
class Convention:
    """A device API's axes, as the basis change ``B`` to bpg axes (``B`` symmetric, ±1)."""

    name: str
    basis: np.ndarray

    def to_bpg(self, rot: np.ndarray | None, pos: np.ndarray | None):
        """(..., 3, 3) rotations and (..., 3) positions in this convention -> bpg."""
        b = self.basis
        r = None if rot is None else b @ np.asarray(rot) @ b
        p = None if pos is None else np.asarray(pos) @ b  # b symmetric: (b @ p^T)^T = p @ b
        return r, p

    def from_bpg(self, rot: np.ndarray | None, pos: np.ndarray | None):
        """bpg -> this convention (the same map: ``B`` is its own inverse)."""
        return self.to_bpg(rot, pos)

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.basis, np.eye(3)))

    def diagonal(self) -> np.ndarray | None:
        """The diagonal of ``B`` if ``B`` is diagonal (every built-in convention), else None:
        then ``B R B`` and ``p B`` are sign flips, which the per-frame runtime uses."""
        d = np.diag(np.asarray(self.basis, dtype=np.float64)).copy()
        return d if np.array_equal(self.basis, np.diag(d)) else None


def get_convention(name: str | Convention) -> Convention:
    """The convention called ``name`` ("bpg", "openxr", "unity")."""
    if isinstance(name, Convention):
        return name
    key = str(name).lower()
    if key not in _BASES:
        raise ValueError(f"unknown convention {name!r}; choose from {', '.join(CONVENTIONS)}")
    return Convention(key, _BASES[key].copy())


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Reorder (..., 4) quaternions from (x, y, z, w) (Unity, OpenXR structs) to (w, x, y, z)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., :3]], -1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder (..., 4) quaternions from (w, x, y, z) to (x, y, z, w)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def _as_rotation(r: np.ndarray | list) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    if r.shape == (4,):
        r = quat_to_matrix(r)
    if r.shape != (3, 3) or not np.isfinite(r).all() or orthonormality_error(r) > 1e-6:
        raise ValueError(f"calibration rotation must be a rotation matrix or quaternion: {r}")
    return r


@dataclass
class DeviceOffset:
    """Pose of a joint in its device's frame (bpg axes): a rotation and a translation [m]."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.rotation = _as_rotation(self.rotation)
        t = np.asarray(self.translation, dtype=np.float64)
        if t.shape != (3,) or not np.isfinite(t).all() or np.abs(t).max() > 2.0:
            raise ValueError(f"calibration translation must be 3 finite values < 2 m: {t}")
        self.translation = t


#: Neutral hold of a controller (pointing forward, top up) -> SMPL wrist frame. The SMPL
#: left hand in the T-pose points +X, palm down; holding a controller forward it points +Z,
#: palm towards the body's midline (-X), thumb up: columns are the images of x, y, z.
_LEFT_GRIP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
_RIGHT_GRIP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


@dataclass
class Calibration:
    """Device -> joint offsets for the head and the two controllers.

    Defaults (:meth:`for_convention`): identity for "bpg" (the training data's sensors *are*
    the joints); for headset APIs the head joint sits 0.10 m below and 0.08 m behind the HMD
    origin (between the eyes), and each wrist 0.08 m behind the grip origin along the
    controller, rotated from the grip frame into the SMPL wrist frame (:data:`_LEFT_GRIP`).
    These are starting points; measure your own rig.
    """

    head: DeviceOffset = field(default_factory=DeviceOffset)
    left: DeviceOffset = field(default_factory=DeviceOffset)
    right: DeviceOffset = field(default_factory=DeviceOffset)

    @classmethod
    def identity(cls) -> Calibration:
        return cls()

    @classmethod
    def for_convention(cls, convention: str | Convention) -> Calibration:
        """The default calibration of a convention (see the class docstring)."""
        if get_convention(convention).name == "bpg":
            return cls()
        return cls(
            head=DeviceOffset(np.eye(3), np.array([0.0, -0.10, -0.08])),
            left=DeviceOffset(_LEFT_GRIP, np.array([0.0, 0.0, -0.08])),
            right=DeviceOffset(_RIGHT_GRIP, np.array([0.0, 0.0, -0.08])),
        )

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """(3, 3, 3) rotations and (3, 3) translations, in sensor order head, left, right."""
        offs = (self.head, self.left, self.right)
        return (np.stack([o.rotation for o in offs]), np.stack([o.translation for o in offs]))

    def apply(self, rot: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Device poses (..., 3, 3, 3) / (..., 3, 3) in bpg axes -> joint poses."""
        r_off, t_off = self.stacked()
        return rot @ r_off, pos + np.einsum("...ij,...j->...i", rot, t_off)

    def invert(self, rot: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint poses -> device poses (inverse of :meth:`apply`)."""
        r_off, t_off = self.stacked()
        r_dev = rot @ np.swapaxes(r_off, -1, -2)
        return r_dev, pos - np.einsum("...ij,...j->...i", r_dev, t_off)
