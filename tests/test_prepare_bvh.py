"""`bpg data prepare --source bvh`, `check-retarget --rig`, the CMU split by take, and the
cache next to Bandai's as the training loader sees it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from _rig_synth import FAMILIES, generate
from bpg.models import data_cli, splits
from bpg.models.dataset import find_motion_files, load_split_stems
from bpg.runtime.io.motion import Motion
from bpg.runtime.tools.cli import main as bpg_main

_DEFAULT_SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
CMU = Path(os.environ.get("BPG_SHARED_DATA", _DEFAULT_SHARED)) / "cmu-acrnn"


@pytest.fixture()
def gen_root(tmp_path: Path) -> Path:
    """cmu-test/: two rigs in two sub folders, 120 and 60 fps, plus a truncated file."""
    root = tmp_path / "cmu-test"
    (root / "salsa").mkdir(parents=True)
    (root / "mb").mkdir()
    (root / "salsa" / "01.bvh").write_text(generate(FAMILIES["cmu-daz"](), 24, seed=1).text)
    (root / "mb" / "a.bvh").write_text(generate(FAMILIES["cmu-motionbuilder"](), 24, 2).text)
    text = generate(FAMILIES["cmu-daz"](), 24, seed=3).text
    (root / "salsa" / "02.bvh").write_text(text[: len(text) // 2])
    return root


def test_prepare_bvh_writes_motion_files(gen_root: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cache"
    rc = bpg_main(["data", "prepare", "--source", "bvh", "--root", str(gen_root), "--out",
                   str(out), "--workers", "1"])
    assert rc == 0
    text = capsys.readouterr()
    assert "cmu: 2 sequences" in text.out and "skipped 1" in text.out
    assert "02.bvh" in text.err
    m = Motion.load(out / "cmu" / "salsa_01.npz")
    assert m.fps == 30.0 and m.name == "salsa_01" and m.source == "cmu/salsa/01.bvh"
    assert m.licence == data_cli.CMU_ACKNOWLEDGEMENT and "mocap.cs.cmu.edu" in m.licence
    assert m.num_frames == int(24 / 120 * 30) + 1  # 25 frames at 120 fps -> 0.2 s at 30 fps
    mb = Motion.load(out / "cmu" / "mb_a.npz")
    assert mb.num_frames == int(24 / 60 * 30) + 1
    s = json.loads((out / "cmu" / "summary.json").read_text())
    assert s["source"] == "bvh" and s["rigs"] == ["cmu-daz", "cmu-motionbuilder"]
    assert s["sequences"] == 2 and s["skipped"] == 1 and s["worst_retarget_err_mm"] < 1.0
    # idempotent: a second run reuses both; --force redoes them
    assert bpg_main(["data", "prepare", "--source", "bvh", "--root", str(gen_root), "--out",
                     str(out), "--workers", "1"]) == 0
    assert "reused 2" in capsys.readouterr().out
    assert bpg_main(["data", "prepare", "--source", "bvh", "--root", str(gen_root), "--out",
                     str(out), "--workers", "1", "--force"]) == 0
    assert "converted 2" in capsys.readouterr().out
    # the loader finds them next to a Bandai cache, by <folder>/<stem>
    bandai = out / "bandai" / "dataset-1"
    bandai.mkdir(parents=True)
    Motion(m.local_quat, m.root_trans, m.offsets, 30.0, name="x").save(bandai / "x.npz")
    every = find_motion_files(out, None)
    assert {f"{f.parent.name}/{f.stem}" for f in every} == {"dataset-1/x", "cmu/salsa_01",
                                                            "cmu/mb_a"}
    assert find_motion_files(out, ["salsa_01"]) == [out / "cmu" / "salsa_01.npz"]
    assert find_motion_files(out, ["cmu/mb_a"]) == [out / "cmu" / "mb_a.npz"]
    # the per-domain evaluation sees one "cmu" domain
    assert {splits.domain_of(f"{f.parent.name}/{f.stem}") for f in every} == {"dataset-1",
                                                                              "cmu"}
    assert find_motion_files(out, ["x"]) == [bandai / "x.npz"]


def test_prepare_bvh_unknown_licence_is_said(gen_root: Path, tmp_path: Path, capsys) -> None:
    root = gen_root.rename(tmp_path / "studio-x")
    assert bpg_main(["data", "prepare", "--source", "bvh", "--root", str(root), "--out",
                     str(tmp_path / "c"), "--workers", "1"]) == 0
    assert "no --licence given" in capsys.readouterr().err
    assert Motion.load(tmp_path / "c" / "studio" / "mb_a.npz").licence.startswith("unknown")


def test_check_retarget_any_rig(gen_root: Path, tmp_path: Path, capsys) -> None:
    (gen_root / "salsa" / "02.bvh").unlink()
    rc = bpg_main(["data", "check-retarget", "--root", str(gen_root), "--workers", "1"])
    out = capsys.readouterr().out
    assert rc == 0
    assert out.count("FK error") == 2 and "T-pose device rotations" in out
    assert "checked 2 files" in out and "cmu-daz, cmu-motionbuilder" in out
    # a rotating joint between mapped ones makes the check fail, and says why
    (gen_root / "mb" / "b.bvh").write_text(
        generate(FAMILIES["cmu-motionbuilder"](), 24, seed=4, moving=("RHipJoint",)).text)
    rc = bpg_main(["data", "check-retarget", "--root", str(gen_root), "--workers", "1"])
    out = capsys.readouterr().out
    assert rc == 1 and "RHipJoint" in out
    # asking for a rig the files are not is a per-file error, not a crash
    rc = bpg_main(["data", "check-retarget", "--root", str(gen_root), "--rig", "mixamo",
                   "--workers", "1", "--summary-only"])
    assert rc == 1 and "not a mixamo rig" in capsys.readouterr().err


def test_take_rule_keeps_salsa_pairs() -> None:
    assert splits.take_of("salsa", "16", "cmu") == "salsa/01"
    assert splits.take_of("salsa", "30", "cmu") == "salsa/15"
    assert splits.take_of("salsa", "07", "cmu") == "salsa/07"
    assert splits.take_of("indian", "16", "cmu") == "indian/16"
    assert splits.take_of("salsa", "16", "other") == "salsa/16"
    items = [("salsa", f"{i:02d}", f"salsa_{i:02d}") for i in range(1, 31)]
    items += [("indian", f"{i:02d}", f"indian_{i:02d}") for i in range(1, 8)]
    names = [q for _, _, q in items]
    parts = splits.assign_by_take(items, "cmu")
    side = {n: k for k, v in parts.items() for n in v}
    assert sorted(side) == sorted(names)
    for i in range(1, 16):
        assert side[f"salsa_{i:02d}"] == side[f"salsa_{i + 15:02d}"]
    for group in ("salsa", "indian"):
        assert {side[n] for n in names if n.startswith(group)} == {"train", "val", "test"}
    # whole takes per side: adding or removing a partner moves nothing else
    less = splits.assign_by_take([t for t in items if t[2] != "salsa_30"], "cmu")
    assert {n: k for k, v in less.items() for n in v} == {
        n: k for n, k in side.items() if n != "salsa_30"}


def test_committed_cmu_split() -> None:
    """The committed lists load by name, are disjoint, and agree with the rule."""
    lists = {k: splits.load_split(f"cmu_{k}") for k in splits.SPLITS}
    every = [n for v in lists.values() for n in v]
    assert len(every) == len(set(every)) == 43
    items = [(n.rpartition("_")[0], n.rpartition("_")[2], n) for n in every]
    assert lists == splits.assign_by_take(items, "cmu")
    assert len(lists["test"]) >= 6 and len(lists["val"]) >= 3
    both = splits.load_split("train+cmu_train")
    assert both[: len(splits.load_split("train"))] == splits.load_split("train")
    assert both[-len(lists["train"]):] == lists["train"]
    assert load_split_stems("cmu_test") == lists["test"]
    with pytest.raises(ValueError, match="unknown split"):
        splits.load_split("cmu")
    files = sorted(CMU.rglob("*.bvh.gz"))
    if files:  # the lists name exactly the clips present
        assert sorted(every) == sorted(data_cli.bvh_sequence(CMU, f)[2] for f in files)


def test_split_command_writes_lists(gen_root: Path, tmp_path: Path) -> None:
    rc = bpg_main(["data", "split", "--source", "bvh", "--root", str(gen_root),
                   "--dataset", "cmu", "--out", str(tmp_path / "s")])
    assert rc == 0
    got = {k: splits.load_split(f"cmu_{k}", split_dir=tmp_path / "s") for k in splits.SPLITS}
    # folders with fewer than 3 takes are not split: everything trains
    assert got == {"train": ["mb_a", "salsa_01", "salsa_02"], "val": [], "test": []}


def test_cmu_trained_model_carries_the_acknowledgement() -> None:
    """The exported model's licence (bpg.licence) adds CMU's sentence when CMU was trained on."""
    from bpg.runtime.metadata import BANDAI_LICENCE, CMU_ACKNOWLEDGEMENT, licence_for

    bandai_only = "cache split 'train_v2': 2407 sequences, 324230 frames at 30 fps"
    both = "cache split 'train_v2+cmu_train': 2437 sequences, 340701 frames at 30 fps"
    assert licence_for(bandai_only) == BANDAI_LICENCE
    assert licence_for(both).startswith(BANDAI_LICENCE) and CMU_ACKNOWLEDGEMENT in licence_for(both)
