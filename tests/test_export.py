"""Export, structural checks, parity, quantisation and golden-file generation (export/)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

torch = pytest.importorskip("torch")

from bpg.export import checks  # noqa: E402
from bpg.export.checks import ExportCheckError, check_model, check_model_file  # noqa: E402
from bpg.export.onnx_export import (  # noqa: E402
    DEFAULT_OPSET,
    export_model,
    metadata_from_checkpoint,
    weights_sha256,
)
from bpg.export.parity import (  # noqa: E402
    TOL_6D,
    TOL_FK_MM,
    cache_available,
    onegraph_parity,
    ort_outputs,
    ort_rot6d,
    random_pose_windows,
    random_windows,
    real_pose_windows,
    torch_rot6d,
    torch_vs_onnx,
)
from bpg.export.standin import standin_model  # noqa: E402
from bpg.runtime.metadata import BANDAI_LICENCE, ModelMetadata  # noqa: E402
from bpg.runtime.posegraph import NUMPY, window_features  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
CACHE = Path(os.environ.get("BPG_CACHE", REPO / "cache"))
SHIPPED = Path(os.environ.get("BPG_EDGE_ONNX", REPO / "runtime" / "assets" / "bpg_edge.onnx"))


def _rest() -> np.ndarray:
    rest = np.zeros((22, 3))
    rest[1:, 1] = -0.1
    rest[1:, 0] = np.linspace(-0.1, 0.1, 21)
    return rest


def _meta(window: int = 40, **kw) -> ModelMetadata:
    base = dict(config="standin", window=window, fps=30.0, rest_offsets=_rest().tolist(),
                training_data="test", licence=BANDAI_LICENCE, weights_sha256="0" * 64,
                git_commit="unknown", export_date="2026-01-01T00:00:00Z")
    base.update(kw)
    return ModelMetadata(**base)


def _real_test_windows(n: int) -> np.ndarray:
    if not cache_available(CACHE):
        pytest.skip(f"no motion cache at {CACHE / 'bandai'} (run `bpg data prepare`)")
    try:
        return real_pose_windows(n, "test", CACHE)[1]["x"]
    except (FileNotFoundError, ImportError) as e:
        pytest.skip(f"test split unavailable: {e}")


# ----------------------------------------------------------------------------- exported edge

def _edge_model():
    """The registry's 'edge' BPG with random weights, or the stand-in until it exists."""
    try:
        from bpg.models.registry import build_model
    except ImportError:
        return standin_model(seed=0), False
    torch.manual_seed(0)
    return build_model("edge").eval(), True


@pytest.fixture(scope="module")
def edge_export(tmp_path_factory):
    """Export a random-weight edge model through the `bpg export` CLI (with --int8)."""
    model, is_registry = _edge_model()
    out_dir = tmp_path_factory.mktemp("edge")
    out = out_dir / "edge.onnx"
    metrics = {"mpjpe_cm": 1.23, "split": "test"}
    if is_registry:
        from bpg.models.registry import model_spec
        from bpg.runtime.tools.cli import main

        ckpt = {**model_spec(model), "model_state": model.state_dict(),
                "rest_offsets": torch.as_tensor(_rest(), dtype=torch.float32), "fps": 30.0,
                "window": 40, "training_data": "bandai train split", "metrics": metrics,
                "samples_seen": 0}
        torch.save(ckpt, out_dir / "edge.pt")
        assert main(["export", str(out_dir / "edge.pt"), "--out", str(out), "--int8"]) == 0
    else:
        ckpt = {"model_name": "standin", "rest_offsets": _rest(), "fps": 30.0, "window": 40,
                "training_data": "bandai train split", "metrics": metrics}
        export_model(model, metadata_from_checkpoint(model, ckpt), out)
        from bpg.export.quantize import quantize_dynamic_int8

        quantize_dynamic_int8(out, out.with_suffix(".int8.onnx"))
    return model, out, metrics


