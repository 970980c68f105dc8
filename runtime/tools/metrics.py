"""Pose-error metrics of the field (numpy only): the one implementation.

Used by ``bpg eval`` and by ``bpg run`` to print errors against a ground-truth recording.
Definitions (the BPG paper, Experiment: Data Preparation and Evaluation Metrics, computed as
the public baselines do; docs/evaluation.md; joint sets from :mod:`bpg.runtime.skeleton`):

- ``mpjre_geodesic`` [deg]: mean geodesic angle of ``R_pred^T R_gt`` over the 21 non-root
  local rotations.
- ``mpjre_axis_angle`` [deg]: the field's MPJRE (AGRoL's variant): mean absolute difference of
  the axis-angle *components* of the 21 non-root local rotations, each difference wrapped into
  [-pi, pi). Not an angle between rotations; reported because published tables use it.
- ``mpjpe`` [cm]: mean L2 joint position error over the 22 joints.
- ``mpjve`` [cm/s]: mean L2 error of the finite-difference velocities (``diff * fps``).
- ``jitter`` [10^2 m/s^3]: mean norm of the third finite difference of the *predicted*
  positions times fps^3, over joints and frames, divided by 100 (the unit published tables
  use); ``jitter_gt`` is the same for the ground truth.
- ``hand_pe``, ``upper_pe``, ``lower_pe``, ``root_pe`` [cm]: MPJPE over HAND_JOINTS (20, 21),
  UPPER_JOINTS, the paper's LOWER_JOINTS {1,2,4,5,7,8,10,11}, and the pelvis.
- ``pe_<joint name>`` [cm] for each lower-body joint (paper Table 3).

Positions are compared in the world frame; the predicted root translation comes from head
pinning, ``t_root = p_head_measured - FK_head(predicted rotations)`` (:func:`head_pinned`).
Every metric is computed per sequence (mean over its frames), then :func:`aggregate` averages
over sequences.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..kinematics import head_pinned_kinematics
from ..rotations import geodesic_angle, matrix_to_axis_angle
from ..skeleton import HAND_JOINTS, JOINT_NAMES, LOWER_JOINTS, UPPER_JOINTS

M_TO_CM = 100.0

#: name -> (unit, description), in report order.
METRICS: dict[str, tuple[str, str]] = {
    "mpjre_geodesic": ("deg", "geodesic angle, 21 non-root local rotations"),
    "mpjre_axis_angle": ("deg", "axis-angle component difference wrapped to ±π (AGRoL style)"),
    "mpjpe": ("cm", "all 22 joints"),
    "mpjve": ("cm/s", "finite-difference velocity error"),
    "jitter": ("10² m/s³", "third difference of predicted positions × fps³"),
    "jitter_gt": ("10² m/s³", "same, ground truth"),
    "hand_pe": ("cm", "joints 20, 21"),
    "upper_pe": ("cm", "joints not in the lower-body set"),
    "lower_pe": ("cm", "paper set {1,2,4,5,7,8,10,11}"),
    "root_pe": ("cm", "pelvis"),
}
LOWER_JOINT_KEYS: tuple[str, ...] = tuple(f"pe_{JOINT_NAMES[j]}" for j in LOWER_JOINTS)


def head_pinned(
    local_rot: np.ndarray, offsets: np.ndarray, head_pos: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions (T, 22, 3) of predicted local rotations (T, 22, 3, 3).

    The root translation is chosen so the FK head lands on the measured head ``head_pos``
    (T, 3). Returns (positions, root translation (T, 3)).
    """
    _, pos, trans = head_pinned_kinematics(local_rot, offsets, head_pos)
    return pos, trans


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap radians into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def sequence_metrics(
    pred_local: np.ndarray,
    gt_local: np.ndarray,
    pred_pos: np.ndarray,
    gt_pos: np.ndarray,
    fps: float,
) -> dict[str, float]:
    """All metrics of one sequence.

    pred_local, gt_local (T, 22, 3, 3) local rotations (joint 0 global root); pred_pos, gt_pos
    (T, 22, 3) world positions in metres; fps of the sequence. Velocity metrics need T >= 2,
    jitter T >= 4 (NaN otherwise).
    """
    pred_local = np.asarray(pred_local, dtype=np.float64)
    gt_local = np.asarray(gt_local, dtype=np.float64)
    p = np.asarray(pred_pos, dtype=np.float64)
    g = np.asarray(gt_pos, dtype=np.float64)
    if p.shape != g.shape or p.ndim != 3 or p.shape[1:] != (22, 3):
        raise ValueError(f"positions must both be (T, 22, 3), got {p.shape} and {g.shape}")
    if pred_local.shape != gt_local.shape or pred_local.shape != p.shape[:2] + (3, 3):
        raise ValueError(f"rotations must both be (T, 22, 3, 3), got {pred_local.shape}")
    out: dict[str, float] = {}
    out["mpjre_geodesic"] = float(
        np.degrees(geodesic_angle(pred_local[:, 1:], gt_local[:, 1:])).mean())
    aa_diff = wrap_angle(matrix_to_axis_angle(pred_local[:, 1:])
                         - matrix_to_axis_angle(gt_local[:, 1:]))
    out["mpjre_axis_angle"] = float(np.degrees(np.abs(aa_diff)).mean())
    err = np.linalg.norm(p - g, axis=-1) * M_TO_CM  # (T, 22)
    out["mpjpe"] = float(err.mean())
    if len(p) >= 2:
        dv = (np.diff(p, axis=0) - np.diff(g, axis=0)) * fps
        out["mpjve"] = float(np.linalg.norm(dv, axis=-1).mean() * M_TO_CM)
    else:
        out["mpjve"] = float("nan")
    out["jitter"] = jitter(p, fps)
    out["jitter_gt"] = jitter(g, fps)
    out["hand_pe"] = float(err[:, list(HAND_JOINTS)].mean())
    out["upper_pe"] = float(err[:, list(UPPER_JOINTS)].mean())
    out["lower_pe"] = float(err[:, list(LOWER_JOINTS)].mean())
    out["root_pe"] = float(err[:, 0].mean())
    for j, key in zip(LOWER_JOINTS, LOWER_JOINT_KEYS, strict=True):
        out[key] = float(err[:, j].mean())
    out["frames"] = int(len(p))
    return out


