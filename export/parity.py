"""Torch vs onnxruntime parity of an exported model, in 6D and in FK joint positions (mm).

The FK comparison decodes both outputs with :func:`bpg.runtime.rotations.sixd_to_matrix` and
poses the metadata's rest skeleton with :func:`bpg.runtime.kinematics.forward_kinematics`, in
float64, so it measures what a user would see, not just raw output differences.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bpg.runtime import posegraph as pg
from bpg.runtime.device_input import DEVICE_NAMES
from bpg.runtime.features import DEFAULT_WINDOW
from bpg.runtime.kinematics import forward_kinematics
from bpg.runtime.metadata import ModelMetadata
from bpg.runtime.posegraph import (
    NUMPY,
    sequence_pose_windows,
    window_features,
    window_slots,
)
from bpg.runtime.reach import reach_pose
from bpg.runtime.rotations import (
    axis_angle_to_quat,
    matrix_to_quat,
    quat_multiply,
    sixd_to_matrix,
    yaw_matrix,
)
from bpg.runtime.skeleton import HEAD_SENSOR
from bpg.runtime.tools.metrics import head_pinned

#: Acceptance thresholds of an fp32 export.
TOL_6D = 1e-4
TOL_FK_MM = 0.1
DEFAULT_CACHE = Path(__file__).resolve().parent.parent / "cache"


@dataclass
class ParityResult:
    n: int
    max_abs_6d: float
    mean_abs_6d: float
    max_fk_mm: float
    mean_fk_mm: float

    def ok(self, tol_6d: float = TOL_6D, tol_fk_mm: float = TOL_FK_MM) -> bool:
        return self.max_abs_6d <= tol_6d and self.max_fk_mm <= tol_fk_mm


def ort_session(onnx_path: str | os.PathLike, threads: int = 1):
    """A CPU onnxruntime session with the runtime's options (``threads`` intra-op threads)."""
    import onnxruntime as ort
    from bpg.runtime.inference import session_options

    return ort.InferenceSession(str(onnx_path), session_options(threads),
                                providers=["CPUExecutionProvider"])


def as_pose_windows(windows: np.ndarray) -> np.ndarray:
    """Device windows (N, W + 2, 3, 7) as they are, or feature windows (N, W, 54) turned into
    the device windows with the same features (to float32 rounding)."""
    w = np.asarray(windows)
    return pg.poses_from_feature_windows(w) if w.ndim == 3 else w.astype(np.float32)


def ort_outputs(session_or_path, windows: np.ndarray, rest_offsets=None) -> dict[str, np.ndarray]:
    """Every output of a one-graph model on each window (batch 1), name -> (N, ...).
    ``rest_offsets`` defaults to the model's own (metadata)."""
    from .onegraph import run_onegraph

    sess = (
        session_or_path if hasattr(session_or_path, "run") else ort_session(session_or_path)
    )
    if rest_offsets is None:
        props = sess.get_modelmeta().custom_metadata_map
        rest_offsets = ModelMetadata.from_props(dict(props)).rest_offsets
    return run_onegraph(sess, as_pose_windows(windows), np.asarray(rest_offsets))


def ort_rot6d(session_or_path, windows: np.ndarray) -> np.ndarray:
    """The network output ``rot6d`` (N, 22, 6) float32 of a one-graph model on each window."""
    return ort_outputs(session_or_path, windows)[pg.OUTPUT_ROT6D]


def torch_rot6d(model, windows: np.ndarray, batch: int = 256) -> np.ndarray:
    """The torch model's rot6d on every window (eval mode, no grad), float32."""
    import torch

    model = model.eval()
    outs = []
    with torch.no_grad():
        for i in range(0, len(windows), batch):
            x = torch.as_tensor(np.ascontiguousarray(windows[i : i + batch], dtype=np.float32))
            out = model(x)
            outs.append((out["rot6d"] if isinstance(out, dict) else out).numpy())
    return np.concatenate(outs)


def fk_positions(rot6d: np.ndarray, rest_offsets: np.ndarray) -> np.ndarray:
    """(N, 22, 6) -> root-relative joint positions (N, 22, 3) in metres, float64."""
    local = sixd_to_matrix(np.asarray(rot6d, dtype=np.float64))
    return forward_kinematics(local, np.asarray(rest_offsets, dtype=np.float64))[1]


