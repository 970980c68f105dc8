"""Skeleton tables, forward kinematics, features and the window builder."""

import numpy as np
import pytest
from bpg.runtime import features as F
from bpg.runtime import skeleton as S
from bpg.runtime.io.motion import Motion, MotionFormatError
from bpg.runtime.kinematics import forward_kinematics, offsets_from_rest_positions, rest_positions
from bpg.runtime.rotations import axis_angle_to_matrix, axis_angle_to_quat, matrix_to_6d


def test_skeleton_tables():
    assert len(S.JOINT_NAMES) == len(S.PARENTS) == S.NUM_JOINTS == 22
    assert all(S.PARENTS[j] < j for j in range(1, 22))
    assert sorted(S.TRUNK_JOINTS + S.LIMB_JOINTS) == list(range(22))
    assert S.SENSOR_JOINTS == (15, 20, 21)
    for (rp, rc), (lp, lc) in S.SYMMETRIC_BONES:
        assert S.PARENTS[rc] == rp and S.PARENTS[lc] == lp
        assert S.JOINT_NAMES[rc].startswith("right") and S.JOINT_NAMES[lc].startswith("left")
    a = S.adjacency()
    assert (a == a.T).all() and a.sum() == 22 + 2 * 21


def _random_pose(t, rng):
    local = axis_angle_to_matrix(rng.normal(size=(t, 22, 3)) * 0.4)
    offsets = rng.normal(size=(22, 3)) * 0.1
    offsets[0] = 0
    trans = rng.normal(size=(t, 3))
    return local, offsets, trans


def test_mirror_permutation_and_reflection():
    """MIRROR_JOINTS swaps left/right names, respects the tree, is an involution; the mirrored
    pose (M R_perm M, M o_perm) has FK positions = the reflected positions, permuted."""
    perm = S.MIRROR_JOINTS
    assert sorted(perm) == list(range(22))
    for j, m in enumerate(perm):
        assert perm[m] == j
        swapped = S.JOINT_NAMES[j].replace("left", "@").replace("right", "left").replace(
            "@", "right")
        assert S.JOINT_NAMES[m] == swapped
        if j:
            assert S.PARENTS[m] == perm[S.PARENTS[j]]
    assert [perm[j] for j in S.SENSOR_JOINTS] == [15, 21, 20]
    rng = np.random.default_rng(3)
    local, offsets, trans = _random_pose(5, rng)
    g, pos = forward_kinematics(local, offsets, trans)
    m = np.diag(S.MIRROR_REFLECTION)
    idx = list(perm)
    g2, pos2 = forward_kinematics(m @ local[:, idx] @ m, offsets[idx] @ m, trans @ m)
    np.testing.assert_allclose(pos2, pos[:, idx] @ m, atol=1e-12)
    np.testing.assert_allclose(g2, m @ g[:, idx] @ m, atol=1e-12)


def test_fk_of_some_joints_equals_the_full_fk():
    from bpg.runtime.kinematics import ancestors_closure, forward_kinematics_joints

    rng = np.random.default_rng(4)
    local, offsets, trans = _random_pose(6, rng)
    g, pos = forward_kinematics(local, offsets, trans)
    joints = (21, 15, 20)
    assert ancestors_closure(joints) == (0, 3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21)
    garbage = local.copy()
    garbage[:, [1, 2, 4, 5, 7, 8, 10, 11]] = np.nan  # joints off the chains are never read
    g2, p2 = forward_kinematics_joints(garbage, offsets, joints, trans)
    np.testing.assert_allclose(g2, g[:, list(joints)], atol=1e-12)
    np.testing.assert_allclose(p2, pos[:, list(joints)], atol=1e-12)


def test_fk_matches_naive_chain():
    rng = np.random.default_rng(0)
    local, offsets, trans = _random_pose(5, rng)
    g, p = forward_kinematics(local, offsets, trans)
    # naive: walk from each joint up to the root
    for t in range(5):
        for j in range(22):
            chain = []
            k = j
            while k != -1:
                chain.append(k)
                k = S.PARENTS[k]
            chain = chain[::-1]
            rot = np.eye(3)
            pos = trans[t] + offsets[0]
            for a, b in zip(chain[:-1], chain[1:], strict=True):
                rot = rot @ local[t, a]
                pos = pos + rot @ offsets[b]
            rot = rot @ local[t, j]
            np.testing.assert_allclose(p[t, j], pos, atol=1e-12)
            np.testing.assert_allclose(g[t, j], rot, atol=1e-12)


