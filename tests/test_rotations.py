"""Rotation conversions: round trips, both dtypes, near identity and near pi."""

import numpy as np
import pytest
from bpg.runtime import rotations as R


def _random_aa(n, rng, scale=1.5):
    return rng.normal(size=(n, 3)) * scale


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-10), (np.float32, 2e-5)])
def test_round_trips(dtype, tol):
    rng = np.random.default_rng(0)
    aa = _random_aa(500, rng).astype(dtype)
    m = R.axis_angle_to_matrix(aa)
    assert m.dtype == dtype
    assert R.orthonormality_error(m).max() < tol
    q = R.matrix_to_quat(m)
    assert q.dtype == dtype and (q[..., 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1, atol=tol)
    np.testing.assert_allclose(R.quat_to_matrix(q), m, atol=tol)
    np.testing.assert_allclose(R.quat_to_matrix(R.axis_angle_to_quat(aa)), m, atol=tol)
    np.testing.assert_allclose(R.axis_angle_to_matrix(R.matrix_to_axis_angle(m)), m, atol=tol)
    np.testing.assert_allclose(R.sixd_to_matrix(R.matrix_to_6d(m)), m, atol=tol)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, np.pi - 1e-6, np.pi])
def test_edge_angles(angle):
    rng = np.random.default_rng(1)
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    aa = axis * angle
    m = R.axis_angle_to_matrix(aa)
    back = R.axis_angle_to_matrix(R.matrix_to_axis_angle(m))
    np.testing.assert_allclose(back, m, atol=1e-9)
    ang = R.geodesic_angle(np.eye(3), m)
    np.testing.assert_allclose(ang, angle, atol=1e-7)
    assert np.isfinite(R.matrix_to_quat(m)).all()


def test_6d_is_first_two_columns_and_gram_schmidt():
    rng = np.random.default_rng(2)
    m = R.axis_angle_to_matrix(_random_aa(10, rng))
    d6 = R.matrix_to_6d(m)
    np.testing.assert_allclose(d6[:, :3], m[:, :, 0])
    np.testing.assert_allclose(d6[:, 3:], m[:, :, 1])
    noisy = d6 + rng.normal(size=d6.shape) * 0.05
    out = R.sixd_to_matrix(noisy)
    assert R.orthonormality_error(out).max() < 1e-12
    # first column keeps the direction of the first vector
    a1 = noisy[:, :3] / np.linalg.norm(noisy[:, :3], axis=-1, keepdims=True)
    np.testing.assert_allclose(out[:, :, 0], a1, atol=1e-12)
    degenerate = R.sixd_to_matrix(np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 2, 0, 0.0]]))
    assert np.isfinite(degenerate).all()
    assert R.orthonormality_error(degenerate).max() < 1e-12


def test_quat_multiply_matches_matrix_product():
    rng = np.random.default_rng(3)
    a, b = R.axis_angle_to_quat(_random_aa(20, rng)), R.axis_angle_to_quat(_random_aa(20, rng))
    np.testing.assert_allclose(
        R.quat_to_matrix(R.quat_multiply(a, b)), R.quat_to_matrix(a) @ R.quat_to_matrix(b),
        atol=1e-12,
    )


def test_slerp_midpoint_and_short_arc():
    a = R.axis_angle_to_quat(np.array([0.0, 0.0, 0.0]))
    b = R.axis_angle_to_quat(np.array([0.0, 1.0, 0.0]))
    mid = R.quat_slerp(a, b, 0.5)
    np.testing.assert_allclose(R.quat_to_axis_angle(mid), [0, 0.5, 0], atol=1e-12)
    mid_neg = R.quat_slerp(a, -b, 0.5)  # same rotation, other sign: short arc
    np.testing.assert_allclose(R.quat_to_matrix(mid_neg), R.quat_to_matrix(mid), atol=1e-12)


def test_euler_zxy_order():
    z, x, y = 30.0, -20.0, 45.0
    m = R.euler_to_matrix(np.array([z, x, y]), "ZXY")
    rz = R.axis_angle_to_matrix(np.array([0, 0, np.deg2rad(z)]))
    rx = R.axis_angle_to_matrix(np.array([np.deg2rad(x), 0, 0]))
    ry = R.axis_angle_to_matrix(np.array([0, np.deg2rad(y), 0]))
    np.testing.assert_allclose(m, rz @ rx @ ry, atol=1e-12)


def test_heading_and_yaw():
    m = R.yaw_matrix(np.array(0.7))
    np.testing.assert_allclose(R.heading_angle(m), 0.7, atol=1e-12)
