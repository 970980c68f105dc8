"""runtime/tools/metrics.py on cases computable by hand."""

from __future__ import annotations

import numpy as np
import pytest
from bpg.runtime.kinematics import forward_kinematics
from bpg.runtime.rotations import axis_angle_to_matrix
from bpg.runtime.skeleton import LOWER_JOINTS
from bpg.runtime.tools import metrics as M


def _rest(t: int = 5):
    local = np.broadcast_to(np.eye(3), (t, 22, 3, 3)).copy()
    rng = np.random.default_rng(0)
    off = rng.normal(size=(22, 3)) * 0.1
    off[0] = 0
    _, pos = forward_kinematics(local, off, np.zeros((t, 3)))
    return local, off, pos


def test_identical_is_zero():
    local, _, pos = _rest()
    m = M.sequence_metrics(local, local, pos, pos, 30.0)
    for k in ("mpjre_geodesic", "mpjre_axis_angle", "mpjpe", "mpjve", "hand_pe", "lower_pe",
              "root_pe", "upper_pe", *M.LOWER_JOINT_KEYS):
        assert m[k] == pytest.approx(0.0, abs=1e-9), k
    assert m["jitter"] == m["jitter_gt"] == pytest.approx(0.0, abs=1e-9)
    assert m["frames"] == 5


def test_translation_of_one_centimetre():
    local, _, pos = _rest()
    m = M.sequence_metrics(local, local, pos + [0.01, 0, 0], pos, 30.0)
    for k in ("mpjpe", "hand_pe", "lower_pe", "upper_pe", "root_pe", "pe_left_knee"):
        assert m[k] == pytest.approx(1.0), k
    assert m["mpjve"] == pytest.approx(0.0, abs=1e-9)


def test_one_joint_error_only_in_its_sets():
    local, _, pos = _rest()
    pred = pos.copy()
    pred[:, 20] += [0, 0.02, 0]  # left wrist 2 cm off
    m = M.sequence_metrics(local, local, pred, pos, 30.0)
    assert m["hand_pe"] == pytest.approx(1.0)  # (2 + 0) / 2
    assert m["mpjpe"] == pytest.approx(2.0 / 22)
    assert m["upper_pe"] == pytest.approx(2.0 / 14)
    assert m["lower_pe"] == pytest.approx(0.0) and m["root_pe"] == pytest.approx(0.0)
    assert len(LOWER_JOINTS) == 8 and len(M.LOWER_JOINT_KEYS) == 8


def test_rotation_metrics_and_the_axis_angle_variant():
    local, _, pos = _rest(2)
    pred = local.copy()
    pred[:, 4] = axis_angle_to_matrix(np.array([np.pi / 2, 0, 0]))
    m = M.sequence_metrics(pred, local, pos, pos, 30.0)
    assert m["mpjre_geodesic"] == pytest.approx(90.0 / 21)
    assert m["mpjre_axis_angle"] == pytest.approx(90.0 / 63)
    # the root is excluded from MPJRE
    pred = local.copy()
    pred[:, 0] = axis_angle_to_matrix(np.array([0, 1.0, 0]))
    assert M.sequence_metrics(pred, local, pos, pos, 30.0)["mpjre_geodesic"] == pytest.approx(0)


def test_axis_angle_difference_is_wrapped():
    local, _, pos = _rest(1)
    pred, gt = local.copy(), local.copy()
    a = np.radians(179.0)
    pred[:, 1] = axis_angle_to_matrix(np.array([a, 0, 0]))
    gt[:, 1] = axis_angle_to_matrix(np.array([-a, 0, 0]))
    m = M.sequence_metrics(pred, gt, pos, pos, 30.0)
    assert m["mpjre_geodesic"] == pytest.approx(2.0 / 21, abs=1e-6)
    assert m["mpjre_axis_angle"] == pytest.approx(2.0 / 63, abs=1e-6)  # 358 deg wraps to 2
    np.testing.assert_allclose(M.wrap_angle(np.array([3 * np.pi / 2, -3 * np.pi / 2])),
                               [-np.pi / 2, np.pi / 2])


