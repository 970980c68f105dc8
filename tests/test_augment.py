"""Motion augmentations: sensors and targets stay one motion (FK), identities, determinism."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from bpg.models import augment as A
from bpg.models import dataset as D
from bpg.runtime.io.motion import Motion
from bpg.runtime.kinematics import forward_kinematics
from bpg.runtime.rotations import matrix_to_6d, matrix_to_quat, sixd_to_matrix
from bpg.runtime.skeleton import BONES, SENSOR_JOINTS

sys.path.insert(0, str(Path(__file__).parent))
from _train_synth import synthetic_motion  # noqa: E402

ALL = "yaw,mirror,proportions,mounting,speed"


@pytest.fixture(scope="module")
def motions():
    return [synthetic_motion(n, 10 + i, name=f"s{i}") for i, n in enumerate((70, 23, 95))]


@pytest.fixture(scope="module")
def ds(motions):
    return D.WindowDataset([D.SequenceData.from_motion(m) for m in motions])


def _idx(ds):
    # stream starts, early frames (padding), and late frames of every sequence
    return np.concatenate([ds.starts + t for t in (0, 1, 5, 22)]
                          + [ds.starts + ds.lengths - 1])


def test_identity_draw_equals_the_precomputed_path(ds):
    """Speed 1, no mirror, scale 1, no mounting: the FK path is the yaw/plain path."""
    idx = _idx(ds)
    for yaw in (None, np.linspace(-3, 3, len(idx))):
        ref = ds.batch(idx, yaw)
        got = ds.batch(idx, yaw, A.Draw.identity(len(idx)))
        for k in ("x", "rot6d", "pos", "offsets", "head_pos"):
            np.testing.assert_allclose(got[k], ref[k], atol=2e-5, err_msg=k)


def _fk_of_targets(b):
    """Global rotations and root-relative positions of the batch's targets (numpy FK)."""
    return forward_kinematics(sixd_to_matrix(b["rot6d"].astype(np.float64)),
                              b["offsets"].astype(np.float64))


@pytest.mark.parametrize("names", ["mirror", "proportions", "speed", "hold", "still",
                                   "yaw,mirror,proportions,speed,hold,still"])
def test_sensors_agree_with_the_targets(ds, names):
    """The last window frame's sensor features are the targets' FK at head and wrists."""
    idx = _idx(ds)
    d = A.draw(names, 7, 0, 3, 0, len(idx), ds.window)
    yaw = np.random.default_rng(0).uniform(-3, 3, len(idx)) if "yaw" in names else None
    b = ds.batch(idx, yaw, d)
    g, pos = _fk_of_targets(b)
    np.testing.assert_allclose(b["pos"], pos, atol=2e-5)
    last = b["x"][:, -1].reshape(len(idx), 3, 18)
    for s, j in enumerate(SENSOR_JOINTS):
        np.testing.assert_allclose(last[:, s, :3], g[:, j, :, 0], atol=2e-5)
        np.testing.assert_allclose(last[:, s, 3:6], g[:, j, :, 1], atol=2e-5)
        # relative to the head (the window is canonicalised by the head's x, z)
        np.testing.assert_allclose(last[:, s, 12:15] - last[:, 0, 12:15],
                                   pos[:, j] - pos[:, 15], atol=2e-5)


def test_mounting_is_a_fixed_offset_in_the_joint_frame(ds):
    idx = _idx(ds)
    d = A.draw("mounting", 1, 2, 3, 0, len(idx), ds.window)
    d.noise_rot[:] = 0
    d.noise_pos[:] = 0
    mw = A.motion_window(ds, idx, None, d)
    g, pos = forward_kinematics(mw["local"].astype(np.float64), mw["offsets"][:, None],
                                mw["root"])
    for s, j in enumerate(SENSOR_JOINTS):
        rel_rot = np.swapaxes(g[:, :, j], -1, -2) @ mw["sensor_rot"][:, :, s]
        np.testing.assert_allclose(rel_rot, np.broadcast_to(d.mount_rot[:, None, s],
                                                            rel_rot.shape), atol=1e-5)
        rel_pos = (np.swapaxes(g[:, :, j], -1, -2) @ (mw["sensor_pos"][:, :, s]
                                                       - pos[:, :, j])[..., None])[..., 0]
        np.testing.assert_allclose(rel_pos, np.broadcast_to(d.mount_pos[:, None, s],
                                                            rel_pos.shape), atol=1e-5)
    ang = np.degrees(np.arccos(np.clip((np.trace(d.mount_rot, axis1=-2, axis2=-1) - 1) / 2,
                                       -1, 1)))
    assert ang.max() <= 5.0 + 1e-6 and np.abs(d.mount_pos).max() <= 0.03
    # the targets are the true joints, untouched by the mounting
    ref = ds.batch(idx)
    b = ds.batch(idx, None, A.draw("mounting", 1, 2, 3, 0, len(idx), ds.window))
    np.testing.assert_allclose(b["pos"], ref["pos"], atol=2e-5)
    assert np.abs(b["x"] - ref["x"]).max() > 1e-3


