"""PoseEstimator: loading, step == sequence, resampling, conventions, tracking loss, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from bpg.bench.fixtures import (
    device_poses,
    save_tiny_model,
    synthetic_body,
    tiny_metadata,
    tiny_model,
    tiny_network,
)
from bpg.runtime.conventions import Calibration, get_convention, wxyz_to_xyzw, xyzw_to_wxyz
from bpg.runtime.estimator import (
    InputError,
    ModelLoadError,
    PoseEstimator,
    PoseFlags,
    TimestampError,
    TrackingPolicy,
)
from bpg.runtime.features import sequence_features, sequence_windows
from bpg.runtime.posegraph import body_outputs
from bpg.runtime.rotations import (
    matrix_to_quat,
    orthonormality_error,
    quat_to_matrix,
    yaw_matrix,
)
from bpg.runtime.skeleton import SENSOR_JOINTS

FPS, WIN = 30.0, 8


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return save_tiny_model(tmp_path_factory.mktemp("m") / "tiny.onnx", window=WIN, fps=FPS)


@pytest.fixture(scope="module")
def est(model_path):
    return PoseEstimator(model_path)


def _mat(pose: np.ndarray) -> np.ndarray:
    m = np.zeros(pose.shape[:-1] + (4, 4))
    m[..., :3, :3] = quat_to_matrix(pose[..., 3:])
    m[..., :3, 3] = pose[..., :3]
    m[..., 3, 3] = 1.0
    return m


def _loop(est, ts, h, l, r, valid=None):
    est.reset()
    v = np.ones((len(ts), 3), bool) if valid is None else valid
    return [est.step(t, h[i], l[i], r[i], valid=tuple(v[i])) for i, t in enumerate(ts)]


def _jitter_times(n=240, rate=90.0, seed=0, drop=(40, 41, 42, 43, 44, 130)):
    rng = np.random.default_rng(seed)
    t = 3.0 + np.cumsum(np.full(n, 1 / rate) + rng.uniform(-0.3, 0.3, n) / rate)
    return np.delete(t, list(drop))


# ------------------------------------------------------------------------------ loading

def test_load_and_metadata(est):
    assert est.metadata.window == WIN and est.metadata.fps == FPS
    assert est.rest_offsets.shape == (22, 3)


def test_session_options_threads(model_path):
    e = PoseEstimator(model_path, threads=2, spinning=True)
    assert e.step(0.0, *[p[0] for p in device_poses(np.zeros(1))]).joints.shape == (22, 3)
    with pytest.raises(ValueError, match="threads"):
        PoseEstimator(model_path, threads=0)


def test_load_errors(tmp_path, model_path):
    with pytest.raises(ModelLoadError, match="no such model file"):
        PoseEstimator(tmp_path / "missing.onnx")
    data = model_path.read_bytes()
    (tmp_path / "trunc.onnx").write_bytes(data[: len(data) // 3])
    with pytest.raises(ModelLoadError, match="not a loadable ONNX model"):
        PoseEstimator(tmp_path / "trunc.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x00\x01garbage" * 50)
    with pytest.raises(ModelLoadError):
        PoseEstimator(tmp_path / "junk.onnx")
    onnx.save(tiny_model(WIN, FPS, metadata=False), str(tmp_path / "nometa.onnx"))
    with pytest.raises(ModelLoadError, match="no bpg metadata"):
        PoseEstimator(tmp_path / "nometa.onnx")
    assert issubclass(ModelLoadError, ValueError)


def _tiny_model_with_props(path: Path, props: dict[str, str]) -> Path:
    """The tiny model (window WIN) saved at ``path`` with ``props`` as its metadata."""
    m = tiny_model(WIN, FPS)
    m.ClearField("metadata_props")
    onnx.helper.set_model_props(m, props)
    onnx.save(m, str(path))
    return path


def test_load_metadata_mismatch(tmp_path):
    props = tiny_metadata(WIN, FPS).to_props()
    props["bpg.parents"] = "[" + ", ".join(["0"] * 22) + "]"
    with pytest.raises(ModelLoadError, match="skeleton"):
        PoseEstimator(_tiny_model_with_props(tmp_path / "skel.onnx", props))
    # metadata says window 12, graph takes 8
    win = _tiny_model_with_props(tmp_path / "win.onnx", tiny_metadata(12, FPS).to_props())
    with pytest.raises(ModelLoadError, match="shape"):
        PoseEstimator(win)


# ----------------------------------------------------------------------------- streaming

def test_step_outputs(est):
    ts = np.arange(20) / FPS
    h, l, r = device_poses(ts)
    res = _loop(est, ts, h, l, r)
    for x in res:
        assert x.local_quat.shape == (22, 4) and x.joints.shape == (22, 3)
        assert x.root_trans.shape == (3,)
        assert np.isfinite(x.local_quat).all() and np.isfinite(x.joints).all()
        assert np.allclose(np.linalg.norm(x.local_quat, axis=-1), 1, atol=1e-5)
        assert orthonormality_error(x.local_matrices()).max() < 1e-5
    # head pinning: the output head joint is the measured head
    assert np.abs(np.stack([x.joints[15] for x in res]) - h[:, :3]).max() < 1e-5
    warm = [bool(x.flags & PoseFlags.WARMING_UP) for x in res]
    assert warm == [i < WIN - 1 for i in range(20)]


def test_model_rate_matches_training_windows(est, model_path):
    """At the model's rate the runtime feeds exactly the training-path windows."""
    ts = 7.0 + np.arange(30) / FPS
    h, l, r = device_poses(ts)
    seq = est.estimate_sequence(ts, h, l, r)
    g, p = synthetic_body(ts)
    idx = list(SENSOR_JOINTS)
    win = sequence_windows(sequence_features(g[:, idx], p[:, idx]), WIN).astype(np.float32)
    core = tiny_network(WIN).SerializeToString()  # the network alone, on the numpy windows
    sess = ort.InferenceSession(core, providers=["CPUExecutionProvider"])
    d6 = np.stack([sess.run(None, {"features": w[None]})[0][0] for w in win])
    # the file's body: that 6D decoded and head-pinned (the tiny file has no hand reach)
    q, joints, _ = body_outputs(d6.astype(np.float64), est.rest_offsets, p[:, 15])
    assert np.abs(q - seq.local_quat).max() < 1e-5
    assert np.abs(joints - seq.joints).max() < 1e-5


