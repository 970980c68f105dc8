"""`bpg eval` on synthetic caches: the oracle scores zero, trivial/torch/ONNX paths agree."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from bpg.models import checkpoint as C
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
    from bpg.runtime.tools.cli import main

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
        ck = C.load_checkpoint_dict(path)
        m = TinyNet()
        m.load_state_dict(ck["model_state"])
        return m.eval(), ck

    monkeypatch.setattr(E, "load_torch_model", fake_load)
    rep = E.evaluate(str(out / "best.pt"), split=str(lists["test"]), data=str(cache_dir),
                     progress=False)
    assert rep["budget_samples"] == 64 and rep["step"] == 4
    assert Path(rep["out"]).parent == out and (Path(rep["out"]) / "metrics.json").is_file()
    assert np.isfinite(rep["metrics"]["mpjpe"])


def test_eval_reports_each_domain_and_the_unseen_split(tmp_path, monkeypatch):
    """Groups all / dataset-1 / dataset-2 / unseen_content, each per sequence and per frame,
    equal to evaluating that subset alone; unseen overlap with the training list is counted."""
    from _train_synth import synthetic_motion

    cache_dir = tmp_path / "cache"
    names = {"dataset-1": ["dataset-1_walk_happy_001", "dataset-1_run_sad_001"],
             "dataset-2": ["dataset-2_walk_active_001", "dataset-2_walk_active_002",
                           "dataset-2_run_old_003"]}
    seed = 0
    for ds, stems in names.items():
        for st in stems:
            synthetic_motion(45 + 11 * seed, seed, name=st).save(
                cache_dir / "bandai" / ds / f"{st}.npz")
            seed += 1
    synthetic_motion(50, 99, name="dataset-1_kick_normal_001").save(
        cache_dir / "bandai" / "dataset-1" / "dataset-1_kick_normal_001.npz")
    test_list = tmp_path / "test.txt"
    test_list.write_text("\n".join(sum(names.values(), [])) + "\n")
    unseen_list = tmp_path / "unseen.txt"
    unseen_list.write_text("dataset-1_kick_normal_001\n")
    train_list = tmp_path / "train.txt"
    train_list.write_text("dataset-1_kick_normal_001\n")
    model = TinyNet().eval()
    ck = {"model_name": "tiny", "window": 40, "fps": 30.0, "samples_seen": 1, "step": 1,
          "options": {"train_split": str(train_list)}}
    monkeypatch.setattr(E, "load_torch_model", lambda path: (model, ck))
    fake = tmp_path / "m.pt"
    fake.write_bytes(b"")
    rep = E.evaluate(str(fake), split=str(test_list), data=str(cache_dir), progress=False,
                     unseen_split=str(unseen_list))
    g = rep["groups"]
    assert list(g) == ["all", "dataset-1", "dataset-2", "unseen_content"]
    assert g["all"]["sequence_mean"] == pytest.approx(rep["metrics"], nan_ok=True)
    predict = E.torch_predictor(model)
    for key, stems in (("dataset-1", names["dataset-1"]), ("dataset-2", names["dataset-2"]),
                       ("unseen_content", ["dataset-1_kick_normal_001"])):
        alone, per = E.evaluate_sequences(predict, D.load_sequences(cache_dir, None, stems))
        assert g[key]["sequence_mean"]["mpjpe"] == pytest.approx(alone["mpjpe"], rel=1e-6)
        assert g[key]["sequence_mean"]["sequences"] == len(stems)
        w = np.array([m["frames"] for m in per], float)
        frame_mpjpe = (np.array([m["mpjpe"] for m in per]) * w).sum() / w.sum()
        assert g[key]["frame_mean"]["mpjpe"] == pytest.approx(frame_mpjpe, rel=1e-6)
    assert rep["unseen_in_training"] == 1
    # an ONNX file has no options, only the training_data line: the split is read from it
    assert E._split_named_in("cache split 'train': 2428 sequences, 1 frames") == "train"
    assert E._split_named_in("") is None
    assert E._unseen_in_training(E._split_named_in(f"c split '{train_list}': 1"),
                                 ["dataset-1/dataset-1_kick_normal_001"]) == 1
    md = (Path(rep["out"]) / "metrics.md").read_text()
    assert "## By domain: mean over sequences" in md and "| unseen_content |" in md
    assert "training list named 1 of the unseen-content" in md
    # an unseen split with no files present: a warning and no group, not a crash
    missing = tmp_path / "missing.txt"
    missing.write_text("dataset-1_punch_normal_001\n")
    rep2 = E.evaluate(str(fake), split=str(test_list), data=str(cache_dir), progress=False,
                      unseen_split=str(missing), out=str(tmp_path / "ev2"))
    assert "unseen_content" not in rep2["groups"] and "not evaluated" in rep2["unseen_note"]
