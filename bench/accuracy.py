"""``bpg bench accuracy``: `bpg eval` reports gathered into accuracy.md/.json: every metric per
domain, the goal ratios, ablations, provenance (row naming: docs/evaluation.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .report import add_options, out_path, table, write_report

ORDER = ("trivial", "avatarposer", "paper", "edge", "edge-no_spatial", "edge-no_temporal",
         "edge-no_feature_integration", "edge-vanilla_gcn", "edge-no_bone_loss")
LABELS = {"trivial": "trivial (mean pose)", "avatarposer": "AvatarPoser", "paper": "BPG-paper",
          "edge": "BPG-edge"}
COLUMNS = (("mpjre_geodesic", "MPJRE geo [deg]"), ("mpjre_axis_angle", "MPJRE aa [deg]"),
           ("mpjpe", "MPJPE [cm]"), ("mpjve", "MPJVE [cm/s]"), ("jitter", "Jitter [10² m/s³]"),
           ("hand_pe", "Hand PE"), ("upper_pe", "Upper PE"), ("lower_pe", "Lower PE"),
           ("root_pe", "Root PE"))
GOALS = {"mpjpe": 0.90, "lower_pe": 0.90}
#: Groups the ratio goals apply to (issue 11); the other groups' ratios are reported only.
GOAL_GROUPS = ("all", "dataset-1")
FIELD_TARGET = 0.80
GROUP_LABELS = {"all": "whole split", "dataset-1": "dataset-1", "dataset-2": "dataset-2",
                "unseen_content": "unseen content"}
HEADLINE = (("mpjpe", "MPJPE"), ("lower_pe", "Lower PE"))
ABLATIONS = ("edge-no_spatial", "edge-no_temporal", "edge-no_feature_integration",
             "edge-vanilla_gcn", "edge-no_bone_loss")


def load_reports(paths: list[str]) -> dict[str, dict]:
    """Reports by row key: the model's config name, or LABEL for an argument LABEL=PATH."""
    rows: dict[str, dict] = {}
    for arg in paths:
        label, sep, p = arg.partition("=")
        if not sep:
            label, p = "", arg
        p, _, old_label = p.partition("#")
        rep = json.loads(Path(p).read_text(encoding="utf-8"))
        if old_label:
            if old_label not in rep.get("rows", {}):
                raise ValueError(f"{p}: no row {old_label!r} in this accuracy.json")
            rep = dict(rep["rows"][old_label])
        if "metrics" not in rep:
            raise ValueError(f"{p}: not a `bpg eval` metrics.json (no 'metrics')")
        name = label or str(rep.get("model_name") or Path(p).parent.name)
        if name in rows:
            print(f"accuracy: {name} given twice; using {p}", file=sys.stderr)
        rep["_path"] = str(p)
        rows[name] = rep
    return rows


def _budget(rep: dict) -> str:
    b = rep.get("budget_samples")
    if b:
        return f"{int(b):,}"
    if rep.get("model_name") == "trivial":
        return "fit on train"
    return "(not in the ONNX file)" if rep.get("kind") == "onnx" else "?"


