"""``bpg bench sweep-report RUNS_DIR``: mean ± std over seeds of a variant sweep per domain,
each run's ``best.pt`` evaluated once (docs/decisions.md)."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
from bpg.runtime.reach import MODES as REACH_MODES

from . import env
from .report import add_options, comma_list, out_path, table, write_report

GROUPS = ("all", "dataset-1", "dataset-2", "unseen_content", "cmu")
METRICS = (("mpjpe", "MPJPE [cm]"), ("lower_pe", "lower PE [cm]"),
           ("mpjre_geodesic", "MPJRE [deg]"))
_SEED = re.compile(r"^(?P<variant>.+)-s(?P<seed>\d+)$")


def run_metrics(run: Path, split: str, data: str, unseen_split: str,
                hand_reach: str = "none") -> dict | None:
    """The eval report of one run's best.pt on ``split`` (computed once, then reused; the
    network-only reports in ``eval-SPLIT``, those with a hand reach in ``eval-SPLIT-MODE``)."""
    out = run / (f"eval-{split}" if hand_reach == "none" else f"eval-{split}-{hand_reach}")
    path = out / "metrics.json"
    if not path.is_file():
        if not (run / "best.pt").is_file():
            return None
        from bpg.models.evaluate import evaluate

        evaluate(str(run / "best.pt"), split=split, data=data, out=str(out), threads=1,
                 progress=False, unseen_split=unseen_split, hand_reach=hand_reach)
    rep = json.loads(path.read_text())
    if rep.get("hand_reach", "none") != hand_reach:
        raise ValueError(f"{path} was evaluated with hand reach {rep.get('hand_reach', 'none')}"
                         f", not {hand_reach}: remove it to evaluate again")
    return rep


def collect(runs_dir: Path, split: str, data: str, unseen_split: str,
            variants: list[str] | None = None,
            hand_reach: str = "none") -> dict[str, list[dict]]:
    by_variant: dict[str, list[dict]] = {}
    for run in sorted(p for p in runs_dir.iterdir() if p.is_dir()):
        m = _SEED.match(run.name)
        if not m or not (run / "summary.json").is_file():
            continue  # not a finished sweep run
        if variants is not None and m["variant"] not in variants:
            continue
        rep = run_metrics(run, split, data, unseen_split, hand_reach)
        if rep is None:
            continue
        summary = json.loads((run / "summary.json").read_text())
        row = {"seed": int(m["seed"]), "run": str(run),
               "samples_seen": summary.get("samples_seen"),
               "params": (rep.get("training") or {}).get("parameters")}
        for g in GROUPS:
            agg = (rep.get("groups", {}).get(g) or {}).get("sequence_mean")
            if agg:
                row[g] = {short: agg.get(short) for short, _ in METRICS}
        by_variant.setdefault(m["variant"], []).append(row)
    return by_variant


def summarise(by_variant: dict[str, list[dict]]) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for variant, rows in by_variant.items():
        entry: dict = {"seeds": sorted(r["seed"] for r in rows), "runs": rows}
        for g in GROUPS:
            for short, _ in METRICS:
                vals = [r[g][short] for r in rows if g in r and r[g].get(short) is not None]
                if vals:
                    entry.setdefault(g, {})[short] = {
                        "mean": float(np.mean(vals)),
                        "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None,
                        "n": len(vals)}
        out[variant] = entry
    return out


def ratios(summary: dict[str, dict], model: str, baseline: str) -> dict[str, dict]:
    """Ratio of the seed means, model / baseline, per group and metric."""
    out: dict[str, dict] = {}
    for g in GROUPS:
        a, b = summary.get(model, {}).get(g), summary.get(baseline, {}).get(g)
        if a and b:
            out[g] = {short: a[short]["mean"] / b[short]["mean"] for short, _ in METRICS
                      if short in a and short in b and b[short]["mean"]}
    return out


def _pm(cell: dict | None) -> str:
    if not cell:
        return "–"
    std = cell["std"]
    return f"{cell['mean']:.2f} ± {std:.2f}" if std is not None else f"{cell['mean']:.2f}"


def markdown(summary: dict[str, dict], meta: dict) -> str:
    groups = [g for g in GROUPS if any(g in e for e in summary.values())]
    head = ["variant", "seeds"] + [f"{g} {name}" for g in groups
                                   for _, name in METRICS]
    title = meta.get("title") or f"Variant sweep on `{meta['split']}` (selection only)"
    lines = [f"# {title}", "",
             f"- command: `{meta['command']}`", f"- runs: `{meta['runs_dir']}`",
             f"- date (UTC): {meta['date']}; machine: {meta['machine']}"]
    if "hand_reach" in meta:  # (tables from before the option are network-only)
        lines.append(f"- hand reach: {meta['hand_reach']} (`none`: the network's arms)")
    lines += ["",
             "Per-sequence means; each cell mean ± sample std over the seeds (MPJPE and "
             "lower-body PE in cm, MPJRE in degrees). Sorted by the mean of the dataset-1 and "
             "dataset-2 MPJPE (the selection criterion of docs/decisions.md).", ""]

    def key(item):
        e = item[1]
        vals = [e[g]["mpjpe"]["mean"] for g in ("dataset-1", "dataset-2")
                if g in e and "mpjpe" in e[g]]
        return float(np.mean(vals)) if vals else float("inf")

    lines += table(head, [[variant, len(e["seeds"]),
                           *(_pm((e.get(g) or {}).get(short)) for g in groups
                             for short, _ in METRICS)]
                          for variant, e in sorted(summary.items(), key=key)])
    for model, baseline in meta.get("compare", []):
        r = ratios(summary, model, baseline)
        if not r:
            continue
        lines += ["", f"Ratio of seed means, `{model}` / `{baseline}`:", "", *table(
            ["group", *(name for _, name in METRICS)],
            [[g, *(f"{vals[short]:.2f}" if short in vals else "–" for short, _ in METRICS)]
             for g, vals in r.items()])]
    return "\n".join(lines) + "\n"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs_dir")
    p.add_argument("--split", default="val_v2")
    p.add_argument("--unseen-split", default="none")
    p.add_argument("--data", default="cache")
    p.add_argument("--variants", default=None, type=comma_list(),
                   help="comma-separated variants to report (default: every finished one)")
    p.add_argument("--compare", action="append", default=[], metavar="MODEL=BASELINE",
                   help="add the ratio table MODEL / BASELINE (repeatable)")
    p.add_argument("--title", default=None, help="the report's first line")
    p.add_argument("--hand-reach", choices=("none", *REACH_MODES), default="none",
                   help="evaluate the network's arms (none, the default, as the tables before "
                        "the option) or the arms reaching the sensed hands (a reach mode)")
    add_options(p, out={"help": "results stem (default: bench/results/sweep_100k)"})


def run(args: argparse.Namespace) -> int:
    runs = Path(args.runs_dir).expanduser()
    if not runs.is_dir():
        print(f"sweep_report: {runs} is not a directory", file=sys.stderr)
        return 2
    compare = [tuple(c.split("=", 1)) for c in args.compare if "=" in c]
    summary = summarise(collect(runs, args.split, args.data, args.unseen_split, args.variants,
                                args.hand_reach))
    cpu = env.cpu_info()
    meta = {"command": args.command_line, "runs_dir": str(runs), "split": args.split,
            "hand_reach": args.hand_reach,
            "compare": compare, "title": args.title, "date": env.utc_now(),
            "machine": f"{cpu['model']} ({cpu['logical_cores']} cores)"}
    text = markdown(summary, meta)
    write_report(out_path(args.out, "sweep_100k"), text, {"meta": meta, "variants": summary})
    print(text)
    return 0
