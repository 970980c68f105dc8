"""`bpg eval` on synthetic caches: the oracle scores zero, trivial/torch/ONNX paths agree."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from bpg.models import dataset as D
from bpg.models import evaluate as E
from bpg.models import train as T

sys.path.insert(0, str(Path(__file__).parent))
from _train_synth import TinyNet, tiny_factory, tiny_loss, write_cache  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalcache")
    return root / "cache", write_cache(root / "cache", n_train=3, n_val=1, n_test=2, frames=50)


def test_oracle_predictions_score_zero(cache):
    cache_dir, lists = cache
    for s in D.load_sequences(cache_dir, str(lists["test"])):
        agg, per = E.evaluate_sequences(lambda x, s=s: s.target_rot6d, [s])
        for k in ("mpjpe", "mpjre_geodesic", "mpjre_axis_angle", "mpjve", "lower_pe", "root_pe"):
            assert agg[k] == pytest.approx(0.0, abs=1e-3), k
        assert agg["jitter"] == pytest.approx(agg["jitter_gt"], rel=1e-3)
        assert per[0]["frames"] == s.num_frames


def test_eval_trivial_checkpoint_writes_reports(cache, tmp_path):
    cache_dir, lists = cache
    run_dir = tmp_path / "triv"
    T.train(T.TrainOptions(config="trivial", data=str(cache_dir), out=str(run_dir),
                           train_split=str(lists["train"]), val_split=str(lists["val"]),
                           progress=False))
    rep = E.evaluate(str(run_dir / "last.pt"), split=str(lists["test"]), data=str(cache_dir),
                     out=str(tmp_path / "ev"), progress=False)
    js = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert js["model_name"] == "trivial" and js["metrics"]["sequences"] == 2
    assert js["metrics"]["frames"] == 50 + 57
    assert len(js["per_sequence"]) == 2 and js["budget_samples"] == 0
    for key in ("command", "wall_s", "machine", "date"):
        assert key in js
    md = (tmp_path / "ev" / "metrics.md").read_text()
    assert "| mpjpe |" in md and "| left_knee |" in md
    assert 0 < rep["metrics"]["mpjpe"] < 100


def test_eval_cli_errors_clearly(tmp_path, capsys):
    from bpg.runtime.cli import main

    assert main(["eval", str(tmp_path / "missing.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_onnx_matches_torch(cache, tmp_path):
    pytest.importorskip("onnxruntime")
    cache_dir, lists = cache
    model = TinyNet().eval()
    seqs = D.load_sequences(cache_dir, str(lists["test"]))[:1]
    torch_agg, _ = E.evaluate_sequences(E.torch_predictor(model), seqs)

    class Wrap(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            return self.m(x)["rot6d"]

    path = tmp_path / "tiny.onnx"
    try:
        torch.onnx.export(Wrap(model), (torch.zeros(1, 40, 54),), str(path),
                          input_names=["features"], output_names=["rot6d"], dynamo=False)
    except Exception as e:  # noqa: BLE001 - exporter availability differs between installs
        pytest.skip(f"torch.onnx.export unavailable here: {e}")
    predict, info = E.onnx_predictor(path)
    assert info == {}  # no bpg metadata in this file
    onnx_agg, _ = E.evaluate_sequences(predict, seqs)
    for k in ("mpjpe", "mpjre_geodesic", "jitter"):
        assert onnx_agg[k] == pytest.approx(torch_agg[k], rel=1e-4, abs=1e-4), k


def test_eval_trained_tiny_checkpoint_through_registry_format(cache, tmp_path, monkeypatch):
    """A checkpoint written by train() is evaluated through a registry-style loader."""
    cache_dir, lists = cache
    out = tmp_path / "tiny"
    T.train(T.TrainOptions(config="tiny", data=str(cache_dir), out=str(out), samples=64,
                           batch=16, threads=1, val_samples=32, progress=False,
                           train_split=str(lists["train"]), val_split=str(lists["val"])),
            tiny_factory, tiny_loss)

    def fake_load(path):
        ck = T.load_checkpoint_dict(path)
        m = TinyNet()
        m.load_state_dict(ck["model_state"])
        return m.eval(), ck

    monkeypatch.setattr(E, "load_torch_model", fake_load)
    rep = E.evaluate(str(out / "best.pt"), split=str(lists["test"]), data=str(cache_dir),
                     progress=False)
    assert rep["budget_samples"] == 64 and rep["step"] == 4
    assert Path(rep["out"]).parent == out and (Path(rep["out"]) / "metrics.json").is_file()
    assert np.isfinite(rep["metrics"]["mpjpe"])
