"""Hash-based train/val/test split: deterministic, independent of which files are present."""

from __future__ import annotations

from pathlib import Path

import pytest
from bpg.models import splits
from bpg.runtime.tools.cli import main as bpg_main


def test_split_is_a_fixed_function_of_the_name() -> None:
    names = [f"dataset-2_walk_style{i}_{k:03d}" for i in range(20) for k in range(50)]
    a = [splits.split_of(n) for n in names]
    assert a == [splits.split_of(n) for n in reversed(names)][::-1]
    # path, suffixes and stem all give the same side
    assert splits.split_of("/x/dataset-1/data/dataset-1_bow_sad_001.bvh.gz") == splits.split_of(
        "dataset-1_bow_sad_001") == splits.split_of("dataset-1_bow_sad_001.npz")
    frac = {s: a.count(s) / len(a) for s in splits.SPLITS}
    assert 0.07 < frac["test"] < 0.13 and 0.025 < frac["val"] < 0.075
    other = [splits.split_of(n, seed=splits.SEED + 1) for n in names]
    assert other != a
    with pytest.raises(ValueError):
        splits.split_of("")


def test_known_assignments_are_stable() -> None:
    """Pinned: changing the hash rule would silently move sequences between splits."""
    assert splits.split_of("dataset-1_bow_sad_001") == "test"
    assert splits._unit(2024, "test", "abc") == pytest.approx(
        int.from_bytes(__import__("hashlib").sha256(b"2024\x00test\x00abc").digest()[:8], "big")
        / 2.0**64
    )


def test_committed_lists_agree_with_the_rule() -> None:
    seen: set[str] = set()
    for s in splits.SPLITS:
        names = splits.load_split(s)
        assert names == sorted(names) and names
        assert all(splits.split_of(n) == s for n in names)
        assert not seen & set(names)
        seen |= set(names)
    with pytest.raises(ValueError):
        splits.load_split("dev")


def test_split_cli_writes_present_sequences(tmp_path: Path, capsys) -> None:
    root = tmp_path / "data" / "dataset-1"
    root.mkdir(parents=True)
    names = [f"dataset-1_x_{i:03d}" for i in range(60)]
    for n in names:
        (root / f"{n}.bvh.gz").write_bytes(b"")
    out = tmp_path / "split"
    assert bpg_main(["data", "split", "--root", str(tmp_path / "data"), "--out", str(out)]) == 0
    got = {s: splits.load_split(s, split_dir=out) for s in splits.SPLITS}
    assert sorted(sum(got.values(), [])) == names
    for s, lst in got.items():
        assert all(splits.split_of(n) == s for n in lst)


def test_v2_lists_hold_out_the_unseen_contents() -> None:
    """Version 2: the unseen contents leave train/val/test; everything else keeps its side."""
    v1 = {s: set(splits.load_split(s)) for s in splits.SPLITS}
    v2 = {s: splits.load_split(s) for s in splits.SPLITS_V2}
    unseen = set(v2["unseen_content"])
    assert unseen and all(splits.is_unseen_content(n) for n in unseen)
    assert {splits.parse_name(n)[1] for n in unseen} == set(splits.UNSEEN_CONTENTS)
    assert {splits.domain_of(n) for n in unseen} == {"dataset-1"}
    seen: set[str] = set()
    for s, names in v2.items():
        assert names == sorted(names) and names
        assert all(splits.split_v2_of(n) == s for n in names)
        assert not seen & set(names)
        seen |= set(names)
    assert seen == set().union(*v1.values())
    assert splits.load_split("train-v2") == v2["train_v2"]  # the hyphen spelling works too
    for s in splits.SPLITS:
        assert set(v2[f"{s}_v2"]) == v1[s] - unseen
        # no sequence of an unseen content is left where training could read it
        assert not any(splits.is_unseen_content(n) for n in v2[f"{s}_v2"])


def test_name_parsing_and_domains() -> None:
    assert splits.parse_name("dataset-2_raise-up-both-hands_active_051") == (
        "dataset-2", "raise-up-both-hands", "active")
    assert splits.parse_name("x/dataset-1_walk-back_not-confident_001.npz") == (
        "dataset-1", "walk-back", "not-confident")
    assert splits.domain_of("dataset-1/dataset-1_bow_sad_001") == "dataset-1"
    assert splits.domain_of("dataset-1/train_00") == "dataset-1"  # folder when the stem is bare
    assert splits.domain_of("cmu/01_01") == "cmu"
    assert splits.domain_of("take") == "other"
    assert splits.split_v2_of("dataset-1_kick_normal_009") == "unseen_content"
    assert splits.split_v2_of("dataset-2_kick_normal_009") == splits.split_of(
        "dataset-2_kick_normal_009") + "_v2"
