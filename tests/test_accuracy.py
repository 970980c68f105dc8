"""bench/accuracy.py gathers eval reports, orders rows and checks the goal ratios."""

from __future__ import annotations

import json

from bpg.runtime.tools.cli import main as bpg


def _accuracy(argv: list[str]) -> int:
    return bpg(["bench", "accuracy", *argv])

def _report(tmp_path, name, mpjpe, lower, budget):
    d = tmp_path / name
    d.mkdir()
    rep = {"model": f"runs/{name}/best.pt", "model_name": name, "split": "test",
           "budget_samples": budget, "command": f"bpg eval runs/{name}/best.pt", "wall_s": 12.0,
           "machine": {"cpu": "X", "cores": 2}, "date": "2025-01-01",
           "metrics": {"mpjpe": mpjpe, "lower_pe": lower, "mpjre_geodesic": 5.0,
                       "pe_left_hip": 1.0, "sequences": 3, "frames": 100}}
    (d / "metrics.json").write_text(json.dumps(rep))
    return str(d / "metrics.json")


def test_accuracy_table_and_ratios(tmp_path):
    paths = [_report(tmp_path, "edge", 4.0, 6.0, 1000), _report(tmp_path, "trivial", 9.0, 12, 0),
             _report(tmp_path, "avatarposer", 5.0, 10.0, 1000)]
    out = tmp_path / "res"
    assert _accuracy([*paths, "--out", str(out)]) == 0
    md = (out / "accuracy.md").read_text()
    body = [ln for ln in md.splitlines() if ln.startswith("| trivial") or ln.startswith("| Avat")
            or ln.startswith("| BPG-edge")]
    assert body[0].startswith("| trivial") and body[1].startswith("| AvatarPoser")
    data = json.loads((out / "accuracy.json").read_text())
    r = data["ratios_edge_over_avatarposer"]
    assert abs(r["mpjpe"]["ratio"] - 0.8) < 1e-12 and r["mpjpe"]["met"]
    assert abs(r["lower_pe"]["ratio"] - 0.6) < 1e-12 and r["lower_pe"]["met"]
    assert "| left_hip |" in md and "1,000" in md


