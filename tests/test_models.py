"""Models: shapes for every registry name, ablation structure, losses and gradients, size,
ONNX export parity with static shapes, checkpoint round trip."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from bpg.models import bpg as bpg_mod
from bpg.models.losses import LossWeights, bone_symmetry_loss, bpg_loss, make_loss, model_loss
from bpg.models.registry import (
    MODELS,
    TupleOutputs,
    build_model,
    count_parameters,
    load_checkpoint,
    model_spec,
)
from bpg.models.torch_geometry import matrix_to_sixd
from bpg.runtime.skeleton import SYMMETRIC_BONES

torch.set_num_threads(1)

FAST_NAMES = [n for n in MODELS if n != "paper"]


def _x(b: int = 2, seed: int = 0) -> torch.Tensor:
    return torch.randn(b, 40, 54, generator=torch.Generator().manual_seed(seed))


def _batch(b: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, 22, 3, 3, generator=g)
    rot = torch.linalg.qr(q).Q  # random orthonormal matrices
    rot = rot * torch.sign(torch.linalg.det(rot))[..., None, None]
    return {
        "x": _x(b, seed),
        "rot6d": matrix_to_sixd(rot),
        "pos": torch.randn(b, 22, 3, generator=g) * 0.3,
        "offsets": torch.randn(b, 22, 3, generator=g) * 0.1,
    }


def _has(model: torch.nn.Module, cls: type) -> bool:
    return any(isinstance(m, cls) for m in model.modules())


@pytest.mark.parametrize("name", FAST_NAMES)
def test_output_shapes(name: str) -> None:
    model = build_model(name).eval()
    out = model(_x(3))
    assert out["rot6d"].shape == (3, 22, 6)
    if name != "avatarposer":
        assert out["aux_pos"].shape == (3, 22, 3)
        assert torch.allclose(out["aux_pos"][:, 0], torch.zeros(3, 3))  # root-relative


@pytest.mark.slow
def test_paper_config_builds_and_runs() -> None:
    model = build_model("paper").eval()
    n = count_parameters(model)
    assert 150e6 < n < 240e6
    with torch.no_grad():
        out = model(_x(1))
    assert out["rot6d"].shape == (1, 22, 6) and out["aux_pos"].shape == (1, 22, 3)


def test_edge_size_and_avatarposer_size() -> None:
    assert count_parameters(build_model("edge")) <= 3_000_000
    assert abs(count_parameters(build_model("avatarposer")) - 4.12e6) < 0.02e6


def test_ablation_structure() -> None:
    edge = build_model("edge")
    assert _has(edge, bpg_mod.FeatureIntegration) and _has(edge, bpg_mod.SCITree)
    assert _has(edge, bpg_mod.EdgePredictor) and _has(edge, bpg_mod.TrunkGuidance)
    assert edge.pyramid.paths == 2

    m = build_model("edge-vanilla_gcn")
    assert not _has(m, bpg_mod.EdgePredictor) and _has(m, bpg_mod.ModulatedGraphConv)
    for name in ("edge-no_temporal", "edge-no_pyramid"):  # one SCI extractor on the window
        m = build_model(name)
        extractors = [x for x in m.modules() if isinstance(x, bpg_mod.SCIExtractor)]
        assert len(extractors) == 1 and extractors[0].time.t_in == m.config.window
        assert not hasattr(m.pyramid, "frame") and not _has(m, bpg_mod.PlainExtractor)
    m = build_model("edge-no_temporal", temporal_ablation="plain")  # before 2026-12-16
    assert not _has(m, bpg_mod.SCITree) and _has(m, bpg_mod.PlainExtractor)
    m = build_model("edge-no_feature_integration")
    assert not _has(m, bpg_mod.FeatureIntegration) and _has(m, bpg_mod.PlainIntegration)
    m = build_model("edge-no_spatial")
    assert not _has(m, bpg_mod.TrunkGuidance) and m.pyramid.paths == 1
    assert m.pyramid.num_nodes == 22
    m = build_model("edge-no_bone_loss")
    assert m.config.no_bone_loss
    assert sum(p.numel() for p in m.parameters()) == count_parameters(edge)


NEW_BASE = {"canonical_heading": True, "standardize": True, "aux_head": False}


@pytest.mark.parametrize("over", [NEW_BASE, {}, {**NEW_BASE, "no_spatial": True}])
def test_no_temporal_has_the_pyramids_size(over: dict) -> None:
    """``no_temporal`` removes the pyramid's structure, not its capacity: its one extractor
    holds within 2 % of the pyramid's parameters; ``no_pyramid`` (same extractor at
    ``sci_hidden``) stays well below."""
    def pyramid_parameters(name: str) -> int:
        return count_parameters(build_model(name, **over).pyramid)

    pyramid = pyramid_parameters("edge")
    assert abs(pyramid_parameters("edge-no_temporal") / pyramid - 1) < 0.02
    assert pyramid_parameters("edge-no_pyramid") < 0.8 * pyramid


def test_no_temporal_on_the_new_base_runs_and_trains() -> None:
    torch.manual_seed(0)
    model = build_model("edge-no_temporal", **NEW_BASE).train()
    batch = _batch()
    out = model(batch["x"])
    assert set(out) == {"rot6d"} and out["rot6d"].shape == (4, 22, 6)
    total, _ = model_loss(model, out, batch["rot6d"], batch["pos"], batch["offsets"])
    total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all()
               for p in model.pyramid.parameters())


def test_no_bone_loss_without_the_aux_head_is_refused() -> None:
    with pytest.raises(ValueError, match="no_bone_loss with aux_head=false"):
        build_model("edge-no_bone_loss", aux_head=False)
    with pytest.raises(ValueError, match="temporal_ablation"):
        build_model("edge-no_temporal", temporal_ablation="cnn")


def test_old_no_temporal_checkpoint_rebuilds_the_plain_extractor(tmp_path) -> None:
    """A checkpoint written before ``temporal_ablation`` existed has no such key: it is the
    plain CNN, and it loads and predicts as saved."""
    torch.manual_seed(1)
    old = build_model("edge-no_temporal", temporal_ablation="plain").eval()
    spec = model_spec(old)
    del spec["model_config"]["temporal_ablation"]
    path = tmp_path / "old.pt"
    torch.save({**spec, "model_state": old.state_dict()}, path)
    loaded, _ = load_checkpoint(path)
    assert _has(loaded, bpg_mod.PlainExtractor) and loaded.config.temporal_ablation == "plain"
    x = _x(2)
    with torch.no_grad():
        assert torch.equal(loaded(x)["rot6d"], old(x)["rot6d"])
    # a checkpoint of another model without the key keeps today's meaning
    edge = build_model("edge")
    spec = model_spec(edge)
    del spec["model_config"]["temporal_ablation"]
    torch.save({**spec, "model_state": edge.state_dict()}, path)
    assert load_checkpoint(path)[0].config.temporal_ablation == "sci_matched"


def test_eval_is_deterministic() -> None:
    model = build_model("edge").eval()
    x = _x(2)
    with torch.no_grad():
        a, b = model(x), model(x)
    assert torch.equal(a["rot6d"], b["rot6d"]) and torch.equal(a["aux_pos"], b["aux_pos"])


def test_untrained_output_is_near_identity() -> None:
    out = build_model("edge").eval()(_x(2))["rot6d"]
    ident = torch.tensor([1.0, 0, 0, 0, 1, 0])
    assert (out - ident).abs().mean() < 0.5


def test_loss_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    model = build_model("edge").train()
    batch = _batch()
    total, parts = make_loss("edge")(model(batch["x"]), batch)
    assert set(parts) == {"rot", "root", "pos", "aux", "bone"}
    total.backward()
    missing = [n for n, p in model.named_parameters()
               if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert not missing, missing


def _aux_head_grad(name: str, term: str | None = None) -> torch.Tensor:
    torch.manual_seed(0)
    model = build_model(name).train()
    batch = _batch()
    out = model(batch["x"])
    w = LossWeights(rot=0, root=0, pos=0, aux=0) if term == "bone" else None
    total, _ = model_loss(model, out, batch["rot6d"], batch["pos"], batch["offsets"], w)
    if total.requires_grad:
        total.backward()
    g = model.head.out.w.weight.grad
    return torch.zeros(1) if g is None else g


def test_bone_loss_reaches_aux_head_and_flag_removes_it() -> None:
    assert _aux_head_grad("edge", "bone").abs().sum() > 0
    # same weights (same seed), only the flag differs: the bone term contributes nothing
    assert _aux_head_grad("edge-no_bone_loss", "bone").abs().sum() == 0
    full, no_bone = _aux_head_grad("edge"), _aux_head_grad("edge-no_bone_loss")
    assert not torch.allclose(full, no_bone)


def test_bone_symmetry_loss_values() -> None:
    pos = torch.zeros(1, 22, 3)
    assert bone_symmetry_loss(pos) < 1e-5
    # stretch one right bone by 0.1: loss = 0.1 / number of pairs
    (r_parent, r_child), _ = SYMMETRIC_BONES[-1]  # child is a leaf: one bone changes
    pos[0, r_child] = pos[0, r_parent] + torch.tensor([0.1, 0.0, 0.0])
    assert torch.isclose(bone_symmetry_loss(pos), torch.tensor(0.1 / len(SYMMETRIC_BONES)),
                         atol=1e-5)


def test_loss_is_zero_for_perfect_prediction() -> None:
    from bpg.models.torch_geometry import forward_kinematics, sixd_to_matrix

    b = _batch()
    pos = forward_kinematics(sixd_to_matrix(b["rot6d"]), b["offsets"]) + 1.5  # any translation
    aux = pos - pos[:, :1]
    # make the aux target symmetric-free: the bone term is not zero in general, so drop it
    total, parts = bpg_loss({"rot6d": b["rot6d"], "aux_pos": aux}, b["rot6d"], pos,
                            b["offsets"], no_bone_loss=True)
    assert total < 1e-5 and parts["pos"] < 1e-6 and parts["aux"] < 1e-6


def test_avatarposer_loss_has_no_aux_terms() -> None:
    model = build_model("avatarposer")
    batch = _batch()
    total, parts = make_loss("avatarposer")(model(batch["x"]), batch)
    assert set(parts) == {"rot", "root", "pos"}
    total.backward()


def test_avatarposer_last_token_layer_equals_full_encoder() -> None:
    """The final layer computed for the last token alone gives the full encoder's last token."""
    torch.manual_seed(3)
    model = build_model("avatarposer").eval()
    x = torch.randn(4, 40, 54)
    with torch.no_grad():
        h = model.embed(x)
        for layer in model.encoder.layers:  # the slow path, token by token equal to the paper's
            h = layer.norm1(h + layer.self_attn(h, h, h, need_weights=False)[0])
            h = layer.norm2(h + layer.linear2(layer.activation(layer.linear1(h))))
        full = torch.cat([model.root_head(h[:, -1]), model.joint_head(h[:, -1])], 1)
        got = model(x)["rot6d"].reshape(4, -1)
    torch.testing.assert_close(got, full, rtol=1e-5, atol=1e-5)
    # and the window's earlier frames still matter (keys and values come from all of them)
    x2 = x.clone()
    x2[:, 0] += 1.0
    with torch.no_grad():
        assert (model(x2)["rot6d"] - model(x)["rot6d"]).abs().max() > 1e-4