def _training_summary(rep: dict) -> dict:
    """The `bpg train` summary.json beside the evaluated checkpoint, if there is one."""
    model = rep.get("model")
    if model:
        try:
            return json.loads((Path(model).parent / "summary.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            pass
    return dict(rep.get("_training") or {})  # a row carried over from an earlier table


def row_groups(rep: dict) -> dict[str, dict]:
    """The report's per-domain groups; recomputed from ``per_sequence`` for reports written
    before `bpg eval` had them; else only ``all`` from the aggregate."""
    if rep.get("groups"):
        return rep["groups"]
    if rep.get("per_sequence"):
        from bpg.models.evaluate import domain_groups

        return domain_groups(rep["per_sequence"], None, str(rep.get("split", "")))
    return {"all": {"split": rep.get("split"), "sequence_mean": rep["metrics"],
                    "frame_mean": rep.get("metrics_frame_mean") or {}}}


def _metric(rep: dict, group: str, key: str, kind: str = "sequence_mean") -> float | None:
    if group == "all" and kind == "sequence_mean":
        return rep["metrics"].get(key)
    g = row_groups(rep).get(group)
    return (g.get(kind) or {}).get(key) if g else None


def ratios(rows: dict[str, dict], edge: str = "edge",
           baseline: str = "avatarposer", group: str = "all") -> dict[str, dict]:
    """Ratios edge / baseline of the goal metrics in one group (per-sequence means)."""
    out = {}
    if edge in rows and baseline in rows:
        for key, goal in GOALS.items():
            e = _metric(rows[edge], group, key)
            a = _metric(rows[baseline], group, key)
            if e is not None and a:
                r = e / a
                out[key] = {"edge": e, "avatarposer": a, "ratio": r,
                            "goal": goal if group in GOAL_GROUPS else None,
                            "met": bool(r <= goal) if group in GOAL_GROUPS else None}
    return out


def _group_names(rows: dict[str, dict], names: list[str]) -> list[str]:
    """Every group any row has, whole split first, then dataset-1, dataset-2, unseen, others."""
    order = list(GROUP_LABELS)
    found = {g for n in names for g in row_groups(rows[n])}
    return sorted(found, key=lambda g: (order.index(g) if g in order else len(order), g))


def _means(group: dict | None) -> list[tuple[dict, str]]:
    """A group's per-sequence and per-frame means (empty when absent), with their tags."""
    return [((group or {}).get(kind) or {}, tag)
            for kind, tag in (("sequence_mean", "sequences"), ("frame_mean", "frames"))]


def _sequence_counts(row: dict[str, dict], groups: list[str]) -> str:
    return ", ".join(f"{g}: {row[g]['sequence_mean'].get('sequences', '?')}"
                     for g in groups if g in row)


def _fmt(v: float | None) -> str:
    return "–" if v is None else f"{v:.2f}"


def _ratio_cells(v: dict | None) -> list[str]:
    """edge, baseline, ratio, goal and met of one ratio (dashes when it is missing)."""
    if not v:
        return ["–", "–", "–", "", ""]
    return [f"{v['edge']:.3f}", f"{v['avatarposer']:.3f}", f"{v['ratio']:.3f}",
            "–" if v["goal"] is None else f"≤ {v['goal']:.2f}",
            "" if v["met"] is None else ("yes" if v["met"] else "no")]


def build(rows: dict[str, dict], edge: str = "edge", baseline: str = "avatarposer",
          ablation_base: str | None = None,
          compare: list[tuple[str, str]] | None = None) -> tuple[str, dict]:
    labelled = any(n not in ORDER for n in rows)
    names = list(rows) if labelled else [n for n in ORDER if n in rows]
    splits = {rows[n].get("split") for n in names}
    lines = ["# Accuracy on the held-out split", "",
             f"Split: {', '.join(sorted(str(s) for s in splits))}; every frame, causal windows, "
             "head-pinned root translation; averaged per sequence, then over sequences "
             "(`bpg eval`, definitions in docs/evaluation.md). MPJRE geo is the geodesic "
             "angle; MPJRE aa the field's axis-angle component difference.", "", *table(
                 ["model", *(c for _, c in COLUMNS), "budget (samples)", "split (sequences)"],
                 [[LABELS.get(n, n), *(_fmt(rows[n]["metrics"].get(k)) for k, _ in COLUMNS),
                   _budget(rows[n]), f"{Path(str(rows[n].get('split'))).name} "
                   f"({rows[n]['metrics'].get('sequences', '?')})"] for n in names],
                 "l" + "r" * (len(COLUMNS) + 1))]
    groups = _group_names(rows, names)
    lines += ["", "## By domain: MPJPE and lower-body PE [cm]", "",
              "Mean over sequences (each sequence weighs the same: the headline) and, in the "
              "`frames` columns, mean over frames (each frame weighs the same). `dataset-1` and "
              "`dataset-2` are the split's sequences of each dataset; `unseen content` is the "
              "unseen-content split (dataset-1 contents no version-2 training run sees). "
              "A dash: the row's report has no such group.", ""]
    head = [f"{lab} {GROUP_LABELS.get(g, g)}" for _, lab in HEADLINE for g in groups]
    head += [f"{lab} whole split, frames" for _, lab in HEADLINE]
    lines += table(["model", *head, "sequences per group"], [
        [LABELS.get(n, n), *(_fmt(_metric(rows[n], g, k)) for k, _ in HEADLINE for g in groups),
         *(_fmt(_metric(rows[n], "all", k, "frame_mean")) for k, _ in HEADLINE),
         _sequence_counts(row_groups(rows[n]), groups)]
        for n in names], "l" + "r" * len(head))
    saw = [f"{LABELS.get(n, n)} ({rows[n]['unseen_in_training']})" for n in names
           if rows[n].get("unseen_in_training")]
    if saw:
        lines += ["", "Not unseen for: " + ", ".join(saw) + " (number of unseen-content "
                  "sequences in the row's training list: version-1 runs trained on them)."]
    for g in groups:
        lines += ["", f"### Every metric, {GROUP_LABELS.get(g, g)}", "",
                  "Per model: the mean over sequences, then (`frames`) the mean over frames.", "",
                  *table(["model", "mean", *(c for _, c in COLUMNS), "sequences", "frames"],
                         [[LABELS.get(n, n), tag, *(_fmt(m.get(k)) for k, _ in COLUMNS),
                           m.get("sequences", "–"), m.get("frames", "–")]
                          for n in names for m, tag in _means(row_groups(rows[n]).get(g))],
                         "ll" + "r" * (len(COLUMNS) + 2))]
    comparisons = []
    for e_key, b_key in compare or [(edge, baseline)]:
        r = ratios(rows, e_key, b_key)
        by_group = {g: ratios(rows, e_key, b_key, g) for g in groups}
        comparisons.append({"edge": e_key, "baseline": b_key, "ratios": r,
                            "ratios_by_group": by_group})
        lines += ["", f"## {LABELS.get(e_key, e_key)} / {LABELS.get(b_key, b_key)}", ""]
        if r:
            if e_key in rows and b_key in rows and rows[e_key].get("split") != rows[b_key].get(
                    "split"):
                lines += [f"Warning: evaluated on different splits ({rows[e_key].get('split')} "
                          f"vs {rows[b_key].get('split')}); the ratios compare unlike sets.", ""]
            lines += [f"Goals (issue 11): ratio ≤ {GOALS['mpjpe']:.2f} on "
                      f"{' and '.join(GROUP_LABELS[g] for g in GOAL_GROUPS)}; the field's "
                      f"target is {FIELD_TARGET:.2f}. Per-sequence means.", "",
                      *table(["metric", "group", e_key, b_key, "ratio", "goal", "met"],
                             [[key, GROUP_LABELS.get(g, g), *_ratio_cells(by_group[g].get(key))]
                              for key in GOALS for g in groups], "llrrrrl")]
        else:
            lines.append(f"Not available: needs both a {e_key!r} and a {b_key!r} report.")
    abl = {}
    if ablation_base and ablation_base in rows:
        base = rows[ablation_base]["metrics"]
        for n in names:
            if n == ablation_base or rows[n].get("budget_samples") != rows[ablation_base].get(
                    "budget_samples") or rows[n].get("model_name") not in ABLATIONS:
                continue
            m = rows[n]["metrics"]
            abl[n] = {"mpjpe": m["mpjpe"], "d_mpjpe": m["mpjpe"] - base["mpjpe"],
                      "lower_pe": m["lower_pe"], "d_lower_pe": m["lower_pe"] - base["lower_pe"]}
        lines += ["", f"## Ablations against {ablation_base} (same budget and recipe)", "",
                  *table(["model", "MPJPE [cm]", "Δ MPJPE", "Lower PE [cm]", "Δ Lower PE"],
                         [[n, f"{a['mpjpe']:.2f}", f"{a['d_mpjpe']:+.2f}", f"{a['lower_pe']:.2f}",
                           f"{a['d_lower_pe']:+.2f}"] for n, a in abl.items()], "lrrrr")]
    lower = [k for k in next(iter(rows.values()))["metrics"] if k.startswith("pe_")] if rows else []
    if lower:
        lines += ["", "## Lower-body per-joint PE [cm] (paper Table 3)", "", *table(
            ["model", *(k[3:] for k in lower)],
            [[LABELS.get(n, n), *(_fmt(rows[n]["metrics"].get(k)) for k in lower)]
             for n in names], "l" + "r" * len(lower))]
    lines += ["", "## Provenance", ""]
    prov = []
    for n in names:
        rep = rows[n]
        mach = rep.get("machine", {})
        tr = _training_summary(rep)
        tw = tr.get("wall_s_this_session") or tr.get("wall_s")
        prov.append([LABELS.get(n, n), f"`{tr.get('command', '?')}`",
                     "?" if tw is None else f"{tw:.0f}", f"`{rep.get('command', '')}`",
                     f"{rep.get('wall_s', float('nan')):.0f}",
                     f"{mach.get('cpu', '?')} ({mach.get('cores', '?')} cores)",
                     rep.get("date", "")])
        rep["_training"] = {k: tr.get(k) for k in ("command", "wall_s_this_session", "date",
                                                    "threads", "device")}
    lines += table(["model", "training command", "train wall [s]", "eval command",
                    "eval wall [s]", "machine", "date"], prov, "llrlrll")
    data = {
        "rows": {n: {k: rows[n].get(k) for k in ("model", "model_name", "kind", "split",
                                                  "metrics", "budget_samples", "steps", "step",
                                                  "command", "wall_s", "machine", "date",
                                                  "training_data", "parameters", "_path",
                                                  "_training", "unseen_in_training")}
                 | {"groups": row_groups(rows[n])}
                 for n in names},
        "ratios_edge_over_avatarposer": comparisons[0]["ratios"],
        "ratio_rows": {"edge": comparisons[0]["edge"], "baseline": comparisons[0]["baseline"]},
        "comparisons": comparisons,
        "ablations": {"base": ablation_base, "rows": abl},
        "goals": GOALS,
        "goal_groups": list(GOAL_GROUPS),
        "field_target": FIELD_TARGET,
    }
    return "\n".join(lines) + "\n", data


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("reports", nargs="+", help="metrics.json files written by `bpg eval`")
    add_options(p)
    p.add_argument("--edge", default="edge", help="row key of the BPG-edge model for the ratios")
    p.add_argument("--baseline", default="avatarposer", help="row key of AvatarPoser")
    p.add_argument("--compare", nargs=2, action="append", metavar=("EDGE", "BASELINE"),
                   help="row keys of one BPG-edge / AvatarPoser pair (repeatable; replaces "
                        "--edge/--baseline)")
    p.add_argument("--ablation-base", default=None,
                   help="row key of the full model the ablations are compared with")


def run(args: argparse.Namespace) -> int:
    try:
        rows = load_reports(args.reports)
    except (OSError, ValueError) as e:
        print(f"accuracy: {e}", file=sys.stderr)
        return 2
    md, data = build(rows, args.edge, args.baseline, args.ablation_base,
                     [tuple(c) for c in args.compare] if args.compare else None)
    md += f"\nGenerated by:\n\n```\n{args.command_line}\n```\n"
    data["command"] = args.command_line
    write_report(out_path(args.out) / "accuracy", md, data)
    print(md)
    return 0
