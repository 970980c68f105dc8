"""Per-frame scalar kernels of the streaming runtime: one frame, Python floats.

``PoseEstimator.step`` handles one frame of three sensors, where numpy's per-call overhead
(a few microseconds a call) costs more than the arithmetic. Each function here is the
one-frame twin of a general, batched function and computes the same expressions in the same
order (equal to about 1 ulp for finite input; ``tests/test_runtime_fastpaths.py`` holds each to
its general function):

====================  ==========================================================
kernel                general function
====================  ==========================================================
quat_and_matrix_1     ``rotations.quat_to_matrix`` and ``matrix_to_quat`` of its result
matrix_to_quat_1      ``rotations.matrix_to_quat``
parse_pose_1          ``device_input.parse_poses`` (the common case only)
joint_poses_1         ``Calibration.apply(*Convention.to_bpg(...))``
joint_quats_1         ``matrix_to_quat`` of ``joint_poses_1``'s rotations
ticks_before_1        ``ticks.ticks_before``
interpolate_poses_1   ``resample.interpolate_poses`` (its slerp: ``rotations.quat_slerp``)
====================  ==========================================================

Everything after resampling (features, network, 6D decode, FK) runs in the model graph, so no
kernel of that side remains. This module imports nothing of the runtime: the stages import it.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence

import numpy as np

#: Below this |w| of a unit quaternion the sign ``matrix_to_quat`` picks depends on rounding
#: (q and -q are the same rotation): ``quat_and_matrix_1`` leaves the quaternion to it.
SIGN_UNDECIDED_W = 1e-9


def quat_and_matrix_1(w: float, x: float, y: float,
                      z: float) -> tuple[list[float] | None, list[float]]:
    """One quaternion -> (the unit quaternion with w >= 0 as 4 floats, its matrix as 9 floats).

    The matrix is ``quat_to_matrix``'s (the same expressions, row-major); the quaternion is what
    ``matrix_to_quat`` of that matrix gives (to about 1 ulp: the same rotation, the same sign
    rule), without the round trip through the matrix; None for |w| < SIGN_UNDECIDED_W."""
    n = math.sqrt(w * w + (x * x + y * y + z * z))
    if n < 1e-12:
        n = 1e-12
    w, x, y, z = w / n, x / n, y / n, z / n
    m = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    if w >= SIGN_UNDECIDED_W:
        return [w, x, y, z], m
    return ([-w, -x, -y, -z] if w <= -SIGN_UNDECIDED_W else None), m


def matrix_to_quat_1(m: Sequence[float]) -> list[float]:
    """One row-major 3x3 (9 floats) -> (w, x, y, z), w >= 0 (as ``matrix_to_quat``: Shepperd's
    largest denominator, so it stays accurate near pi)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    tr = m00 + m11 + m22
    eps = 1e-12
    if tr >= m00 and tr >= m11 and tr >= m22:
        s = math.sqrt(max(1.0 + tr, 0.0)) * 2
        d = max(s, eps)
        q = [0.25 * s, (m21 - m12) / d, (m02 - m20) / d, (m10 - m01) / d]
    elif m00 >= m11 and m00 >= m22:
        s = math.sqrt(max(1.0 + m00 - m11 - m22, 0.0)) * 2
        d = max(s, eps)
        q = [(m21 - m12) / d, 0.25 * s, (m01 + m10) / d, (m02 + m20) / d]
    elif m11 >= m22:
        s = math.sqrt(max(1.0 - m00 + m11 - m22, 0.0)) * 2
        d = max(s, eps)
        q = [(m02 - m20) / d, (m01 + m10) / d, 0.25 * s, (m12 + m21) / d]
    else:
        s = math.sqrt(max(1.0 - m00 - m11 + m22, 0.0)) * 2
        d = max(s, eps)
        q = [(m10 - m01) / d, (m02 + m20) / d, (m12 + m21) / d, 0.25 * s]
    w, x, y, z = q
    n = max(math.sqrt(w * w + (x * x + y * y + z * z)), eps)
    if w / n < 0:
        n = -n
    return [w / n, x / n, y / n, z / n]


def parse_pose_1(x, quat_tolerance: float, max_position: float,
                 signs: Sequence[float] | None = None
                 ) -> tuple[list[float], list[float], list[float] | None] | None:
    """The common case of ``parse_poses`` for one pose: a finite, in-range, near-unit 7-vector
    ``[px, py, pz, qw, qx, qy, qz]`` (float ndarray or list of floats) -> (rotation as 9 floats
    row-major, position as 3 floats, the unit quaternion of ``quat_and_matrix_1`` or None).
    None for anything else: the general function decides (and raises with its message), so
    this kernel never has to explain an error.

    The norm test uses half of ``quat_tolerance``, so a quaternion near the limit goes to the
    general function, which draws the line exactly. ``signs`` (6 floats: ``det(B) diag(B)``
    for the quaternion's vector part, then ``diag(B)`` for the position) applies a diagonal
    convention ``B`` on the way: the rotation is then ``B R B`` and the position ``B p``, bit
    for bit (negation commutes with every rounding), with no matrix maths."""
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
        return None  # non-finite (or overflowing): a tracking loss, the general path says so
    if abs(math.sqrt(w * w + (qx * qx + qy * qy + qz * qz)) - 1.0) > quat_tolerance * 0.5:
        return None
    if max(abs(px), abs(py), abs(pz)) > max_position:
        return None
    if signs is not None:
        s1, s2, s3, d0, d1, d2 = signs
        qx, qy, qz, px, py, pz = qx * s1, qy * s2, qz * s3, px * d0, py * d1, pz * d2
    quat, rot = quat_and_matrix_1(w, qx, qy, qz)
    return rot, [px, py, pz], quat