def test_checkpoint_round_trip(tmp_path) -> None:
    model = build_model("edge-no_spatial", dropout=0.1).eval()
    spec = model_spec(model)
    assert spec["model_name"] == "edge-no_spatial" and spec["model_config"]["dropout"] == 0.1
    import json

    json.dumps(spec)
    path = tmp_path / "m.pt"
    torch.save({**spec, "model_state": model.state_dict(), "step": 7}, path)
    loaded, ckpt = load_checkpoint(path)
    assert not loaded.training and ckpt["step"] == 7
    x = _x(2)
    with torch.no_grad():
        assert torch.equal(loaded(x)["rot6d"], model(x)["rot6d"])


@pytest.mark.parametrize("name", FAST_NAMES)
def test_onnx_export_static_and_matches(name: str, tmp_path) -> None:
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from bpg.export.parity import ort_session

    model = TupleOutputs(build_model(name)).eval()
    x = _x(1)
    path = tmp_path / "m.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (x,), str(path), input_names=["x"], dynamo=False,
                          opset_version=17)
    model.eval()  # export restores the wrapper's mode
    graph = onnx.shape_inference.infer_shapes(onnx.load(str(path))).graph
    ops = {n.op_type for n in graph.node}
    assert not ops & {"NonZero", "ScatterND", "ScatterElements", "Where", "Loop", "If"}, ops
    # BPG: every shape static. AvatarPoser's nn.MultiheadAttention exports reshapes computed
    # from Shape ops, so only its inputs and outputs are checked.
    values = list(graph.input) + list(graph.output)
    if name != "avatarposer":
        values += list(graph.value_info)
    for v in values:
        dims = v.type.tensor_type.shape.dim
        assert all(d.HasField("dim_value") for d in dims), v.name
    sess = ort_session(path)
    got = sess.run(None, {"x": x.numpy()})
    with torch.no_grad():
        ref = model(x)
    for g, r in zip(got, ref, strict=True):
        assert np.abs(g - r.numpy()).max() < 1e-4