def test_export_is_one_checked_static_file(edge_export):
    model, path, metrics = edge_export
    assert sorted(p.name for p in path.parent.iterdir() if p.suffix != ".pt") == [
        "edge.int8.onnx", "edge.onnx"], "no external-data sidecar files"
    meta = check_model_file(path, precision="fp32")
    proto = onnx.load(str(path))
    assert [(o.domain, o.version) for o in proto.opset_import] == [("", DEFAULT_OPSET)]
    def dims(vi):
        return [d.dim_value for d in vi.type.tensor_type.shape.dim]

    assert [(i.name, dims(i)) for i in proto.graph.input] == [
        ("poses", [1, 42, 3, 7]), ("rest_offsets", [22, 3])]
    assert [(o.name, dims(o)) for o in proto.graph.output] == [
        ("local_quat", [1, 22, 4]), ("joints", [1, 22, 3]), ("root_trans", [1, 3]),
        ("rot6d", [1, 22, 6])]
    # the lean network: 1xk convolutions only; no element-indexed gathers on activations
    # (replication pads are constant products); the only gathers place each graph layer's
    # predicted edge values (one row of at most 22 * 22 values) into its 22 x 44 matrix
    net = [n for n in proto.graph.node if n.name.startswith("net/")]
    inits = {i.name: i for i in proto.graph.initializer}
    inferred = onnx.shape_inference.infer_shapes(proto)
    shapes = {v.name: dims(v) for v in inferred.graph.value_info}
    gathers = [n for n in net if n.op_type.startswith("Gather")]
    assert all(n.op_type == "Gather" for n in gathers), [n.op_type for n in gathers]
    for n in gathers:
        assert n.input[1] in inits and np.prod(inits[n.input[1]].dims) == 22 * 44
        data = shapes[n.input[0]]
        assert len(data) == 2 and data[0] == 1 and data[1] <= 22 * 22, data
    kernels = [next(list(a.ints) for a in n.attribute if a.name == "kernel_shape")
               for n in net if n.op_type == "Conv"]
    assert kernels and all(k[0] == 1 and len(k) == 2 for k in kernels if k != [1]), kernels
    # every metadata field filled from the checkpoint and the export environment
    assert meta.window == 40 and meta.fps == 30.0 and meta.precision == "fp32"
    assert meta.licence == BANDAI_LICENCE and meta.training_data == "bandai train split"
    assert meta.metrics == metrics
    assert meta.weights_sha256 == weights_sha256(model.state_dict())
    assert meta.git_commit and meta.export_date.endswith("Z")
    np.testing.assert_allclose(meta.rest_offsets, _rest())


def test_parity_random_windows(edge_export):
    model, path, _ = edge_export
    res = torch_vs_onnx(model, path, random_windows(64, seed=3), check_model_file(path)
                        .rest_offsets)
    assert res.max_abs_6d <= TOL_6D and res.max_fk_mm <= TOL_FK_MM, res


def test_parity_real_windows(edge_export):
    model, path, _ = edge_export
    x = _real_test_windows(64)
    res = torch_vs_onnx(model, path, x, check_model_file(path).rest_offsets)
    assert res.max_abs_6d <= TOL_6D and res.max_fk_mm <= TOL_FK_MM, res


def test_int8_copy_is_checked_and_carries_metadata(edge_export):
    _, path, _ = edge_export
    q = path.with_suffix(".int8.onnx")
    meta_q = check_model_file(q, precision="int8")
    meta = check_model_file(path)
    assert meta_q.weights_sha256 == meta.weights_sha256 and meta_q.metrics == meta.metrics
    ops = {n.op_type for n in onnx.load(str(q)).graph.node}
    assert "MatMulInteger" in ops and "ConvInteger" not in ops
    x = random_windows(4, seed=5)
    assert np.isfinite(ort_rot6d(q, x)).all()