def joint_poses_1(rot: np.ndarray, pos: np.ndarray,
                  axis_signs: tuple[np.ndarray, np.ndarray] | None,
                  offsets: tuple[np.ndarray, np.ndarray] | None):
    """Device poses of one frame (3, 3, 3) / (3, 3) -> bpg joint poses. The convention's
    ``B R B`` and ``p B`` are exact sign flips for a diagonal +-1 basis ``B``: ``axis_signs`` =
    (the outer product of its diagonal (3, 3), the diagonal (3,)), None for the identity (or
    a convention already applied). Then the device->joint offsets ``(R_off (3, 3, 3),
    t_off (3, 3, 1))``, None for the identity calibration."""
    if axis_signs is not None:
        rot, pos = rot * axis_signs[0], pos * axis_signs[1]
    if offsets is None:
        return rot, pos
    r_off, t_off = offsets
    return rot @ r_off, pos + (rot @ t_off)[..., 0]


def joint_quats_1(quats: list[float], offsets: list[float]) -> list[float] | None:
    """The joint quaternions of ``joint_poses_1``'s calibration straight from the (bpg-frame)
    device quaternions (12 floats, unit, w >= 0): a Hamilton product by each offset's
    quaternion (``offsets``, 12 floats; as ``rotations.quat_multiply``), renormalised with
    w >= 0. Equal to ``matrix_to_quat`` of the joint rotations to about 1 ulp; None where a
    product's |w| < SIGN_UNDECIDED_W (the sign is then the round trip's to choose)."""
    out: list[float] = []
    for i in (0, 4, 8):
        aw, ax, ay, az = quats[i:i + 4]
        bw, bx, by, bz = offsets[i:i + 4]
        w = aw * bw - ax * bx - ay * by - az * bz
        x = aw * bx + ax * bw + ay * bz - az * by
        y = aw * by - ax * bz + ay * bw + az * bx
        z = aw * bz + ax * by - ay * bx + az * bw
        n = math.sqrt(w * w + (x * x + y * y + z * z))
        if abs(w) < SIGN_UNDECIDED_W * n:
            return None
        if w < 0:
            n = -n
        out += [w / n, x / n, y / n, z / n]
    return out


def ticks_before_1(t: float, t0: float, fps: float) -> int:
    """Number of model ticks ``t0 + k / fps`` strictly before ``t`` (as ``ticks_before``,
    the same expressions: the rounding of ``(t - t0) * fps`` is corrected both ways)."""
    k = max(math.ceil((t - t0) * fps), 0)
    if k > 0 and t0 + (k - 1) / fps >= t:
        k -= 1
    return k + 1 if t0 + k / fps < t else k


def interpolate_poses_1(times: Sequence[float], quats: Sequence[Sequence[float]],
                        positions: Sequence[Sequence[float]],
                        query: float) -> tuple[list[float], list[float]]:
    """The three sensors' pose at time ``query`` from a short history (as
    ``interpolate_poses``: lerp positions, slerp rotations, hold the end values outside it).

    ``times`` increasing; ``quats[i]`` the three quaternions of frame i as 12 floats,
    ``positions[i]`` the three positions as 9 floats. Returns (12 floats, 9 floats)."""
    n = len(times)
    if n == 1:
        return quats[0], positions[0]
    i1 = min(max(bisect_right(times, query), 1), n - 1)
    i0 = i1 - 1
    w = min(max((query - times[i0]) / (times[i1] - times[i0]), 0.0), 1.0)
    qa, qb = quats[i0], quats[i1]
    wa = 1 - w
    pos = [a * wa + b * w for a, b in zip(positions[i0], positions[i1], strict=True)]
    quat: list[float] = []
    for j in (0, 4, 8):  # quat_slerp of each sensor, written out (a call each costs more)
        a0, a1, a2, a3 = qa[j:j + 4]
        b0, b1, b2, b3 = qb[j:j + 4]
        dot = a0 * b0 + (a1 * b1 + a2 * b2 + a3 * b3)
        if dot < 0:
            b0, b1, b2, b3 = -b0, -b1, -b2, -b3
        if w == 0.0 or w == 1.0:  # the weights are exactly (1, 0) / (0, 1): no trigonometry
            q0, q1, q2, q3 = (a0, a1, a2, a3) if w == 0.0 else (b0, b1, b2, b3)
        else:
            dot = min(abs(dot), 1.0)
            theta = math.acos(dot)
            sin_t = math.sin(theta)
            if sin_t < 1e-6:
                ka, kb = wa, w
            else:
                ka, kb = math.sin(wa * theta) / sin_t, math.sin(w * theta) / sin_t
            q0, q1, q2, q3 = (ka * a0 + kb * b0, ka * a1 + kb * b1, ka * a2 + kb * b2,
                              ka * a3 + kb * b3)
        n = math.sqrt(q0 * q0 + (q1 * q1 + q2 * q2 + q3 * q3))
        quat += [q0 / n, q1 / n, q2 / n, q3 / n]
    return quat, pos
