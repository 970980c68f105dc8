"""The runtime's per-frame kernels (bpg.runtime.frame_kernels) equal their general (batched)
functions on random input."""

from __future__ import annotations

import numpy as np
import pytest
from bpg.runtime import frame_kernels as K
from bpg.runtime import rotations as R
from bpg.runtime.device_input import MAX_POSITION, QUAT_TOLERANCE, parse_poses
from bpg.runtime.ticks import ticks_before

TOL = dict(rtol=1e-12, atol=1e-12)


def _rotations(rng, n):
    aa = rng.normal(size=(n, 3))
    aa *= rng.uniform(0, np.pi, (n, 1)) / np.linalg.norm(aa, axis=-1, keepdims=True)
    aa[: n // 8] *= 1e-9  # near identity
    aa[n // 8: n // 4] *= np.pi / np.linalg.norm(aa[n // 8: n // 4], axis=-1, keepdims=True)
    return R.axis_angle_to_matrix(aa)  # near pi: every Shepperd branch is taken


def test_quaternion_conversions_one():
    rng = np.random.default_rng(0)
    m = _rotations(rng, 400)
    for mi in m:
        np.testing.assert_allclose(K.matrix_to_quat_1(mi.ravel().tolist()), R.matrix_to_quat(mi),
                                   **TOL)
    q = rng.normal(size=(400, 4)) * rng.uniform(0.5, 2.0, (400, 1))
    q[:20, 0] = 0.0  # w = 0: the sign rule's edge, left to the round trip
    q[20:40, 0] = np.linalg.norm(q[20:40], axis=-1) * 2e-9 * np.sign(q[20:40, 1])
    for i, qi in enumerate(q):
        unit, matrix = K.quat_and_matrix_1(*qi.tolist())
        np.testing.assert_allclose(matrix, R.quat_to_matrix(qi).ravel(), **TOL)
        assert (unit is None) == (i < 20)
        if unit is None:
            continue
        # the quaternion without the matrix round trip is the round trip's result
        np.testing.assert_allclose(unit, R.matrix_to_quat(R.quat_to_matrix(qi)), **TOL)


@pytest.mark.parametrize("t", [0.0, 1.0, 0.3, 1e-9])
def test_slerp_one(t):
    rng = np.random.default_rng(1)
    a = R.matrix_to_quat(_rotations(rng, 200))
    b = R.matrix_to_quat(_rotations(rng, 200))
    b[:20] = a[:20]  # equal
    b[20:40] = -a[20:40]  # same rotation, other sign
    b[40:60] = a[40:60] + 1e-9  # nearly equal
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    a, b = a[:198], b[:198]  # 66 frames of three sensors
    want = R.quat_slerp(a, b, np.full(len(a), t))
    # the slerp inside interpolate_poses_1: a two-frame history, queried at weight t
    got = [K.interpolate_poses_1([0.0, 1.0], [x.tolist(), y.tolist()], [[0.0] * 9] * 2, t)[0]
           for x, y in zip(a.reshape(-1, 12), b.reshape(-1, 12), strict=True)]
    np.testing.assert_allclose(np.reshape(got, (-1, 4)), want, **TOL)


def test_batched_sixd_fast_path():
    rng = np.random.default_rng(2)
    m = _rotations(rng, 1000)
    d6 = R.matrix_to_6d(m) * rng.uniform(0.2, 3, (1000, 1)) + rng.normal(size=(1000, 6)) * 0.3
    np.testing.assert_allclose(R.sixd_to_matrix_n(d6), R.sixd_to_matrix(d6), **TOL)
    out = np.full((1000, 4, 4), 7.0)
    R.sixd_to_matrix_n(d6, out=out)
    np.testing.assert_allclose(out[:, :3, :3], R.sixd_to_matrix(d6), **TOL)
    assert (out[:, 3] == 7).all() and (out[:, :, 3] == 7).all()
    degenerate = d6.copy()
    degenerate[5, 3:] = degenerate[5, :3] * 2
    assert R.sixd_to_matrix_n(degenerate) is None
    degenerate[5] = 0
    assert R.sixd_to_matrix_n(degenerate) is None


def test_ticks_before_one():
    rng = np.random.default_rng(4)
    for fps in (30.0, 60.0, 29.97):
        t0 = float(rng.uniform(-5, 5))
        ts = np.concatenate([t0 + np.arange(200) / fps, t0 + rng.uniform(-1, 10, 500)])
        assert [K.ticks_before_1(float(t), t0, fps) for t in ts] == ticks_before(ts, t0,
                                                                                 fps).tolist()


def _parse_fast(x):
    return K.parse_pose_1(x, QUAT_TOLERANCE, MAX_POSITION)


def test_parse_fast_equals_parse_poses():
    rng = np.random.default_rng(5)
    q = R.matrix_to_quat(_rotations(rng, 300)) * rng.uniform(0.996, 1.004, (300, 1))
    x = np.concatenate([rng.normal(size=(300, 3)) * 2, q], -1)
    for xi in list(x) + [xi.astype(np.float32) for xi in x[:50]] + [xi.tolist() for xi in x[:50]]:
        rot, pos, quat = _parse_fast(xi)
        r, p, ok = parse_poses(xi, "head")
        assert ok[0]
        np.testing.assert_allclose(np.reshape(rot, (3, 3)), r[0], **TOL)
        np.testing.assert_allclose(pos, p[0], **TOL)
        want = R.matrix_to_quat(r[0])
        if quat is None:  # a half turn: the sign is left to matrix_to_quat
            assert abs(want[0]) < 2 * K.SIGN_UNDECIDED_W
        else:
            np.testing.assert_allclose(quat, want, **TOL)
    bad = x[0].copy()
    for k, v in ((0, np.nan), (4, np.inf), (3, 1.5), (1, 2e3)):
        b = bad.copy()
        b[k] = v
        assert _parse_fast(b) is None  # the general path decides
    assert _parse_fast(np.eye(4)) is None and _parse_fast((x[0, :3], x[0, 3:])) is None


def test_interpolate_poses_one():
    from bpg.runtime.resample import interpolate_poses

    rng = np.random.default_rng(6)
    times = np.cumsum(rng.uniform(0.005, 0.02, 7))
    quat = R.matrix_to_quat(_rotations(rng, 21)).reshape(7, 3, 4)
    pos = rng.normal(size=(7, 3, 3))
    queries = np.concatenate([rng.uniform(times[0] - 0.05, times[-1] + 0.05, 200), times])
    want_pos, want_quat = interpolate_poses(times, pos, quat, queries)
    history = (times.tolist(), quat.reshape(7, 12).tolist(), pos.reshape(7, 9).tolist())
    for i, tq in enumerate(queries):
        q, p = K.interpolate_poses_1(*history, float(tq))
        np.testing.assert_allclose(q, want_quat[i].ravel(), **TOL)
        np.testing.assert_allclose(p, want_pos[i].ravel(), **TOL)
    q, p = K.interpolate_poses_1(times[:1].tolist(), history[1][:1], history[2][:1], 5.0)
    assert q == history[1][0] and p == history[2][0]  # one frame: held, as the batched one


@pytest.mark.parametrize("name", ["bpg", "openxr", "unity"])
def test_joint_poses_one(name):
    from bpg.runtime.conventions import Calibration, get_convention

    rng = np.random.default_rng(7)
    conv = get_convention(name)
    rot, pos = _rotations(rng, 3), rng.normal(size=(3, 3))
    d = conv.diagonal()
    signs = None if conv.is_identity else (np.multiply.outer(d, d), d)
    for cal in (Calibration.identity(), Calibration.for_convention("openxr")):
        r_off, t_off = cal.stacked()
        want_rot, want_pos = cal.apply(*conv.to_bpg(rot, pos))
        got_rot, got_pos = K.joint_poses_1(rot, pos, signs, (r_off, t_off[..., None]))
        np.testing.assert_allclose(got_rot, want_rot, **TOL)
        np.testing.assert_allclose(got_pos, want_pos, **TOL)
    got_rot, got_pos = K.joint_poses_1(rot, pos, signs, None)  # identity calibration
    want_rot, want_pos = conv.to_bpg(rot, pos)
    np.testing.assert_allclose(got_rot, want_rot, **TOL)
    np.testing.assert_allclose(got_pos, want_pos, **TOL)


@pytest.mark.parametrize("name", ["bpg", "openxr", "unity"])
def test_convention_in_the_parse_is_bit_exact(name):
    """parse_pose_1 with a convention's signs gives exactly the sign flips of joint_poses_1."""
    from bpg.runtime.conventions import get_convention

    rng = np.random.default_rng(9)
    d = get_convention(name).diagonal()
    signs = (np.prod(d) * d).tolist() + d.tolist()
    q = R.matrix_to_quat(_rotations(rng, 300)) * rng.uniform(0.996, 1.004, (300, 1))
    for xi in np.concatenate([rng.normal(size=(300, 3)), q], -1):
        rot, pos, _ = _parse_fast(xi)
        want_rot, want_pos = K.joint_poses_1(np.reshape(rot, (1, 3, 3)), np.array([pos]),
                                             (np.multiply.outer(d, d), d), None)
        flipped_rot, flipped_pos, _ = K.parse_pose_1(xi, QUAT_TOLERANCE, MAX_POSITION, signs)
        assert np.array_equal(np.reshape(flipped_rot, (1, 3, 3)), want_rot)
        assert np.array_equal([flipped_pos], want_pos)


def test_joint_quats_one():
    """joint_quats_1 is matrix_to_quat of the calibration's rotations."""
    from bpg.runtime.conventions import Calibration

    rng = np.random.default_rng(8)
    cal = Calibration.for_convention("openxr")
    offsets = R.matrix_to_quat(cal.stacked()[0]).ravel().tolist()
    undecided = 0
    for _ in range(200):
        rot = _rotations(rng, 3)
        want = R.matrix_to_quat(cal.apply(rot, np.zeros((3, 3)))[0])
        got = K.joint_quats_1(R.matrix_to_quat(rot).ravel().tolist(), offsets)
        if got is None:  # a half turn: the sign is the round trip's
            assert np.abs(want[:, 0]).min() < 2 * K.SIGN_UNDECIDED_W
            undecided += 1
            continue
        np.testing.assert_allclose(np.reshape(got, (3, 4)), want, **TOL)
    assert undecided < 100