def test_metrics_file_overrides_checkpoint(tmp_path):
    from bpg.export.onnx_export import load_metrics_file

    p = tmp_path / "eval.json"
    p.write_text(json.dumps({"metrics": {"mpjpe_cm": 4.5}, "command": "bpg eval"}))
    model = standin_model()
    ckpt = {"model_name": "x", "rest_offsets": _rest(), "fps": 60, "window": 40,
            "metrics": {"mpjpe_cm": 9.0}}
    meta = metadata_from_checkpoint(model, ckpt, metrics=load_metrics_file(p))
    assert meta.metrics == {"mpjpe_cm": 4.5}
    with pytest.raises(ValueError, match="rest_offsets"):
        metadata_from_checkpoint(model, {"model_name": "x", "fps": 60, "window": 40})


# ----------------------------------------------------------------------------- tiny model

@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    model = standin_model(seed=1)
    path = export_model(model, _meta(), tmp_path_factory.mktemp("tiny") / "tiny.onnx")
    return model, path


def test_tiny_model_matches_onnx_reference_evaluator(tiny_export):
    from onnx.reference import ReferenceEvaluator

    model, path = tiny_export
    poses = random_pose_windows(4, seed=7)
    x = window_features(NUMPY, poses.astype(np.float64), 40).astype(np.float32)
    ref = ReferenceEvaluator(str(path))
    rest = _rest().astype(np.float32)
    got = [ref.run(None, {"poses": poses[i:i + 1], "rest_offsets": rest}) for i in range(4)]
    np.testing.assert_allclose(np.concatenate([g[3] for g in got]), torch_rot6d(model, x),
                               atol=1e-5)
    outs = ort_outputs(path, poses, rest)
    for k, name in enumerate(("local_quat", "joints", "root_trans", "rot6d")):
        np.testing.assert_allclose(outs[name], np.concatenate([g[k] for g in got]), atol=1e-5)


def test_torchscript_fallback_exporter_also_passes(tiny_export, tmp_path):
    model, _ = tiny_export
    path = export_model(model, _meta(), tmp_path / "ts.onnx", exporter="torchscript")
    check_model_file(path)
    x = random_windows(8, seed=2)
    assert torch_vs_onnx(model, path, x, _rest()).ok()


def test_failed_check_leaves_previous_file(tiny_export, tmp_path, monkeypatch):
    import bpg.export.onnx_export as ox

    model, _ = tiny_export
    out = tmp_path / "m.onnx"
    out.write_bytes(b"previous")

    def boom(*a, **k):
        raise ExportCheckError("synthetic failure")

    monkeypatch.setattr(ox, "check_model", boom)
    with pytest.raises(ExportCheckError, match="synthetic"):
        export_model(model, _meta(), out)
    assert out.read_bytes() == b"previous" and sorted(os.listdir(tmp_path)) == ["m.onnx"]


def test_equivalence_check_refuses_a_slightly_wrong_graph(tmp_path, monkeypatch):
    """The export check compares the written graph with the training forward on real motion:
    one network weight off by 0.1 % is refused (and nothing is written), the exact graph
    passes."""
    import bpg.export.bpg_graph as bg

    model, is_registry = _edge_model()
    if not is_registry:
        pytest.skip("needs the registry's edge model (export/bpg_graph.py writes it)")
    meta = _meta(config="edge")
    export_model(model, meta, tmp_path / "exact.onnx")
    exact = bg.network_graph

    def off_by_a_little(m):
        graph = exact(m)
        big = max(graph.graph.initializer, key=lambda t: int(np.prod(t.dims)))
        big.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(big) * 1.001, big.name))
        return graph

    monkeypatch.setattr(bg, "network_graph", off_by_a_little)
    with pytest.raises(ExportCheckError, match="differs from the training forward"):
        export_model(model, meta, tmp_path / "wrong.onnx")
    assert not (tmp_path / "wrong.onnx").exists()