def test_placement_matrix_builds_symmetric_expressive_edges() -> None:
    from bpg.runtime.skeleton import BONES, adjacency

    place, n_skel = bpg_mod._placement()
    assert place.shape == (253, 484) and n_skel == 43
    iu, ju = np.triu_indices(22)
    skel = adjacency(self_loops=True)[iu, ju] > 0
    pairs = list(zip(iu[skel], ju[skel], strict=True)) + list(
        zip(iu[~skel], ju[~skel], strict=True))
    vec = torch.randn(2, 253, generator=torch.Generator().manual_seed(0))
    upper = torch.zeros(2, 22, 22)
    for k, (i, j) in enumerate(pairs):
        upper[:, i, j] = vec[:, k]
    a = (vec @ place).reshape(2, 22, 22)
    assert torch.allclose(a, upper + upper.transpose(1, 2))
    # the first 43 values land exactly on the skeleton (bones and self loops)
    a_ds = (vec[:, :43] @ place[:43]).reshape(2, 22, 22)
    mask = torch.from_numpy(adjacency(self_loops=True)) > 0
    assert (a_ds[:, ~mask] == 0).all() and (a_ds[:, mask] != 0).all()
    assert len(BONES) + 22 == 43


def test_trunk_and_limb_nodes_are_placed_on_their_joints() -> None:
    from bpg.runtime.skeleton import LIMB_JOINTS, TRUNK_JOINTS

    order = list(TRUNK_JOINTS) + list(LIMB_JOINTS)
    idx = build_model("edge").to_joint_order.tolist()
    assert [order[k] for k in idx] == list(range(22))


