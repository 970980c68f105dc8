"""Every benchmark end to end through `bpg bench`, with tiny settings, a tiny model and a
temporary results folder (nothing here asserts a timing; bench/results/ is never touched)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from bpg.bench.fixtures import write_tiny_model  # noqa: E402
from bpg.runtime.tools.cli import main as bpg  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return write_tiny_model(tmp_path_factory.mktemp("model") / "tiny.onnx")


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> dict[str, Path]:
    from _train_synth import write_cache

    return write_cache(tmp_path_factory.mktemp("cache"), n_train=1, n_val=0, n_test=2,
                       frames=200)


def _runs(path: Path, key: str = "runs") -> list[dict]:
    return json.loads(path.read_text())[key]


def test_fuzz(tiny, tmp_path):
    assert bpg(["bench", "fuzz", "--cases", "40", "--file-cases", "2", "--model", str(tiny),
                "--out", str(tmp_path)]) == 0
    rec = _runs(tmp_path / "reliability.json", "fuzz")[-1]
    assert [r["target"] for r in rec["results"]] == ["PoseEstimator.step", "onnx", "bvh", "npz"]
    assert rec["totals"]["cases"] == 40 + 3 * 2 and rec["model_meta"]["config"] == "tiny-test"
    assert "### Fuzz, run" in (tmp_path / "reliability.md").read_text()


def test_tracking_loss(tiny, cache, tmp_path):
    assert bpg(["bench", "tracking-loss", "--model", str(tiny), "--cache",
                str(cache["test"].parent), "--split", str(cache["test"]), "--out",
                str(tmp_path)]) == 0
    rec = _runs(tmp_path / "reliability.json", "tracking_loss")[-1]
    assert len(rec["sequences"]) == 2 and rec["summary"]
    assert {s["side"] for s in rec["summary"]} == {"left", "right"}
    assert all(s["all_finite"] for s in rec["summary"])


def test_install_size(tmp_path):
    assert bpg(["bench", "install-size", "--out", str(tmp_path)]) == 0
    rec = _runs(tmp_path / "reliability.json", "install_size")[-1]
    assert rec["total_bytes"] > rec["deps_bytes"] > 0


def test_int8_report(tiny, cache, tmp_path):
    pytest.importorskip("onnxruntime.quantization")
    assert bpg(["bench", "int8-report", "--fp32", str(tiny), "--cache",
                str(cache["test"].parent), "--split", str(cache["test"]), "--max-frames", "50",
                "--rounds", "1", "--calls", "3", "--out", str(tmp_path)]) == 0
    rec = _runs(tmp_path / "int8.json")[-1]
    assert set(rec["timing"]) == {"fp32", "int8_dynamic"}
    assert rec["test_split"]["sequences"] == 2 and rec["decision"]
    assert "**Decision**" in (tmp_path / "int8.md").read_text()


def test_server_abuse_baseline(tiny, tmp_path):
    bpg(["bench", "server-abuse", "--attacks", "baseline", "--workers", "1", "--duration",
         "0.6", "--no-memory", "--model", str(tiny), "--out", str(tmp_path)])
    rec = _runs(tmp_path / "server_abuse.json")[-1]
    (s,) = rec["scenarios"]
    assert s["scenario"] == "baseline" and s["wrong"] == 0 and s["server_exit_code"] == 0
    assert rec["model_source"] == "given" and "| 1 | baseline |" in (
        tmp_path / "server_abuse.md").read_text()


def test_results_written_before_runs_were_appended_keep_their_run(tmp_path):
    """A results file holding one run (server.json before 2026-12-16) gets a `runs` list
    whose first entry is that run, unchanged."""
    from bpg.bench.report import append_run

    old = {"machine": {"cpu": "x"}, "wrong": 0}
    (tmp_path / "server.json").write_text(json.dumps(old))
    data = append_run(tmp_path / "server.json", "runs", {"wrong": 1})
    assert data == {"runs": [old, {"wrong": 1}]}
    assert json.loads((tmp_path / "server.json").read_text()) == data


@pytest.mark.slow
def test_latency_end_to_end(tmp_path):
    pytest.importorskip("torch")
    assert bpg(["bench", "latency", "--models", "edge,edge-int8", "--frames", "20",
                "--warmup", "2", "--rounds", "2", "--cores", "0", "--threads", "1",
                "--no-profile", "--out", str(tmp_path)]) == 0
    rec = _runs(tmp_path / "latency.json")[-1]
    assert {"edge/ort/1t", "edge/step/1t", "edge-int8/ort/1t"} <= set(rec["results"])
    assert "edge: fp32 vs int8 (ort)" in {r["comparison"] for r in rec["ratios"]}


def test_held_still_clips_follow_the_committed_split(tmp_path):
    """`bpg bench held-still`: every dataset-1 sequence, every 10th dataset-2 take and every CMU
    take of the split, as cache paths; a cache without them is refused before any model runs."""
    from bpg.bench import held_still
    from bpg.models.splits import load_split

    val = held_still.clip_names("val")
    names = load_split("val_v2")
    assert [n for s, n in val if n.startswith("dataset-1_")] == [
        n for n in names if n.startswith("dataset-1_")]
    d2 = [n for n in names if n.startswith("dataset-2_")]
    assert [n for s, n in val if n.startswith("dataset-2_")] == d2[::10]
    assert [n for s, n in val if s == "cmu"] == load_split("cmu_val")
    cache = tmp_path / "cache"  # the layout `bpg data prepare` writes (names only matter)
    for src, n in held_still.clip_names("test"):
        f = (cache / "bandai" / n.split("_")[0] if src == "bandai" else cache / "cmu") / f"{n}.npz"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.touch()
    (cache / "cmu" / "summary.json").write_text('{"source": "bvh"}')
    files = held_still.cache_files(cache, "test")
    assert [f.stem for f in files] == [n for _, n in held_still.clip_names("test")]
    assert files[0].parent == cache / "bandai" / "dataset-1"
    assert files[-1].parent == cache / "cmu"
    args = argparse.Namespace(model=tmp_path / "m.onnx", cache=tmp_path, split="val",
                              heights=[1.7])
    with pytest.raises(SystemExit, match="not in the cache"):
        held_still.run(args)
