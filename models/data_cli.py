"""``bpg data``: convert datasets into the motion cache, check the retarget, write the split.

Subcommands::

    bpg data prepare --source bandai --root ../shared/data/bandai-namco-motion --out cache
    bpg data prepare --source bvh --root ../shared/data/cmu-acrnn --out cache [--rig auto]
    bpg data prepare --source amass --root AMASS --body-models DIR --datasets CMU,BMLrub,HDM05
    bpg data check-retarget [--root DIR] [--rig auto|NAME|FILE] [--tol-mm 1]
    bpg data split [--root DIR] [--out models/data_split]   (version 1 and 2 lists)
    bpg data split --source bvh --root ../shared/data/cmu-acrnn --dataset cmu

The Bandai cache is ``OUT/bandai/<dataset-N>/<stem>.npz`` (``Motion.save``) plus
``OUT/bandai/summary.json``; any other BVH folder (``--source bvh``, any rig of
:mod:`bpg.runtime.io.retarget`) goes to ``OUT/<dataset>/<sub folder>_<stem>.npz`` plus
``OUT/<dataset>/summary.json``. See docs/data.md and docs/own-mocap.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from bpg.runtime.io.atomic import atomic_write_text
from bpg.runtime.io.bandai import RetargetError, retarget, retarget_error, source_name
from bpg.runtime.io.bvh import BVHError, read_bvh
from bpg.runtime.io.motion import MotionFormatError
from bpg.runtime.io.retarget import (
    UNITS,
    describe,
    resample_motion,
    retarget_bvh,
    tpose_check,
    trim_bind_pose,
)
from bpg.runtime.io.retarget import (
    retarget_error as rig_retarget_error,
)
from bpg.runtime.metadata import CMU_ACKNOWLEDGEMENT

from . import splits

DEFAULT_BANDAI_ROOT = "../shared/data/bandai-namco-motion"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    p = sub.add_parser("prepare", help="convert a dataset into the motion cache")
    p.add_argument("--source", choices=("bandai", "bvh", "amass"), required=True,
                   help="bandai; bvh = any BVH folder of a mapped rig (docs/own-mocap.md); amass")
    p.add_argument("--root", default=None, help=f"dataset folder (bandai: {DEFAULT_BANDAI_ROOT})")
    p.add_argument("--out", default="cache", help="cache folder (default: cache)")
    p.add_argument("--force", action="store_true", help="redo files already converted")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    _bvh_options(p)
    p.add_argument("--dataset", default=None,
                   help="bvh: cache sub folder and split prefix (default: the --root folder's "
                        "name up to its first '-', e.g. cmu-acrnn -> cmu)")
    p.add_argument("--licence", default=None,
                   help="bvh: licence/attribution stored in every file (default for a 'cmu' "
                        "dataset: the CMU acknowledgement)")
    p.add_argument("--body-models", default=None, help="amass: SMPL-H body model folder")
    p.add_argument("--datasets", default="CMU,BMLrub,HDM05", help="amass: comma-separated")
    p.add_argument("--fps", type=float, default=None,
                   help="output frame rate (bvh: default 30, the model's; amass: default 60)")
    p.add_argument("--betas", choices=("zero", "subject"), default="zero",
                   help="amass: skeleton from zero shape or each subject's betas")
    c = sub.add_parser("check-retarget",
                       help="retarget every BVH file: FK error and T-pose device check per file")
    c.add_argument("--root", default=DEFAULT_BANDAI_ROOT)
    _bvh_options(c)
    c.add_argument("--tol-mm", type=float, default=1.0, help="fail above this (default 1 mm)")
    c.add_argument("--tol-deg", type=float, default=0.01,
                   help="fail if a T-pose device rotation is further from identity (default 0.01)")
    c.add_argument("--summary-only", action="store_true", help="no per-file lines")
    c.add_argument("--workers", type=int, default=2)
    s = sub.add_parser("split", help="write the train/val/test lists of the present sequences")
    s.add_argument("--source", choices=("bandai", "bvh"), default="bandai",
                   help="bandai (hash of the name) or bvh (by take, per sub folder)")
    s.add_argument("--root", default=DEFAULT_BANDAI_ROOT, help="data folder")
    s.add_argument("--dataset", default=None, help="bvh: list prefix (default as for prepare)")
    s.add_argument("--out", default=str(splits.SPLIT_DIR), help="folder for the *_train.txt ...")
    s.add_argument("--seed", type=int, default=splits.SEED)


def _bvh_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", default="auto",
                   help="BVH rig: auto (detect by joint names), a built-in name or a rig map "
                        ".json (docs/own-mocap.md)")
    p.add_argument("--units", default=None, choices=sorted(UNITS),
                   help="BVH length unit (default: the rig map's, else detected)")


def dataset_name(root: Path) -> str:
    """Default dataset tag of a BVH folder: its name up to the first '-' (cmu-acrnn -> cmu)."""
    name = Path(root).resolve().name.split("-")[0].strip().lower()
    return name or "bvh"


def find_bvh(root: Path) -> list[Path]:
    """Every ``*.bvh`` / ``*.bvh.gz`` under root, recursively, sorted (root itself if a file)."""
    if root.is_file():
        return [root]
    files = {p for pat in ("*.bvh", "*.bvh.gz") for p in root.rglob(pat) if p.is_file()}
    return sorted(files)


def cache_path(out: Path, src: Path) -> Path:
    dataset, stem = source_name(src)
    return out / "bandai" / dataset / f"{stem}.npz"


def _convert(src: str, dst: str) -> dict:
    """Worker: one BVH -> one .npz. Never raises; returns a record for the summary."""
    rec: dict = {"file": src, "out": dst}
    try:
        bvh = read_bvh(src)
        dataset, stem = source_name(src)
        motion = retarget(bvh, name=stem, source=f"bandai-namco/{dataset}/{Path(src).name}")
        err, joint, frame = retarget_error(bvh, motion)
        motion.save(dst)
        rec.update(status="ok", frames=motion.num_frames, fps=motion.fps,
                   retarget_err_m=err, retarget_joint=joint)
    except (BVHError, RetargetError, MotionFormatError) as e:
        rec.update(status="bad", error=str(e))
    except Exception as e:  # a batch job reports and goes on; the record names the file
        rec.update(status="bad", error=f"{src}: unexpected {type(e).__name__}: {e}")
    return rec


def _check(src: str, rig: str = "auto", units: str | None = None) -> dict:
    """Worker: retarget one file; FK error, T-pose device rotations, how it was read."""
    rec: dict = {"file": src}
    try:
        bvh = read_bvh(src)
        motion, info = retarget_bvh(bvh, rig, units=units)
        err, joint, frame = rig_retarget_error(bvh, motion, info)
        tp = tpose_check(bvh, info)
        rec.update(status="ok", frames=bvh.num_frames, err=err, joint=joint, frame=frame,
                   rig=info.rig, how=describe(info), tpose_deg=tp.device_deg,
                   zero_pose_deg=tp.zero_pose_deg,
                   tpose_bone_deg=tp.worst_bone_deg, tpose_bone=tp.worst_bone)
    except (BVHError, RetargetError, MotionFormatError) as e:
        rec.update(status="bad", error=str(e))
    return rec


def _run_pool(fn, jobs: list[tuple], workers: int, desc: str) -> Iterator[dict]:
    """Apply fn to each job tuple, in worker processes if workers > 1, with a progress bar."""
    try:
        from tqdm import tqdm
    except ModuleNotFoundError:  # progress bar is a nicety, not a requirement
        def tqdm(it: Iterable, **_: object) -> Iterable:
            return it
    if workers <= 1 or len(jobs) < 4:
        yield from tqdm((fn(*j) for j in jobs), total=len(jobs), desc=desc, unit="file")
        return
    with ProcessPoolExecutor(max_workers=workers) as ex:
        chunks = max(1, min(16, len(jobs) // (workers * 8)))
        it = ex.map(fn, *zip(*jobs, strict=True), chunksize=chunks)
        yield from tqdm(it, total=len(jobs), desc=desc, unit="file")


def _cached_frames(path: Path) -> tuple[int, float]:
    with np.load(path, allow_pickle=False) as z:
        return int(z["root_trans"].shape[0]), float(z["fps"])


def prepare_bandai(root: Path, out: Path, force: bool = False, workers: int = 2) -> dict:
    """Convert every Bandai BVH under root into the cache; return (and write) the summary."""
    t0 = time.time()
    files = find_bvh(root)
    if not files:
        raise FileNotFoundError(f"{root}: no *.bvh or *.bvh.gz files found")
    summary_path = out / "bandai" / "summary.json"
    previous: dict[str, dict] = {}
    if summary_path.is_file():
        try:
            previous = json.loads(summary_path.read_text())["files"]
        except (ValueError, KeyError, TypeError):
            previous = {}
    jobs, records = [], []
    claimed: dict[Path, Path] = {}
    for src in files:
        dst = cache_path(out, src)
        key = str(dst.relative_to(out))
        if dst in claimed:  # x.bvh and x.bvh.gz side by side: one sequence, convert once
            records.append({"file": str(src), "status": "bad",
                            "error": f"{src}: same sequence as {claimed[dst]}, not converted"})
            continue
        claimed[dst] = src
        if not force and dst.is_file() and dst.stat().st_mtime >= src.stat().st_mtime:
            rec = dict(previous.get(key, {}))
            if rec.get("status") != "ok":
                try:
                    frames, fps = _cached_frames(dst)
                except (OSError, ValueError, KeyError):
                    jobs.append((str(src), str(dst)))
                    continue
                rec = {"file": str(src), "status": "ok", "frames": frames, "fps": fps}
            rec["reused"] = True
            records.append(rec)
        else:
            jobs.append((str(src), str(dst)))
    records += list(_run_pool(_convert, jobs, workers, "bandai"))
    ok = [r for r in records if r["status"] == "ok"]
    bad = [r for r in records if r["status"] == "bad"]
    for r in bad:
        print(f"skipped: {r['error']}", file=sys.stderr)
    errs = [r for r in ok if r.get("retarget_err_m") is not None]
    worst = max(errs, key=lambda r: r["retarget_err_m"]) if errs else None
    frames = sum(int(r["frames"]) for r in ok)
    seconds = sum(int(r["frames"]) / float(r["fps"]) for r in ok)
    per_dataset: dict[str, int] = {}
    for r in ok:
        d = source_name(r["file"])[0]
        per_dataset[d] = per_dataset.get(d, 0) + 1
    summary = {
        "source": "bandai",
        "root": str(root),
        "sequences": len(ok),
        "per_dataset": dict(sorted(per_dataset.items())),
        "frames": frames,
        "hours": round(seconds / 3600.0, 4),
        "converted_this_run": len(jobs) - len(bad),
        "reused": sum(1 for r in ok if r.get("reused")),
        "skipped": len(bad),
        "skipped_files": [r["error"] for r in bad],
        "worst_retarget_err_mm": None if worst is None else worst["retarget_err_m"] * 1e3,
        "worst_retarget_file": None if worst is None else worst["file"],
        "worst_retarget_joint": None if worst is None else worst.get("retarget_joint"),
        "wall_s": round(time.time() - t0, 2),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
        "files": {
            str(Path(r["out"]).relative_to(out)) if "out" in r else
            str(cache_path(out, Path(r["file"])).relative_to(out)): {
                k: v for k, v in r.items() if k not in ("out", "reused")
            }
            for r in ok
        },
    }
    atomic_write_text(summary_path, json.dumps(summary, indent=1) + "\n")
    return summary


def _print_summary(s: dict) -> None:
    worst = s["worst_retarget_err_mm"]
    print(
        f"bandai: {s['sequences']} sequences {s['per_dataset']}, {s['frames']} frames, "
        f"{s['hours']:.2f} h; converted {s['converted_this_run']}, reused {s['reused']}, "
        f"skipped {s['skipped']}; worst retarget error "
        + ("n/a" if worst is None else
           f"{worst:.2e} mm ({s['worst_retarget_joint']}, {s['worst_retarget_file']})")
        + f"; {s['wall_s']:.1f} s"
    )


def run_check_retarget(root: Path, tol_mm: float, workers: int, rig: str = "auto",
                       units: str | None = None, tol_deg: float = 0.01,
                       per_file: bool = True) -> int:
    t0 = time.time()
    files = find_bvh(root)
    if not files:
        print(f"{root}: no *.bvh or *.bvh.gz files found", file=sys.stderr)
        return 2
    recs = list(_run_pool(_check, [(str(f), rig, units) for f in files], workers, "check"))
    ok = [r for r in recs if r["status"] == "ok"]
    bad = [r for r in recs if r["status"] == "bad"]
    for r in bad:
        print(f"unreadable: {r['error']}", file=sys.stderr)
    if per_file:
        for r in ok:
            dev = ", ".join(f"{k} {v:.1e}" for k, v in r["tpose_deg"].items())
            zero = ", ".join(f"{k} {v:.1f}" for k, v in r["zero_pose_deg"].items())
            print(f"{r['file']}: FK error {r['err'] * 1e3:.2e} mm ({r['joint']} frame "
                  f"{r['frame']}); T-pose device rotations [deg] {dev}; worst T-pose bone "
                  f"{r['tpose_bone_deg']:.1e} deg; zero pose -> T-pose swing [deg] {zero}; "
                  f"{r['how']}")
    if not ok:
        print("no file could be retargeted", file=sys.stderr)
        return 1
    w = max(ok, key=lambda r: r["err"])
    dev_worst = max(ok, key=lambda r: max(r["tpose_deg"].values()))
    dmax = max(dev_worst["tpose_deg"].values())
    frames = sum(r["frames"] for r in ok)
    rigs = sorted({r["rig"] for r in ok})
    print(
        f"checked {len(ok)} files ({frames} frames, {len(bad)} unreadable; rig "
        f"{', '.join(rigs)}) in {time.time() - t0:.1f} s; worst joint position error "
        f"{w['err'] * 1e3:.3e} mm at {w['joint']} frame {w['frame']} of {w['file']}; "
        f"worst T-pose device rotation {dmax:.1e} deg ({dev_worst['file']})"
    )
    return 0 if w["err"] * 1e3 <= tol_mm and dmax <= tol_deg and not bad else 1


def run_split(root: Path, out: Path, seed: int) -> int:
    files = find_bvh(root)
    if not files:
        print(f"{root}: no *.bvh or *.bvh.gz files found", file=sys.stderr)
        return 2
    names = [source_name(f)[1] for f in files]
    for version in (1, 2):
        parts = splits.assign(names, seed, version=version)
        for name, stems in parts.items():
            atomic_write_text(out / f"bandai_{name}.txt", "".join(s + "\n" for s in stems))
        total = sum(len(v) for v in parts.values())
        print(f"split v{version} (seed {seed}): " + ", ".join(
            f"{k} {len(v)} ({100.0 * len(v) / total:.1f} %)" for k, v in parts.items()
        ) + f" -> {out}")
    return 0


def run_split_bvh(root: Path, dataset: str, out: Path, seed: int) -> int:
    """``<dataset>_{train,val,test}.txt`` of a BVH folder, by take (splits.assign_by_take)."""
    files = find_bvh(root)
    if not files:
        print(f"{root}: no *.bvh or *.bvh.gz files found", file=sys.stderr)
        return 2
    parts = splits.assign_by_take([bvh_sequence(root, f) for f in files], dataset, seed)
    for name, seqs in parts.items():
        head = (f"# {dataset} {name}: by take, per sub folder, seed {seed} "
                f"(bpg data split --source bvh --dataset {dataset})\n")
        atomic_write_text(out / f"{dataset}_{name}.txt", head + "".join(q + "\n" for q in seqs))
    total = sum(len(v) for v in parts.values())
    print(f"{dataset} split by take (seed {seed}): " + ", ".join(
        f"{k} {len(v)} ({100.0 * len(v) / total:.1f} %)" for k, v in parts.items()
    ) + f" -> {out}")
    return 0


# ------------------------------------------------------------------ any BVH folder (--source bvh)

def bvh_sequence(root: Path, src: Path) -> tuple[str, str, str]:
    """(sub folder, file stem, sequence name) of a file under root: ``salsa/01.bvh.gz`` ->
    ("salsa", "01", "salsa_01"); deeper sub folders are joined with '_'; a file directly
    under root is just its stem. The cache file is ``OUT/<dataset>/<sequence name>.npz``."""
    rel = Path(src).resolve().relative_to(Path(root).resolve())
    stem = splits.sequence_name(rel.name)
    group = "_".join(rel.parent.parts)
    return group, stem, (f"{group}_{stem}" if group else stem)


def _convert_bvh(src: str, dst: str, rig: str, units: str | None, fps: float, name: str,
                 source: str, licence: str) -> dict:
    """Worker: one BVH of any mapped rig -> one .npz at ``fps``. Never raises."""
    rec: dict = {"file": src, "out": dst}
    try:
        bvh = read_bvh(src)
        motion, info = retarget_bvh(bvh, rig, units=units, name=name, source=source,
                                    licence=licence)
        err, joint, _ = rig_retarget_error(bvh, motion, info)
        trimmed, n_trim = trim_bind_pose(motion, info)
        out = resample_motion(trimmed, fps)
        out.save(dst)
        rec.update(status="ok", frames=out.num_frames, fps=out.fps, source_fps=info.fps,
                   trimmed_leading_frames=n_trim,
                   source_frames=bvh.num_frames, rig=info.rig, units=info.units,
                   body_size_m=round(info.size_m, 4), retarget_err_m=err,
                   retarget_joint=joint, moving_unmapped=info.moving_unmapped,
                   dropped=info.dropped)
    except (BVHError, RetargetError, MotionFormatError) as e:
        rec.update(status="bad", error=str(e))
    except Exception as e:  # a batch job reports and goes on; the record names the file
        rec.update(status="bad", error=f"{src}: unexpected {type(e).__name__}: {e}")
    return rec


def prepare_bvh(root: Path, out: Path, dataset: str, rig: str = "auto",
                units: str | None = None, fps: float = 30.0, licence: str = "",
                force: bool = False, workers: int = 2) -> dict:
    """Convert every BVH under root (any mapped rig) into ``OUT/<dataset>/``; the summary."""
    t0 = time.time()
    files = find_bvh(root)
    if not files:
        raise FileNotFoundError(f"{root}: no *.bvh or *.bvh.gz files found")
    base = out / dataset
    summary_path = base / "summary.json"
    settings = {"rig": rig, "units": units, "fps": fps, "licence": licence}
    previous: dict[str, dict] = {}
    if summary_path.is_file():
        try:
            old = json.loads(summary_path.read_text())
            if old.get("settings") == settings:
                previous = old["files"]
        except (ValueError, KeyError, TypeError):
            previous = {}
    jobs, records, claimed = [], [], {}
    for src in files:
        _, _, seq = bvh_sequence(root, src)
        dst = base / f"{seq}.npz"
        key = str(dst.relative_to(out))
        if dst in claimed:
            records.append({"file": str(src), "status": "bad",
                            "error": f"{src}: same sequence as {claimed[dst]}, not converted"})
            continue
        claimed[dst] = src
        rec = previous.get(key, {})
        if (not force and rec.get("status") == "ok" and dst.is_file()
                and dst.stat().st_mtime >= src.stat().st_mtime):
            records.append({**rec, "reused": True})
            continue
        rel = Path(src).resolve().relative_to(Path(root).resolve())
        jobs.append((str(src), str(dst), rig, units, fps, seq, f"{dataset}/{rel.as_posix()}",
                     licence))
    records += list(_run_pool(_convert_bvh, jobs, workers, dataset))
    ok = [r for r in records if r["status"] == "ok"]
    bad = [r for r in records if r["status"] == "bad"]
    for r in bad:
        print(f"skipped: {r['error']}", file=sys.stderr)
    worst = max(ok, key=lambda r: r["retarget_err_m"]) if ok else None
    per_group: dict[str, int] = {}
    for r in ok:
        g = bvh_sequence(root, Path(r["file"]))[0] or "."
        per_group[g] = per_group.get(g, 0) + 1
    summary = {
        "source": "bvh",
        "dataset": dataset,
        "root": str(root),
        "settings": settings,
        "rigs": sorted({r["rig"] for r in ok}),
        "sequences": len(ok),
        "per_folder": dict(sorted(per_group.items())),
        "frames": sum(int(r["frames"]) for r in ok),
        "source_frames": sum(int(r["source_frames"]) for r in ok),
        "hours": round(sum(int(r["frames"]) / float(r["fps"]) for r in ok) / 3600.0, 4),
        "converted_this_run": len(jobs) - sum(1 for r in bad if "same sequence" not in r["error"]),
        "reused": sum(1 for r in ok if r.get("reused")),
        "skipped": len(bad),
        "skipped_files": [r["error"] for r in bad],
        "worst_retarget_err_mm": None if worst is None else worst["retarget_err_m"] * 1e3,
        "worst_retarget_file": None if worst is None else worst["file"],
        "worst_retarget_joint": None if worst is None else worst["retarget_joint"],
        "licence": licence,
        "wall_s": round(time.time() - t0, 2),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
        "files": {str(Path(r["out"]).relative_to(out)): {k: v for k, v in r.items()
                                                         if k != "reused"} for r in ok},
    }
    atomic_write_text(summary_path, json.dumps(summary, indent=1) + "\n")
    return summary


def run(args: argparse.Namespace) -> int:
    if args.action == "check-retarget":
        return run_check_retarget(Path(args.root), args.tol_mm, args.workers, rig=args.rig,
                                  units=args.units, tol_deg=args.tol_deg,
                                  per_file=not args.summary_only)
    if args.action == "split":
        if args.source == "bvh":
            root = Path(args.root)
            return run_split_bvh(root, args.dataset or dataset_name(root), Path(args.out),
                                 args.seed)
        return run_split(Path(args.root), Path(args.out), args.seed)
    out = Path(args.out)
    if args.source == "bvh":
        if not args.root or not Path(args.root).is_dir():
            print(f"bpg data prepare --source bvh: --root {args.root}: no such folder",
                  file=sys.stderr)
            return 2
        root = Path(args.root)
        dataset = args.dataset or dataset_name(root)
        licence = args.licence
        if licence is None:
            if dataset.startswith("cmu"):
                licence = CMU_ACKNOWLEDGEMENT
            else:
                licence = "unknown (pass --licence)"
                print("bpg data prepare: no --licence given; the files say "
                      f"{licence!r}", file=sys.stderr)
        try:
            summary = prepare_bvh(root, out, dataset, rig=args.rig, units=args.units,
                                  fps=args.fps or 30.0, licence=licence, force=args.force,
                                  workers=args.workers)
        except FileNotFoundError as e:
            print(f"bpg data prepare: {e}", file=sys.stderr)
            return 2
        worst = summary["worst_retarget_err_mm"]
        print(f"{dataset}: {summary['sequences']} sequences {summary['per_folder']}, rig "
              f"{', '.join(summary['rigs'])}, {summary['source_frames']} source frames -> "
              f"{summary['frames']} frames at {args.fps or 30.0:g} fps, {summary['hours']:.3f} h; "
              f"converted {summary['converted_this_run']}, reused {summary['reused']}, "
              f"skipped {summary['skipped']}; worst retarget error "
              + ("n/a" if worst is None else f"{worst:.2e} mm ({summary['worst_retarget_joint']}"
                 f", {summary['worst_retarget_file']})") + f"; {summary['wall_s']:.1f} s")
        print(f"summary: {out / dataset / 'summary.json'}")
        return 0
    if args.source == "bandai":
        root = Path(args.root or DEFAULT_BANDAI_ROOT)
        if not root.is_dir():
            print(f"bpg data prepare: {root}: no such folder", file=sys.stderr)
            return 2
        try:
            summary = prepare_bandai(root, out, force=args.force, workers=args.workers)
        except FileNotFoundError as e:
            print(f"bpg data prepare: {e}", file=sys.stderr)
            return 2
        _print_summary(summary)
        print(f"summary: {out / 'bandai' / 'summary.json'}")
        return 0
    # amass
    if not args.root or not args.body_models:
        print("bpg data prepare --source amass needs --root and --body-models", file=sys.stderr)
        return 2
    from bpg.models.amass import prepare_amass  # another module; imported only when used

    datasets = [d.strip() for d in args.datasets.split(",") if d.strip()]
    try:
        summary = prepare_amass(
            Path(args.root), Path(args.body_models), datasets, out,
            fps=args.fps or 60.0, use_subject_betas=(args.betas == "subject"),
        )
    except (FileNotFoundError, ValueError) as e:  # BodyModelError is a FileNotFoundError
        print(f"bpg data prepare: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1, default=str))
    return 0