def test_sample_clip_windows_are_the_clip_turned_rigidly():
    """The check's windows: unit quaternions, every heading, and each window a rigid yaw
    turn + floor shift of the clip (heights and the hands' place in the head's frame kept)."""
    from bpg.export.parity import _sample_clip_stream, sample_clip_pose_windows
    from bpg.runtime.posegraph import sequence_pose_windows
    from bpg.runtime.rotations import heading_angle, quat_to_matrix

    got = sample_clip_pose_windows(8, 40, 30.0).astype(np.float64)
    quat, pos = _sample_clip_stream(30.0)
    wins = sequence_pose_windows(quat, pos, 40).astype(np.float64)
    plain = wins[np.linspace(40, len(wins) - 1, 8).astype(np.int64)]
    assert np.abs(np.linalg.norm(got[..., 3:], axis=-1) - 1).max() < 1e-6
    np.testing.assert_allclose(got[..., 1], plain[..., 1], atol=1e-5)  # heights

    def hands_in_head(w):
        head_r = quat_to_matrix(w[..., 0:1, 3:])
        return (np.swapaxes(head_r, -1, -2) @ (w[..., 1:, :3] - w[..., 0:1, :3])[..., None])

    np.testing.assert_allclose(hands_in_head(got), hands_in_head(plain), atol=1e-5)
    turns = heading_angle(quat_to_matrix(got[:, -1, 0, 3:])) - heading_angle(
        quat_to_matrix(plain[:, -1, 0, 3:]))
    assert np.ptp(np.mod(turns, 2 * np.pi)) > 2.0  # not one heading


def test_export_rejects_wrong_output_shape(tmp_path):
    class Bad(torch.nn.Module):
        def forward(self, x):
            return {"rot6d": x[:, :22, :6].reshape(1, 6, 22)}

    with pytest.raises(ValueError, match=r"\(1, 22, 6\)"):
        export_model(Bad(), _meta(), tmp_path / "bad.onnx")


def test_static_quantisation_passes_checks(tiny_export, tmp_path):
    from bpg.export.quantize import quantize_static_qdq

    _, path = tiny_export
    q = quantize_static_qdq(path, tmp_path / "qdq.onnx", random_windows(16, seed=4))
    assert check_model_file(q).precision == "int8"
    ops = {n.op_type for n in onnx.load(str(q)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops


def test_make_golden_random_mechanism(tmp_path):
    from bpg.export.make_golden import GOLDEN_TOL, file_sha256, main

    assert main(["--random", "--out", str(tmp_path), "--n", "3"]) == 0
    man = json.loads((tmp_path / "manifest.json").read_text())
    model = tmp_path / "random_model.onnx"
    assert man["onnx_sha256"] == file_sha256(model) and man["num_windows"] == 3
    x = np.load(tmp_path / "poses.npy")
    exp = np.load(tmp_path / "expected_joints.npy")
    assert x.shape == (3, 42, 3, 7) and exp.shape == (3, 22, 3)
    rest = np.load(tmp_path / "rest_offsets.npy")
    assert np.abs(ort_outputs(model, x, rest)["joints"] - exp).max() <= GOLDEN_TOL


# ----------------------------------------------------------------------------- check failures

def _good_model(
    in_dims=(1, 40, 54), out_dims=(1, 22, 6), meta: ModelMetadata | None = None,
    extra_nodes=(), extra_inits=(), out_name="rot6d", opsets=None, matmul_rows=54,
) -> onnx.ModelProto:
    """features -> ReduceMean(time) -> MatMul(W) -> Reshape -> rot6d, with metadata."""
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(size=(matmul_rows, 132)).astype(np.float32), "W")
    shape = numpy_helper.from_array(np.array([1, 22, 6], dtype=np.int64), "shape")
    axes = numpy_helper.from_array(np.array([1], dtype=np.int64), "axes")
    nodes = [
        helper.make_node("ReduceMean", ["features", "axes"], ["m"], keepdims=0, name="mean"),
        helper.make_node("MatMul", ["m", "W"], ["h"], name="mm"),
        helper.make_node("Reshape", ["h", "shape"], ["r"], name="reshape"),
        *extra_nodes,
    ]
    last = nodes[-1].output[0] if extra_nodes else "r"
    nodes.append(helper.make_node("Identity", [last], ["rot6d"], name="out"))
    graph = helper.make_graph(
        nodes, "g",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, [1, 40, 54])],
        [helper.make_tensor_value_info("rot6d", TensorProto.FLOAT, list(out_dims))],
        initializer=[w, shape, axes, *extra_inits],
    )
    core = helper.make_model(
        graph, opset_imports=opsets or [helper.make_opsetid("", 18)], ir_version=9
    )
    from bpg.export.onegraph import assemble

    model = assemble(core, _meta())  # the one-graph file around this network
    del model.metadata_props[:]
    if meta is not False:
        helper.set_model_props(model, (meta or _meta()).to_props())
    if in_dims != (1, 40, 54):  # make the graph input's shape what the test asks for
        dim = model.graph.input[0].type.tensor_type.shape.dim
        for d, v in zip(dim, in_dims, strict=False):
            d.Clear()
            if isinstance(v, str):
                d.dim_param = v
            elif v is not None:
                d.dim_value = v
    if out_name != "rot6d":
        model.graph.output[3].name = out_name

        def rename(graph):  # the If branches of the decode read rot6d too
            for n in graph.node:
                n.input[:] = [out_name if i == "rot6d" else i for i in n.input]
                n.output[:] = [out_name if o == "rot6d" else o for o in n.output]
                for a in n.attribute:
                    if a.type == onnx.AttributeProto.GRAPH:
                        rename(a.g)

        rename(model.graph)
    return model


