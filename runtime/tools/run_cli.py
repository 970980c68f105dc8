"""``bpg run``: estimate full-body pose for a recording with the ONNX runtime.

Inputs (by content, not only by name):

- ``.bvh`` / ``.bvh.gz``: any rig with a rig map (Bandai Namco, CMU Daz / MotionBuilder /
  3dsMax, Mixamo-style, or ``--rig FILE.json``; retargeted by :mod:`.retarget`, the rig
  detected by its joint names) or an SMPL-22 BVH written by ``--bvh-out``;
- a bpg-motion ``.npz`` (:class:`bpg.runtime.io.motion.Motion`);
- an ``.npz`` of device poses: ``timestamps`` (T,), ``head``/``left``/``right`` (T, 7)
  [px, py, pz, qw, qx, qy, qz] or (T, 4, 4), optional ``valid`` (T, 3), optional
  ``convention`` ("bpg", "openxr", "unity"; default bpg).

For a full-body input the device poses are its head and wrist joints' world transforms
(sensor = joint, as in the training data) and the errors against it are printed.
Output ``--out pred.npz`` (atomic): ``joints`` (T, 22, 3), ``local_rot`` (T, 22, 4) w,x,y,z,
``root_trans`` (T, 3), ``joint_names``, ``fps``, ``timestamps``, ``flags`` (T,).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

from .. import default_model_path
from ..device_input import DEVICE_NAMES
from ..io.atomic import atomic_write_bytes
from ..io.motion import FORMAT, Motion, MotionFormatError, load_npz
from ..rotations import matrix_to_quat
from ..skeleton import JOINT_NAMES, SENSOR_JOINTS

DEFAULT_MODEL = default_model_path()
INPUT_SUFFIXES = (".bvh", ".bvh.gz", ".npz")
RENDER_SUFFIXES = (".gif", ".png")


class RunInputError(ValueError):
    """The --input file cannot be read as a recording."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", required=True, type=Path,
                        help=".bvh/.bvh.gz, bpg-motion .npz, or device-pose .npz")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL,
                        help=f"ONNX model (default: {DEFAULT_MODEL})")
    parser.add_argument("--out", required=True, type=Path, help="prediction .npz to write")
    parser.add_argument("--bvh-out", type=Path, help="also write the prediction as SMPL BVH")
    parser.add_argument("--render", type=Path,
                        help="animated GIF (or .png strip) of truth vs prediction")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--height", type=float, default=None, metavar="M",
                        help="fit the skeleton to a user this tall (standing height, metres); "
                             "replaces a full-body input's own skeleton")
    parser.add_argument("--arm-span", type=float, default=None, metavar="M",
                        help="with --height: fingertip-to-fingertip T-pose span, metres")
    parser.add_argument("--rig", default="auto",
                        help="BVH rig: auto (default), a built-in name (bandai, cmu-daz, "
                             "cmu-motionbuilder, cmu-3dsmax, mixamo) or a rig map .json "
                             "(docs/own-mocap.md)")
    from ..io.retarget import UNITS

    parser.add_argument("--units", default=None, choices=sorted(UNITS),
                        help="BVH length unit (default: detected from the bone lengths)")


def missing_extra(modules: tuple[str, ...], extra: str) -> str | None:
    """One line naming the pip install for the first of ``modules`` not installed, or None."""
    import importlib.util

    for name in modules:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            return (f"needs {name!r} from the {extra!r} extra: "
                    f"pip install 'bpg-edge[{extra}]'")
    return None