def test_trunk_and_limb_pyramids_are_independent() -> None:
    """The two paths of the grouped pyramid have separate weights: trunk node features do not
    depend on the limb path's weights."""
    model = build_model("edge").eval()
    pyr = model.pyramid
    f = model.integrate(_x(2))
    trunk = pyr(f)[:, :11]
    trunk.square().sum().backward()
    for lin in (pyr.frame.time, pyr.clip.time, pyr.current.time):
        assert lin.weight.grad[0].abs().sum() > 0 and lin.weight.grad[1].abs().sum() == 0
    conv = pyr.frame.tree.block.phi_psi.net[1]  # groups: even-trunk, even-limb, odd-trunk, odd-limb
    g = conv.weight.grad.reshape(4, -1)
    assert g[0].abs().sum() > 0 and g[2].abs().sum() > 0
    assert g[1].abs().sum() == 0 and g[3].abs().sum() == 0


@pytest.mark.slow
def test_onnx_dynamo_export_matches() -> None:
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    import tempfile

    model = TupleOutputs(build_model("edge")).eval()
    x = _x(1)
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        path = f"{tmp}/m.onnx"
        torch.onnx.export(model, (x,), path, input_names=["x"], dynamo=True)
        model.eval()
        got = ort.InferenceSession(path, providers=["CPUExecutionProvider"]).run(
            None, {"x": x.numpy()})
    with torch.no_grad():
        ref = model(x)
    for g, r in zip(got, ref, strict=True):
        assert np.abs(g - r.numpy()).max() < 1e-4


def test_head_frame_position_loss_counts_the_pelvis_to_head_chain() -> None:
    """A spine error moves the legs relative to the head (what head-pinned MPJPE sees) but
    not relative to the pelvis: only the head-frame position loss counts it on the legs."""
    from bpg.models.losses import POS_FRAMES
    from bpg.models.torch_geometry import forward_kinematics, sixd_to_matrix
    from bpg.runtime.skeleton import HEAD_JOINT

    b = _batch()
    target = forward_kinematics(sixd_to_matrix(b["rot6d"]), b["offsets"]) + 0.7
    pred = b["rot6d"].clone()
    pred[:, 3] = torch.tensor([0.9, 0.3, 0.0, -0.3, 0.9, 0.1])  # spine1 bent
    out = {"rot6d": pred}
    _, root = bpg_loss(out, b["rot6d"], target, b["offsets"])
    _, root_explicit = bpg_loss(out, b["rot6d"], target, b["offsets"], pos_frame="root")
    _, head = bpg_loss(out, b["rot6d"], target, b["offsets"], pos_frame="head")
    assert torch.equal(root["pos"], root_explicit["pos"])
    p = forward_kinematics(sixd_to_matrix(pred), b["offsets"])
    h = HEAD_JOINT
    by_hand = ((p - p[:, h:h + 1]) - (target - target[:, h:h + 1])).abs().mean()
    assert torch.isclose(head["pos"], by_hand)
    legs = [1, 2, 4, 5, 7, 8, 10, 11]  # below the spine: the pelvis-frame error there is zero
    assert (p - p[:, :1] - (target - target[:, :1]))[:, legs].abs().max() < 1e-5
    assert ((p - p[:, h:h + 1]) - (target - target[:, h:h + 1]))[:, legs].abs().max() > 1e-2
    assert set(POS_FRAMES) == {"root", "head"}
    with pytest.raises(ValueError, match="pos_frame"):
        bpg_loss(out, b["rot6d"], target, b["offsets"], pos_frame="hips")