def test_good_hand_made_model_passes():
    assert check_model(_good_model()).config == "standin"


@pytest.mark.parametrize("dims", [("batch", 42, 3, 7), (1, None, 3, 7)])
def test_dynamic_input_dimension_fails(dims):
    with pytest.raises(ExportCheckError, match="dimension"):
        check_model(_good_model(in_dims=dims))


def test_unknown_intermediate_shape_fails():
    # Reshape to a runtime-computed shape: inference knows the rank but not the dims
    extra = [
        helper.make_node("Shape", ["r"], ["s"], name="shape_of"),
        helper.make_node("Reshape", ["r", "s"], ["r2"], name="dyn_reshape"),
    ]
    with pytest.raises(ExportCheckError, match="r2"):
        check_model(_good_model(extra_nodes=extra, out_dims=(1, 22, 6)))


def test_non_default_domain_fails():
    extra = [helper.make_node("Relu", ["r"], ["r2"], domain="com.example", name="custom")]
    m = _good_model(extra_nodes=extra, opsets=[helper.make_opsetid("", 18),
                                               helper.make_opsetid("com.example", 1)])
    with pytest.raises(ExportCheckError, match="com.example"):
        checks.check_domains(m, checks.DEFAULT_DOMAINS)
    with pytest.raises(ExportCheckError):
        check_model(m)


def test_com_microsoft_only_allowed_for_int8():
    extra = [helper.make_node("Gelu", ["r"], ["r2"], domain="com.microsoft", name="gelu")]
    ops = [helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)]
    m = _good_model(extra_nodes=extra, opsets=ops)
    with pytest.raises(ExportCheckError, match="com.microsoft"):
        checks.check_domains(m, checks.DEFAULT_DOMAINS)
    checks.check_domains(m, checks.DEFAULT_DOMAINS | checks.INT8_EXTRA_DOMAINS)


