"""Gather ``bpg eval`` reports into ``bench/results/accuracy.md`` and ``accuracy.json``.

Usage::

    python -m bpg.bench.accuracy runs/*/eval-test-best/metrics.json [--out bench/results]
    python -m bpg.bench.accuracy "BPG-edge 100k=runs/edge-100k/.../metrics.json" ... \
        --edge "BPG-edge 100k" --baseline "AvatarPoser 100k" --ablation-base "BPG-edge 30k"

Rows given as LABEL=PATH keep the order given and are keyed by LABEL. A row measured earlier,
whose run directory is gone, is carried over unchanged (its own command, machine and date) as
``LABEL=bench/results/accuracy.json#OLD_LABEL``. ``--compare EDGE BASELINE`` (repeatable) adds
one ratio table per pair of row keys.

Each input is a ``metrics.json`` written by ``bpg eval``. Rows are named by the evaluated
model's config (trivial, avatarposer, paper, edge, edge-<ablation>) and listed in that order;
if several reports share a config, the last one given wins (a warning says so). Every row keeps
its provenance: command, training budget (samples seen), wall time, machine, date.

The ratios BPG-edge / AvatarPoser of MPJPE and of the lower-body PE are compared with the
project goals (at most 0.80 and 0.78).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from bpg.runtime.io_utils import atomic_write_text

ORDER = ("trivial", "avatarposer", "paper", "edge", "edge-no_spatial", "edge-no_temporal",
         "edge-no_feature_integration", "edge-vanilla_gcn", "edge-no_bone_loss")
LABELS = {"trivial": "trivial (mean pose)", "avatarposer": "AvatarPoser", "paper": "BPG-paper",
          "edge": "BPG-edge"}
COLUMNS = (("mpjre_geodesic", "MPJRE geo [deg]"), ("mpjre_axis_angle", "MPJRE aa [deg]"),
           ("mpjpe", "MPJPE [cm]"), ("mpjve", "MPJVE [cm/s]"), ("jitter", "Jitter [10² m/s³]"),
           ("hand_pe", "Hand PE"), ("upper_pe", "Upper PE"), ("lower_pe", "Lower PE"),
           ("root_pe", "Root PE"))
GOALS = {"mpjpe": 0.80, "lower_pe": 0.78}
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


def ratios(rows: dict[str, dict], edge: str = "edge",
           baseline: str = "avatarposer") -> dict[str, dict]:
    out = {}
    if edge in rows and baseline in rows:
        for key, goal in GOALS.items():
            e = rows[edge]["metrics"].get(key)
            a = rows[baseline]["metrics"].get(key)
            if e is not None and a:
                r = e / a
                out[key] = {"edge": e, "avatarposer": a, "ratio": r, "goal": goal,
                            "met": bool(r <= goal)}
    return out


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
             "angle; MPJRE aa the field's axis-angle component difference.", ""]
    lines.append("| model | " + " | ".join(c for _, c in COLUMNS)
                 + " | budget (samples) | split (sequences) |")
    lines.append("|---|" + "---:|" * len(COLUMNS) + "---:|---|")
    for n in names:
        m = rows[n]["metrics"]
        vals = " | ".join(f"{m[k]:.2f}" if k in m else "–" for k, _ in COLUMNS)
        split = f"{Path(str(rows[n].get('split'))).name} ({m.get('sequences', '?')})"
        lines.append(f"| {LABELS.get(n, n)} | {vals} | {_budget(rows[n])} | {split} |")
    comparisons = []
    for e_key, b_key in compare or [(edge, baseline)]:
        r = ratios(rows, e_key, b_key)
        comparisons.append({"edge": e_key, "baseline": b_key, "ratios": r})
        lines += ["", f"## {LABELS.get(e_key, e_key)} / {LABELS.get(b_key, b_key)}", ""]
        if r:
            lines += [f"| metric | {e_key} | {b_key} | ratio | goal | met |",
                      "|---|---:|---:|---:|---:|---|"]
            for key, v in r.items():
                lines.append(f"| {key} | {v['edge']:.3f} | {v['avatarposer']:.3f} | "
                             f"{v['ratio']:.3f} | ≤ {v['goal']:.2f} | "
                             f"{'yes' if v['met'] else 'no'} |")
        else:
            lines.append(f"Not available: needs both a {e_key!r} and a {b_key!r} report.")
    abl = {}
    if ablation_base and ablation_base in rows:
        base = rows[ablation_base]["metrics"]
        lines += ["", f"## Ablations against {ablation_base} (same budget and recipe)", "",
                  "| model | MPJPE [cm] | Δ MPJPE | Lower PE [cm] | Δ Lower PE |",
                  "|---|---:|---:|---:|---:|"]
        for n in names:
            if n == ablation_base or rows[n].get("budget_samples") != rows[ablation_base].get(
                    "budget_samples") or rows[n].get("model_name") not in ABLATIONS:
                continue
            m = rows[n]["metrics"]
            abl[n] = {"mpjpe": m["mpjpe"], "d_mpjpe": m["mpjpe"] - base["mpjpe"],
                      "lower_pe": m["lower_pe"], "d_lower_pe": m["lower_pe"] - base["lower_pe"]}
            lines.append(f"| {n} | {m['mpjpe']:.2f} | {abl[n]['d_mpjpe']:+.2f} | "
                         f"{m['lower_pe']:.2f} | {abl[n]['d_lower_pe']:+.2f} |")
    lower = [k for k in next(iter(rows.values()))["metrics"] if k.startswith("pe_")] if rows else []
    if lower:
        lines += ["", "## Lower-body per-joint PE [cm] (paper Table 3)", "",
                  "| model | " + " | ".join(k[3:] for k in lower) + " |",
                  "|---|" + "---:|" * len(lower)]
        for n in names:
            m = rows[n]["metrics"]
            lines.append(f"| {LABELS.get(n, n)} | "
                         + " | ".join(f"{m[k]:.2f}" if k in m else "–" for k in lower) + " |")
    lines += ["", "## Provenance", "",
              "| model | training command | train wall [s] | eval command | eval wall [s] "
              "| machine | date |",
              "|---|---|---:|---|---:|---|---|"]
    for n in names:
        rep = rows[n]
        mach = rep.get("machine", {})
        tr = _training_summary(rep)
        tw = tr.get("wall_s_this_session") or tr.get("wall_s")
        lines.append(f"| {LABELS.get(n, n)} | `{tr.get('command', '?')}` | "
                     f"{'?' if tw is None else f'{tw:.0f}'} | `{rep.get('command', '')}` | "
                     f"{rep.get('wall_s', float('nan')):.0f} | {mach.get('cpu', '?')} "
                     f"({mach.get('cores', '?')} cores) | {rep.get('date', '')} |")
        rep["_training"] = {k: tr.get(k) for k in ("command", "wall_s_this_session", "date",
                                                    "threads", "device")}
    data = {
        "rows": {n: {k: rows[n].get(k) for k in ("model", "model_name", "kind", "split",
                                                  "metrics", "budget_samples", "steps", "step",
                                                  "command", "wall_s", "machine", "date",
                                                  "training_data", "parameters", "_path",
                                                  "_training")}
                 for n in names},
        "ratios_edge_over_avatarposer": comparisons[0]["ratios"],
        "ratio_rows": {"edge": comparisons[0]["edge"], "baseline": comparisons[0]["baseline"]},
        "comparisons": comparisons,
        "ablations": {"base": ablation_base, "rows": abl},
        "goals": GOALS,
    }
    return "\n".join(lines) + "\n", data


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bpg.bench.accuracy", description=__doc__)
    p.add_argument("reports", nargs="+", help="metrics.json files written by `bpg eval`")
    p.add_argument("--out", default="bench/results", help="output directory")
    p.add_argument("--edge", default="edge", help="row key of the BPG-edge model for the ratios")
    p.add_argument("--baseline", default="avatarposer", help="row key of AvatarPoser")
    p.add_argument("--compare", nargs=2, action="append", metavar=("EDGE", "BASELINE"),
                   help="row keys of one BPG-edge / AvatarPoser pair (repeatable; replaces "
                        "--edge/--baseline)")
    p.add_argument("--ablation-base", default=None,
                   help="row key of the full model the ablations are compared with")
    args = p.parse_args(argv)
    try:
        rows = load_reports(args.reports)
    except (OSError, ValueError) as e:
        print(f"accuracy: {e}", file=sys.stderr)
        return 2
    md, data = build(rows, args.edge, args.baseline, args.ablation_base,
                     [tuple(c) for c in args.compare] if args.compare else None)
    command = "python -m bpg.bench.accuracy " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    md += f"\nGenerated by:\n\n```\n{command}\n```\n"
    data["command"] = command
    out = Path(args.out)
    atomic_write_text(out / "accuracy.md", md)
    atomic_write_text(out / "accuracy.json", json.dumps(data, indent=2))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
