"""Mechanics of the benchmark harness (no timing is asserted)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from bpg.bench import env, latency, report, roofline, tracking_loss  # noqa: E402
from bpg.bench.fixtures import synthetic_sequence, tiny_network, write_tiny_model  # noqa: E402
from bpg.bench.model_under_test import BenchModel  # noqa: E402
from bpg.bench.timing import Samples, run_interleaved, summarize, time_block  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_tiny_model(tmp_path_factory.mktemp("bench") / "tiny.onnx")


def test_flops_from_graph(tiny, tmp_path):
    import onnx

    net = tmp_path / "net.onnx"
    onnx.save(tiny_network(40), str(net))
    c = roofline.count_flops(net)  # the network alone: one MatMul (1, 2160) x (2160, 132)
    assert c["flops"] == c["flops_by_op"]["MatMul"] == 2 * 40 * 54 * 132
    assert c["weight_bytes"] > 4 * 40 * 54 * 132 and c["uncounted_nodes"] == []
    whole = roofline.count_flops(tiny)  # plus the one-graph shell (features, decode, FK)
    assert whole["flops"] > c["flops"] and whole["uncounted_nodes"] == []


def test_timing_records_every_frame():
    s = Samples()
    time_block(lambda i: sum(range(100)), 0, 50, s)
    time_block(lambda i: None, 50, 25, s)
    r = summarize(s)
    assert r["frames"] == 75 and len(s.thread_cpu) == 75 and len(s.block_p50) == 2
    assert r["p50_us"] <= r["p95_us"] <= r["p99_us"] <= r["max_us"]
    assert summarize(Samples()) == {"frames": 0}


def test_interleaved_variants_and_report(tiny, tmp_path):
    seq = synthetic_sequence(120)
    pool = seq.windows()[:16, None]
    bm = BenchModel("edge", tiny, None, "registry", "fp32", 0, 0.0)
    variants = latency.build_variants({"edge": bm}, 1, {"edge": pool}, seq, frames=40,
                                      paper_frames=4, rounds=4, modes=["ort", "step"])
    assert [v.key for v in variants] == ["edge/ort/1t", "edge/step/1t"]
    run_interleaved(variants, rounds=4, warmup=5)
    res = {v.key: summarize(v.samples) for v in variants}
    assert all(r["frames"] == 40 for r in res.values())
    assert all(len(v.samples.block_p50) == 4 for v in variants)
    rat = latency.ratios(res, 1)
    assert [r["comparison"] for r in rat] == ["edge: step vs ort"]
    assert rat[0]["ratio"] == res["edge/step/1t"]["p50_us"] / res["edge/ort/1t"]["p50_us"]
    peaks = {1: {"peak": 1e11, "onnxruntime": 1e11, "torch": 9e10}}
    bw = {"copy": 2e10, "read": 1e10, "array_bytes": 2.0**28}
    roof = latency.roofline({"edge": bm}, res, peaks, bw)
    g = latency.goals(res, roof)
    assert {x["goal"] for x in g} >= {"edge full step() p50 <= 500 us (fp32, 1 core)"}
    prof = latency.profile_ort(tiny, 1, pool, 20)
    assert prof["ops"] and "Gemm" in {o["op"] for o in prof["ops"]}
    rec = {**env.describe_run("test"), "duration_s": 1.0, "loadavg_after": [0.0],
           "inputs": "synthetic", "estimator": "x",
           "models": {"edge": {"source": "registry", "precision": "fp32", "params": 0,
                               "file_bytes": bm.file_bytes, "export_s": 0.0}},
           "shipped_files": {}, "frames": 40, "paper_frames": 4, "rounds": 4, "warmup": 5,
           "phases": [{"cores": [0], "threads": 1}], "results": res,
           "session_setup_s": {"edge/ort/1t": 0.01}, "ratios": rat,
           "peak_flops": {"1": peaks[1]}, "bandwidth": bw, "roofline": roof, "goals": g,
           "profiles": {"edge/ort/1t": prof}, "sequence_throughput": {}}
    def write():
        return report.write_run(tmp_path, "latency", rec, lambda d: latency.markdown(d["runs"]))

    md, js = write()
    text = md.read_text()
    assert "edge/step/1t" in text and "command: `test`" in text
    assert len(json.loads(js.read_text())["runs"]) == 1
    write()
    assert len(json.loads(js.read_text())["runs"]) == 2


def test_latency_feeds_each_file_windows_of_its_own_length(tiny, tmp_path):
    """A file with another input window than the default gets the same test windows at its
    length (it used to be fed 40-frame windows and fail inside onnxruntime)."""
    from bpg.bench.fixtures import save_tiny_model

    w24 = save_tiny_model(tmp_path / "w24.onnx", window=24)
    models = {n: BenchModel(n, p, None, "file", "fp32", 0, 0.0)
              for n, p in (("tiny", tiny), ("w24", w24))}
    seq = synthetic_sequence(60)
    pool = seq.windows()[:8, None]
    pools = latency.window_pools(models, Path("/nonexistent"), pool)
    assert pools["tiny"] is pool and pools["w24"].shape[1:] == (1, 24, 54)
    assert latency.graph_window(w24) == 24
    variants = latency.build_variants(models, 1, pools, seq, frames=4, paper_frames=4,
                                      rounds=2, modes=["ort", "step"])
    run_interleaved(variants, rounds=2, warmup=1)
    assert all(summarize(v.samples)["frames"] == 4 for v in variants)


def test_latency_times_step_of_another_revision(tiny, tmp_path):
    """``--runtime-rev REV``: step() of runtime/ at a git revision beside this tree's, in the
    same rounds, with the ratio between them (until 2026-12-17 `bpg bench step-cpu
    --baseline-rev`)."""
    import subprocess

    if subprocess.run(["git", "-C", str(env.REPO_ROOT), "rev-parse", "HEAD"],
                      capture_output=True).returncode:
        pytest.skip("not a git checkout")
    old = latency.revision_estimator("HEAD", tmp_path)
    assert old.__module__ == "bpg_runtime_HEAD.estimator"
    seq = synthetic_sequence(60)
    bm = BenchModel("tiny", tiny, None, "file", "fp32", 0, 0.0)
    variants = latency.build_variants({"tiny": bm}, 1, {"tiny": seq.windows()[:8, None]}, seq,
                                      frames=12, paper_frames=4, rounds=2,
                                      modes=["ort", "step"], revisions={"HEAD": old})
    assert [v.key for v in variants] == ["tiny/ort/1t", "tiny/step/1t", "tiny/step@HEAD/1t"]
    run_interleaved(variants, rounds=2, warmup=2)
    res = {v.key: summarize(v.samples) for v in variants}
    assert {r["comparison"] for r in latency.ratios(res, 1)} == {
        "tiny: step vs ort", "tiny: step@HEAD vs ort", "tiny: step vs step@HEAD"}


def test_latency_parts_mode_times_each_part_on_what_the_parts_before_make(tiny):
    """``--modes parts``: the pre-processing, network and post-processing of a one-graph file,
    each cut by node name as a graph of its own (the post-processing's If branch whole), fed
    the values the parts before it make; together they make the whole file's outputs."""
    import onnxruntime as ort
    from bpg.runtime.posegraph import session_feeds

    seq = synthetic_sequence(60)
    pool = seq.windows()[:4, None]
    bm = BenchModel("tiny", tiny, None, "file", "fp32", 0, 0.0)
    variants = latency.build_variants({"tiny": bm}, 1, {"tiny": pool}, seq, frames=6,
                                      paper_frames=4, rounds=2, modes=["ort", "parts"])
    assert [v.key for v in variants] == [f"tiny/{m}/1t" for m in ("ort", "pre", "net", "post")]
    whole = ort.InferenceSession(str(tiny), providers=["CPUExecutionProvider"])
    want = dict(zip([o.name for o in whole.get_outputs()],
                    whole.run(None, session_feeds(whole, pool)[1]), strict=True))
    got = [out for v in variants[1:] for out in v.fn(1)]
    assert all(any(np.array_equal(g, w) for g in got) for w in want.values())
    run_interleaved(variants, rounds=2, warmup=2)
    rat = {r["comparison"] for r in latency.ratios(
        {v.key: summarize(v.samples) for v in variants}, 1)}
    assert rat == {f"tiny: {m} vs ort" for m in latency.PARTS}


def test_frames_to_recover():
    ref = np.full(100, 5.0)
    err = ref.copy()
    err[10:20] = 9.0
    assert tracking_loss.frames_to_recover(err, ref, 10, 60) == 10
    assert tracking_loss.frames_to_recover(ref, ref, 10, 60) == 0
    err[:] = 9.0
    assert tracking_loss.frames_to_recover(err, ref, 10, 60) is None


def test_env_describes_machine():
    d = env.describe_run("cmd")
    assert d["command"] == "cmd" and d["cpu"]["logical_cores"] >= 1
    assert "numpy" in d["versions"] and d["date"].endswith("Z")
    cores = report.comma_list(int)
    assert cores("0,1") == [0, 1] and cores("") == [] and cores(" 2, ") == [2]


def test_cli_has_all_subcommands():
    from bpg.bench import cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    for sub in cli.SUBCOMMANDS:
        args = p.parse_args([sub] + (["x"] if sub in ("accuracy", "sweep-report", "held-still")
                                     else []))
        assert args._bench_module.startswith("bpg.bench.")
    # the shared options (report.add_options), also where a benchmark changes their defaults
    lat = p.parse_args(["latency", "--cores", "0", "--cache", "c", "--out", "o"])
    assert (lat.cores, lat.cache, str(lat.out)) == ([0], "c", "o")
    assert p.parse_args(["latency"]).cores == [0, 1] and p.parse_args(["soak"]).cores == [0]
    assert p.parse_args(["latency"]).threads == [1, 2]
    assert p.parse_args(["int8-report", "--cache", "c", "--note", "n"]).cache == "c"
    assert p.parse_args(["server-abuse", "--model", "m"]).model == Path("m")


def test_install_size_closure():
    from bpg.bench import install_size

    names = {d.metadata["Name"].lower() for d in install_size.closure()}
    assert {"onnxruntime", "numpy"} <= names
    assert "torch" not in names


def test_train_throughput_records_both_precisions(tmp_path):
    from bpg.runtime.tools.cli import main as bpg

    assert bpg(["bench", "train-throughput", "--models", "edge", "--batch", "4", "--rounds",
                "1", "--steps", "1", "--threads", "1", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "train_throughput.json").read_text())
    row = data["runs"][-1]["rows"][0]
    assert row["model"] == "edge" and row["fp32_samples_per_s"] > 0
    assert row["bf16_over_fp32"] == row["bf16_samples_per_s"] / row["fp32_samples_per_s"]
    md = (tmp_path / "train_throughput.md").read_text()
    assert "| edge |" in md and "command: `bpg " in md


def test_report_benchmarks_run_as_bpg_bench_subcommands(tmp_path, capsys):
    """loader-throughput, accuracy and sweep-report through `bpg bench` (small inputs;
    nothing timed is asserted)."""
    import sys
    from pathlib import Path

    from bpg.runtime.tools.cli import main as bpg

    sys.path.insert(0, str(Path(__file__).parent))
    from _train_synth import write_cache
    from test_sweep_report import _run

    lists = write_cache(tmp_path / "cache", n_train=2, n_val=0, n_test=0, frames=45)
    assert bpg(["bench", "loader-throughput", "--data", str(tmp_path / "cache"), "--split",
                str(lists["train"]), "--batches", "2", "--batch", "8", "--augment", "none",
                "yaw,mirror"]) == 0
    last = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert set(last["rows"]) == {"none", "yaw,mirror"}
    assert all(r["samples_per_s"] > 0 for r in last["rows"].values())

    runs = tmp_path / "runs"
    _run(runs, "edge-s0", 4.0, 2.0)
    _run(runs, "edge-s1", 5.0, 2.0)
    out = tmp_path / "sweep"
    assert bpg(["bench", "sweep-report", str(runs), "--out", str(out)]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["variants"]["edge"]["seeds"] == [0, 1]
    assert data["meta"]["command"].startswith("bpg ")

    rep = {"model_name": "edge", "split": "test", "metrics": {"mpjpe": 4.0, "lower_pe": 6.0}}
    (tmp_path / "m.json").write_text(json.dumps(rep))
    assert bpg(["bench", "accuracy", str(tmp_path / "m.json"), "--out", str(tmp_path)]) == 0
    assert "| BPG-edge |" in (tmp_path / "accuracy.md").read_text()


def test_soak_through_bpg_bench_writes_the_reliability_record(tmp_path):
    """`bpg bench soak` on a tiny model and 200 frames: slices from bench/timing, the record
    appended to reliability.json and rendered under the common run header."""
    from bpg.runtime.tools.cli import main as bpg

    model = write_tiny_model(tmp_path / "tiny.onnx")
    out = tmp_path / "res"
    bpg(["bench", "soak", "--frames", "200", "--model", str(model), "--cores", "",
         "--out", str(out)])
    rec = json.loads((out / "reliability.json").read_text())["soak"][-1]
    assert rec["frames"] == 200 and len(rec["slices"]) == 10
    s = rec["slices"][0]
    assert s["frames"] == [0, 20] and s["p50_us"] <= s["p95_us"] <= s["p99_us"] <= s["max_us"]
    assert rec["model_meta"]["config"] == "tiny-test" and rec["model_source"] == "given"
    md = (out / "reliability.md").read_text()
    assert "### Soak, run" in md and "- model metadata: config tiny-test" in md


@pytest.mark.parametrize("name", ["latency", "reliability", "train_throughput", "server",
                                  "sweep_100k", "sweep_1m", "sweep_4m", "ablations_100k",
                                  "augment_100k", "augment_100k_test",
                                  "rb0_100k_val_two_bone_arms", "rb0_1m_val_two_bone_arms",
                                  "rb0_4m_val_none", "rb0_4m_val_two_bone_arms",
                                  "rb0still_4m_val_two_bone_arms", "eh64_4m_val_none"])
def test_committed_results_are_rendered_from_their_json(name):
    """Every table of these results files comes from its JSON (no hand edits): rendering the
    committed JSON with today's code gives the committed Markdown."""
    from pathlib import Path

    from bpg.bench import reliability_report, server_load, sweep_report, train_throughput

    render = {"latency": lambda d: latency.markdown(d["runs"]),
              "reliability": reliability_report.reliability_markdown,
              "train_throughput": lambda d: train_throughput.markdown(d["runs"]),
              "server": lambda d: server_load.markdown(d["runs"][-1])}.get(
        name, lambda d: sweep_report.markdown(d["variants"], d["meta"]))
    results = Path(__file__).resolve().parent.parent / "bench" / "results"
    data = json.loads((results / f"{name}.json").read_text(encoding="utf-8"))
    assert render(data) == (results / f"{name}.md").read_text(encoding="utf-8")


def test_file_models_and_their_ratios(tiny):
    from bpg.bench.model_under_test import file_models

    m = file_models([f"cand={tiny}"])
    assert m["cand"].onnx_path == Path(tiny) and m["cand"].source == "file"
    assert m["cand"].params > 0
    for bad in ["cand", f"edge={tiny}", "x=/no/such.onnx", f"a/b={tiny}"]:
        with pytest.raises(SystemExit):
            file_models([bad])
    with pytest.raises(SystemExit):
        file_models([f"c={tiny}", f"c={tiny}"])
    res = {k: {"p50_us": v} for k, v in
           {"cand/step/1t": 500.0, "avatarposer/step/1t": 2000.0, "edge/step/1t": 400.0}.items()}
    got = {r["comparison"]: r["ratio"] for r in latency.ratios(res, 1)}
    assert got["avatarposer vs cand (step)"] == 4.0 and got["cand vs edge (step)"] == 1.25