@pytest.mark.parametrize("op", ["ScatterND", "NonZero", "Compress"])
def test_data_dependent_ops_fail(op):
    if op == "ScatterND":
        idx = numpy_helper.from_array(np.zeros((1, 1), dtype=np.int64), "idx")
        upd = numpy_helper.from_array(np.zeros((1, 22, 6), dtype=np.float32), "upd")
        m = _good_model(extra_nodes=[helper.make_node(op, ["r", "idx", "upd"], ["r2"])],
                        extra_inits=[idx, upd])
    elif op == "NonZero":
        m = _good_model(extra_nodes=[
            helper.make_node("NonZero", ["r"], ["nz"]),
            helper.make_node("Cast", ["nz"], ["nzf"], to=TensorProto.FLOAT),
            helper.make_node("ReduceSum", ["nzf"], ["s"], keepdims=0),
            helper.make_node("Add", ["r", "s"], ["r2"]),
        ])
    else:
        cond = numpy_helper.from_array(np.ones(22, dtype=bool), "cond")
        m = _good_model(extra_nodes=[helper.make_node(op, ["r", "cond"], ["r2"], axis=1)],
                        extra_inits=[cond])
    with pytest.raises(ExportCheckError, match=op):
        checks.check_forbidden_ops(m)
    with pytest.raises(ExportCheckError):
        check_model(m)


def test_missing_metadata_fails():
    with pytest.raises(ExportCheckError, match="no bpg metadata"):
        check_model(_good_model(meta=False))


def test_invalid_metadata_fails():
    m = _good_model()
    for p in m.metadata_props:
        if p.key == "bpg.rest_offsets":
            p.value = json.dumps([[0.0, 0.0, 0.0]] * 5)
    with pytest.raises(ExportCheckError, match="rest_offsets"):
        check_model(m)


def test_metadata_window_must_match_input():
    with pytest.raises(ExportCheckError, match="input 'poses' has shape"):
        check_model(_good_model(meta=_meta(window=60)))


def test_output_name_must_match_metadata():
    with pytest.raises(ExportCheckError, match="one-graph file has"):
        check_model(_good_model(out_name="pose"))


def test_checker_failure_is_reported():
    m = _good_model()
    next(n for n in m.graph.node if n.name == "net/mm").input[1] = "undefined_weight"
    with pytest.raises(ExportCheckError, match="onnx.checker"):
        check_model(m)


def test_strict_shape_inference_failure_is_reported():
    with pytest.raises(ExportCheckError, match="(shape inference|checker)"):
        check_model(_good_model(matmul_rows=50))  # (1,54) @ (50,132)


def test_external_data_file_fails(tmp_path):
    m = _good_model()
    path = tmp_path / "ext.onnx"
    onnx.save_model(m, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                    location="ext.data", size_threshold=0)
    with pytest.raises(ExportCheckError, match="external data"):
        check_model_file(path)


def test_precision_mismatch_fails():
    with pytest.raises(ExportCheckError, match="precision"):
        check_model(_good_model(), precision="int8")


# ----------------------------------------------------------------------------- shipped model

#: The model shipped until 2026-12-16 as the last commit that ships it holds it (a one-graph
#: file whose schema-1 original is in git history, export/recover_checkpoint.LEGACY_FILES),
#: and its training steps (1,000,064 samples at batch 128).
FORMER_SHIPPED = ("f2920af0b65f64538fe1c8c564eaabba99185884", "runtime/assets/bpg_edge.onnx")
FORMER_SHIPPED_STEPS = 7813


def test_one_graph_weights_recover_bit_exactly(tmp_path):
    """A one-graph file gives back the exact weights it was exported from (its
    bpg.weights_sha256, through its schema-1 original in git history), and a wrong step count
    is refused rather than guessed; a file without a known original is refused too (the
    shipped one since 2026-12-16: its checkpoint is the run's, docs/export.md)."""
    import subprocess

    from bpg.export.recover_checkpoint import RecoveryError, main, recover
    from bpg.models.registry import load_checkpoint

    rev, rel = FORMER_SHIPPED
    former = tmp_path / "former.onnx"
    former.write_bytes(subprocess.run(["git", "show", f"{rev}:{rel}"], cwd=REPO, check=True,
                                      capture_output=True).stdout)
    out = tmp_path / "edge.pt"
    assert main([str(former), "--out", str(out), "--steps", str(FORMER_SHIPPED_STEPS)]) == 0
    model, ckpt = load_checkpoint(out)
    meta = check_model_file(former)
    assert weights_sha256(model.state_dict()) == meta.weights_sha256
    np.testing.assert_allclose(ckpt["rest_offsets"].numpy(), meta.rest_offsets, atol=0)
    with pytest.raises(RecoveryError, match="steps"):
        recover(former, FORMER_SHIPPED_STEPS + 1)
    if SHIPPED.is_file():
        with pytest.raises(RecoveryError, match="no schema-1 file"):
            recover(SHIPPED, 7300)


