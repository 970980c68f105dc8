"""The measurements behind the body fit of :mod:`bpg.runtime.body`: how its
``STANDING_HEAD_RATIO`` is measured (``ratio``) and the feet-to-floor error of simulated users
(``floor``). A tool for the developers, kept out of the embed core because it reads motion
files and runs ``bpg run``'s input loader."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..body import HEAD_JOINT, BodyFitError, head_height_for, head_to_feet, standing_head_height


def standing_ratio(paths: list[Path]) -> float:
    """Median over motion files of (median head-joint height above y = 0) / head_to_feet:
    how :data:`STANDING_HEAD_RATIO` is measured."""
    from ..io.motion import Motion

    vals = []
    for p in paths:
        m = Motion.load(p)
        _, pos = m.global_pose()
        vals.append(float(np.median(pos[:, HEAD_JOINT, 1])) / head_to_feet(m.offsets))
    if not vals:
        raise BodyFitError("no motion files")
    return float(np.median(vals))


def simulated_user(motion, height_m: float):
    """``motion`` (a :class:`~bpg.runtime.io.motion.Motion` whose floor is y = 0) as a user
    ``height_m`` tall: skeleton and root path scaled by the same factor, so its standing head
    joint sits at :func:`head_height_for` and its floor stays at y = 0."""
    from ..io.motion import Motion

    s = head_height_for(height_m) / standing_head_height(motion.offsets)
    return Motion(motion.local_quat, motion.root_trans * s, motion.offsets * s, motion.fps,
                  name=f"{motion.name} at {height_m:g} m")


def held_frame(motion, seconds: float = 3.0):
    """'Standing' generated from a walk: its double-support frame (both feet lowest) held
    still for ``seconds`` (the body-fit test's held-still case)."""
    from ..io.motion import Motion

    _, p = motion.global_pose()
    i = int(np.argmin(p[:, FEET, 1].max(1)))
    n = int(seconds * motion.fps)
    return Motion(np.repeat(motion.local_quat[i:i + 1], n, 0),
                  np.repeat(motion.root_trans[i:i + 1], n, 0), motion.offsets, motion.fps)


#: SMPL left/right foot (the toe bases): the floor measure's joints
FEET = [10, 11]


def floor_error(est, user) -> np.ndarray:
    """Per frame: lowest predicted foot joint (SMPL 10, 11, the toe bases) minus the user's
    own, metres, for ``est`` (a PoseEstimator) fed the user's head and wrist joints."""
    from .run_cli import devices_from_motion

    dev = devices_from_motion(user)
    res = est.estimate_sequence(dev["timestamps"], dev["head"], dev["left"], dev["right"])
    _, gt = user.global_pose()
    return res.joints[:, FEET, 1].min(1) - gt[:, FEET, 1].min(1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bpg.runtime.tools.body_measure",
                                 description="the measurements behind the body fit")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("ratio", help="median standing head height / rest head-to-feet")
    r.add_argument("folder", type=Path, help="a folder of bpg-motion .npz (prepared cache)")
    r.add_argument("--pattern", action="append",
                   help="glob(s) of the standing clips (default: *_bye_*, *_byebye_*, *_guide_*)")
    f = sub.add_parser("floor", help="feet-to-floor error of simulated users with fit_body")
    f.add_argument("inputs", nargs="+", type=Path, help="full-body .bvh/.bvh.gz/.npz motions")
    f.add_argument("--heights", type=float, nargs="+", default=[1.5, 1.7, 1.9])
    f.add_argument("--model", type=Path, default=None, help="default: the shipped model")
    f.add_argument("--no-fit", action="store_true", help="keep the model's skeleton")
    f.add_argument("--hold-still", type=float, default=None, metavar="SECONDS",
                   help="instead of each motion: its double-support frame held still this "
                        "long (the body-fit test's held-still case)")
    args = ap.parse_args(argv)
    if args.cmd == "ratio":
        pats = args.pattern or ["*_bye_*.npz", "*_byebye_*.npz", "*_guide_*.npz"]
        paths = sorted({p for pat in pats for p in args.folder.glob(pat)})
        print(f"{len(paths)} clips: STANDING_HEAD_RATIO = {standing_ratio(paths):.4f}")
        return 0
    from ..estimator import PoseEstimator
    from .run_cli import load_input

    est = PoseEstimator(args.model)
    print("| clip | height [m] | mean [cm] | mean abs [cm] | p95 abs [cm] |")
    print("|---|---:|---:|---:|---:|")
    per_h: dict[float, list[float]] = {h: [] for h in args.heights}
    for path in args.inputs:
        _, motion = load_input(path)
        if motion is None:
            raise SystemExit(f"{path}: not a full-body motion")
        if args.hold_still is not None:
            motion = held_frame(motion, args.hold_still)
        for h in args.heights:
            if args.no_fit:
                est.set_rest_offsets(est.metadata.rest_offsets)
            else:
                est.fit_body(h)
            d = 100 * floor_error(est, simulated_user(motion, h))
            per_h[h].append(float(np.abs(d).mean()))
            print(f"| {path.name} | {h:.2f} | {d.mean():+.2f} | {np.abs(d).mean():.2f} | "
                  f"{np.percentile(np.abs(d), 95):.2f} |")
    for h, v in per_h.items():
        print(f"height {h:.2f} m: mean abs over {len(v)} clips {np.mean(v):.2f} cm, "
              f"median clip {np.median(v):.2f} cm, worst clip {max(v):.2f} cm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