def test_mirror_twice_is_identity_and_equals_the_mirrored_recording(motions, ds):
    rng = np.random.default_rng(1)
    local = sixd_to_matrix(ds.target_rot6d[:50].astype(np.float64))
    root, off = rng.normal(size=(50, 3)), rng.normal(size=(50, 22, 3))
    twice = A.mirror_motion(*A.mirror_motion(local, root, off))
    for a, b in zip(twice, (local, root, off), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    # the batch code mirrors in 6D: the same as M R M on the matrices
    once = A.mirror_motion(local, root, off)[0]
    np.testing.assert_allclose(sixd_to_matrix(matrix_to_6d(local)[:, A.MIRROR_JOINTS]
                                              * A._MIRROR_6D), once, atol=1e-12)
    # the mirror path on the recording = the plain path on the mirror-image recording
    mirrored = []
    for m in motions:
        lm, rm, om = A.mirror_motion(m.local_matrices(), m.root_trans, m.offsets)
        mirrored.append(Motion(local_quat=matrix_to_quat(lm), root_trans=rm, offsets=om,
                               fps=m.fps, source="mirror", licence="test", name=m.name))
    ds_m = D.WindowDataset([D.SequenceData.from_motion(m) for m in mirrored])
    idx = _idx(ds)
    d = A.Draw.identity(len(idx))
    d.mirror[:] = True
    got, ref = ds.batch(idx, None, d), ds_m.batch(idx)
    for k in ("x", "rot6d", "pos", "offsets"):
        np.testing.assert_allclose(got[k], ref[k], atol=5e-5, err_msg=k)
    # left and right controllers trade places
    plain = ds.batch(idx)
    np.testing.assert_allclose(got["x"][:, -1, 12 + 18], -plain["x"][:, -1, 12 + 36],
                               atol=5e-5)


def test_speed_two_equals_every_second_frame(motions, ds):
    """At speed 2 the window is the recording's every second frame, exactly."""
    m = motions[2]
    t0 = 81
    sub = Motion(local_quat=m.local_quat[t0 % 2 :: 2], root_trans=m.root_trans[t0 % 2 :: 2],
                 offsets=m.offsets, fps=m.fps, source="sub", licence="test", name="sub")
    ref = D.WindowDataset([D.SequenceData.from_motion(sub)]).batch(np.array([t0 // 2]))
    d = A.Draw.identity(1)
    d.speed[:] = 2.0
    got = ds.batch(np.array([ds.starts[2] + t0]), None, d)
    for k in ("x", "rot6d", "pos"):
        np.testing.assert_allclose(got[k], ref[k], atol=5e-5, err_msg=k)
    # and at a fractional speed the window still starts at the stream start, padded
    d.speed[:] = 1.25
    early = ds.batch(np.array([ds.starts[2] + 3]), None, d)["x"][0]
    np.testing.assert_array_equal(early[0], early[-4 + 1 - 1])  # frames before t=0.5 pad
    assert np.abs(early[-1] - early[-2]).max() > 0


def test_hold_repeats_the_target_frame_at_the_window_end(ds):
    """A hold of h: the window's last h positions are the target frame (zero velocity there),
    the ones before are the recording up to it; the targets are the target frame's."""
    idx = _idx(ds)
    plain = ds.batch(idx)
    for h in (2, 7, ds.window + 1):
        d = A.Draw.identity(len(idx))
        d.hold = np.full(len(idx), h)
        got = ds.batch(idx, None, d)
        for k in ("rot6d", "pos", "offsets"):
            np.testing.assert_allclose(got[k], plain[k], atol=2e-5, err_msg=k)
        x = got["x"]  # features of positions 1..W: the last h - 1 are still
        np.testing.assert_allclose(x[:, -(h - 1):], np.broadcast_to(
            x[:, -1:], x[:, -(h - 1):].shape), atol=2e-5)
        last = x[:, -1].reshape(len(idx), 3, 18)  # still: identity rotation velocity (6D)
        np.testing.assert_allclose(last[:, :, 6:12], np.broadcast_to(
            [1.0, 0, 0, 0, 1, 0], last[:, :, 6:12].shape), atol=2e-5)
        np.testing.assert_allclose(last[:, :, 15:18], 0.0, atol=2e-5)  # no linear velocity
        if h <= ds.window:  # before the hold: the recording's frames up to the target
            mw, ref = A.motion_window(ds, idx, None, d), A.motion_window(
                ds, idx, None, A.Draw.identity(len(idx)))
            np.testing.assert_allclose(mw["sensor_pos"][:, : -(h - 1)],
                                       ref["sensor_pos"][:, h - 1:], atol=2e-5)
    d = A.draw("hold", 5, 0, 0, 0, 4000, ds.window)
    held = d.hold[d.hold > 0]
    assert 0.07 < len(held) / 4000 < 0.13 and held.min() >= 2 and held.max() <= ds.window + 1


def test_still_holds_the_whole_window_and_keeps_the_other_draws(ds):
    """``still``: a whole-window hold (W + 1) for ~5 % of the samples, nothing for the rest;
    with ``hold`` on too, the samples that are not still keep their hold draw unchanged."""
    d = A.draw("still", 5, 0, 0, 0, 4000, ds.window)
    assert set(np.unique(d.hold)) == {0, ds.window + 1}
    assert 0.035 < (d.hold > 0).mean() < 0.065
    both = A.draw("hold,still", 5, 0, 0, 0, 4000, ds.window)
    hold = A.draw("hold", 5, 0, 0, 0, 4000, ds.window).hold
    still = d.hold > 0
    np.testing.assert_array_equal(both.hold[~still], hold[~still])
    assert (both.hold[still] == ds.window + 1).all()
    idx = _idx(ds)
    d = A.draw("still", 5, 0, 0, 0, len(idx), ds.window)
    d.hold[:] = ds.window + 1
    x = ds.batch(idx, None, d)["x"]  # every window position the target frame
    np.testing.assert_allclose(x, np.broadcast_to(x[:, -1:], x.shape), atol=2e-5)


def test_proportions_scale_the_bones_as_drawn(ds):
    idx = _idx(ds)
    d = A.draw("proportions", 3, 1, 0, 0, len(idx), ds.window)
    assert d.scale.min() >= 0.85 and d.scale.max() <= 1.25
    b = ds.batch(idx, None, d)
    ref = ds.batch(idx)
    group = {j: 0 for j in A.TRUNK_BONES} | {j: 1 for j in A.ARM_BONES} | {
        j: 2 for j in A.LEG_BONES}
    for _, j in BONES:
        ratio = np.linalg.norm(b["offsets"][:, j], axis=-1) / np.linalg.norm(
            ref["offsets"][:, j], axis=-1)
        np.testing.assert_allclose(ratio, d.scale[:, group[j]], rtol=1e-5)
    mw = A.motion_window(ds, idx, None, d)
    np.testing.assert_allclose(mw["root"][:, -1], ds.root_trans[idx] * d.scale[:, 2:3],
                               rtol=1e-5)


def test_draws_are_a_function_of_the_batch_position():
    a = A.draw(ALL, 0, 1, 256, 0, 8, 40)
    b = A.draw(ALL, 0, 1, 256, 0, 8, 40)
    c = A.draw(ALL, 0, 1, 384, 0, 8, 40)
    np.testing.assert_array_equal(a.speed, b.speed)
    np.testing.assert_array_equal(a.noise_pos, b.noise_pos)
    assert not np.array_equal(a.speed, c.speed)
    only = A.draw("speed", 0, 1, 256, 0, 8, 40)  # switching others off keeps the speeds
    np.testing.assert_array_equal(only.speed, a.speed)
    assert only.mount_rot is None and not only.mirror.any() and (only.scale == 1).all()
    assert A.draw("yaw", 0, 1, 256, 0, 8, 40) is None
    assert 0.8 <= a.speed.min() and a.speed.max() <= 1.25
    assert A.normalise_augment("speed, yaw,mirror") == "yaw,mirror,speed"
    with pytest.raises(ValueError, match="unknown"):
        A.check_augment("yaw,flip")