@pytest.mark.slow
def test_shipped_model_parity_on_1000_test_windows():
    if not SHIPPED.is_file():
        pytest.skip(f"no shipped model at {SHIPPED}")
    ckpt_path = Path(os.environ.get("BPG_EDGE_CHECKPOINT", SHIPPED.with_suffix(".pt")))
    if not ckpt_path.is_file():
        pytest.skip("the shipped one-graph file's weights cannot be recovered from it: set "
                    "BPG_EDGE_CHECKPOINT to the checkpoint it was exported from (docs/export.md)")
    from bpg.models.registry import load_checkpoint

    meta = check_model_file(SHIPPED)
    model, _ = load_checkpoint(ckpt_path)
    assert weights_sha256(model.state_dict()) == meta.weights_sha256, (
        "checkpoint is not the one the shipped ONNX was exported from")
    _real_test_windows(1)  # skips without the cache
    poses, batch = real_pose_windows(1000, "test", CACHE, meta.window)
    assert len(poses) >= 1000
    res = onegraph_parity(model, SHIPPED, poses, batch["x"])
    assert res["max_abs_6d_vs_training_forward"] <= 1e-5, res
    assert res["max_joint_mm_vs_training_forward"] <= TOL_FK_MM, res


def test_cli_missing_checkpoint_fails_cleanly(tmp_path, capsys):
    from bpg.runtime.tools.cli import main

    rc = main(["export", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "m.onnx")])
    assert rc == 1 and not (tmp_path / "m.onnx").exists()


def test_eval_predictor_runs_one_graph_files(tiny_export):
    """`bpg eval` on a one-graph file: feature windows in, the network's rot6d out."""
    from bpg.models.evaluate import onnx_predictor

    model, path = tiny_export
    predict, info = onnx_predictor(path)
    x = random_windows(6, seed=9)
    np.testing.assert_allclose(predict(x), torch_rot6d(model, x), atol=1e-5)
    assert info["window"] == 40


# ----------------------------------------------------------------------------- registry

def _registry_variants():
    from bpg.models.registry import MODELS

    out = [(n, {}) for n in MODELS if n != "paper"]
    out += [("edge-no_temporal", {"temporal_ablation": "plain"})]  # its checkpoints before 12-16
    out += [("edge", {"canonical_heading": True, "standardize": True}),
            ("edge", {"joint_head": True, "non_local": True, "frame_skip": True,
                      "aux_head": False}),
            ("avatarposer", {"canonical_heading": True, "standardize": True})]
    return out


def _random_model(name, over):
    from bpg.models.registry import build_model

    torch.manual_seed(0)
    m = build_model(name, **over).eval()
    with torch.no_grad():
        for mod in m.modules():  # statistics away from their identity defaults
            if isinstance(mod, torch.nn.BatchNorm1d):
                mod.running_mean.uniform_(-0.5, 0.5)
                mod.running_var.uniform_(0.5, 2.0)
            if type(mod).__name__ == "Standardizer":
                mod.mean.uniform_(-0.3, 0.3)
                mod.std.uniform_(0.5, 2.0)
    return m