def test_sequence_equals_step_loop(est):
    ts = _jitter_times()
    h, l, r = device_poses(ts)
    valid = np.ones((len(ts), 3), bool)
    valid[60:120, 1] = False
    valid[150:160, 0] = False
    valid[170:200, 2] = False
    r = r.copy()
    r[100] = np.nan  # non-finite = lost
    res = _loop(est, ts, h, l, r, valid)
    seq = est.estimate_sequence(ts, h, l, r, valid)
    assert len(seq) == len(ts)
    assert np.abs(np.stack([x.joints for x in res]) - seq.joints).max() < 1e-5
    assert np.abs(np.stack([x.local_quat for x in res]) - seq.local_quat).max() < 1e-5
    assert np.abs(np.stack([x.root_trans for x in res]) - seq.root_trans).max() < 1e-5
    assert [int(x.flags) for x in res] == seq.flags.tolist()
    assert seq[5].flags == res[5].flags
    # the (T, 4, 4) form gives the same result
    seq2 = est.estimate_sequence(ts, _mat(h), _mat(l), _mat(r), valid)
    assert np.abs(seq2.joints - seq.joints).max() < 1e-5


def test_resampling_90hz_matches_model_rate(est):
    """90 Hz input whose every third frame is on a model tick, the others jittered: at the tick
    frames the output equals a 30 Hz stream's (ticks are interpolated exactly there)."""
    n = 90
    t90 = 2.0 + np.arange(n) / 90.0
    rng = np.random.default_rng(3)
    off = rng.uniform(-0.004, 0.004, n)
    off[::3] = 0.0
    t90 = t90 + off
    t30 = t90[::3]
    seq90 = est.estimate_sequence(t90, *device_poses(t90))
    seq30 = est.estimate_sequence(t30, *device_poses(t30))
    assert np.abs(seq90.local_quat[::3] - seq30.local_quat).max() < 1e-5
    assert np.abs(seq90.joints[::3] - seq30.joints).max() < 1e-5
    # one output per input frame, at the input times
    assert np.array_equal(seq90.timestamps, t90)


def test_resampling_jitter_close_to_model_rate(est):
    t = _jitter_times(drop=())
    seq = est.estimate_sequence(t, *device_poses(t))
    t30 = t[0] + np.arange(int((t[-1] - t[0]) * FPS)) / FPS
    ref = est.estimate_sequence(t30, *device_poses(t30))
    # outputs at nearby times agree (smooth motion, small interpolation error)
    i = np.searchsorted(t, t30[10:])
    j = np.abs(seq.joints[i] - ref.joints[10:]).max()
    assert j < 0.03


