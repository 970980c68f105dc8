"""runtime/reach.py: the arms reach the sensed hands; the numpy reference, its graph form and
the exported file agree, and nothing but the arm chain moves."""

from __future__ import annotations

import numpy as np
import pytest
from bpg.runtime import kinematics as K
from bpg.runtime import reach
from bpg.runtime import rotations as R
from bpg.runtime.metadata import MetadataError, ModelMetadata
from test_posegraph import _rotations

REST = np.zeros((22, 3))
REST[1:, 1] = -0.1
REST[1:, 0] = np.linspace(-0.1, 0.1, 21)
REST[[16, 17], 0], REST[[18, 19, 20, 21], 1] = (0.12, -0.12), (-0.26, -0.26, -0.25, -0.25)
REST[18:22, 0] = 0.0  # forearm in line with the upper arm: identity elbows are straight


def _pose(rng, t: int):
    local = _rotations(rng, t * 22).reshape(t, 22, 3, 3)
    head = rng.normal(size=(t, 3))
    _, pos = K.forward_kinematics(local, REST)
    return local, head, pos + (head - pos[:, 15])[:, None]


def _arm_lengths(pos):
    return (np.linalg.norm(pos[:, 18:20] - pos[:, 16:18], axis=-1),
            np.linalg.norm(pos[:, 20:22] - pos[:, 18:20], axis=-1))


def test_wrists_land_on_reachable_targets_and_nothing_else_moves():
    rng = np.random.default_rng(0)
    local, head, pos = _pose(rng, 300)
    hands = pos[:, 20:22] + rng.normal(size=(300, 2, 3)) * 0.05
    out, joints = reach.reach_pose(local, REST, head, hands)
    _, fk = K.forward_kinematics(out, REST)
    np.testing.assert_allclose(joints, fk + (head - fk[:, 15])[:, None], atol=1e-12)  # FK
    a, b = _arm_lengths(pos)
    reachable = ((np.linalg.norm(hands - pos[:, 16:18], axis=-1) < a + b - 1e-3)
                 & (np.linalg.norm(hands - pos[:, 16:18], axis=-1) > np.abs(a - b) + 1e-3))
    assert reachable.mean() > 0.5
    err = np.linalg.norm(joints[:, 20:22] - hands, axis=-1)
    assert err[reachable].max() < 1e-9
    for got, want in zip(_arm_lengths(joints), (a, b), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)  # bones keep their lengths
    np.testing.assert_array_equal(joints[:, :18], pos[:, :18])
    np.testing.assert_array_equal(out[:, :16], local[:, :16])
    np.testing.assert_array_equal(out[:, 20:], local[:, 20:])  # the wrists' local rotations


def test_no_change_at_the_target_and_an_aimed_straight_arm_beyond_it():
    rng = np.random.default_rng(1)
    local, head, pos = _pose(rng, 100)
    out, joints = reach.reach_pose(local, REST, head, pos[:, 20:22])
    np.testing.assert_allclose(out, local, atol=1e-10)
    np.testing.assert_allclose(joints, pos, atol=1e-10)
    far = pos[:, 16:18] + rng.normal(size=(100, 2, 3)) * 3.0
    _, joints = reach.reach_pose(local, REST, head, far)
    arm, aim = joints[:, 20:22] - joints[:, 16:18], far - joints[:, 16:18]
    cos = (arm * aim).sum(-1) / np.linalg.norm(arm, axis=-1) / np.linalg.norm(aim, axis=-1)
    np.testing.assert_allclose(cos, 1.0, atol=1e-9)
    a, b = _arm_lengths(pos)
    np.testing.assert_allclose(np.linalg.norm(arm, axis=-1), a + b, atol=1e-9)  # straight


def _straight_and_folded(rng):
    """Arms with no bend plane (straight, folded) and a target at the shoulder."""
    local, head, _ = _pose(rng, 3)
    local[:, 18:20] = np.eye(3)  # straight: the elbow turns nothing
    local[1, 18] = R.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi]))  # folded back
    _, pos = K.forward_kinematics(local, REST)
    pos = pos + (head - pos[:, 15])[:, None]
    hands = pos[:, 20:22] + np.array([0.03, -0.08, 0.02])
    hands[2] = pos[2, 16:18]  # a target on the shoulder
    return local, head, pos, hands


def test_degenerate_arms_stay_finite_and_keep_their_bones():
    local, head, pos, hands = _straight_and_folded(np.random.default_rng(2))
    out, joints = reach.reach_pose(local, REST, head, hands)
    assert np.isfinite(out).all() and np.isfinite(joints).all()
    for got, want in zip(_arm_lengths(joints), _arm_lengths(pos), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-9)
    np.testing.assert_allclose(joints[2], pos[2], atol=1e-12)  # straight, nothing to aim at


onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")