def jitter(pos: np.ndarray, fps: float) -> float:
    """Mean norm of the third difference × fps³ of (T, J, 3) metres, in 10² m/s³."""
    pos = np.asarray(pos, dtype=np.float64)
    if len(pos) < 4:
        return float("nan")
    jerk = np.diff(pos, n=3, axis=0) * fps**3
    return float(np.linalg.norm(jerk, axis=-1).mean() / 100.0)


def aggregate(per_sequence: Sequence[dict[str, float]]) -> dict[str, float]:
    """Mean over sequences of each metric (NaN entries, e.g. too-short sequences, skipped)."""
    if not per_sequence:
        raise ValueError("no sequences to aggregate")
    keys = [k for k in per_sequence[0] if k != "frames"]
    out: dict[str, float] = {}
    for k in keys:
        vals = np.array([s[k] for s in per_sequence], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        out[k] = float(vals.mean()) if len(vals) else float("nan")
    out["sequences"] = len(per_sequence)
    out["frames"] = int(sum(int(s.get("frames", 0)) for s in per_sequence))
    return out


#: Terms a sequence of T frames contributes to a metric (velocity: T-1, jitter: T-3).
_TERMS_LOST = {"mpjve": 1, "jitter": 3, "jitter_gt": 3}


def aggregate_frames(per_sequence: Sequence[dict[str, float]]) -> dict[str, float]:
    """Frame-weighted mean of each metric: every frame counts once, whatever its sequence.

    Each sequence's mean is weighted by the number of terms it averaged (T frames; T-1
    velocities for ``mpjve``; T-3 third differences for jitter), so the result is the mean
    over all frames of the set. :func:`aggregate` (per-sequence mean) is the headline figure;
    this one says how much long sequences weigh.
    """
    if not per_sequence:
        raise ValueError("no sequences to aggregate")
    keys = [k for k in per_sequence[0] if k != "frames"]
    frames = np.array([int(s.get("frames", 0)) for s in per_sequence], dtype=np.float64)
    out: dict[str, float] = {}
    for k in keys:
        vals = np.array([s[k] for s in per_sequence], dtype=np.float64)
        w = np.maximum(frames - _TERMS_LOST.get(k, 0), 0.0)
        ok = np.isfinite(vals) & (w > 0)
        out[k] = float((vals[ok] * w[ok]).sum() / w[ok].sum()) if ok.any() else float("nan")
    out["sequences"] = len(per_sequence)
    out["frames"] = int(frames.sum())
    return out


def format_table(metrics: dict[str, float]) -> str:
    """Markdown tables: the summary metrics, then the lower-body per-joint errors."""
    lines = ["| metric | value | unit | definition |", "|---|---:|---|---|"]
    for k, (unit, desc) in METRICS.items():
        if k in metrics:
            lines.append(f"| {k} | {metrics[k]:.3f} | {unit} | {desc} |")
    lines += ["", "| lower-body joint | PE [cm] |", "|---|---:|"]
    for key in LOWER_JOINT_KEYS:
        if key in metrics:
            lines.append(f"| {key[3:]} | {metrics[key]:.3f} |")
    return "\n".join(lines) + "\n"
