"""Rotation conversions shared by training and the runtime (numpy, batched over leading axes).

Conventions, used everywhere in bpg-edge:
- matrices act on column vectors (``v' = R @ v``);
- quaternions are ``(w, x, y, z)``, scalar first, unit norm, sign canonicalised to ``w >= 0``
  where a function produces them;
- axis-angle is a 3-vector whose norm is the angle in radians;
- 6D is the first two *columns* of the matrix, ``(R[:, 0], R[:, 1])`` (the same numbers as the
  "first two rows" of the row-vector convention that pytorch3d/AvatarPoser use); decoding uses
  Gram-Schmidt (Zhou et al., "On the Continuity of Rotation Representations in Neural
  Networks", CVPR 2019; the README's "Conventions").

Every function keeps the input dtype (float32 or float64) and is safe near identity and pi.
"""

from __future__ import annotations

import numpy as np

_EPS = {np.dtype(np.float32): 1e-6, np.dtype(np.float64): 1e-12}


def _float(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x)
    if x.dtype not in (np.float32, np.float64):
        x = x.astype(np.float64)
    return x


def _eps(x: np.ndarray) -> float:
    return _EPS[x.dtype]


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3) via Rodrigues, with a Taylor series near zero."""
    aa = _float(aa)
    theta2 = np.sum(aa * aa, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-8
    safe_t = np.where(small, 1.0, theta)
    # sin(t)/t and (1-cos(t))/t^2 with series for small angles
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe_t) / safe_t)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe_t)) / (safe_t * safe_t))
    k = _skew(aa)
    eye = np.broadcast_to(np.eye(3, dtype=aa.dtype), k.shape)
    return (eye + a * k + b * (k @ k)).astype(aa.dtype)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack(
        [np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternion (w, x, y, z) -> (..., 3, 3). The input is normalised first."""
    q = _float(q)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _eps(q))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternion (w, x, y, z) with w >= 0.

    Uses the largest of the four candidate denominators per element (Shepperd's method),
    so it stays accurate at angles near pi where w -> 0.
    """
    m = _float(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], -1)
    best = np.argmax(cand, axis=-1)
    q = np.empty(m.shape[:-2] + (4,), dtype=m.dtype)
    # case 0: w largest
    s0 = np.sqrt(np.maximum(1.0 + tr, 0.0)) * 2
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 0.0)) * 2
    s2 = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 0.0)) * 2
    s3 = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 0.0)) * 2
    eps = _eps(m)
    s0s, s1s, s2s, s3s = (np.maximum(s, eps) for s in (s0, s1, s2, s3))
    c0 = np.stack([0.25 * s0, (m[..., 2, 1] - m[..., 1, 2]) / s0s,
                   (m[..., 0, 2] - m[..., 2, 0]) / s0s, (m[..., 1, 0] - m[..., 0, 1]) / s0s], -1)
    c1 = np.stack([(m[..., 2, 1] - m[..., 1, 2]) / s1s, 0.25 * s1,
                   (m[..., 0, 1] + m[..., 1, 0]) / s1s, (m[..., 0, 2] + m[..., 2, 0]) / s1s], -1)
    c2 = np.stack([(m[..., 0, 2] - m[..., 2, 0]) / s2s, (m[..., 0, 1] + m[..., 1, 0]) / s2s,
                   0.25 * s2, (m[..., 1, 2] + m[..., 2, 1]) / s2s], -1)
    c3 = np.stack([(m[..., 1, 0] - m[..., 0, 1]) / s3s, (m[..., 0, 2] + m[..., 2, 0]) / s3s,
                   (m[..., 1, 2] + m[..., 2, 1]) / s3s, 0.25 * s3], -1)
    q = np.where((best == 0)[..., None], c0,
                 np.where((best == 1)[..., None], c1, np.where((best == 2)[..., None], c2, c3)))
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), eps)
    return np.where(q[..., :1] < 0, -q, q).astype(m.dtype)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) (w, x, y, z) -> (..., 3) axis-angle with angle in [0, pi]."""
    q = _float(q)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _eps(q))
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-7
    # angle/s -> 2/w as s -> 0
    scale = np.where(small, 2.0 / np.maximum(q[..., :1], 0.5), angle / np.where(small, 1.0, s))
    return (v * scale).astype(q.dtype)