def test_dropped_frames_gap_flag(est):
    ts = np.concatenate([np.arange(10) / 90.0, 0.6 + np.arange(10) / 90.0])
    h, l, r = device_poses(ts)
    seq = est.estimate_sequence(ts, h, l, r)
    assert seq.flags[10] & PoseFlags.INPUT_GAP
    assert not seq.flags[11] & PoseFlags.INPUT_GAP
    assert np.isfinite(seq.joints).all()
    # a gap longer than the window: step() computes only the last ticks, same result
    res = _loop(est, ts, h, l, r)
    assert np.abs(np.stack([x.joints for x in res]) - seq.joints).max() < 1e-5


def test_tick_count():
    from bpg.runtime.ticks import ticks_before

    rng = np.random.default_rng(0)
    for fps in (30.0, 60.0, 72.0):
        t0 = rng.uniform(0, 1e4)
        t = t0 + np.concatenate([rng.uniform(0, 3, 200), np.arange(50) / fps])
        ticks = t0 + np.arange(400) / fps
        want = (ticks[None] < t[:, None]).sum(1)
        assert np.array_equal(ticks_before(t, t0, fps), want)


def test_timestamp_errors(est):
    h, l, r = (p[0] for p in device_poses(np.zeros(1)))
    est.reset()
    est.step(1.0, h, l, r)
    with pytest.raises(TimestampError, match="strictly increase"):
        est.step(1.0, h, l, r)
    with pytest.raises(TimestampError, match="strictly increase"):
        est.step(0.5, h, l, r)
    with pytest.raises(TimestampError, match="finite"):
        est.step(float("nan"), h, l, r)
    with pytest.raises(TimestampError):
        est.step("soon", h, l, r)
    assert est.step(1.01, h, l, r).timestamp == 1.01  # state survived the errors
    ts = np.array([0.0, 0.1, 0.1, 0.2])
    with pytest.raises(TimestampError, match=r"t\[1\]"):
        est.estimate_sequence(ts, *device_poses(ts))
    assert issubclass(TimestampError, ValueError)


# ---------------------------------------------------------------------------- conventions

@pytest.mark.parametrize("name", ["openxr", "unity"])
def test_convention_round_trip(name):
    c = get_convention(name)
    rng = np.random.default_rng(0)
    rot = quat_to_matrix(rng.standard_normal((5, 4)))
    pos = rng.standard_normal((5, 3))
    r2, p2 = c.from_bpg(*c.to_bpg(rot, pos))
    assert np.allclose(r2, rot) and np.allclose(p2, pos)
    rb, _ = c.to_bpg(rot, pos)
    assert np.allclose(np.linalg.det(rb), 1.0)  # proper rotations in bpg, even from Unity


def test_convention_semantics():
    # a headset at identity looks along its API's forward; in bpg it faces +Z
    for name in ("openxr", "unity"):
        r, p = get_convention(name).to_bpg(np.eye(3), np.array([0.0, 1.7, 0.0]))
        assert np.allclose(r, np.eye(3)) and np.allclose(p, [0, 1.7, 0])
    # forward is -Z in OpenXR, +Z in Unity: both map to bpg +Z
    _, f = get_convention("openxr").to_bpg(None, np.array([0.0, 0.0, -1.0]))
    assert np.allclose(f, [0, 0, 1])
    # the user's right: +X in both APIs, -X in bpg (left = +X)
    for name in ("openxr", "unity"):
        _, rr = get_convention(name).to_bpg(None, np.array([1.0, 0.0, 0.0]))
        assert np.allclose(rr, [-1, 0, 0])
    # Unity Quaternion.AngleAxis(90, up) (x, y, z, w) turns the user to their right
    q_unity = xyzw_to_wxyz(np.array([0.0, np.sqrt(0.5), 0.0, np.sqrt(0.5)]))
    r, _ = get_convention("unity").to_bpg(quat_to_matrix(q_unity), None)
    assert np.allclose(r @ [0, 0, 1], [-1, 0, 0])
    assert np.array_equal(wxyz_to_xyzw(q_unity), [0.0, np.sqrt(0.5), 0.0, np.sqrt(0.5)])