def test_rest_positions_inverse():
    rng = np.random.default_rng(1)
    off = rng.normal(size=(22, 3))
    np.testing.assert_allclose(offsets_from_rest_positions(rest_positions(off)), off, atol=1e-12)
    _, p = forward_kinematics(np.broadcast_to(np.eye(3), (22, 3, 3)), off)
    np.testing.assert_allclose(p, rest_positions(off), atol=1e-12)


def test_features_layout_and_values():
    rng = np.random.default_rng(2)
    rot = axis_angle_to_matrix(rng.normal(size=(6, 3, 3)))
    pos = rng.normal(size=(6, 3, 3))
    f = F.sequence_features(rot, pos)
    assert f.shape == (6, 54) and len(F.FEATURE_LAYOUT) == 54
    for s in range(3):
        b = 18 * s
        np.testing.assert_allclose(f[3, b:b + 6], matrix_to_6d(rot[3, s]))
        np.testing.assert_allclose(f[3, b + 6:b + 12], matrix_to_6d(rot[2, s].T @ rot[3, s]))
        np.testing.assert_allclose(f[3, b + 12:b + 15], pos[3, s])
        np.testing.assert_allclose(f[3, b + 15:b + 18], pos[3, s] - pos[2, s])
    # frame 0: zero velocity, identity rotation velocity
    np.testing.assert_allclose(f[0, 15:18], 0)
    np.testing.assert_allclose(f[0, 6:12], [1, 0, 0, 0, 1, 0], atol=1e-12)
    assert F.FEATURE_LAYOUT[18 * 1 + 12] == "left_hand.pos0"


def test_window_padding_and_canonicalization():
    rng = np.random.default_rng(3)
    feats = rng.normal(size=(10, 54))
    idx = F.window_indices(10, 4)
    assert idx[0].tolist() == [0, 0, 0, 0] and idx[5].tolist() == [2, 3, 4, 5]
    win = F.sequence_windows(feats, 4)
    assert win.shape == (10, 4, 54)
    # last frame's head x, z are zero after canonicalisation; y (height) is kept
    np.testing.assert_allclose(win[:, -1, 12], 0, atol=1e-12)
    np.testing.assert_allclose(win[:, -1, 14], 0, atol=1e-12)
    np.testing.assert_allclose(win[:, -1, 13], feats[:, 13])
    # invariance: moving the whole scene horizontally does not change the window
    shifted = feats.copy()
    for s in range(3):
        shifted[:, 18 * s + 12] += 5.0
        shifted[:, 18 * s + 14] -= 3.0
    np.testing.assert_allclose(F.sequence_windows(shifted, 4), win, atol=1e-9)


def test_motion_round_trip(tmp_path):
    rng = np.random.default_rng(5)
    q = axis_angle_to_quat(rng.normal(size=(7, 22, 3)) * 0.3)
    m = Motion(q, rng.normal(size=(7, 3)), rng.normal(size=(22, 3)) * 0.1, fps=30.0,
               source="synthetic", licence="none", name="x")
    path = m.save(tmp_path / "a" / "x.npz")
    back = Motion.load(path)
    np.testing.assert_array_equal(back.local_quat, m.local_quat)
    assert back.fps == 30.0 and back.source == "synthetic"
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(MotionFormatError):
        Motion.load(tmp_path / "bad.npz")
    with pytest.raises(MotionFormatError):
        Motion.load(tmp_path / "missing.npz")
    with pytest.raises(MotionFormatError):
        Motion(q[:, :21], np.zeros((7, 3)), np.zeros((22, 3)), fps=30.0)
    bad = q.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(MotionFormatError):
        Motion(bad, np.zeros((7, 3)), np.zeros((22, 3)), fps=30.0)


def test_motion_load_corrupt_zip_members(tmp_path):
    rng = np.random.default_rng(6)
    q = axis_angle_to_quat(rng.normal(size=(4, 22, 3)) * 0.3)
    data = bytearray(Motion(q, np.zeros((4, 3)), np.zeros((22, 3)), fps=30.0).to_bytes())
    for i in range(60, len(data) - 200, 97):  # flip bytes inside the compressed members
        data[i] ^= 0xFF
    (tmp_path / "flipped.npz").write_bytes(bytes(data))
    with pytest.raises(MotionFormatError):
        Motion.load(tmp_path / "flipped.npz")