def axis_angle_to_quat(aa: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) (w, x, y, z), w >= 0."""
    aa = _float(aa)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    half = 0.5 * theta
    small = theta < 1e-6
    k = np.where(small, 0.5 - theta * theta / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    q = np.concatenate([np.cos(half), aa * k], -1)
    return np.where(q[..., :1] < 0, -q, q).astype(aa.dtype)


def matrix_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3), through the quaternion (robust near 0 and pi)."""
    return quat_to_axis_angle(matrix_to_quat(m))


def matrix_to_6d(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): first column then second column."""
    m = _float(m)
    return np.concatenate([m[..., :, 0], m[..., :, 1]], -1)


def sixd_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns; the third is their cross.

    A degenerate input (a zero or parallel pair) yields a valid rotation, not NaN.
    """
    d6 = _float(d6)
    eps = _eps(d6)
    a1, a2 = d6[..., :3], d6[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = np.where(n1 > eps, a1 / np.maximum(n1, eps), np.array([1, 0, 0], dtype=d6.dtype))
    a2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    n2 = np.linalg.norm(a2, axis=-1, keepdims=True)
    # fall back to any vector orthogonal to b1 if a2 was parallel to it
    alt = np.cross(b1, np.where(np.abs(b1[..., :1]) < 0.9, np.array([1, 0, 0], dtype=d6.dtype),
                                np.array([0, 1, 0], dtype=d6.dtype)))
    alt = alt / np.linalg.norm(alt, axis=-1, keepdims=True)
    b2 = np.where(n2 > eps, a2 / np.maximum(n2, eps), alt)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], -1).astype(d6.dtype)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (w, x, y, z) quaternions (apply b, then a)."""
    a, b = _float(a), _float(b)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation between unit quaternions along the short arc."""
    a, b = _float(a), _float(b)
    t = np.asarray(t, dtype=a.dtype)
    if t.ndim:
        t = t[..., None]
    dot = np.sum(a * b, -1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin_t = np.sin(theta)
    near = sin_t < 1e-6
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(near, 1.0, sin_t))
    wb = np.where(near, t, np.sin(t * theta) / np.where(near, 1.0, sin_t))
    q = wa * a + wb * b
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def geodesic_angle(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Angle in radians of ``ra^T rb`` for (..., 3, 3) matrices, in [0, pi].

    Computed from the quaternion of the relative rotation (atan2 form), which is accurate
    both near 0 and near pi, unlike ``arccos((trace - 1) / 2)``.
    """
    rel = np.swapaxes(_float(ra), -1, -2) @ _float(rb)
    q = matrix_to_quat(rel)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def euler_to_matrix(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """(..., 3) Euler angles in degrees, intrinsic, in channel ``order`` (e.g. "ZXY") -> matrix.

    BVH convention: the channels listed ``Zrotation Xrotation Yrotation`` give
    ``R = Rz @ Rx @ Ry`` (the first listed axis is outermost).
    """
    a = np.deg2rad(_float(angles_deg))
    out = None
    for i, axis in enumerate(order.upper()):
        r = _axis_matrix(a[..., i], axis)
        out = r if out is None else out @ r
    return out


def _axis_matrix(theta: np.ndarray, axis: str) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    o, l = np.zeros_like(theta), np.ones_like(theta)
    if axis == "X":
        rows = [[l, o, o], [o, c, -s], [o, s, c]]
    elif axis == "Y":
        rows = [[c, o, s], [o, l, o], [-s, o, c]]
    elif axis == "Z":
        rows = [[c, -s, o], [s, c, o], [o, o, l]]
    else:
        raise ValueError(f"unknown rotation axis {axis!r}")
    return np.stack([np.stack(r, -1) for r in rows], -2)


def yaw_matrix(angle: np.ndarray) -> np.ndarray:
    """Rotation about +Y (the up axis) by ``angle`` radians, (...,) -> (..., 3, 3)."""
    return _axis_matrix(_float(angle), "Y")


def heading_angle(
    m: np.ndarray, forward: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """Yaw (radians about +Y) of the direction ``m @ forward`` projected on the floor."""
    f = _float(m) @ np.asarray(forward, dtype=_float(m).dtype)
    return np.arctan2(f[..., 0], f[..., 2])


def orthonormality_error(m: np.ndarray) -> np.ndarray:
    """max |R^T R - I| and |det R - 1| per matrix: how far (..., 3, 3) is from a rotation."""
    m = _float(m)
    e = np.abs(np.swapaxes(m, -1, -2) @ m - np.eye(3, dtype=m.dtype)).max(axis=(-1, -2))
    return np.maximum(e, np.abs(np.linalg.det(m) - 1.0))


def matrix_to_euler(m: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`euler_to_matrix` for Tait-Bryan orders (three distinct axes).

    (..., 3, 3) -> (..., 3) degrees, the middle angle in [-90, 90]. At gimbal lock (middle
    angle +-90) the last angle is set to 0 and the first absorbs the rest, so
    ``euler_to_matrix(matrix_to_euler(m, o), o)`` reproduces ``m`` everywhere.
    """
    m = _float(m)
    axes = ["XYZ".index(a) for a in order.upper()]
    if len(axes) != 3 or len(set(axes)) != 3:
        raise ValueError(f"matrix_to_euler needs three distinct axes, got {order!r}")
    i, j, k = axes
    sign = 1.0 if (j - i) % 3 == 1 else -1.0  # even permutation of XYZ
    cos_mid = np.hypot(m[..., i, i], m[..., i, j])
    b = np.arctan2(sign * m[..., i, k], cos_mid)
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    lock = cos_mid < 16 * _eps(m)
    if np.any(lock):
        # R = Ri(a) Rj(+-90) with c = 0: a is read from the j-th column, rows j and k.
        a_lock = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(lock, a_lock, a)
        c = np.where(lock, 0.0, c)
    return np.rad2deg(np.stack([a, b, c], axis=-1)).astype(m.dtype)


# ------------------------------------------------------------------ batched fast path

def sixd_to_matrix_n(d6: np.ndarray, out: np.ndarray | None = None) -> np.ndarray | None:
    """(N, 6) finite float64 -> (N, 3, 3) as :func:`sixd_to_matrix`, or None if some pair is
    degenerate (then call the general function); the training augmentations' fast decode.
    ``out`` (N, >=3, >=3) receives the matrix in its top-left 3x3 block."""
    eps = 1e-12
    a1, a2 = d6[:, :3], d6[:, 3:]
    n1 = np.sqrt(np.einsum("ij,ij->i", a1, a1))
    if not n1.min() > eps:
        return None
    b1 = a1 / n1[:, None]
    a2 = a2 - np.einsum("ij,ij->i", b1, a2)[:, None] * b1
    n2 = np.sqrt(np.einsum("ij,ij->i", a2, a2))
    if not n2.min() > eps:
        return None
    b2 = a2 / n2[:, None]
    if out is None:
        out = np.empty((len(d6), 3, 3))
    out[:, :3, 0] = b1
    out[:, :3, 1] = b2
    c = out[:, :3, 2]
    np.multiply(b1[:, 1], b2[:, 2], out=c[:, 0])
    c[:, 0] -= b1[:, 2] * b2[:, 1]
    np.multiply(b1[:, 2], b2[:, 0], out=c[:, 1])
    c[:, 1] -= b1[:, 0] * b2[:, 2]
    np.multiply(b1[:, 0], b2[:, 1], out=c[:, 2])
    c[:, 2] -= b1[:, 1] * b2[:, 0]
    return out