def compare_rot6d(a: np.ndarray, b: np.ndarray, rest_offsets: np.ndarray) -> ParityResult:
    """Differences between two (N, 22, 6) outputs: raw 6D and FK joint positions in mm."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 3 or a.shape[1:] != (22, 6):
        raise ValueError(f"expected two (N, 22, 6) arrays, got {a.shape} and {b.shape}")
    diff_6d = np.abs(a - b)
    diff_mm = np.linalg.norm(fk_positions(a, rest_offsets) - fk_positions(b, rest_offsets), axis=-1)
    diff_mm *= 1000.0
    return ParityResult(
        n=int(a.shape[0]),
        max_abs_6d=float(diff_6d.max()),
        mean_abs_6d=float(diff_6d.mean()),
        max_fk_mm=float(diff_mm.max()),
        mean_fk_mm=float(diff_mm.mean()),
    )


def torch_vs_onnx(model, onnx_path, windows: np.ndarray, rest_offsets) -> ParityResult:
    """Compare the torch model and its ONNX export on ``windows`` (N, window, 54)."""
    return compare_rot6d(torch_rot6d(model, windows), ort_rot6d(onnx_path, windows), rest_offsets)


def random_pose_windows(n: int, window: int = DEFAULT_WINDOW, seed: int = 0) -> np.ndarray:
    """``n`` plausible random device windows (N, window + 2, 3, 7) float32.

    Random smooth sensor trajectories (a head around 1.6 m and hands within arm's reach), so
    quaternions are unit and velocities small, as in real data; the last window of each.
    """
    rng = np.random.default_rng(seed)
    t = window + 1
    out = np.empty((n, window + 2, 3, 7), dtype=np.float32)
    for i in range(n):
        start_axis_angle = rng.normal(0, 1.0, (1, 3, 3))
        axis_angle = start_axis_angle + np.cumsum(rng.normal(0, 0.03, (t, 3, 3)), axis=0)
        quat = axis_angle_to_quat(axis_angle)
        base = np.array([[0.0, 1.6, 0.0], [0.25, 1.1, 0.2], [-0.25, 1.1, 0.2]])
        pos = base + rng.normal(0, 0.15, (1, 3, 3)) + np.cumsum(
            rng.normal(0, 0.01, (t, 3, 3)), axis=0
        )
        pos[..., [0, 2]] += rng.uniform(-2, 2, (1, 1, 2))
        out[i] = sequence_pose_windows(quat, pos, window)[-1]
    return out


#: Real motion for checks that need in-domain input: the sample clip the package ships.
SAMPLE_CLIP = (Path(__file__).resolve().parent.parent / "runtime" / "assets"
               / "sample_dataset-1_walk_happy_001.bvh.gz")


@functools.lru_cache(maxsize=4)
def _sample_clip_stream(fps: float) -> tuple[np.ndarray, np.ndarray]:
    """(quat (T, 3, 4), pos (T, 3, 3)) of the sample clip's devices at ``fps``."""
    from bpg.runtime.resample import interpolate_poses, resample_times
    from bpg.runtime.tools.run_cli import devices_from_motion, load_motion_bvh

    dev = devices_from_motion(load_motion_bvh(SAMPLE_CLIP))
    t = dev.pop("timestamps")
    stacked = np.stack([dev[name] for name in DEVICE_NAMES], 1).astype(np.float64)
    pos, quat = interpolate_poses(t, stacked[..., :3], stacked[..., 3:],
                                  resample_times(t[0], t[-1], fps))
    return quat, pos


def sample_clip_pose_windows(n: int, window: int, fps: float, seed: int = 7) -> np.ndarray:
    """``n`` device windows (N, window + 2, 3, 7) float32 of real motion: evenly spaced full
    windows of :data:`SAMPLE_CLIP` at ``fps``, each turned about +Y by a random yaw and shifted
    on the floor (every heading and place, still motion a body makes: the export check's
    input, docs/export.md)."""
    quat, pos = _sample_clip_stream(float(fps))
    wins = sequence_pose_windows(quat, pos, window).astype(np.float64)
    if len(wins) <= window:
        raise ValueError(f"sample clip has {len(wins)} frames at {fps:g} fps, fewer than a "
                         f"window of {window} + 1")
    out = wins[np.linspace(window, len(wins) - 1, n).astype(np.int64)]
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, n)
    shift = np.stack([rng.uniform(-2, 2, n), np.zeros(n), rng.uniform(-2, 2, n)], -1)
    turn = yaw_matrix(yaw)[:, None, None]                                 # (N, 1, 1, 3, 3)
    out[..., :3] = (turn @ out[..., :3, None])[..., 0] + shift[:, None, None]
    turn_q = axis_angle_to_quat(yaw[:, None] * np.array([0.0, 1.0, 0.0]))[:, None, None]
    out[..., 3:] = quat_multiply(np.broadcast_to(turn_q, out[..., 3:].shape), out[..., 3:])
    return out.astype(np.float32)


def sample_clip_windows(n: int, window: int, fps: float = 30.0, seed: int = 7) -> np.ndarray:
    """The network inputs (N, window, 54) float32 of :func:`sample_clip_pose_windows` (30 fps:
    the rate of the motion the models are trained on), by the runtime's feature code."""
    poses = sample_clip_pose_windows(n, window, fps, seed).astype(np.float64)
    return window_features(NUMPY, poses, window).astype(np.float32)


