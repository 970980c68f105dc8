"""bench/sweep_report: seeds of a variant are pooled into mean ± std per domain, unfinished
runs are left out, and the table is sorted by the selection criterion."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from bpg.bench.sweep_report import collect, markdown, summarise


def _run(root: Path, name: str, d1: float, d2: float, finished: bool = True,
         reach: str = "none") -> None:
    """A finished sweep run whose validation report is already there (network-only: the
    report's folder as before the option and no key; with a hand reach: its own folder)."""
    run = root / name
    folder = run / ("eval-val_v2" if reach == "none" else f"eval-val_v2-{reach}")
    folder.mkdir(parents=True)
    if finished:
        (run / "summary.json").write_text(json.dumps({"samples_seen": 100}))
    groups = {g: {"sequence_mean": {"mpjpe": v, "lower_pe": 2 * v, "mpjre_geodesic": 3 * v}}
              for g, v in (("all", (d1 + d2) / 2), ("dataset-1", d1), ("dataset-2", d2))}
    rep = {"groups": groups} | ({} if reach == "none" else {"hand_reach": reach})
    (folder / "metrics.json").write_text(json.dumps(rep))


def test_seeds_pooled_per_variant(tmp_path: Path) -> None:
    _run(tmp_path, "a-s0", 4.0, 2.0)
    _run(tmp_path, "a-s1", 6.0, 2.0)
    _run(tmp_path, "b-s0", 3.0, 1.0)
    _run(tmp_path, "b-s1", 3.0, 1.0, finished=False)  # still training: not counted
    summary = summarise(collect(tmp_path, "val_v2", "cache", "none"))
    assert summary["a"]["seeds"] == [0, 1] and summary["b"]["seeds"] == [0]
    cell = summary["a"]["dataset-1"]["mpjpe"]
    assert cell["mean"] == 5.0 and abs(cell["std"] - 2**0.5) < 1e-12 and cell["n"] == 2
    assert summary["a"]["dataset-2"]["lower_pe"]["mean"] == 4.0
    assert summary["b"]["dataset-1"]["mpjpe"]["std"] is None
    text = markdown(summary, {"split": "val_v2", "command": "x", "runs_dir": "r",
                              "date": "d", "machine": "m"})
    rows = [ln for ln in text.splitlines() if ln.startswith("| a") or ln.startswith("| b")]
    assert rows[0].startswith("| b") and "5.00 ± 1.41" in rows[1]


def test_ratio_table(tmp_path: Path) -> None:
    _run(tmp_path, "edge-s0", 4.0, 2.0)
    _run(tmp_path, "ap-s0", 5.0, 2.5)
    _run(tmp_path, "other-s0", 1.0, 1.0)
    summary = summarise(collect(tmp_path, "val_v2", "cache", "none", ["edge", "ap"]))
    assert set(summary) == {"edge", "ap"}
    text = markdown(summary, {"split": "s", "command": "x", "runs_dir": "r", "date": "d",
                              "machine": "m", "compare": [("edge", "ap")]})
    assert "| dataset-1 | 0.80 | 0.80 | 0.80 |" in text


def test_reports_with_and_without_the_hand_reach_are_never_mixed(tmp_path: Path) -> None:
    _run(tmp_path, "a-s0", 4.0, 2.0, reach="two_bone_arms")
    _run(tmp_path, "a-s0", 5.0, 3.0, finished=False)  # the same run's network-only report
    with_reach = summarise(collect(tmp_path, "val_v2", "cache", "none",
                                   hand_reach="two_bone_arms"))
    network = summarise(collect(tmp_path, "val_v2", "cache", "none"))
    assert with_reach["a"]["dataset-1"]["mpjpe"]["mean"] == 4.0
    assert network["a"]["dataset-1"]["mpjpe"]["mean"] == 5.0
    bad = tmp_path / "a-s0" / "eval-val_v2-two_bone_arms" / "metrics.json"
    bad.write_text(json.dumps({"groups": {}, "hand_reach": "swing_arms"}))
    with pytest.raises(ValueError, match="evaluated with hand reach swing_arms"):
        collect(tmp_path, "val_v2", "cache", "none", hand_reach="two_bone_arms")