@pytest.mark.parametrize("mode", reach.MODES)
def test_graph_form_equals_the_numpy_reference(mode):
    """graph_maths.body_outputs with hands, as a float32 ONNX graph, against
    posegraph.body_outputs (the numpy reference), ordinary and degenerate arms alike."""
    from bpg.export import graph_maths as M
    from bpg.runtime import posegraph as G
    from bpg.runtime.posegraph import NUMPY
    from test_posegraph import _run_graph

    rng = np.random.default_rng(3)
    cases = []
    for _ in range(4):
        local, head, pos = _pose(rng, 1)
        cases.append((local, head, pos[:, 20:22] + rng.normal(size=(1, 2, 3)) * 0.06))
    local, head, _, hands = _straight_and_folded(rng)
    cases += [(local[i:i + 1], head[i:i + 1], hands[i:i + 1]) for i in range(3)]
    for local, head, hands in cases:
        d6 = R.matrix_to_6d(local)
        ref = G.body_outputs(d6, REST, head, hands, mode)
        q, j, root = M.body_outputs(NUMPY, d6, REST, head, hands, mode)  # graph form, numpy
        np.testing.assert_allclose(np.abs((q * ref[0]).sum(-1)), 1.0, atol=1e-12)  # q ~ -q
        np.testing.assert_allclose(j, ref[1], atol=1e-12)
        np.testing.assert_allclose(root, ref[2], atol=1e-12)
        q, j, root = _run_graph(lambda o, *x: M.body_outputs(o, *x, reach_mode=mode), d6,
                                REST, head, hands)
        np.testing.assert_allclose(np.abs((q * ref[0]).sum(-1)), 1.0, atol=1e-5)
        np.testing.assert_allclose(j, ref[1], atol=2e-6)
        np.testing.assert_allclose(root, ref[2], atol=2e-6)


def test_exported_file_reaches_and_the_none_file_does_not(tmp_path):
    """The same random-weight edge network exported with and without the stage: same 6D,
    same body but the arms, wrists on the window's current hand positions."""
    torch = pytest.importorskip("torch")
    from bpg.export.onegraph import run_onegraph
    from bpg.export.onnx_export import export_model, metadata_from_checkpoint
    from bpg.export.parity import ort_session, random_pose_windows
    from bpg.models.registry import build_model

    torch.manual_seed(0)
    model = build_model("edge").eval()
    ckpt = {"model_name": "edge", "rest_offsets": REST, "fps": 30.0, "window": 40,
            "training_data": "test"}
    outs = {}
    for mode in ("two_bone_arms", "swing_arms", "none"):
        path = export_model(model, metadata_from_checkpoint(model, ckpt, hand_reach=mode),
                            tmp_path / f"{mode}.onnx")
        sess = ort_session(path)
        assert ModelMetadata.from_props(
            dict(sess.get_modelmeta().custom_metadata_map)).hand_reach == mode
        poses = random_pose_windows(16, 40, seed=5)
        outs[mode] = run_onegraph(sess, poses, REST)
    off = outs["none"]
    hands = poses[:, -1, 1:3, :3]
    for mode in ("two_bone_arms", "swing_arms"):
        on = outs[mode]
        np.testing.assert_array_equal(on["rot6d"], off["rot6d"])
        np.testing.assert_allclose(on["joints"][:, :18], off["joints"][:, :18], atol=1e-6)
        np.testing.assert_allclose(on["root_trans"], off["root_trans"], atol=1e-6)
        keep = [j for j in range(22) if j not in (16, 17, 18, 19)]
        np.testing.assert_allclose(np.abs((on["local_quat"][:, keep]
                                           * off["local_quat"][:, keep]).sum(-1)), 1.0,
                                   atol=1e-6)
        _, ref = reach.reach_pose(R.sixd_to_matrix(off["rot6d"].astype(np.float64)), REST,
                                  poses[:, -1, 0, :3], hands, mode)
        np.testing.assert_allclose(on["joints"], ref, atol=1e-5)
    a, b = _arm_lengths(off["joints"].astype(np.float64))
    dist = np.linalg.norm(hands - off["joints"][:, 16:18], axis=-1)
    ok = (dist < a + b - 1e-3) & (dist > np.abs(a - b) + 1e-3)
    err = np.linalg.norm(outs["two_bone_arms"]["joints"][:, 20:22] - hands, axis=-1)
    assert ok.any() and err[ok].max() < 1e-4  # 0.1 mm, float32


def test_metadata_reads_files_from_before_the_key_and_refuses_unknown_modes():
    meta = ModelMetadata(config="x", window=40, fps=30.0, rest_offsets=REST.tolist())
    props = meta.to_props()
    assert props["bpg.hand_reach"] == "none"  # unless the export asks for a reach
    del props["bpg.hand_reach"]
    assert ModelMetadata.from_props(props).hand_reach == "none"
    props["bpg.hand_reach"] = "full_body_ik"
    with pytest.raises(MetadataError, match="unknown hand reach"):
        ModelMetadata.from_props(props)