def random_windows(n: int, window: int = DEFAULT_WINDOW, seed: int = 0) -> np.ndarray:
    """The network inputs (N, window, 54) float32 of :func:`random_pose_windows`, computed
    by the runtime's feature code."""
    poses = random_pose_windows(n, window, seed).astype(np.float64)
    return window_features(NUMPY, poses, window).astype(np.float32)


def real_pose_windows(
    n: int,
    split: str = "test",
    cache_dir: str | os.PathLike = DEFAULT_CACHE,
    window: int = DEFAULT_WINDOW,
    seed: int = 0,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The device windows (N, window + 2, 3, 7) of ``n`` fixed windows of a split of the motion
    cache, and ``models.dataset``'s batch of the same frames (``x`` (N, window, 54),
    ``rot6d``, ``pos`` root-relative, ``offsets``, ``head_pos``). Raises FileNotFoundError if
    the cache or split is absent."""
    from bpg.models.dataset import WindowDataset, fixed_subsample, load_sequences

    ds = WindowDataset(load_sequences(cache_dir, split=split), window=window)
    idx = fixed_subsample(len(ds), n, seed=seed)
    starts = ds.starts[ds.seq_of_frame[idx]]
    slots = window_slots(idx, starts, window)
    quat = matrix_to_quat(ds.sensor_rot.astype(np.float64))
    poses = np.concatenate([ds.sensor_pos.astype(np.float64), quat], -1)[slots]
    return poses.astype(np.float32), ds.batch(idx)


def cache_available(cache_dir: str | os.PathLike = DEFAULT_CACHE) -> bool:
    base = Path(cache_dir) / "bandai"
    return base.is_dir() and any(base.glob("*/*.npz"))


def onegraph_parity(model, onnx_path, poses: np.ndarray, windows: np.ndarray) -> dict:
    """The one-graph file on device windows against the training forward on the training
    path's feature windows of the same frames: max |Δ rot6d|, and the joints in mm against
    the numpy contract (Gram-Schmidt decode + FK on the file's rest skeleton + head pin) of the
    training forward's 6D (with the hand reach where the file has it); also the file's own 6D
    through the numpy contract."""
    sess = ort_session(onnx_path)
    meta = ModelMetadata.from_props(dict(sess.get_modelmeta().custom_metadata_map))
    rest = np.asarray(meta.rest_offsets, dtype=np.float64)
    got = ort_outputs(sess, poses, rest)
    training_rot6d = torch_rot6d(model, windows).astype(np.float64)
    head = poses[:, -1, HEAD_SENSOR, :3].astype(np.float64)
    hands = poses[:, -1, 1:3, :3].astype(np.float64)

    def body(d6):
        if meta.hand_reach != "none":
            return reach_pose(sixd_to_matrix(d6), rest, head, hands, meta.hand_reach)[1]
        return head_pinned(sixd_to_matrix(d6), rest, head)[0]

    d_joint = np.linalg.norm(got["joints"] - body(training_rot6d), axis=-1) * 1000.0
    d_contract = np.linalg.norm(got["joints"] - body(got["rot6d"].astype(np.float64)),
                                axis=-1) * 1000.0
    return {"n": int(len(poses)),
            "max_abs_6d_vs_training_forward": float(np.abs(got["rot6d"] - training_rot6d).max()),
            "max_joint_mm_vs_training_forward": float(d_joint.max()),
            "mean_joint_mm_vs_training_forward": float(d_joint.mean()),
            "max_joint_mm_graph_vs_numpy_contract": float(d_contract.max())}


def main(argv: list[str] | None = None) -> int:
    """python -m bpg.export.parity MODEL.onnx CKPT.pt --cache DIR [--n 1000]: the one-graph
    parity on real test-split windows, as JSON."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m bpg.export.parity", description=main.__doc__)
    p.add_argument("model")
    p.add_argument("checkpoint")
    p.add_argument("--cache", default=str(DEFAULT_CACHE))
    p.add_argument("--n", type=int, default=1000)
    args = p.parse_args(argv)
    import torch
    from bpg.models.registry import load_checkpoint

    torch.set_num_threads(1)
    model, _ = load_checkpoint(args.checkpoint)
    meta = ModelMetadata.from_props(dict(ort_session(args.model).get_modelmeta()
                                         .custom_metadata_map))
    poses, batch = real_pose_windows(args.n, "test", args.cache, meta.window)
    res = onegraph_parity(model, args.model, poses, batch["x"])
    print(json.dumps(res, indent=2))
    ok = (res["max_abs_6d_vs_training_forward"] <= 1e-5
          and res["max_joint_mm_vs_training_forward"] <= TOL_FK_MM)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
