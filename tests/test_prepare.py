"""`bpg data prepare --source bandai`: cache layout, idempotency, bad files skipped and reported."""

from __future__ import annotations

import gzip
import json
import os
import shutil
from pathlib import Path

import pytest
from bpg.models import data_cli
from bpg.runtime.io.motion import Motion
from bpg.runtime.metadata import BANDAI_ATTRIBUTION
from bpg.runtime.tools.cli import main as bpg_main

_DEFAULT_SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
BANDAI = Path(os.environ.get("BPG_SHARED_DATA", _DEFAULT_SHARED)) / "bandai-namco-motion"


@pytest.fixture()
def mini_root(tmp_path: Path) -> Path:
    """Two real files (one per dataset, one decompressed to .bvh) and a truncated copy."""
    picks = []
    for ds in ("dataset-1", "dataset-2"):
        files = sorted((BANDAI / ds).rglob("*.bvh.gz"))
        if not files:
            pytest.skip(f"no Bandai files under {BANDAI / ds} (set BPG_SHARED_DATA)")
        picks.append(files[0])
    root = tmp_path / "bandai"
    d1 = root / "dataset-1" / "data"
    d2 = root / "dataset-2" / "data"
    d1.mkdir(parents=True)
    d2.mkdir(parents=True)
    shutil.copy(picks[0], d1 / picks[0].name)
    (d2 / picks[1].name[:-3]).write_bytes(gzip.decompress(picks[1].read_bytes()))
    text = gzip.decompress(picks[0].read_bytes()).decode()
    cut = text[: int(len(text) * 0.6)]
    (d1 / "dataset-1_broken_copy_001.bvh").write_text(cut)
    return root


def test_prepare_idempotent_and_skips_bad(mini_root: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cache"
    argv = ["data", "prepare", "--source", "bandai", "--root", str(mini_root),
            "--out", str(out), "--workers", "1"]
    assert bpg_main(argv) == 0
    err = capsys.readouterr().err
    assert "dataset-1_broken_copy_001.bvh:" in err and "truncated" in err
    npz = sorted(out.rglob("*.npz"))
    assert [p.parent.name for p in npz] == ["dataset-1", "dataset-2"]
    m = Motion.load(npz[1])
    assert m.licence == BANDAI_ATTRIBUTION
    assert m.source == f"bandai-namco/dataset-2/{m.name}.bvh"
    s = json.loads((out / "bandai" / "summary.json").read_text())
    assert s["sequences"] == 2 and s["skipped"] == 1 and s["converted_this_run"] == 2
    assert s["frames"] > 0 and s["worst_retarget_err_mm"] < 1.0
    assert "broken_copy" in s["skipped_files"][0]

    mtimes = [p.stat().st_mtime_ns for p in npz]
    assert bpg_main(argv) == 0
    s2 = json.loads((out / "bandai" / "summary.json").read_text())
    assert s2["converted_this_run"] == 0 and s2["reused"] == 2 and s2["skipped"] == 1
    assert s2["frames"] == s["frames"] and s2["worst_retarget_err_mm"] == s["worst_retarget_err_mm"]
    assert [p.stat().st_mtime_ns for p in npz] == mtimes

    # a source newer than its output is redone; --force redoes everything
    src = next(mini_root.rglob("*.bvh.gz"))
    os.utime(src, (npz[0].stat().st_mtime + 10, npz[0].stat().st_mtime + 10))
    data_cli.prepare_bandai(mini_root, out, workers=1)
    s3 = json.loads((out / "bandai" / "summary.json").read_text())
    assert s3["converted_this_run"] == 1
    s4 = data_cli.prepare_bandai(mini_root, out, force=True, workers=2)
    assert s4["converted_this_run"] == 2 and s4["sequences"] == 2
    assert not list(out.rglob("*.tmp"))


def test_prepare_duplicate_stem_converted_once(mini_root: Path, tmp_path: Path) -> None:
    src = next(mini_root.rglob("*.bvh.gz"))
    (src.parent / src.name[:-3]).write_bytes(gzip.decompress(src.read_bytes()))
    s = data_cli.prepare_bandai(mini_root, tmp_path / "c", workers=1)
    assert s["sequences"] == 2 and s["skipped"] == 2
    assert any("same sequence as" in e for e in s["skipped_files"])


def test_prepare_missing_root(tmp_path: Path, capsys) -> None:
    rc = bpg_main(["data", "prepare", "--source", "bandai", "--root", str(tmp_path / "no"),
                   "--out", str(tmp_path / "c")])
    assert rc == 2 and "no such folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    rc = bpg_main(["data", "prepare", "--source", "bandai", "--root", str(tmp_path / "empty"),
                   "--out", str(tmp_path / "c")])
    assert rc == 2 and "no *.bvh" in capsys.readouterr().err


def test_check_retarget_cli(mini_root: Path, capsys) -> None:
    rc = bpg_main(["data", "check-retarget", "--root", str(mini_root), "--workers", "1"])
    out = capsys.readouterr()
    assert "checked 2 files" in out.out and "worst joint position error" in out.out
    assert rc == 1  # the broken copy makes the check fail
    (next(mini_root.rglob("*broken*"))).unlink()
    assert bpg_main(["data", "check-retarget", "--root", str(mini_root), "--workers", "1"]) == 0


def test_amass_branch_requires_paths(tmp_path: Path, capsys) -> None:
    rc = bpg_main(["data", "prepare", "--source", "amass", "--out", str(tmp_path)])
    assert rc == 2 and "--body-models" in capsys.readouterr().err