@pytest.mark.parametrize("name", ["openxr", "unity"])
def test_estimator_convention_equivalence(model_path, est, name):
    """Device poses expressed in another convention give the same body, expressed there."""
    ts = np.arange(15) / FPS
    h, l, r = device_poses(ts)
    ref = est.estimate_sequence(ts, h, l, r)
    conv = get_convention(name)
    e2 = PoseEstimator(model_path, convention=name, calibration=Calibration.identity())
    conv_dev = []
    for d in (h, l, r):
        rot, pos = conv.from_bpg(quat_to_matrix(d[:, 3:]), d[:, :3])
        conv_dev.append(np.concatenate([pos, matrix_to_quat(rot)], -1))
    out = e2.estimate_sequence(ts, *conv_dev)
    rb, jb = conv.to_bpg(out.local_matrices(), out.joints)
    assert np.abs(jb - ref.joints).max() < 1e-5
    assert np.abs(rb - ref.local_matrices()).max() < 1e-5


def test_default_calibration_round_trip(model_path, est):
    ts = np.arange(12) / FPS
    h, l, r = device_poses(ts)
    ref = est.estimate_sequence(ts, h, l, r)
    cal = Calibration.for_convention("openxr")
    assert not np.allclose(cal.head.translation, 0)
    # joints -> devices with the default rig, then openxr axes
    rot = np.stack([quat_to_matrix(d[:, 3:]) for d in (h, l, r)], 1)
    pos = np.stack([d[:, :3] for d in (h, l, r)], 1)
    dr, dp = cal.invert(rot, pos)
    conv = get_convention("openxr")
    dr, dp = conv.from_bpg(dr, dp)
    e2 = PoseEstimator(model_path, convention="openxr")
    dev = [np.concatenate([dp[:, s], matrix_to_quat(dr[:, s])], -1) for s in range(3)]
    out = e2.estimate_sequence(ts, *dev)
    _, jb = conv.to_bpg(None, out.joints)
    assert np.abs(jb - ref.joints).max() < 1e-5
    assert Calibration.for_convention("bpg").head.translation.tolist() == [0, 0, 0]


# -------------------------------------------------------------------------- tracking loss

def test_tracking_loss_hold_decay_recover(model_path):
    pol = TrackingPolicy(hold_s=0.3, decay_s=0.5, recover_s=0.2)
    e = PoseEstimator(model_path, tracking=pol)
    ts = np.arange(120) / 60.0
    h, l, r = device_poses(ts)
    valid = np.ones((len(ts), 3), bool)
    valid[30:90, 1] = False  # left lost 0.5 s .. 1.5 s
    seq = e.estimate_sequence(ts, h, l, r, valid)
    assert np.isfinite(seq.joints).all() and np.isfinite(seq.local_quat).all()
    lost = (seq.flags & PoseFlags.LEFT_LOST) != 0
    assert lost.tolist() == valid[:, 1].__invert__().tolist()
    assert ((seq.flags[30:90] & PoseFlags.EXTRAPOLATED) != 0).all()
    rec = (seq.flags & PoseFlags.RECOVERING) != 0
    assert rec[90:102].all() and not rec[103:].any() and not rec[:90].any()
    # internal filled sensor poses: check through the filter directly
    from bpg.runtime.tracking import TrackingFilter

    f = TrackingFilter(e.rest_offsets, pol)
    g, p = synthetic_body(ts)
    idx = list(SENSOR_JOINTS)
    rel = []
    for i, t in enumerate(ts):
        rot, pos = g[i, idx].copy(), p[i, idx].copy()
        rot, pos, _ = f.apply(float(t), rot, pos, valid[i])
        yaw = yaw_matrix(np.arctan2(*(rot[0] @ [0, 0, 1])[[0, 2]]))
        rel.append(yaw.T @ (pos[1] - pos[0]))
    rel = np.array(rel)
    assert np.allclose(rel[30:48], rel[29], atol=1e-9)  # held for 0.3 s
    nl = f.neutral[1][1]
    assert np.allclose(rel[79:90], nl, atol=1e-9)  # neutral after hold + decay
    assert nl[1] < -0.4 and nl[0] > 0.1  # hanging at the left side, below the head
    steps = np.linalg.norm(np.diff(rel[25:110], axis=0), axis=-1)
    assert steps.max() < 0.08  # no jumps: hold, smooth decay, smooth recovery