def check_arguments(args: argparse.Namespace) -> str | None:
    """Everything decidable before reading or writing anything; the problem, or None."""
    name = args.input.name.lower()
    if not name.endswith(INPUT_SUFFIXES):
        return (f"{args.input}: unknown input type; expected one of "
                f"{', '.join(INPUT_SUFFIXES)}")
    if args.out.suffix.lower() != ".npz":
        return f"--out {args.out}: the prediction is written as .npz; name it *.npz"
    if args.bvh_out is not None and args.bvh_out.suffix.lower() != ".bvh":
        return f"--bvh-out {args.bvh_out}: must end in .bvh"
    if args.render is not None:
        if args.render.suffix.lower() not in RENDER_SUFFIXES:
            return (f"--render {args.render}: writes .gif (animation) or .png (strip), "
                    f"not {args.render.suffix or 'no extension'!r}")
        problem = missing_extra(("matplotlib", "PIL"), "render")
        if problem:
            return f"--render {problem}"
    if args.arm_span is not None and args.height is None:
        return "--arm-span needs --height"
    if not (isinstance(args.threads, int) and 1 <= args.threads <= 256):
        return f"--threads must be in [1, 256], got {args.threads}"
    if getattr(args, "rig", "auto") != "auto":
        from ..io.retarget import RigError, get_rig

        try:
            get_rig(args.rig)
        except RigError as err:
            return f"--rig: {err}"
    return None


def load_motion_bvh(path: Path, rig: str = "auto", units: str | None = None,
                    notes: list[str] | None = None) -> Motion:
    """A BVH file as a Motion: SMPL-named (our writer) or any rig with a rig map
    (:mod:`.retarget`; ``rig`` = "auto", a built-in name or a map file). A line on how it
    was read (rig, units, fps) is appended to ``notes``."""
    from ..io.bvh import read_bvh, smpl_bvh_to_motion

    bvh = read_bvh(path)
    if rig == "auto" and all(n in bvh.names for n in JOINT_NAMES):
        return smpl_bvh_to_motion(bvh)
    from ..io.bandai import source_name
    from ..io.retarget import describe, detect_rig, get_rig, retarget_bvh, trim_bind_pose

    rig_map = detect_rig(bvh) if rig == "auto" else get_rig(rig)
    if rig_map.corrections == "bandai":  # the names load_bandai gives
        dataset, stem = source_name(path)
        name, source = stem, f"bandai-namco/{dataset}/{Path(path).name}"
    else:
        name, source = Path(path).name, str(path)
    motion, info = retarget_bvh(bvh, rig_map, units=units, name=name, source=source)
    motion, n_trim = trim_bind_pose(motion, info)
    if notes is not None:
        notes.append(f"{path}: {describe(info)}")
        if n_trim:
            notes.append(f"{path}: dropped {n_trim} leading frames (a bind pose and the "
                         "settling transient after it)")
    return motion


def devices_from_motion(motion: Motion) -> dict[str, np.ndarray]:
    """Head / wrist world transforms of a full-body motion as (T, 7) device poses."""
    g, p = motion.global_pose()
    out = {"timestamps": np.arange(motion.num_frames) / float(motion.fps)}
    for name, j in zip(DEVICE_NAMES, SENSOR_JOINTS, strict=True):
        out[name] = np.concatenate([p[:, j], matrix_to_quat(g[:, j])], -1)
    return out


def load_input(path: Path, rig: str = "auto", units: str | None = None,
               notes: list[str] | None = None) -> tuple[dict, Motion | None]:
    """(device poses dict, ground-truth Motion or None) of an input file."""
    if not path.is_file():
        raise RunInputError(f"{path}: no such input file")
    name = path.name.lower()
    if name.endswith(".bvh") or name.endswith(".bvh.gz"):
        motion = load_motion_bvh(path, rig, units, notes)
        return devices_from_motion(motion), motion
    if not name.endswith(".npz"):
        raise RunInputError(f"{path}: unknown input type; expected one of "
                            f"{', '.join(INPUT_SUFFIXES)}")
    z = load_npz(path, error=RunInputError)
    keys = set(z)
    if "format" in keys and str(z["format"]) == FORMAT:
        motion = Motion.from_arrays(z, path)
        return devices_from_motion(motion), motion
    need = {"timestamps", *DEVICE_NAMES}
    if not need <= keys:
        raise RunInputError(f"{path}: device-pose npz needs keys {sorted(need)}, "
                            f"has {sorted(keys)}")
    dev = {k: z[k] for k in need | ({"valid"} & keys)}
    if "convention" in keys:
        c = z["convention"]
        if c.shape != () or c.dtype.kind != "U":
            raise RunInputError(f"{path}: 'convention' must be a string")
        dev["convention"] = str(c)
    else:
        dev["convention"] = "bpg"
    return dev, None


