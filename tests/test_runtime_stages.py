"""Each stage of the estimator (docs/runtime.md, "Stages") against its contract, on its own."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
from bpg.bench.fixtures import REST_OFFSETS, device_poses, save_tiny_model, synthetic_body
from bpg.runtime import posegraph as pg
from bpg.runtime.conventions import Calibration, get_convention
from bpg.runtime.decoder import Decoder
from bpg.runtime.device_input import DeviceInput, InputError, parse_poses
from bpg.runtime.inference import GraphOutputs, GraphRunner, load_session
from bpg.runtime.kinematics import rest_positions
from bpg.runtime.pose_flags import PoseFlags
from bpg.runtime.resample import TimestampError
from bpg.runtime.rotations import matrix_to_quat, quat_to_matrix
from bpg.runtime.skeleton import HEAD_JOINT, SENSOR_JOINTS
from bpg.runtime.ticks import TickResampler
from bpg.runtime.tracking import TrackingFilter, TrackingPolicy

FPS, WIN = 30.0, 8


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return save_tiny_model(tmp_path_factory.mktemp("m") / "tiny.onnx", window=WIN, fps=FPS)


def _joint_stream(ts):
    g, p = synthetic_body(ts)
    idx = list(SENSOR_JOINTS)
    return g[:, idx], p[:, idx]


# ------------------------------------------------------------------------- device input

@pytest.mark.parametrize("name", ["bpg", "openxr", "unity"])
def test_device_input_frame_equals_sequence_and_general_maps(name):
    conv = get_convention(name)
    stage = DeviceInput(conv, Calibration.for_convention(conv))
    ts = np.arange(12) / 90.0
    h, l, r = device_poses(ts)
    valid = np.ones((12, 3), bool)
    valid[3, 1] = False
    l = l.copy()
    l[5] = np.nan  # a tracking loss, not an error
    rot, pos, tracked = stage.sequence(12, h, l, r, valid)
    assert tracked[:, 1].tolist() == [i not in (3, 5) for i in range(12)]
    for i in range(12):
        fr, fp, ft = stage.frame(h[i], None if i == 3 else l[i], r[i], valid=tuple(valid[i]))
        assert ft == tracked[i].tolist()
        np.testing.assert_allclose(fr[ft], rot[i][ft], atol=1e-12)
        np.testing.assert_allclose(fp[ft], pos[i][ft], atol=1e-12)
    # the general path: parse, convention, calibration, as documented
    r0, p0, _ = parse_poses(h[0], "head")
    b, offset = conv.basis, Calibration.for_convention(conv).head
    want_rot = b @ r0[0] @ b @ offset.rotation
    want_pos = b @ p0[0] + (b @ r0[0] @ b) @ offset.translation
    np.testing.assert_allclose(rot[0, 0], want_rot, atol=1e-12)
    np.testing.assert_allclose(pos[0, 0], want_pos, atol=1e-12)


@pytest.mark.parametrize("name", ["bpg", "openxr", "unity"])
@pytest.mark.parametrize("calibrated", [False, True])
def test_device_input_quaternions_are_the_joint_rotations(name, calibrated):
    """``DeviceInput.quats`` (the resampler's shortcut past matrix -> quaternion) is
    ``matrix_to_quat`` of the frame's joint rotations, and None where it cannot be."""
    conv = get_convention(name)
    ts = np.arange(12) / 90.0
    h, l, r = device_poses(ts)
    h = h.copy()
    h[::3, 3:] *= -1  # w < 0: the same rotation
    cal = Calibration.for_convention("openxr") if calibrated else Calibration.identity()
    stage = DeviceInput(conv, cal)
    for i in range(12):
        rot, _, _ = stage.frame(h[i], l[i], r[i])
        np.testing.assert_allclose(np.reshape(stage.quats, (3, 4)), matrix_to_quat(rot),
                                   atol=1e-12)
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(h[0, 3:])
    stage.frame(m, l[0], r[0])  # a matrix input: the general path
    assert stage.quats is None
    stage.frame(h[0], l[0], r[0])
    assert stage.quats is not None


def test_device_input_refuses_and_sees_a_new_calibration():
    stage = DeviceInput(get_convention("bpg"), Calibration.identity())
    h, l, r = (p[0] for p in device_poses(np.zeros(1)))
    with pytest.raises(InputError, match="left"):
        stage.frame(h, [1.0, 2.0], r)
    with pytest.raises(InputError, match="valid"):
        stage.frame(h, l, r, valid=(True, True))
    before = stage.frame(h, l, r)[1][0].copy()
    stage.calibration.head = Calibration.for_convention("openxr").head  # replaced in place
    after = stage.frame(h, l, r)[1][0]
    assert np.abs(after - before).max() > 0.05


# ------------------------------------------------------------------------- tracking filter

def test_tracking_filter_sequence_equals_frames():
    ts = np.arange(90) / FPS
    rot, pos = _joint_stream(ts)
    tracked = np.ones((90, 3), bool)
    tracked[10:50, 1] = False
    tracked[60:65, 0] = False
    policy = TrackingPolicy(hold_s=0.3, decay_s=0.5, recover_s=0.2)
    one = TrackingFilter(REST_OFFSETS, policy)
    frames = [one.apply(float(t), rot[i].copy(), pos[i].copy(), tracked[i])
              for i, t in enumerate(ts)]
    rot_seq, pos_seq = rot.copy(), pos.copy()
    flags = TrackingFilter(REST_OFFSETS, policy).apply_sequence(ts, rot_seq, pos_seq, tracked)
    assert flags.tolist() == [int(f) for _, _, f in frames]
    assert np.array_equal(rot_seq, np.stack([x[0] for x in frames]))
    assert np.array_equal(pos_seq, np.stack([x[1] for x in frames]))
    assert all(flags[10:50] & PoseFlags.LEFT_LOST) and all(flags[60:65] & PoseFlags.HEAD_LOST)
    assert np.array_equal(pos_seq[62, 0], pos[59, 0])  # a lost head holds its last pose
    # what step() relies on to pass the device stage's quaternions on: an unflagged frame
    # leaves every pose as it came (and a changed pose is always flagged)
    unflagged = flags == 0
    assert unflagged.sum() > 30 and (~unflagged).sum() > 30
    assert np.array_equal(rot_seq[unflagged], rot[unflagged])
    assert np.array_equal(pos_seq[unflagged], pos[unflagged])


# ------------------------------------------------------------------------- tick resampler

def test_resampler_at_model_rate_writes_the_training_windows():
    ts = 2.0 + np.arange(20) / FPS
    rot, pos = _joint_stream(ts)
    poses = np.zeros(pg.graph_inputs(WIN)[pg.INPUT_POSES], np.float32)
    stage = TickResampler(FPS, WIN, poses)
    want = pg.sequence_pose_windows(matrix_to_quat(rot), pos, WIN)
    for i, t in enumerate(ts):
        tc, n = stage.check_time(t)
        flags = stage.push(tc, n, rot[i], pos[i])
        assert bool(flags & PoseFlags.WARMING_UP) == (i < WIN - 1)
        np.testing.assert_allclose(poses[0], want[i], atol=2e-6)


def test_resampler_stream_equals_sequence_windows():
    rng = np.random.default_rng(3)
    ts = 1.0 + np.cumsum(np.full(120, 1 / 90) + rng.uniform(-0.3, 0.3, 120) / 90)
    ts[60:] += 0.5  # a gap longer than the window
    rot, pos = _joint_stream(ts)
    poses = np.zeros(pg.graph_inputs(WIN)[pg.INPUT_POSES], np.float32)
    stage = TickResampler(FPS, WIN, poses)
    windows = stage.sequence(ts, rot, pos)
    batched = np.zeros_like(poses)
    given = TickResampler(FPS, WIN, np.zeros_like(poses))  # the quaternions passed in
    quats = matrix_to_quat(rot)
    for i, t in enumerate(ts):
        tc, n = stage.check_time(t)
        assert int(stage.push(tc, n, rot[i], pos[i])) == windows.flags[i]
        assert given.push(tc, n, rot[i], pos[i], quats[i].ravel().tolist()) == windows.flags[i]
        windows.write(i, batched)
        np.testing.assert_allclose(poses, batched, atol=2e-6)
        np.testing.assert_allclose(given.poses, poses, rtol=0, atol=1e-6)
    assert windows.flags[60] & PoseFlags.INPUT_GAP


def test_resampler_check_time_changes_nothing():
    poses = np.zeros(pg.graph_inputs(WIN)[pg.INPUT_POSES], np.float32)
    stage = TickResampler(FPS, WIN, poses)
    rot, pos = _joint_stream(np.zeros(1))
    stage.push(*stage.check_time(1.0), rot[0], pos[0])
    snapshot = poses.copy()
    for bad in (1.0, 0.5, float("nan"), "2.0", True, 1e300):
        with pytest.raises(TimestampError):
            stage.check_time(bad)
    assert stage.t_last == 1.0 and np.array_equal(poses, snapshot)
    assert stage.check_time(1.0 + 2.5 / FPS) == (1.0 + 2.5 / FPS, 3)


# ------------------------------------------------------------------------- inference

def test_graph_runner_binding_writes_its_outputs_in_place(model_path):
    session, meta = load_session(model_path, 1, False)
    bound, plain = GraphRunner(session, WIN, True), GraphRunner(session, WIN, False)
    ts = np.arange(WIN + 2) / FPS
    rot, pos = _joint_stream(ts)
    window = np.concatenate([pos, matrix_to_quat(rot)], -1)[None].astype(np.float32)
    for runner in (bound, plain):
        runner.poses[:] = window
        runner.rest_offsets[:] = meta.rest_offsets
    out_bound, out_plain = bound.run(), plain.run()
    assert out_bound is bound.outputs  # preallocated, no new arrays per frame
    direct = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"]).run(
        None, {pg.INPUT_POSES: window, pg.INPUT_REST: np.asarray(meta.rest_offsets, np.float32)})
    for name, arr in zip([o.name for o in session.get_outputs()], direct, strict=True):
        np.testing.assert_allclose(out_bound[name], arr, atol=1e-6)
        np.testing.assert_allclose(out_plain[name], arr, atol=1e-6)


