"""Dataset windows, the resumable sampler, and `bpg train` (tiny runs on synthetic motions)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from bpg.models import checkpoint as C
from bpg.models import dataset as D
from bpg.models import train as T
from bpg.models import validation as V
from bpg.runtime import features as F
from bpg.runtime.rotations import sixd_to_matrix, yaw_matrix

sys.path.insert(0, str(Path(__file__).parent))
from _train_synth import synthetic_motion, tiny_factory, tiny_loss, write_cache  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture()
def cache(tmp_path):
    lists = write_cache(tmp_path / "cache")
    return tmp_path / "cache", lists


def _opts(cache_dir, lists, out, **kw) -> T.TrainOptions:
    base = dict(config="tiny", data=str(cache_dir), out=str(out), samples=16 * 12, batch=16,
                lr=1e-3, threads=1, ckpt_every=4, val_every=5, val_samples=64, log_every=2,
                train_split=str(lists["train"]), val_split=str(lists["val"]), progress=False)
    base.update(kw)
    return T.TrainOptions(**base)


# ----------------------------------------------------------------- dataset


def test_windows_match_runtime():
    seqs = [D.SequenceData.from_motion(synthetic_motion(n, i), name=f"s{i}")
            for i, n in enumerate((50, 23, 61))]
    ds = D.WindowDataset(seqs)
    assert len(ds) == 50 + 23 + 61
    idx = np.arange(len(ds))
    b = ds.batch(idx)
    ref = np.concatenate([F.sequence_windows(s.features) for s in seqs])
    np.testing.assert_array_equal(b["x"], ref.astype(np.float32))
    # window_indices padding: the first frame of a sequence repeats itself window times
    start2 = 50
    np.testing.assert_array_equal(b["x"][start2][0], b["x"][start2][-1])
    assert b["x"].shape == (len(ds), 40, 54) and b["rot6d"].shape == (len(ds), 22, 6)
    assert np.allclose(b["rot6d"][:, 0], seqs and np.concatenate(
        [s.target_rot6d[:, 0] for s in seqs]))
    np.testing.assert_allclose(ds.rest_offsets, np.average(
        [s.offsets for s in seqs], axis=0, weights=[50, 23, 61]), atol=1e-6)


def test_yaw_augmentation_equals_rotating_the_motion():
    m = synthetic_motion(45, 3)
    seq = D.SequenceData.from_motion(m)
    ds = D.WindowDataset([seq])
    a = 0.7
    aug = ds.batch(np.array([44, 10]), yaw=np.array([a, a]))
    # rotate the raw motion: root orientation and root translation about +Y, then recompute
    from bpg.runtime.io.motion import Motion
    from bpg.runtime.rotations import matrix_to_quat, quat_to_matrix

    y = yaw_matrix(np.array(a))
    q = m.local_quat.astype(np.float64).copy()
    q[:, 0] = matrix_to_quat(y @ quat_to_matrix(q[:, 0]))
    rotated = Motion(q, m.root_trans @ y.T, m.offsets, m.fps)
    ref = D.WindowDataset([D.SequenceData.from_motion(rotated)]).batch(np.array([44, 10]))
    for k in ("x", "rot6d", "pos"):
        np.testing.assert_allclose(aug[k], ref[k], atol=2e-5, err_msg=k)
    # rotvel features are yaw-invariant, the others are not
    plain = ds.batch(np.array([44]))
    np.testing.assert_allclose(aug["x"][0, :, 6:12], plain["x"][0, :, 6:12], atol=1e-5)
    assert not np.allclose(aug["x"][0, :, :6], plain["x"][0, :, :6], atol=1e-3)
    # 6D of the augmented root is still a rotation
    r = sixd_to_matrix(aug["rot6d"][:, 0].astype(np.float64))
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-5)


def test_sampler_is_deterministic_resumable_and_sharded():
    s = D.ResumableSampler(10, seed=3)
    batches = [s.next_batch(4)[0] for _ in range(6)]
    flat = np.concatenate(batches)
    assert sorted(flat[:10]) == list(range(10)) and sorted(flat[10:20]) == list(range(10))
    s2 = D.ResumableSampler(10, seed=3)
    for _ in range(2):
        s2.next_batch(4)
    state = s2.state_dict()
    s3 = D.ResumableSampler(10, seed=3)
    s3.load_state_dict(state)
    np.testing.assert_array_equal(np.concatenate([s3.next_batch(4)[0] for _ in range(4)]),
                                  np.concatenate(batches[2:]))
    with pytest.raises(ValueError):
        D.ResumableSampler(10, seed=4).load_state_dict(state)
    r0, r1 = D.ResumableSampler(11, 0, 0, 2), D.ResumableSampler(11, 0, 1, 2)
    a, b = r0.next_batch(5)[0], r1.next_batch(5)[0]
    assert not set(a) & set(b) and len(set(a) | set(b)) == 10


def test_split_lists_and_missing_files(cache):
    cache_dir, lists = cache
    seqs = D.load_sequences(cache_dir, str(lists["train"]))
    assert [s.name for s in seqs] == [f"dataset-1/train_{i:02d}" for i in range(4)]
    with pytest.raises(FileNotFoundError, match="no motion files"):
        D.load_sequences(cache_dir, stems=["nope"])


# ----------------------------------------------------------------- training


def test_train_writes_log_checkpoints_and_summary(cache, tmp_path):
    cache_dir, lists = cache
    out = tmp_path / "run"
    summary = T.train(_opts(cache_dir, lists, out), tiny_factory, tiny_loss)
    assert summary["steps"] == 12 and summary["samples_seen"] == 192
    for name in ("last.pt", "best.pt", "log.csv", "summary.json"):
        assert (out / name).is_file(), name
    ck = C.load_checkpoint_dict(out / "last.pt")
    for key in ("model_name", "model_config", "model_state", "optimizer", "scheduler", "rng",
                "sampler", "step", "samples_seen", "best_val_mpjpe", "rest_offsets", "fps",
                "window", "training_data", "metrics"):
        assert key in ck, key
    assert ck["step"] == 12 and ck["fps"] == 30.0 and ck["window"] == 40
    assert tuple(ck["rest_offsets"].shape) == (22, 3)
    assert np.isfinite(ck["best_val_mpjpe"])
    lines = (out / "log.csv").read_text().splitlines()
    assert lines[0].startswith("step,samples,loss,rot,pos,lr,samples_per_s,val_mpjpe")
    steps = [int(r.split(",")[0]) for r in lines[1:]]
    assert steps == [2, 4, 5, 6, 8, 10, 12]  # every 2 steps, plus the validation at 5
    assert not list(out.glob(".*.tmp"))


def test_network_window_sets_the_data_windows(cache, tmp_path):
    """``--set window=N`` changes the network's input window; the training and validation
    windows follow it (they used to stay at 40 frames and the first batch failed)."""
    cache_dir, lists = cache
    assert T.TrainOptions(config="edge", model_set={"window": 24}).window == 24
    out = tmp_path / "w24"
    opts = _opts(cache_dir, lists, out, config="edge", samples=16 * 2, val_every=2,
                 model_set={"window": 24, "channels": 8, "node_dim": 16})
    assert T.train(opts)["steps"] == 2
    ck = C.load_checkpoint_dict(out / "last.pt")
    assert ck["window"] == 24 and ck["model_config"]["window"] == 24


def _assert_same_run(got: dict, ref: dict, step: int, *, atol: float, val_atol: float) -> None:
    """A resumed run's checkpoint is the uninterrupted run's: step, weights, sampler state and
    best validation MPJPE."""
    assert got["step"] == ref["step"] == step
    for k, v in ref["model_state"].items():
        torch.testing.assert_close(got["model_state"][k], v, rtol=0, atol=atol)
    assert got["sampler"] == ref["sampler"]
    assert got["best_val_mpjpe"] == pytest.approx(ref["best_val_mpjpe"], abs=val_atol)


def test_resume_after_kill_is_exact(cache, tmp_path):
    cache_dir, lists = cache
    full = tmp_path / "full"
    T.train(_opts(cache_dir, lists, full), tiny_factory, tiny_loss)
    ref = C.load_checkpoint_dict(full / "last.pt")

    cut = tmp_path / "cut"
    # "killed" at step 6: the last checkpoint is the one of step 4, steps 5-6 are lost
    assert T.train(_opts(cache_dir, lists, cut, stop_after=6), tiny_factory,
                   tiny_loss) == {"stopped_at": 6}
    assert C.load_checkpoint_dict(cut / "last.pt")["step"] == 4
    T.train(_opts(cache_dir, lists, cut, resume=True), tiny_factory, tiny_loss)
    _assert_same_run(C.load_checkpoint_dict(cut / "last.pt"), ref, 12, atol=1e-6, val_atol=1e-6)
    # the log has no duplicated steps after the resume
    steps = [int(r.split(",")[0]) for r in (cut / "log.csv").read_text().splitlines()[1:]]
    ref_steps = [int(r.split(",")[0]) for r in (full / "log.csv").read_text().splitlines()[1:]]
    assert steps == ref_steps


def test_no_temporal_run_from_before_temporal_ablation_resumes_its_network(cache, tmp_path):
    """An ``edge-no_temporal`` run started before ``temporal_ablation`` existed (its checkpoint
    has no such key) resumes as the plain CNN it was started as, to the weights of the
    uninterrupted run."""
    cache_dir, lists = cache
    kw = dict(config="edge-no_temporal", samples=16 * 4, ckpt_every=2, val_every=4)
    full, cut = tmp_path / "full", tmp_path / "cut"
    T.train(_opts(cache_dir, lists, full, model_set={"temporal_ablation": "plain"}, **kw))
    ref = C.load_checkpoint_dict(full / "last.pt")
    T.train(_opts(cache_dir, lists, cut, model_set={"temporal_ablation": "plain"},
                  stop_after=3, **kw))
    old = C.load_checkpoint_dict(cut / "last.pt")  # what the code before wrote at step 2
    del old["model_config"]["temporal_ablation"]
    old["options"]["model_set"] = {}
    C.save_checkpoint(cut / "last.pt", old)
    T.train(_opts(cache_dir, lists, cut, resume=True, **kw))
    got = C.load_checkpoint_dict(cut / "last.pt")
    assert got["step"] == ref["step"] == 4 and got["model_config"]["temporal_ablation"] == "plain"
    for k, v in ref["model_state"].items():
        torch.testing.assert_close(got["model_state"][k], v, rtol=0, atol=1e-6)


def test_resume_refuses_a_different_recipe(cache, tmp_path):
    cache_dir, lists = cache
    out = tmp_path / "r"
    T.train(_opts(cache_dir, lists, out, stop_after=4), tiny_factory, tiny_loss)
    with pytest.raises(ValueError, match="lr"):
        T.train(_opts(cache_dir, lists, out, resume=True, lr=5e-4), tiny_factory, tiny_loss)


def test_bf16_autocast_trains_in_fp32_and_resume_keeps_it(cache, tmp_path):
    cache_dir, lists = cache
    out = tmp_path / "amp"
    seen = []

    def loss(o, b):  # the loss sees fp32 outputs even though the forward ran in bf16
        seen.append(o["rot6d"].dtype)
        return tiny_loss(o, b)

    forward_dtypes = []

    def factory(name):
        net = tiny_factory(name)
        net.out.register_forward_hook(lambda m, i, o: forward_dtypes.append(o.dtype))
        return net

    T.train(_opts(cache_dir, lists, out, stop_after=4, amp="bf16"), factory, loss)
    assert forward_dtypes[0] == torch.bfloat16  # the training forward ran under autocast
    assert seen and set(seen) == {torch.float32}
    ck = C.load_checkpoint_dict(out / "last.pt")
    assert ck["options"]["amp"] == "bf16"
    assert all(v.dtype == torch.float32 for v in ck["model_state"].values())
    with pytest.raises(ValueError, match="amp"):
        T.train(_opts(cache_dir, lists, out, resume=True), tiny_factory, tiny_loss)
    with pytest.raises(ValueError, match="amp"):
        T.train(_opts(cache_dir, lists, tmp_path / "x", amp="fp8"), tiny_factory, tiny_loss)


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    C.save_checkpoint(path, {"model_state": {"w": torch.ones(3)}, "step": 1})

    def boom(obj, f, *a, **k):
        f.write(b"partial")
        raise KeyboardInterrupt  # a kill in the middle of the write

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        C.save_checkpoint(path, {"model_state": {"w": torch.zeros(3)}, "step": 2})
    monkeypatch.undo()
    assert C.load_checkpoint_dict(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_trivial_config_checkpoint(cache, tmp_path):
    cache_dir, lists = cache
    out = tmp_path / "triv"
    T.train(_opts(cache_dir, lists, out, config="trivial"))
    ck = C.load_checkpoint_dict(out / "last.pt")
    assert ck["model_name"] == "trivial" and ck["samples_seen"] == 0
    assert np.isfinite(ck["metrics"]["val_mpjpe"])


# ----------------------------------------------------------------- distributed (slow)

_DDP_SCRIPT = r"""
import sys, torch
sys.path.insert(0, {tests!r})
torch.set_num_threads(1)
from _train_synth import tiny_factory, tiny_loss
from bpg.models import train as T
opt = T.TrainOptions(config="tiny", data={data!r}, out={out!r}, samples=16 * 6, batch=16,
                     lr=1e-3, threads=1, ckpt_every=3, val_every=100, val_samples=32,
                     train_split={train!r}, val_split={val!r}, progress=False)