def test_lost_from_start_and_head_lost(est):
    ts = np.arange(20) / FPS
    h, l, r = device_poses(ts)
    valid = np.ones((20, 3), bool)
    valid[:, 2] = False
    valid[5:10, 0] = False
    h = h.copy()
    h[12] = np.inf
    seq = est.estimate_sequence(ts, h, l, None, valid)  # all invalid: may be None
    assert np.isfinite(seq.joints).all()
    assert ((seq.flags & PoseFlags.RIGHT_LOST) != 0).all()
    head_lost = (seq.flags & PoseFlags.HEAD_LOST) != 0
    assert head_lost[5:10].all() and head_lost[12] and not head_lost[10:12].any()
    # head held at its last good position while lost
    assert np.allclose(seq.joints[5:10, 15], h[4, :3], atol=1e-5)
    est.reset()
    x = est.step(0.0, None, None, None, valid=(False, False, False))
    assert np.isfinite(x.joints).all() and x.flags & PoseFlags.HEAD_LOST


def test_nonfinite_network_output_holds_last_pose(tmp_path):
    p = save_tiny_model(tmp_path / "nan.onnx", window=WIN, fps=FPS, nan_above=1.62)
    e = PoseEstimator(p)
    ts = np.arange(30) / FPS
    h, l, r = device_poses(ts)
    h = h.copy()
    h[:, 1] = 1.5
    h[15:20, 1] = 1.7  # the network returns NaN for these frames
    res = _loop(e, ts, h, l, r)
    for i, x in enumerate(res):
        assert np.isfinite(x.joints).all() and np.isfinite(x.local_quat).all()
        assert bool(x.flags & PoseFlags.OUTPUT_HELD) == (15 <= i < 20)
    assert np.allclose(res[17].local_quat, res[14].local_quat)
    assert np.allclose(res[17].joints[15], h[17, :3], atol=1e-5)  # still pinned to the head
    seq = e.estimate_sequence(ts, h, l, r)
    assert np.abs(seq.joints - np.stack([x.joints for x in res])).max() < 1e-5
    e_all = PoseEstimator(save_tiny_model(tmp_path / "nan2.onnx", window=WIN, fps=FPS,
                                          nan_above=-10.0))
    x = e_all.step(0.0, h[0], l[0], r[0])
    assert x.flags & PoseFlags.OUTPUT_HELD and np.allclose(x.local_quat[:, 0], 1.0)


# ------------------------------------------------------------------------------ bad input

def test_pose_forms_agree(est):
    h, l, r = (p[0] for p in device_poses(np.zeros(1)))
    est.reset()
    a = est.step(0.0, h, l, r)
    est.reset()
    b = est.step(0.0, _mat(h), (l[:3], l[3:]), list(r))
    est.reset()
    c = est.step(0.0, (list(h[:3]), list(h[3:])), _mat(l), _mat(r))
    assert np.allclose(a.joints, b.joints, atol=1e-5)
    assert np.allclose(a.joints, c.joints, atol=1e-5)


def test_bad_inputs(est):
    h, l, r = (p[0] for p in device_poses(np.zeros(1)))
    bad = [
        (np.zeros(6), "shape"),
        (np.zeros((3, 3)), "shape"),
        (np.array(["a"] * 7), "dtype"),
        (np.array([0, 1, 0, 2.0, 0, 0, 0]), "norm"),
        (np.array([0, 1, 0, 0.0, 0, 0, 0]), "norm"),
        (np.concatenate([[2e3, 0, 0], h[3:]]), "beyond"),
        ((np.zeros(2), h[3:]), "shapes"),
        (_mat(h) * np.array([[1.1], [1.1], [1.1], [1]]), "not a rotation"),
        (_mat(h) @ np.diag([-1.0, 1, 1, 1]), "not a rotation"),
        (_mat(h) + np.array([[0], [0], [0], [1]]) * np.array([0, 0, 0.5, 0]), "last row"),
        (np.array([object()] * 7), "dtype"),
        (np.array([True] * 7), "dtype"),
    ]
    for x, msg in bad:
        est.reset()
        with pytest.raises(InputError, match=msg):
            est.step(0.0, h, x, r)
    with pytest.raises(InputError, match="valid"):
        est.step(0.0, h, l, r, valid=(True, True))
    assert issubclass(InputError, ValueError)
    # slightly off-unit quaternions and matrices are renormalised
    est.reset()
    x = est.step(0.0, h * np.r_[1, 1, 1, [1.004] * 4], l, r)
    est.reset()
    y = est.step(0.0, h, l, r)
    assert np.allclose(x.joints, y.joints, atol=1e-5)
    with pytest.raises(InputError, match=r"\(10, 7\)"):
        est.estimate_sequence(np.arange(10.0), np.zeros((9, 7)), np.zeros((10, 7)),
                              np.zeros((10, 7)))


