"""The one-graph model's maths: the graph forms (bpg.export.graph_maths, posegraph's window
features) run on numpy against the numpy reference (features, rotations, kinematics), as an
ONNX graph against that reference, and the training side's torch twins against it."""

from __future__ import annotations

import numpy as np
import pytest
from bpg.runtime import features as F
from bpg.runtime import kinematics as K
from bpg.runtime import posegraph as G
from bpg.runtime import rotations as R
from bpg.runtime.posegraph import NUMPY

M = pytest.importorskip("bpg.export.graph_maths")  # numpy only; the graph's form of the maths

TOL = dict(rtol=0, atol=1e-12)


def _rotations(rng, n):
    aa = rng.normal(size=(n, 3))
    aa *= rng.uniform(0, np.pi, (n, 1)) / np.linalg.norm(aa, axis=-1, keepdims=True)
    aa[n // 8: n // 4] *= np.pi / np.linalg.norm(aa[n // 8: n // 4], axis=-1, keepdims=True)
    m = R.axis_angle_to_matrix(aa)
    m[:3] = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    return m  # every Shepperd branch, near pi, exact half turns


def _degenerate_6d(rng, m):
    d6 = R.matrix_to_6d(m) * rng.uniform(0.2, 3, (len(m), 1)) + rng.normal(size=(len(m), 6)) * 0.3
    d6[0] = 0.0                      # degenerate: zero first column
    d6[1, 3:] = 2 * d6[1, :3]        # degenerate: parallel columns
    d6[2, :3] = [2.0, 0.1, 0.0]      # parallel, first column along x (the other fallback)
    d6[2, 3:] = -d6[2, :3]
    return d6


def test_rotations_equal_the_numpy_reference():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(400, 4))
    np.testing.assert_allclose(M.quat_to_matrix(NUMPY, q), R.quat_to_matrix(q), **TOL)
    m = _rotations(rng, 400)
    np.testing.assert_allclose(M.matrix_to_quat(NUMPY, m), R.matrix_to_quat(m), **TOL)
    d6 = _degenerate_6d(rng, m)
    np.testing.assert_allclose(M.sixd_to_matrix(NUMPY, d6), R.sixd_to_matrix(d6), **TOL)
    a, b = rng.normal(size=(2, 50, 3))
    np.testing.assert_allclose(M.cross(NUMPY, a, b), np.cross(a, b), **TOL)


def test_forward_kinematics_equals_the_numpy_reference():
    rng = np.random.default_rng(1)
    local = R.quat_to_matrix(rng.normal(size=(6, 22, 4)))
    off = rng.normal(size=(22, 3)) * 0.2
    g, p = M.forward_kinematics(NUMPY, local, off)
    g_ref, p_ref = K.forward_kinematics(local, off)
    np.testing.assert_allclose(g, g_ref, **TOL)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-12)
    # the file's flat form: 3x3 products as constant selections, bones from flat rotations
    rows = np.swapaxes(local, -1, -2).reshape(6, 22, 9)
    flat = M.global_rows_flat(NUMPY, rows)
    np.testing.assert_allclose(flat[:, :22], np.swapaxes(g_ref, -1, -2).reshape(6, 22, 9),
                               **TOL)
    np.testing.assert_allclose(flat[:, 22], np.tile(np.eye(3).ravel(), (6, 1)), **TOL)
    terms = M.global_terms(NUMPY, rows)
    np.testing.assert_allclose(terms @ M.PROD_SUM, flat, **TOL)
    np.testing.assert_allclose(M.ANCESTORS @ M.bones_from_terms(NUMPY, terms, off), p_ref, **TOL)
    a, b = rng.normal(size=(2, 5, 3, 3))
    np.testing.assert_allclose(((a.reshape(5, 9) @ M.PROD_A) * (b.reshape(5, 9) @ M.PROD_B))
                               @ M.PROD_SUM, (a @ b).reshape(5, 9), **TOL)