model = T.train(opt, tiny_factory, tiny_loss, return_model=True)["model"]
import torch.distributed as dist
rank = dist.get_rank()
sd = {{k: v.detach().clone() for k, v in model.state_dict().items()}}
torch.save(sd, {out!r} + f"/rank{{rank}}.pt")
dist.destroy_process_group()
"""


@pytest.mark.slow
def test_two_process_gloo_ranks_agree(cache, tmp_path):
    cache_dir, lists = cache
    out = tmp_path / "ddp"
    out.mkdir()
    script = tmp_path / "ddp_run.py"
    script.write_text(_DDP_SCRIPT.format(tests=str(Path(__file__).parent), data=str(cache_dir),
                                         out=str(out), train=str(lists["train"]),
                                         val=str(lists["val"])))
    torchrun = Path(sys.executable).parent / "torchrun"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([str(torchrun), "--standalone", "--nproc-per-node=2", str(script)],
                         capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    a, b = torch.load(out / "rank0.pt"), torch.load(out / "rank1.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    ck = C.load_checkpoint_dict(out / "last.pt")
    assert ck["world_size"] == 2 and ck["samples_seen"] == 96 and len(ck["rng"]["per_rank"]) == 2
    # and the weights moved away from their initialisation
    init = tiny_factory("tiny").state_dict()
    assert any(not torch.equal(init[k], a[k]) for k in ("inp.weight", "out.weight"))


# ----------------------------------------------------------------- recipe v2: domains, sampler


def _two_domain_val(tmp_path, cache_dir):
    """A val list with one dataset-1 and two dataset-2 sequences (Bandai-style names)."""
    stems = []
    for i, (ds, st) in enumerate((("dataset-1", "dataset-1_bow_sad_001"),
                                  ("dataset-2", "dataset-2_walk_active_001"),
                                  ("dataset-2", "dataset-2_walk_active_002"))):
        synthetic_motion(40 + 9 * i, 50 + i, name=st).save(
            cache_dir / "bandai" / ds / f"{st}.npz")
        stems.append(st)
    path = tmp_path / "val2.txt"
    path.write_text("\n".join(stems) + "\n")
    return path


def test_validation_reports_each_domain_and_selects_on_their_mean(cache, tmp_path):
    cache_dir, lists = cache
    val = _two_domain_val(tmp_path, cache_dir)
    out = tmp_path / "dom"
    T.train(_opts(cache_dir, lists, out, val_split=str(val)), tiny_factory, tiny_loss)
    ck = C.load_checkpoint_dict(out / "last.pt")
    m = ck["metrics"]
    assert m["val_select"] == "domains" and ck["options"]["val_select"] == "domains"
    assert m["val_mpjpe"] == pytest.approx((m["val_mpjpe_dataset-1"]
                                            + m["val_mpjpe_dataset-2"]) / 2)
    header = (out / "log.csv").read_text().splitlines()[0].split(",")
    assert header[-3:] == ["val_mpjpe", "val_mpjpe_dataset-1", "val_mpjpe_dataset-2"]
    rows = [r.split(",") for r in (out / "log.csv").read_text().splitlines()[1:]]
    assert all(r[-1] for r in rows if r[-3]) and any(not r[-3] for r in rows)
    # the version-1 rule on the same frames: one frame mean, domains still reported
    ds = D.WindowDataset(D.load_sequences(cache_dir, str(val)))
    plan = V.validation_plan(ds, 64, "frames")
    np.testing.assert_array_equal(plan.idx, D.fixed_subsample(len(ds), 64))
    dplan = V.validation_plan(ds, 30, "domains")
    counts = {d: int((dplan.domain == d).sum()) for d in dplan.domains}
    assert counts == {"dataset-1": 30, "dataset-2": 30}
    with pytest.raises(ValueError, match="val-select"):
        V.validation_plan(ds, 30, "best")


def test_balanced_run_resumes_exactly_and_keeps_its_recipe(cache, tmp_path):
    cache_dir, lists = cache
    kw = dict(sampler="balanced", group_power=0.0)
    full = tmp_path / "full"
    T.train(_opts(cache_dir, lists, full, **kw), tiny_factory, tiny_loss)
    ref = C.load_checkpoint_dict(full / "last.pt")
    assert ref["options"]["sampler"] == "balanced" and ref["sampler"]["kind"] == "balanced"
    assert set(ref["sampler_info"]) == {"dataset-1"}
    cut = tmp_path / "cut"
    T.train(_opts(cache_dir, lists, cut, stop_after=6, **kw), tiny_factory, tiny_loss)
    # resume naming no sampler options: they come from the checkpoint
    T.train(_opts(cache_dir, lists, cut, resume=True), tiny_factory, tiny_loss)
    got = C.load_checkpoint_dict(cut / "last.pt")
    for k, v in ref["model_state"].items():
        torch.testing.assert_close(got["model_state"][k], v, rtol=0, atol=1e-6)
    assert got["sampler"] == ref["sampler"]
    for bad in (dict(sampler="uniform"), dict(group_power=0.5), dict(augment="none"),
                dict(val_select="frames")):
        with pytest.raises(ValueError, match="--resume with"):
            T.train(_opts(cache_dir, lists, cut, resume=True, **bad), tiny_factory, tiny_loss)


def test_recipe_defaults_and_checkpoints_from_before_v2():
    opt = T.TrainOptions(config="x")
    C.resolve_recipe(opt, None)
    assert (opt.train_split, opt.val_split, opt.val_select, opt.sampler, opt.augment) == (
        "train_v2", "val_v2", "domains", "uniform", "yaw")
    old = {"train_split": "train", "val_split": "val", "augment": True}  # a 2026-12-14 run
    opt = T.TrainOptions(config="x")
    C.resolve_recipe(opt, old)
    assert (opt.train_split, opt.val_split, opt.val_select, opt.sampler, opt.augment) == (
        "train", "val", "frames", "uniform", "yaw")
    opt = T.TrainOptions(config="x", augment=False)
    with pytest.raises(ValueError, match="augment"):
        C.resolve_recipe(opt, old)
    opt = T.TrainOptions(config="x", augment=False)
    C.resolve_recipe(opt, {**old, "augment": False})
    assert opt.augment == "none"
    assert (opt.pos_frame, opt.pos_weight) == ("root", 1.0)  # runs from before the option
    opt = T.TrainOptions(config="x", pos_frame="head")
    with pytest.raises(ValueError, match="pos_frame"):
        C.resolve_recipe(opt, {**old, "pos_frame": "root"})
    with pytest.raises(ValueError, match="pos-frame"):
        C.resolve_recipe(T.TrainOptions(config="x", pos_frame="hips"), None)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="pos-weight"):
            C.resolve_recipe(T.TrainOptions(config="x", pos_weight=bad), None)
    with pytest.raises(ValueError, match="domain-shares"):
        C.resolve_recipe(T.TrainOptions(config="x", domain_shares="dataset-1=0.3"), None)
    with pytest.raises(ValueError, match="augment"):
        T.train(T.TrainOptions(config="x", augment="yaw,wobble", data="/nonexistent"))


def test_standardizer_fit_follows_augment_none(monkeypatch):
    """--augment none must fit the input standardisation on un-rotated windows."""
    from bpg.models import dataset as Dm
    from bpg.models import input_frame

    seqs = [D.SequenceData.from_motion(synthetic_motion(30, 1), name="s")]
    ds = D.WindowDataset(seqs)
    got = {}
    monkeypatch.setattr(input_frame, "fit_standardizer", lambda m, x: got.setdefault("x", x))
    model = type("M", (), {"input_frame": object()})()
    calls = []
    real = Dm.random_yaw
    monkeypatch.setattr(Dm, "random_yaw", lambda *a: calls.append(a) or real(*a))
    T.fit_input_standardizer(model, ds, T.TrainOptions(config="x", augment="none"), count=8)
    assert not calls
    np.testing.assert_array_equal(got["x"], ds.batch(D.fixed_subsample(len(ds), 8))["x"])
    got.clear()
    T.fit_input_standardizer(model, ds, T.TrainOptions(config="x", augment="yaw"), count=8)
    assert calls
    got.clear()  # with motion augmentations the windows are augmented ones (in chunks)
    T.fit_input_standardizer(model, ds, T.TrainOptions(config="x", augment="speed,mounting"),
                             count=8)
    assert got["x"].shape == (8, 40, 54)
    assert np.abs(got["x"] - ds.batch(D.fixed_subsample(len(ds), 8))["x"]).max() > 1e-3


def test_every_augmentation_trains_and_resumes_exactly(cache, tmp_path):
    cache_dir, lists = cache
    aug = "yaw,mirror,proportions,mounting,speed"
    full = tmp_path / "full"
    T.train(_opts(cache_dir, lists, full, augment=aug, samples=16 * 8), tiny_factory, tiny_loss)
    ref = C.load_checkpoint_dict(full / "last.pt")
    assert ref["options"]["augment"] == aug
    cut = tmp_path / "cut"
    T.train(_opts(cache_dir, lists, cut, augment="speed,mounting,proportions,mirror,yaw",
                  samples=16 * 8, stop_after=5), tiny_factory, tiny_loss)
    T.train(_opts(cache_dir, lists, cut, resume=True, samples=None), tiny_factory, tiny_loss)
    got = C.load_checkpoint_dict(cut / "last.pt")
    assert got["step"] == 8
    for k, v in ref["model_state"].items():
        torch.testing.assert_close(got["model_state"][k], v, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="--resume with augment"):
        T.train(_opts(cache_dir, lists, cut, resume=True, samples=None, augment="yaw,mirror"),
                tiny_factory, tiny_loss)


def test_command_line_is_the_options():
    """``bpg train``'s flags are TrainOptions' fields: the defaults are the dataclass's, each
    flag lands in its field, and only the caller-side fields have no flag."""
    import argparse
    from dataclasses import fields

    parser = argparse.ArgumentParser()
    T.add_arguments(parser)
    assert T.options_from_args(parser.parse_args(["--config", "edge"])) == T.TrainOptions(
        config="edge")
    opt = T.options_from_args(parser.parse_args([
        "--config", "edge", "--ckpt-every", "7", "--val-select", "frames", "--no-augment",
        "--no-progress", "--set", "res_blocks=2", "--resume", "--group-power", "0.25"]))
    assert (opt.ckpt_every, opt.val_select, opt.augment, opt.progress, opt.model_set,
            opt.resume, opt.group_power) == (7, "frames", "none", False, {"res_blocks": 2},
                                             True, 0.25)
    assert {f.name for f in fields(T.TrainOptions) if not f.metadata} == {
        "weight_decay", "window", "stop_after", "progress", "model_set"}
    with pytest.raises(SystemExit):
        parser.parse_args(["--config", "edge", "--amp", "fp8"])


# ----------------------------------------------------------------- checkpoint format

#: The layout the code before models/checkpoint.py wrote (commit 51cb7d9's models/train.py,
#: a tiny run's step-4 checkpoint): keys in order, run options, RNG streams, fixed fields.
SCHEMA_V1 = json.loads((Path(__file__).parent / "golden" / "checkpoint_v1_schema.json")
                       .read_text())
#: The tiny run of that checkpoint, with paths relative to the working directory so that the
#: recipe check on ``--resume`` (split names compared as given) passes wherever the test runs.
OPTIONS = dict(config="tiny", data="cache", out="run", samples=16 * 12, batch=16, lr=1e-3,
               threads=1, ckpt_every=4, val_every=5, val_samples=64, log_every=2,
               train_split="cache/train.txt", val_split="cache/val.txt", progress=False)


ADDED_OPTIONS = {"pos_frame": "root", "pos_weight": 1.0}


def test_a_new_run_writes_the_pre_split_checkpoint_layout(tmp_path, monkeypatch):
    """The same tiny run, killed after step 6, writes the checkpoint layout the pre-split code
    wrote (same keys in the same order, same options, RNG streams and fixed fields), and
    resumes to a summary.json with the keys it had: a running sweep's ``--resume`` and its
    reports keep working across the split."""
    monkeypatch.chdir(tmp_path)
    write_cache(Path("cache"))
    T.train(T.TrainOptions(**OPTIONS, stop_after=6), tiny_factory, tiny_loss)
    new = C.load_checkpoint_dict("run/last.pt")
    assert list(new) == SCHEMA_V1["keys"]
    options = json.loads(json.dumps(new["options"]))
    # options added since (2026-12-17: the position loss), at the values the old code had
    assert {k: options.pop(k) for k in ADDED_OPTIONS} == ADDED_OPTIONS
    assert options == SCHEMA_V1["options"]
    assert list(new["rng"]) == SCHEMA_V1["rng_keys"] and len(new["rng"]["per_rank"]) == 1
    for k, v in SCHEMA_V1["fields"].items():
        assert json.loads(json.dumps(new[k])) == v, k
    T.train(T.TrainOptions(**OPTIONS, resume=True), tiny_factory, tiny_loss)
    assert C.load_checkpoint_dict("run/last.pt")["step"] == 12
    summary = json.loads(Path("run/summary.json").read_text())
    assert set(summary) == {  # the keys of summary.json before the split
        "config", "steps", "samples_seen", "budget_samples", "batch", "lr", "schedule", "amp",
        "train_split", "val_split", "val_select", "sampler", "sampler_info", "augment",
        "world_size", "device", "threads", "best_val_mpjpe", "metrics",
        "train_samples_per_s_this_session", "wall_s_this_session", "training_data", "machine",
        "command", "date"}


def test_init_starts_a_fine_tune_from_a_checkpoint_of_the_same_config(cache, tmp_path):
    """--init: the checkpoint's weights and standardisation statistics, a fresh schedule over
    --samples, the init path recorded; a checkpoint of another config is refused."""
    cache_dir, lists = cache
    recipe = {"canonical_heading": True, "standardize": True, "aux_head": False,
              "channels": 24}
    T.train(_opts(cache_dir, lists, tmp_path / "a", config="edge", model_set=recipe,
                  samples=16 * 3, val_every=3))
    source = C.load_checkpoint_dict(tmp_path / "a" / "best.pt")
    T.train(_opts(cache_dir, lists, tmp_path / "b", config="edge", model_set=recipe,
                  samples=16 * 2, val_every=2, lr=0.0, init=str(tmp_path / "a" / "best.pt")))
    tuned = C.load_checkpoint_dict(tmp_path / "b" / "last.pt")
    assert tuned["step"] == 2 and tuned["options"]["init"] == str(tmp_path / "a" / "best.pt")
    moving = ("running_mean", "running_var", "num_batches_tracked")  # BatchNorm in train mode
    kept = [n for n in source["model_state"] if not n.endswith(moving)]
    assert any("standardizer" in n for n in kept)
    for name in kept:  # lr 0: no weight moved, the standardisation not refitted
        assert torch.equal(tuned["model_state"][name], source["model_state"][name]), name
    with pytest.raises(ValueError, match="config differs"):
        T.train(_opts(cache_dir, lists, tmp_path / "c", config="edge",
                      model_set={**recipe, "res_blocks": 2}, samples=16,
                      init=str(tmp_path / "a" / "best.pt")))
    with pytest.raises(ValueError, match="a 'edge' checkpoint"):
        T.train(_opts(cache_dir, lists, tmp_path / "d", config="avatarposer", samples=16,
                      init=str(tmp_path / "a" / "best.pt")))