def test_invalid_device_pose_is_not_checked(est):
    h, l, r = (p[0] for p in device_poses(np.zeros(1)))
    est.reset()
    x = est.step(0.0, h, l, np.full(7, 1e9), valid=(True, True, False))
    assert x.flags & PoseFlags.RIGHT_LOST and np.isfinite(x.joints).all()


# ------------------------------------------------------------------- transactional step()

def test_failed_steps_leave_the_stream_unchanged(est):
    """A stream replayed with bad calls interleaved (absurd or overflowing timestamps,
    duplicates, malformed poses) gives exactly the clean stream's outputs: every bad call
    raises a typed error and changes nothing."""
    ts = _jitter_times(n=120, drop=(50, 51))
    h, l, r = device_poses(ts)
    clean = _loop(est, ts, h, l, r)
    est.reset()
    bad_poses = [np.zeros(6), np.array([0, 1, 0, 2.0, 0, 0, 0]), np.full(7, "x"),
                 np.concatenate([[5e3, 0, 0], h[0, 3:]])]
    got = []
    for i, t in enumerate(ts):
        if i % 7 == 3:
            for bad_t in (1e308, 10**400, float("inf"), float("nan"), t - 10.0, "soon",
                          -1e308, None):
                with pytest.raises(TimestampError):
                    est.step(bad_t, h[i], l[i], r[i])
        if i % 11 == 5:
            for bad in bad_poses:
                with pytest.raises(InputError):
                    est.step(t, h[i], bad, r[i])
            with pytest.raises(InputError):
                est.step(t, h[i], l[i], r[i], valid=(True, 1.5, True))
        got.append(est.step(t, h[i], l[i], r[i]))
        if i % 13 == 6:
            with pytest.raises(TimestampError, match="strictly increase"):
                est.step(t, h[i], l[i], r[i])  # the same frame again
    for a, b in zip(clean, got, strict=True):
        assert a.flags == b.flags
        np.testing.assert_array_equal(a.local_quat, b.local_quat)
        np.testing.assert_array_equal(a.joints, b.joints)
        np.testing.assert_array_equal(a.root_trans, b.root_trans)


def test_sequence_call_leaves_the_stream_unchanged(est):
    ts = np.arange(40) / FPS
    h, l, r = device_poses(ts)
    clean = _loop(est, ts, h, l, r)
    est.reset()
    got = []
    for i, t in enumerate(ts):
        if i == 20:
            est.estimate_sequence(ts[:10] + 100.0, h[:10], l[:10], r[:10])
        got.append(est.step(t, h[i], l[i], r[i]))
    assert np.array_equal(np.stack([x.joints for x in clean]), np.stack([x.joints for x in got]))


def test_rest_skeleton_input_poses_the_given_body(model_path):
    """The rest skeleton is a graph input: after set_rest_offsets the joints are numpy FK of
    the output rotations on the new skeleton, pinned to the measured head (also with the
    feature scale fit_body's skeletons get)."""
    from bpg.runtime.kinematics import forward_kinematics

    e = PoseEstimator(model_path)
    ts = np.arange(12) / FPS
    h, l, r = device_poses(ts)
    a = _loop(e, ts, h, l, r)[-1]
    e.set_rest_offsets(np.asarray(e.metadata.rest_offsets) * 1.1)
    b = _loop(e, ts, h, l, r)[-1]
    _, pos = forward_kinematics(quat_to_matrix(b.local_quat.astype(np.float64)),
                                e.rest_offsets)
    want = pos + (h[-1, :3] - pos[15])
    np.testing.assert_allclose(b.joints, want, atol=1e-5)
    np.testing.assert_allclose(b.root_trans, h[-1, :3] - pos[15], atol=1e-5)
    assert np.abs(a.joints - b.joints).max() > 0.01
    with pytest.raises(ValueError, match="rest_offsets"):
        e.set_rest_offsets(np.zeros((21, 3)))


def test_io_binding_and_plain_run_agree(model_path):
    ts = _jitter_times(n=60, drop=())
    h, l, r = device_poses(ts)
    a = _loop(PoseEstimator(model_path, io_binding=True), ts, h, l, r)
    b = _loop(PoseEstimator(model_path, io_binding=False), ts, h, l, r)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.joints, y.joints)


def test_schema1_model_is_refused_with_a_clear_error(tmp_path):
    props = tiny_metadata(WIN, FPS).to_props()
    props["bpg.schema_version"] = "1"
    with pytest.raises(ModelLoadError, match="schema-1 format.*re-export"):
        PoseEstimator(_tiny_model_with_props(tmp_path / "old.onnx", props))