def test_window_features_equal_the_training_windows():
    """At the model's rate the device windows give sequence_windows(sequence_features(...))
    (stream-start padding included), and feature windows map back to device windows."""
    rng = np.random.default_rng(2)
    t, w = 30, 8
    quat = R.matrix_to_quat(R.quat_to_matrix(rng.normal(size=(t, 3, 4))))
    pos = rng.normal(size=(t, 3, 3)) + [0.0, 1.5, 0.0]
    ref = F.sequence_windows(F.sequence_features(R.quat_to_matrix(quat), pos), w)
    slots = G.window_slots(np.arange(t), np.zeros(t, np.int64), w)
    poses = np.concatenate([pos, quat], -1)[slots]
    np.testing.assert_allclose(G.window_features(NUMPY, poses, w), ref, rtol=0, atol=1e-12)
    # non-unit quaternions: normalised first
    scaled = poses.copy()
    scaled[..., 3:] *= rng.uniform(0.5, 2.0, scaled.shape[:-1] + (1,))
    np.testing.assert_allclose(G.window_features(NUMPY, scaled, w), ref, rtol=0, atol=1e-12)
    # the graph's rotation part, on numpy (non-unit quaternions too: both normalise)
    q = scaled[:, :2, :, 3:]  # (B, 2, N, 4): two slots as "current" and "previous"
    np.testing.assert_allclose(M.rotation_pair_features(NUMPY, q),
                               NUMPY.rotation_pair_features(q), rtol=0, atol=1e-12)
    assert G.sequence_pose_windows(quat, pos, w).shape == (t, w + 2, 3, 7)
    back = G.poses_from_feature_windows(ref)
    np.testing.assert_allclose(G.window_features(NUMPY, back.astype(np.float64), w), ref,
                               atol=2e-6)


def test_body_outputs_pin_the_head():
    rng = np.random.default_rng(3)
    d6 = R.matrix_to_6d(_rotations(rng, 22))[None]
    off = rng.normal(size=(22, 3)) * 0.2
    head = np.array([[0.3, 1.7, -2.0]])
    q, j, root = G.body_outputs(d6, off, head)
    for got, want in zip(M.body_outputs(NUMPY, d6, off, head), (q, j, root), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)  # the graph's form, on numpy
    _, pos = K.forward_kinematics(R.sixd_to_matrix(d6), off)
    np.testing.assert_allclose(j, pos + (head - pos[:, 15])[:, None], atol=1e-12)
    np.testing.assert_allclose(j[:, 15], head, atol=1e-12)
    np.testing.assert_allclose(root, head - pos[:, 15], atol=1e-12)
    np.testing.assert_allclose(q, R.matrix_to_quat(R.sixd_to_matrix(d6)), atol=1e-12)
    d6 = _degenerate_6d(rng, _rotations(rng, 22))[None]  # the fallbacks' branch, on numpy
    for got, want in zip(M.body_outputs(NUMPY, d6, off, head), G.body_outputs(d6, off, head),
                         strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)


# ------------------------------------------------------------------ as an ONNX graph

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")