@pytest.mark.parametrize("height", [None, 1.5, 1.9])
def test_the_runtime_puts_the_wrists_on_the_hands_with_and_without_a_body_fit(tmp_path, height):
    """PoseEstimator on a reaching file: the wrists on the measured hands wherever the arm
    reaches them, also after a body fit (the graph poses the body in the world scaled to
    the model's size; the runtime scales it back)."""
    from bpg.bench.fixtures import device_poses, save_tiny_model
    from bpg.runtime.estimator import PoseEstimator

    est = PoseEstimator(save_tiny_model(tmp_path / "tiny.onnx", window=8, fps=30.0,
                                        hand_reach="two_bone_arms"))
    if height is not None:
        est.fit_body(height)
    ts = 3.0 + np.arange(40) / 45.0
    head, left, right = device_poses(ts)
    for hand in (left, right):  # hands nearer the body: most within the arms' reach
        hand[:, :3] = head[:, :3] + (0.6 if height is None else 0.5) * (hand[:, :3]
                                                                        - head[:, :3])
    seq = est.estimate_sequence(ts, head, left, right)
    hands = np.stack([left[:, :3], right[:, :3]], 1)
    joints = seq.joints.astype(np.float64)
    np.testing.assert_allclose(joints[:, 15], head[:, :3], atol=1e-5)
    a, b = _arm_lengths(joints)
    to_hand = hands - joints[:, 16:18]
    dist = np.linalg.norm(to_hand, axis=-1)
    ok = (dist < a + b - 1e-3) & (dist > np.abs(a - b) + 1e-3)
    assert ok.mean() > 0.5
    err = np.linalg.norm(joints[:, 20:22] - hands, axis=-1)
    assert err[ok].max() < 1e-4
    far = dist > a + b + 1e-3  # beyond reach: the straight arm points at the hand
    arm = joints[:, 20:22] - joints[:, 16:18]
    cos = (arm * to_hand).sum(-1) / np.linalg.norm(arm, axis=-1) / dist
    assert np.all(cos[far] > 1 - 1e-6)
    np.testing.assert_allclose(_arm_lengths(joints)[0],
                               np.linalg.norm(K.rest_positions(est.rest_offsets)[18]
                                              - K.rest_positions(est.rest_offsets)[16]),
                               atol=1e-5)  # the fitted body's upper arm


def test_swing_puts_the_wrists_on_the_target_line_and_moves_only_the_shoulders():
    rng = np.random.default_rng(6)
    local, head, pos = _pose(rng, 200)
    hands = pos[:, 20:22] + rng.normal(size=(200, 2, 3)) * 0.05
    out, joints = reach.reach_pose(local, REST, head, hands, reach.SWING)
    arm, aim = joints[:, 20:22] - joints[:, 16:18], hands - joints[:, 16:18]
    cos = (arm * aim).sum(-1) / np.linalg.norm(arm, axis=-1) / np.linalg.norm(aim, axis=-1)
    np.testing.assert_allclose(cos, 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(arm, axis=-1),  # the elbow's angle is kept
                               np.linalg.norm(pos[:, 20:22] - pos[:, 16:18], axis=-1), atol=1e-9)
    np.testing.assert_array_equal(out[:, :16], local[:, :16])
    np.testing.assert_array_equal(out[:, 18:], local[:, 18:])
    np.testing.assert_array_equal(joints[:, :18], pos[:, :18])


def test_bpg_export_restages_an_exported_file(tmp_path):
    """`bpg export FILE.onnx --hand-reach MODE`: the file's own network with another last
    stage, the same outputs as a file assembled with that stage, and back."""
    from bpg.bench.fixtures import save_tiny_model, tiny_model
    from bpg.export.onegraph import run_onegraph
    from bpg.export.parity import ort_session, random_pose_windows
    from bpg.runtime.tools.cli import main

    plain = save_tiny_model(tmp_path / "plain.onnx", window=8, fps=30.0)
    assert main(["export", str(plain), "--hand-reach", "two_bone_arms",
                 "--out", str(tmp_path / "reach.onnx")]) == 0
    assert main(["export", str(tmp_path / "reach.onnx"), "--hand-reach", "none",
                 "--out", str(tmp_path / "back.onnx")]) == 0
    direct = tmp_path / "direct.onnx"
    direct.write_bytes(tiny_model(window=8, fps=30.0, hand_reach="two_bone_arms")
                       .SerializeToString())
    poses = random_pose_windows(8, 8, seed=2)
    out = {name: run_onegraph(ort_session(tmp_path / f"{name}.onnx"), poses, REST)
           for name in ("plain", "reach", "back", "direct")}
    for key in out["plain"]:
        np.testing.assert_allclose(out["reach"][key], out["direct"][key], atol=1e-6)
        np.testing.assert_allclose(out["back"][key], out["plain"][key], atol=1e-6)
    meta = ModelMetadata.from_props(dict(ort_session(tmp_path / "reach.onnx")
                                         .get_modelmeta().custom_metadata_map))
    assert meta.hand_reach == "two_bone_arms"
    assert main(["export", str(plain), "--int8", "--out", str(tmp_path / "x.onnx")]) == 1