def test_every_registry_config_has_an_exact_lean_form():
    from bpg.export.lean import lean_network

    x = torch.from_numpy(random_windows(4, seed=12))
    for name, over in _registry_variants():
        if name == "edge-no_bone_loss" or (name == "avatarposer" and not over):
            continue  # the same networks as edge / the heading-frame AvatarPoser
        m = _random_model(name, over)
        lean = lean_network(m, x)  # raises if it differs by more than 1e-5
        with torch.no_grad():
            assert torch.equal(lean(x), lean(x))


@pytest.mark.slow
def test_every_registry_config_exports(tmp_path):
    for i, (name, over) in enumerate(_registry_variants()):
        m = _random_model(name, over)
        meta = metadata_from_checkpoint(m, {"model_name": name, "rest_offsets": _rest(),
                                            "fps": 30.0, "window": 40})
        path = export_model(m, meta, tmp_path / f"{i}.onnx")  # checks + 1e-5 equivalence
        assert check_model_file(path).config == name


def test_direct_network_graph_is_exact_for_the_structures_it_knows():
    """export/bpg_graph.py writes the edge family op by op: each such graph equals the
    training forward (<= 1e-5 on 6D) on random windows, BatchNorm and standardisation
    statistics randomised; every other config is left to the torch lean form (None)."""
    import onnxruntime as ort
    from bpg.export.bpg_graph import network_graph

    x = random_windows(4, seed=13)
    written = []
    extra = [("edge", {"standardize": True}), ("edge", {"canonical_heading": True})]
    for name, over in _registry_variants() + extra:
        m = _random_model(name, over)
        g = network_graph(m)
        if g is None:
            continue
        onnx.checker.check_model(g, full_check=True)
        sess = ort.InferenceSession(g.SerializeToString(), providers=["CPUExecutionProvider"])
        got = np.concatenate([sess.run(None, {"features": x[i:i + 1]})[0] for i in range(4)])
        with torch.no_grad():
            want = m(torch.from_numpy(x))["rot6d"].numpy()
        assert np.abs(got - want).max() <= 1e-5, (name, over)
        written.append((name, tuple(over)))
    assert ("edge", ()) in written and ("edge-large", ()) in written
    assert ("edge-vanilla_gcn", ()) in written and ("edge", ("standardize",)) in written
    assert ("edge", ("canonical_heading",)) in written
    assert ("edge", ("canonical_heading", "standardize")) in written
    assert network_graph(_random_model("edge", {"joint_head": True})) is None
    assert network_graph(_random_model("avatarposer", {})) is None


@pytest.mark.parametrize("heading", [False, True])
def test_standardisation_of_a_channel_far_from_its_std_stays_exact(heading):
    """A trained standardiser has channels hundreds of stds from zero (a rotation-velocity
    entry: mean ~1, std ~0.002): folding that mean into the embedding's bias cancels in float32;
    the writers centre those channels first (lean.split_mean), the direct graph and the
    torch lean form alike, and stay within 1e-5 of the training forward."""
    import onnxruntime as ort
    from bpg.export.bpg_graph import network_graph
    from bpg.export.lean import lean_network

    m = _random_model("edge", {"standardize": True, "canonical_heading": heading})
    x = random_windows(4, seed=21)
    far = [6, 10, 13, 24, 28]  # untouched by the heading turn (velocity diagonals, head y)
    with torch.no_grad():
        m.input_frame.standardizer.mean[far] = 0.9998
        m.input_frame.standardizer.std[far] = 2e-5  # sharper than trained stats: a clear
        x[..., far] = 0.9998 + 4e-5 * np.tanh(x[..., far])  # failure if folded whole
        want = m(torch.from_numpy(x))["rot6d"].numpy()
    g = network_graph(m)
    sess = ort.InferenceSession(g.SerializeToString(), providers=["CPUExecutionProvider"])
    got = np.concatenate([sess.run(None, {"features": x[i:i + 1]})[0] for i in range(4)])
    assert np.abs(got - want).max() <= 1e-5
    lean_network(m, torch.from_numpy(x))  # raises if it differs by more than 1e-5