def test_accuracy_rejects_non_reports(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text("{}")
    assert _accuracy([str(bad), "--out", str(tmp_path / "o")]) == 2


def test_accuracy_labelled_rows_and_ablations(tmp_path):
    paths = [f"E 1k={_report(tmp_path, 'edge', 4.0, 6.0, 1000)}",
             f"AP 1k={_report(tmp_path, 'avatarposer', 5.0, 10.0, 1000)}",
             f"abl={_report(tmp_path, 'edge-vanilla_gcn', 4.5, 7.0, 1000)}"]
    out = tmp_path / "res"
    assert _accuracy([*paths, "--out", str(out), "--edge", "E 1k", "--baseline", "AP 1k",
                   "--ablation-base", "E 1k"]) == 0
    data = json.loads((out / "accuracy.json").read_text())
    assert list(data["rows"]) == ["E 1k", "AP 1k", "abl"]
    assert abs(data["ratios_edge_over_avatarposer"]["mpjpe"]["ratio"] - 0.8) < 1e-12
    assert abs(data["ablations"]["rows"]["abl"]["d_mpjpe"] - 0.5) < 1e-12
    assert "AP 1k" not in data["ablations"]["rows"]


def test_accuracy_carries_rows_over_and_compares_several_pairs(tmp_path):
    first = tmp_path / "first"
    assert _accuracy([f"E 1k={_report(tmp_path, 'edge', 4.0, 6.0, 1000)}",
                   f"AP 1k={_report(tmp_path, 'avatarposer', 5.0, 10.0, 1000)}",
                   "--out", str(first), "--edge", "E 1k", "--baseline", "AP 1k"]) == 0
    old = first / "accuracy.json"
    (tmp_path / "edge").rename(tmp_path / "gone")  # the earlier run directory is gone
    new_ap = tmp_path / "n"
    new_ap.mkdir()
    out = tmp_path / "second"
    assert _accuracy([f"E 1k={old}#E 1k", f"AP 1k={old}#AP 1k",
                   f"AP 9k={_report(new_ap, 'avatarposer', 2.0, 3.0, 9000)}",
                   "--compare", "E 1k", "AP 1k", "--compare", "E 1k", "AP 9k",
                   "--out", str(out)]) == 0
    data = json.loads((out / "accuracy.json").read_text())
    assert list(data["rows"]) == ["E 1k", "AP 1k", "AP 9k"]
    assert data["rows"]["E 1k"]["metrics"]["mpjpe"] == 4.0
    assert data["rows"]["E 1k"]["date"] == "2025-01-01"  # its own provenance, kept
    ratios = [c["ratios"]["mpjpe"]["ratio"] for c in data["comparisons"]]
    assert abs(ratios[0] - 0.8) < 1e-12 and abs(ratios[1] - 2.0) < 1e-12
    md = (out / "accuracy.md").read_text()
    assert "## E 1k / AP 1k" in md and "## E 1k / AP 9k" in md
    assert _accuracy([f"x={old}#missing", "--out", str(out)]) == 2


def _group(mpjpe, lower, n):
    m = {"mpjpe": mpjpe, "lower_pe": lower, "sequences": n, "frames": 10 * n}
    return {"split": "x", "sequence_mean": m, "frame_mean": dict(m, mpjpe=mpjpe + 0.5)}


def test_accuracy_by_domain_and_ratios_per_group(tmp_path):
    """Per-domain tables and ratios: from a report's groups, or recomputed from the
    per-sequence metrics of an older report that has none."""
    new = json.loads(open(_report(tmp_path, "edge", 4.0, 6.0, 1000)).read())
    new["groups"] = {"all": _group(4.0, 6.0, 3), "dataset-1": _group(8.0, 12.0, 1),
                     "dataset-2": _group(2.0, 3.0, 2), "unseen_content": _group(9.0, 14.0, 4)}
    new["unseen_in_training"] = 0
    p_new = tmp_path / "edge" / "metrics.json"
    p_new.write_text(json.dumps(new))
    old = json.loads(open(_report(tmp_path, "avatarposer", 5.0, 10.0, 1000)).read())
    old["per_sequence"] = [
        {"name": "dataset-1/dataset-1_walk_happy_001", "mpjpe": 10.0, "lower_pe": 16.0,
         "frames": 10},
        {"name": "dataset-2/dataset-2_walk_active_001", "mpjpe": 2.0, "lower_pe": 4.0,
         "frames": 30},
        {"name": "dataset-2/dataset-2_walk_active_002", "mpjpe": 3.0, "lower_pe": 10.0,
         "frames": 10}]
    old["unseen_in_training"] = 4
    p_old = tmp_path / "avatarposer" / "metrics.json"
    p_old.write_text(json.dumps(old))
    out = tmp_path / "res"
    assert _accuracy([str(p_new), str(p_old), "--out", str(out)]) == 0
    data = json.loads((out / "accuracy.json").read_text())
    by = data["comparisons"][0]["ratios_by_group"]
    assert abs(by["all"]["mpjpe"]["ratio"] - 0.8) < 1e-12 and by["all"]["mpjpe"]["met"]
    assert abs(by["dataset-1"]["mpjpe"]["ratio"] - 0.8) < 1e-12
    assert abs(by["dataset-1"]["lower_pe"]["ratio"] - 0.75) < 1e-12
    assert abs(by["dataset-2"]["mpjpe"]["ratio"] - 0.8) < 1e-12  # (2+3)/2 = 2.5
    assert by["dataset-2"]["mpjpe"]["goal"] is None  # reported, no goal there
    assert by["unseen_content"] == {}  # the old report has no unseen group
    ap = data["rows"]["avatarposer"]["groups"]
    assert abs(ap["dataset-2"]["frame_mean"]["mpjpe"] - 2.25) < 1e-12  # (2*30+3*10)/40
    md = (out / "accuracy.md").read_text()
    assert "## By domain: MPJPE and lower-body PE" in md
    assert "### Every metric, dataset-1" in md
    assert "| BPG-edge | frames | – | – | 8.50 |" in md  # dataset-1 frame mean, beside
    assert "| BPG-edge | sequences | – | – | 8.00 |" in md  # the per-sequence mean
    assert "| mpjpe | dataset-1 | 8.000 | 10.000 | 0.800 | ≤ 0.90 | yes |" in md
    assert "Not unseen for: AvatarPoser (4)" in md
    # carried over, the groups come along
    again = tmp_path / "again"
    assert _accuracy([f"E={out / 'accuracy.json'}#edge", "--out", str(again)]) == 0
    assert json.loads((again / "accuracy.json").read_text())["rows"]["E"]["groups"][
        "unseen_content"]["sequence_mean"]["mpjpe"] == 9.0