def _run_graph(fn, *arrays):
    """Build ``fn(ops, *inputs)`` with the ONNX backend, run it in onnxruntime (float32)."""
    from bpg.export.onnx_ops import Builder, value_info
    from onnx import helper

    b = Builder("t")
    ins = [b.input(f"in{i}", a.shape) for i, a in enumerate(arrays)]
    outs = fn(b.ops, *ins)
    outs = outs if isinstance(outs, tuple) else (outs,)
    names = [f"out{i}" for i in range(len(outs))]
    b.nodes += [helper.make_node("Identity", [o.name], [n]) for o, n in zip(outs, names,
                                                                            strict=True)]
    graph = helper.make_graph(b.nodes, "t", [value_info(f"in{i}", a.shape)
                                             for i, a in enumerate(arrays)],
                              [value_info(n, o.shape) for n, o in zip(names, outs,
                                                                      strict=True)], b.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(names, {f"in{i}": a.astype(np.float32) for i, a in enumerate(arrays)})


def test_graph_equals_the_numpy_reference():
    """Each graph form as a float32 ONNX graph against rotations / kinematics / posegraph."""
    rng = np.random.default_rng(4)
    m = _rotations(rng, 64)
    d6 = _degenerate_6d(rng, m)
    (got,) = _run_graph(M.sixd_to_matrix, d6)
    np.testing.assert_allclose(got, R.sixd_to_matrix(d6), atol=2e-6)
    (got,) = _run_graph(M.matrix_to_quat, m)
    want = R.matrix_to_quat(m)
    np.testing.assert_allclose(np.abs((got * want).sum(-1)), 1.0, atol=1e-5)  # q ~ -q at w=0
    np.testing.assert_allclose(got[np.abs(want[:, 0]) > 1e-3], want[np.abs(want[:, 0]) > 1e-3],
                               atol=2e-6)
    q = rng.normal(size=(64, 4))
    (got,) = _run_graph(M.quat_to_matrix, q)
    np.testing.assert_allclose(got, R.quat_to_matrix(q), atol=2e-6)
    local = R.quat_to_matrix(rng.normal(size=(1, 22, 4)))
    off = rng.normal(size=(22, 3)) * 0.2
    g, p = _run_graph(M.forward_kinematics, local, off)
    g_ref, p_ref = K.forward_kinematics(local, off)
    np.testing.assert_allclose(g, g_ref, atol=2e-6)
    np.testing.assert_allclose(p, p_ref, atol=2e-6)
    d6 = R.matrix_to_6d(_rotations(rng, 22))[None] * 1.2
    head = np.array([[0.3, 1.7, -2.0]])
    (q, j, root), (q_ref, j_ref, root_ref) = (_run_graph(M.body_outputs, d6, off, head),
                                              G.body_outputs(d6, off, head))
    np.testing.assert_allclose(np.abs((q * q_ref).sum(-1)), 1.0, atol=1e-5)  # half turns
    np.testing.assert_allclose(j, j_ref, atol=1e-5)
    np.testing.assert_allclose(root, root_ref, atol=1e-5)
    t, w = 20, 6
    quat = R.matrix_to_quat(R.quat_to_matrix(rng.normal(size=(t, 3, 4))))
    pos = rng.normal(size=(t, 3, 3))
    poses = G.sequence_pose_windows(quat, pos, w)[-1:].astype(np.float64)
    (got,) = _run_graph(lambda ops, x: G.window_features(ops, x, w), poses)
    np.testing.assert_allclose(got, G.window_features(NUMPY, poses, w), atol=2e-6)
    _, j, _ = _run_graph(M.body_outputs, d6, off, head[:, None])
    np.testing.assert_allclose(j, j_ref, atol=1e-5)  # the head as (B, 1, 3)
    # degenerate pairs (zero, parallel, NaN): the If's branch with the decode's fallbacks
    d6 = _degenerate_6d(rng, _rotations(rng, 22))[None]
    d6[0, 3] = np.nan
    (q, j, root), (q_ref, j_ref, root_ref) = (_run_graph(M.body_outputs, d6, off, head),
                                              G.body_outputs(d6, off, head))
    assert np.isfinite(q).all() and np.isfinite(j).all()
    np.testing.assert_allclose(np.abs((q * q_ref).sum(-1)), 1.0, atol=1e-5)
    np.testing.assert_allclose(j, j_ref, atol=1e-5)
    np.testing.assert_allclose(root, root_ref, atol=1e-5)


# ------------------------------------------------------------------ training's torch twins

def test_torch_twins_equal_the_numpy_reference():
    torch = pytest.importorskip("torch")
    from bpg.models import torch_geometry as TG

    rng = np.random.default_rng(5)
    d6 = R.matrix_to_6d(_rotations(rng, 22)) * 1.3
    off = rng.normal(size=(22, 3)) * 0.2
    loc_t = TG.sixd_to_matrix(torch.from_numpy(d6[None]))
    np.testing.assert_allclose(loc_t.numpy()[0], R.sixd_to_matrix(d6), atol=1e-12)
    pos_t = TG.forward_kinematics(loc_t, torch.from_numpy(off[None]))
    _, pos = K.forward_kinematics(R.sixd_to_matrix(d6)[None], off)
    np.testing.assert_allclose(pos_t.numpy(), pos - off[0], atol=1e-12)  # root-relative


def test_frame_features_follow_the_written_contract():
    """features.frame_features (= posegraph.frame_features on numpy) against the contract
    spelled out with rotations.matrix_to_6d: per sensor [6D(R), 6D(R_prev^T R), p, p - p_prev]."""
    rng = np.random.default_rng(6)
    rot, prev = R.quat_to_matrix(rng.normal(size=(2, 10, 3, 4)))
    pos, ppos = rng.normal(size=(2, 10, 3, 3))
    want = np.concatenate([R.matrix_to_6d(rot), R.matrix_to_6d(np.swapaxes(prev, -1, -2) @ rot),
                           pos, pos - ppos], -1).reshape(10, 54)
    np.testing.assert_allclose(F.frame_features(rot, pos, prev, ppos), want, atol=1e-15)
    assert F.frame_features(rot.astype(np.float32), pos, prev, ppos).dtype == np.float32