# ------------------------------------------------------------------------- decoder

def _outputs(shift=0.0):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(1, 22, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    joints = rng.normal(size=(1, 22, 3)).astype(np.float32) + shift
    return {pg.OUTPUT_QUAT: q, pg.OUTPUT_JOINTS: joints,
            pg.OUTPUT_ROOT: joints[:, 0].copy(), pg.OUTPUT_ROT6D: np.zeros((1, 22, 6), np.float32)}


def test_decoder_guard_holds_and_repins():
    dec = Decoder(get_convention("bpg"), REST_OFFSETS)
    head = np.array([0.1, 1.6, -0.2])
    bad = _outputs()
    bad[pg.OUTPUT_ROT6D][0, 3, 2] = np.nan
    q, j, r, held = dec.decode(bad, head)  # before any good output: the rest pose at the head
    rest = rest_positions(REST_OFFSETS)
    assert held == PoseFlags.OUTPUT_HELD and np.allclose(q[:, 0], 1.0)
    np.testing.assert_allclose(j, rest - rest[HEAD_JOINT] + head, atol=1e-6)
    good = _outputs()
    q, j, r, held = dec.decode(good, good[pg.OUTPUT_JOINTS][0, HEAD_JOINT])
    assert held == PoseFlags.NONE and np.array_equal(q, good[pg.OUTPUT_QUAT][0])
    assert not np.shares_memory(j, good[pg.OUTPUT_JOINTS])  # the caller owns the arrays
    moved = head + 0.3
    q2, j2, r2, held = dec.decode(bad, moved)  # the last good pose, pinned to the new head
    assert held and np.array_equal(q2, q)
    np.testing.assert_allclose(j2 - j2[HEAD_JOINT], j - j[HEAD_JOINT], atol=1e-6)
    np.testing.assert_allclose(j2[HEAD_JOINT], moved, atol=1e-6)
    np.testing.assert_allclose(r2 - j2[HEAD_JOINT], r - j[HEAD_JOINT], atol=1e-6)


@pytest.mark.parametrize("name", ["bpg", "openxr"])
def test_decoder_reads_graph_outputs_as_a_plain_dict(name):
    """GraphRunner's outputs (views of one buffer, checked by one sum) decode as the same
    arrays in a plain dict; a NaN anywhere (rot6d included) holds the last good pose."""
    shapes = pg.graph_outputs()
    plain_dec, buf_dec = (Decoder(get_convention(name), REST_OFFSETS) for _ in range(2))
    head = np.array([0.1, 1.6, -0.2])
    for k, bad in enumerate([None, (pg.OUTPUT_ROT6D, np.nan), None, (pg.OUTPUT_QUAT, np.inf),
                             (pg.OUTPUT_ROOT, -np.inf)]):
        plain = _outputs(shift=0.1 * k)
        if bad:
            plain[bad[0]].flat[5 % plain[bad[0]].size] = bad[1]
        buffered = GraphOutputs(shapes)
        for n in shapes:
            buffered[n][...] = plain[n]
        assert np.shares_memory(buffered[pg.OUTPUT_JOINTS], buffered.buffer)
        a, b = plain_dec.decode(plain, head + k), buf_dec.decode(buffered, head + k)
        assert a[3] == b[3] == (PoseFlags.OUTPUT_HELD if bad else PoseFlags.NONE)
        for x, y in zip(a[:3], b[:3], strict=True):
            assert x.dtype == y.dtype == np.float32 and np.array_equal(x, y)
            assert not np.shares_memory(y, buffered.buffer)


def test_decoder_scales_the_graph_world_back_to_the_measured_one():
    """After a body fit the graph posed the body in the world scaled by the body scale (the
    fed head is the measured one times it, the skeleton too): every position comes back
    divided by it, the head on the measured head, the bones at the fitted size."""
    dec = Decoder(get_convention("bpg"), REST_OFFSETS, body_scale=1 / 1.2)
    out = _outputs()
    fed = out[pg.OUTPUT_JOINTS][0, HEAD_JOINT].astype(np.float64)
    measured = fed * 1.2  # the graph saw the head at measured * body_scale
    q, j, r, _ = dec.decode(out, measured)
    np.testing.assert_allclose(j[HEAD_JOINT], measured, atol=1e-6)
    np.testing.assert_allclose(j, out[pg.OUTPUT_JOINTS][0] * 1.2, atol=1e-6)
    np.testing.assert_allclose(r, out[pg.OUTPUT_ROOT][0] * 1.2, atol=1e-6)
    np.testing.assert_array_equal(q, out[pg.OUTPUT_QUAT][0])


@pytest.mark.parametrize("name", ["openxr", "unity"])
def test_decoder_convention_sign_flips_equal_the_general_map(name):
    dec = Decoder(get_convention(name), REST_OFFSETS)
    out = _outputs()
    q, j, r = (out[k][0] for k in (pg.OUTPUT_QUAT, pg.OUTPUT_JOINTS, pg.OUTPUT_ROOT))
    fast = dec.to_convention(q, j, r)
    assert not any(np.shares_memory(a, b) for a, b in zip(fast, (q, j, r), strict=True))
    general = dec.to_convention_general(q, j, r)
    np.testing.assert_allclose(np.abs((fast[0] * general[0]).sum(-1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(fast[1], general[1], atol=1e-6)
    np.testing.assert_allclose(fast[2], general[2], atol=1e-6)
