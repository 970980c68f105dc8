"""``bpg bench tracking-loss``: error during and after a lost controller against no loss, and
frames to recover (docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import env
from .fixtures import TEST_SPLIT, real_test_sequences
from .model_under_test import resolve_model
from .reliability_report import reliability_markdown
from .report import add_options, out_path, write_run

DURATIONS = (0.1, 0.5, 1.0, 3.0)
SIDES = {"left": 1, "right": 2}
HORIZON_S = 3.0
AFTER_S = 1.0


def mpjpe_cm(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return 100.0 * np.linalg.norm(pred - gt, axis=-1).mean(axis=-1)


def frames_to_recover(err: np.ndarray, ref: np.ndarray, start: int, horizon: int) -> int | None:
    """First k >= 0 such that frames start+k .. start+horizon all satisfy the 10 % rule."""
    end = min(len(err), start + horizon)
    ok = err[start:end] <= 1.1 * ref[start:end] + 0.1
    if ok.all():
        return 0
    bad = np.nonzero(~ok)[0]
    k = int(bad[-1]) + 1
    return k if k < end - start else None


def run_sequence(est, seq, durations=DURATIONS) -> list[dict[str, Any]]:
    fps = seq.fps
    t = np.arange(seq.num_frames) / fps
    dev = seq.devices
    ref = est.estimate_sequence(t, dev[:, 0], dev[:, 1], dev[:, 2])
    err_ref = mpjpe_cm(ref.joints, seq.joints)
    s0 = est.window + int(round(fps))
    horizon = int(HORIZON_S * fps)
    rows = []
    for d in durations:
        n = max(1, int(round(d * fps)))
        if s0 + n + horizon > seq.num_frames:
            continue
        for side, s in SIDES.items():
            valid = np.ones((seq.num_frames, 3), bool)
            valid[s0:s0 + n, s] = False
            devs = [dev[:, k].copy() for k in range(3)]
            devs[s][s0:s0 + n] = np.nan
            res = est.estimate_sequence(t, *devs, valid=valid)
            err = mpjpe_cm(res.joints, seq.joints)
            after = slice(s0 + n, s0 + n + int(AFTER_S * fps))
            k = frames_to_recover(err, err_ref, s0 + n, horizon)
            rows.append({
                "sequence": seq.name, "side": side, "duration_s": d, "lost_frames": n,
                "fps": fps, "start_frame": s0,
                "mpjpe_during": float(err[s0:s0 + n].mean()),
                "ref_during": float(err_ref[s0:s0 + n].mean()),
                "mpjpe_after_1s": float(err[after].mean()),
                "ref_after_1s": float(err_ref[after].mean()),
                "frames_to_recover": k,
                "finite": bool(np.isfinite(res.joints).all()),
            })
    return rows


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for d in DURATIONS:
        for side in SIDES:
            sel = [r for r in rows if r["duration_s"] == d and r["side"] == side]
            if not sel:
                continue
            rec = [r["frames_to_recover"] for r in sel if r["frames_to_recover"] is not None]
            out.append({
                "duration_s": d, "side": side, "sequences": len(sel),
                **{k: float(np.mean([r[k] for r in sel])) for k in (
                    "mpjpe_during", "ref_during", "mpjpe_after_1s", "ref_after_1s")},
                "recover_frames_median": float(np.median(rec)) if rec else None,
                "recover_frames_max": int(max(rec)) if rec else None,
                "not_recovered": len(sel) - len(rec),
                "fps": sel[0]["fps"],
                "all_finite": all(r["finite"] for r in sel),
            })
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sequences", type=int, default=60, help="test sequences at most")
    parser.add_argument("--split", default=str(TEST_SPLIT), help="list of the test stems")
    add_options(parser, "model", "cache")


def run(args: argparse.Namespace) -> int:
    from bpg.runtime.estimator import PoseEstimator

    desc = env.describe_run(args.command_line)
    model, info = resolve_model(args.model)
    seqs = real_test_sequences(args.cache, limit=args.sequences,
                               min_frames=160, split=Path(args.split))
    if not seqs:
        print("tracking-loss: no test sequences (need cache/bandai and the test split)")
        return 2
    est = PoseEstimator(model)
    t0 = time.perf_counter()
    rows = [r for s in seqs for r in run_sequence(est, s)]
    rec = {**desc, **info, "sequences": [s.name for s in seqs],
           "duration_s": time.perf_counter() - t0, "rows": rows, "summary": aggregate(rows)}
    md, js = write_run(out_path(args.out), "reliability", rec, reliability_markdown,
                       "tracking_loss")
    print(f"wrote {md} and {js}")
    return 0