def write_prediction(path: Path, *, joints: np.ndarray, local_rot: np.ndarray,
                     root_trans: np.ndarray, timestamps: np.ndarray, flags: np.ndarray,
                     fps: float) -> None:
    """Write the ``pred.npz`` of `bpg run` (and `bpg client`) atomically: one key set."""
    buf = io.BytesIO()
    np.savez_compressed(
        buf, joints=joints, local_rot=local_rot, root_trans=root_trans,
        joint_names=np.array(JOINT_NAMES), fps=np.array(fps), timestamps=timestamps,
        flags=flags)
    atomic_write_bytes(path, buf.getvalue())


def run(args: argparse.Namespace) -> int:
    from ..body import BodyFitError
    from ..estimator import InputError, ModelLoadError, PoseEstimator
    from ..io.bvh import BVHError
    from ..resample import TimestampError

    problem = check_arguments(args)
    if problem:
        print(f"bpg run: {problem}", file=sys.stderr)
        return 2
    if args.model == DEFAULT_MODEL and not DEFAULT_MODEL.is_file():
        print(f"bpg run: the shipped model {DEFAULT_MODEL} is not there; pass --model PATH "
              "(an ONNX file written by `bpg export`)", file=sys.stderr)
        return 2
    try:
        notes: list[str] = []
        dev, truth = load_input(args.input, getattr(args, "rig", "auto"),
                                getattr(args, "units", None), notes)
        for line in notes:
            print(line)
        # a full-body input brings its own skeleton: FK on it, as the evaluation does
        est = PoseEstimator(args.model, threads=args.threads,
                            convention=dev.get("convention", "bpg"),
                            rest_offsets=None if truth is None else truth.offsets)
        if args.height is not None:
            est.fit_body(args.height, args.arm_span)
        res = est.estimate_sequence(dev["timestamps"], dev["head"], dev["left"], dev["right"],
                                    dev.get("valid"))
    except (RunInputError, MotionFormatError, BVHError, ModelLoadError, InputError,
            TimestampError, BodyFitError, ValueError, OverflowError, RecursionError,
            MemoryError) as e:
        print(f"bpg run: {type(e).__name__ + ': ' if isinstance(e, ArithmeticError) else ''}"
              f"{str(e)[:500]}", file=sys.stderr)
        return 2
    dt = np.diff(res.timestamps)
    fps = float(truth.fps) if truth is not None else (
        float(1.0 / np.median(dt)) if len(dt) else float(est.fps))
    write_prediction(args.out, joints=res.joints, local_rot=res.local_quat,
                     root_trans=res.root_trans, timestamps=res.timestamps, flags=res.flags,
                     fps=fps)
    print(f"wrote {args.out}: {len(res)} frames at {fps:.3g} fps "
          f"(model {est.metadata.config!r}, {est.fps:g} fps, window {est.window})")
    if args.bvh_out is not None:
        from ..io.bvh import write_bvh

        pred = Motion(res.local_quat, res.root_trans, est.rest_offsets.astype(np.float32), fps,
                      source=str(args.input), name=f"pred_{args.input.name}")
        write_bvh(args.bvh_out, pred)
        print(f"wrote {args.bvh_out}")
    gt_joints = None
    if truth is not None:
        _, gt_joints = truth.global_pose()
        _print_metrics(res, truth, gt_joints, fps)
    if args.render is not None:
        from .render import render

        render(args.render, res.joints, gt_joints, fps=fps)
        print(f"wrote {args.render}")
    return 0


def _print_metrics(res, truth: Motion, gt_joints: np.ndarray, fps: float) -> None:
    try:
        from .metrics import format_table, sequence_metrics
    except ImportError:  # metrics module absent: MPJPE only
        err = np.linalg.norm(res.joints - gt_joints, axis=-1).mean() * 100
        print(f"MPJPE {err:.2f} cm")
        return
    m = sequence_metrics(res.local_matrices(), truth.local_matrices(), res.joints, gt_joints,
                         fps)
    print(format_table(m), end="")