def test_velocity_and_jitter():
    t, fps = 8, 30.0
    local, _, pos = _rest(t)
    k = np.arange(t)[:, None, None]
    moving = pos + np.array([0.001, 0, 0]) * k  # 1 mm per frame
    m = M.sequence_metrics(local, local, moving, pos, fps)
    assert m["mpjve"] == pytest.approx(0.1 * fps)  # 0.1 cm/frame * 30
    assert m["jitter"] == pytest.approx(0.0, abs=1e-9)  # linear motion has no jerk
    c = 1e-4
    cubic = pos + np.array([0, c, 0]) * k**3  # third difference of k^3 is 6
    m = M.sequence_metrics(local, local, cubic, pos, fps)
    assert m["jitter"] == pytest.approx(6 * c * fps**3 / 100)
    assert m["jitter_gt"] == pytest.approx(0.0, abs=1e-9)
    short = M.sequence_metrics(local[:1], local[:1], pos[:1], pos[:1], fps)
    assert np.isnan(short["mpjve"]) and np.isnan(short["jitter"])


def test_head_pinning_recovers_the_translation():
    rng = np.random.default_rng(2)
    t = 4
    local = axis_angle_to_matrix(rng.normal(size=(t, 22, 3)) * 0.3)
    off = rng.normal(size=(22, 3)) * 0.1
    trans = rng.normal(size=(t, 3))
    _, pos = forward_kinematics(local, off, trans)
    got, tr = M.head_pinned(local, off, pos[:, 15])
    np.testing.assert_allclose(got, pos, atol=1e-12)
    np.testing.assert_allclose(tr, trans, atol=1e-12)


def test_aggregate_is_per_sequence_then_over_sequences():
    a = {"mpjpe": 1.0, "jitter": float("nan"), "frames": 100}
    b = {"mpjpe": 3.0, "jitter": 2.0, "frames": 10}
    agg = M.aggregate([a, b])
    assert agg["mpjpe"] == 2.0 and agg["jitter"] == 2.0
    assert agg["sequences"] == 2 and agg["frames"] == 110
    with pytest.raises(ValueError):
        M.aggregate([])
    assert "| mpjpe | 2.000 | cm |" in M.format_table(agg)


def test_frame_mean_equals_the_mean_over_all_frames():
    """aggregate_frames of per-sequence means = the metric over the concatenated frames."""
    rng = np.random.default_rng(5)
    per_seq, errs, vel = [], [], []
    for t in (5, 40, 9):
        local = axis_angle_to_matrix(rng.normal(size=(t, 22, 3)) * 0.2)
        gt = rng.normal(size=(t, 22, 3))
        pred = gt + rng.normal(size=(t, 22, 3)) * 0.01
        per_seq.append(M.sequence_metrics(local, local, pred, gt, 30.0))
        errs.append(np.linalg.norm(pred - gt, axis=-1).mean(-1))
        vel.append(np.linalg.norm(np.diff(pred - gt, axis=0) * 30.0, axis=-1).mean(-1))
    fm = M.aggregate_frames(per_seq)
    assert fm["mpjpe"] == pytest.approx(np.concatenate(errs).mean() * 100, rel=1e-12)
    assert fm["mpjve"] == pytest.approx(np.concatenate(vel).mean() * 100, rel=1e-12)
    assert fm["frames"] == 54 and fm["sequences"] == 3
    assert fm["mpjpe"] != pytest.approx(M.aggregate(per_seq)["mpjpe"], rel=1e-6)
    with pytest.raises(ValueError):
        M.aggregate_frames([])


def test_shape_errors():
    local, _, pos = _rest()
    with pytest.raises(ValueError):
        M.sequence_metrics(local, local, pos[:, :21], pos[:, :21], 30.0)
