"""The forms ``bpg bench conv-forms`` times compute the training branches' function (so the
benchmark compares like with like); no timing is asserted."""


from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
torch = pytest.importorskip("torch")


def test_every_branch_form_equals_the_training_forward():
    from bpg.bench.conv_forms import FORM_TOL, branches, check_forms
    from bpg.models.bpg import BPG, EDGE

    torch.manual_seed(3)
    model = BPG(EDGE).eval()
    found = branches(model)
    assert len(found) == 5
    for name, (branch, steps) in found.items():
        errs = check_forms(branch, steps, seed=4)
        assert set(errs) == {"conv", "time-major", "dense"}, name
        assert max(errs.values()) <= FORM_TOL, (name, errs)


def test_a_wrong_form_is_caught(monkeypatch):
    from bpg.bench import conv_forms
    from bpg.models.bpg import BPG, EDGE

    model = BPG(EDGE).eval()
    branch, steps = next(iter(conv_forms.branches(model).values()))
    real = conv_forms.form_outputs

    def off_by_one(*a, **k):
        out = real(*a, **k)
        out["dense"] = out["dense"] + np.float32(1e-3)
        return out

    monkeypatch.setattr(conv_forms, "form_outputs", off_by_one)
    with pytest.raises(RuntimeError, match="dense"):
        conv_forms.check_forms(branch, steps)


def test_l2_chain_models_run():
    import onnxruntime as ort
    from bpg.bench.conv_forms import l2_chain

    x = np.ones((1, 256, 1, 14), np.float32)
    for distinct in (False, True):
        s = ort.InferenceSession(l2_chain(3, distinct), providers=["CPUExecutionProvider"])
        assert s.run(None, {"x": x})[0].shape == (1, 256, 1, 14)


def test_a_prefix_of_the_shipped_file_computes_its_tensor():
    import onnx
    import onnxruntime as ort
    from bpg.bench.conv_forms import default_cuts, prefix
    from bpg.runtime import default_model_path
    from bpg.runtime import posegraph as pg
    from bpg.runtime.metadata import ModelMetadata

    path = default_model_path()
    if not path.is_file():
        pytest.skip(f"no shipped model at {path}")
    model = onnx.load(path)
    meta = ModelMetadata.from_props({p.key: p.value for p in model.metadata_props})
    poses = np.load(Path(__file__).parent / "golden" / "poses.npy")[:1].astype(np.float32)
    feed = {pg.INPUT_POSES: poses, pg.INPUT_REST: np.asarray(meta.rest_offsets, np.float32)}
    want = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        [pg.OUTPUT_ROT6D], feed)[0]
    cuts = default_cuts(model)
    assert [c[0] for c in cuts] == ["pre-processing", "network"]
    data, n = prefix(model, pg.OUTPUT_ROT6D)
    assert 0 < n < len(model.graph.node)
    s = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    got = s.run(None, {k: v for k, v in feed.items() if k in {i.name for i in s.get_inputs()}})[0]
    np.testing.assert_allclose(got, want, atol=1e-6)
    data, n_pre = prefix(model, cuts[0][1])
    assert [i.name for i in ort.InferenceSession(data).get_inputs()] == [pg.INPUT_POSES]
    assert n_pre < n
