"""The trivial baseline: what any learned model must beat.

``TrivialModel`` ignores everything but the head's heading in the window's last frame:

- joints 1..21 get the mean training local rotation of each joint (the chordal mean: the
  average matrix projected back onto SO(3));
- the root orientation is ``yaw(heading(head)) @ R_c``, where ``R_c`` is the mean over the
  training frames of the root orientation expressed in the head's heading frame
  (``yaw(-heading(head)) @ R_root``), so the body faces where the head faces, with the mean
  pelvis tilt and the mean head-to-pelvis yaw offset;
- the root translation is recovered downstream by head pinning, as for every model.

It is a ``torch.nn.Module`` with the models' interface (``forward(x (B, window, 54)) ->
{"rot6d": (B, 22, 6)}``), saved by ``bpg train --config trivial`` in the same checkpoint format
and evaluated by ``bpg eval`` like the others.
"""

from __future__ import annotations

import json
import sys
import time
from typing import TYPE_CHECKING

import numpy as np
import torch
from bpg.models.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, save_checkpoint
from bpg.runtime.io.atomic import atomic_write_text
from bpg.runtime.rotations import heading_angle, matrix_to_6d, sixd_to_matrix, yaw_matrix
from bpg.runtime.skeleton import HEAD_SENSOR, NUM_JOINTS
from torch import nn

if TYPE_CHECKING:
    from bpg.models.train import TrainOptions

TRIVIAL = "trivial"
_FIT_FRAMES = 200_000


def project_to_rotation(m: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius) to each (..., 3, 3) matrix, by SVD with det fixed to +1."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


class TrivialModel(nn.Module):
    """Mean pose, root yaw from the head's heading (see the module docstring)."""

    def __init__(self, mean_local6d: np.ndarray | None = None,
                 root_in_head6d: np.ndarray | None = None) -> None:
        super().__init__()
        eye6 = np.array([1, 0, 0, 0, 1, 0], dtype=np.float32)
        m = np.tile(eye6, (NUM_JOINTS, 1)) if mean_local6d is None else mean_local6d
        r = eye6 if root_in_head6d is None else root_in_head6d
        self.register_buffer("mean_local6d", torch.as_tensor(np.asarray(m, np.float32)))
        self.register_buffer("root_in_head6d", torch.as_tensor(np.asarray(r, np.float32)))
        self.config = {"name": TRIVIAL}

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        head6 = x[:, -1, 6 * HEAD_SENSOR : 6 * HEAD_SENSOR + 6]  # the head's rot6d, last frame
        c0, c1 = head6[:, :3], head6[:, 3:]
        fwd = torch.linalg.cross(c0, c1, dim=-1)  # third column up to a positive scale
        h = torch.atan2(fwd[:, 0], fwd[:, 2])
        c, s = torch.cos(h)[:, None], torch.sin(h)[:, None]
        r = self.root_in_head6d.to(x.dtype)

        def yaw(v: torch.Tensor) -> torch.Tensor:  # yaw_matrix(h) @ v for (3,) columns
            return torch.cat([c * v[0] + s * v[2], v[1].expand_as(c), -s * v[0] + c * v[2]], -1)

        root = torch.cat([yaw(r[:3]), yaw(r[3:])], -1)
        rest = self.mean_local6d[1:].to(x.dtype).expand(x.shape[0], NUM_JOINTS - 1, 6)
        return {"rot6d": torch.cat([root[:, None], rest], 1)}


def fit_trivial(ds, max_frames: int = _FIT_FRAMES, seed: int = 0) -> TrivialModel:
    """Fit the trivial model on a :class:`bpg.models.dataset.WindowDataset` (training split)."""
    n = len(ds)
    idx = np.arange(n)
    if n > max_frames:
        idx = np.sort(np.random.default_rng(seed).choice(n, max_frames, replace=False))
    local = sixd_to_matrix(ds.target_rot6d[idx].astype(np.float64))  # (N, 22, 3, 3)
    mean_local = project_to_rotation(local.mean(0))
    head = ds.sensor_rot[idx, HEAD_SENSOR].astype(np.float64)
    unyaw = yaw_matrix(-heading_angle(head))
    root_c = project_to_rotation((unyaw @ local[:, 0]).mean(0))
    return TrivialModel(matrix_to_6d(mean_local).astype(np.float32),
                        matrix_to_6d(root_c).astype(np.float32))


def trivial_checkpoint(model: TrivialModel, ds, training_data: str, metrics: dict) -> dict:
    """A checkpoint in the training format (no optimizer: nothing was optimised)."""
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "model_name": TRIVIAL,
        "model_config": dict(model.config),
        "model_state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": None,
        "scheduler": None,
        "rng": None,
        "sampler": None,
        "step": 0,
        "samples_seen": 0,
        "best_val_mpjpe": metrics.get("val_mpjpe", float("inf")),
        "rest_offsets": torch.from_numpy(np.asarray(ds.rest_offsets, np.float32).copy()),
        "fps": float(ds.fps),
        "window": int(ds.window),
        "training_data": training_data,
        "metrics": metrics,
    }


def train_trivial(opt: TrainOptions, started: float, write: bool = True) -> dict:
    """``bpg train --config trivial``: fit on the training split, validate like a trained model,
    write ``last.pt`` = ``best.pt`` and ``summary.json`` into the run directory (``write``:
    rank 0); return the summary. Nothing is optimised, so there is nothing to resume.
    ``started``: ``time.time()`` when the command started (the summary's wall time)."""
    from bpg.models.augment import check_augment
    from bpg.models.checkpoint import resolve_recipe
    from bpg.models.dataset import load_train_val
    from bpg.models.run_log import machine_info
    from bpg.models.validation import validate, validation_plan

    resolve_recipe(opt, None)
    check_augment(opt.augment)
    train_ds, val_ds, training_data = load_train_val(opt.data, opt.train_split, opt.val_split,
                                                     opt.window, verbose=write)
    model = fit_trivial(train_ds)
    metrics = validate(model, val_ds, validation_plan(val_ds, opt.val_samples, opt.val_select),
                       "cpu") if val_ds is not None else {}
    ckpt = trivial_checkpoint(model, train_ds, training_data, metrics)
    summary = {"config": TRIVIAL, "steps": 0, "samples_seen": 0, "metrics": metrics,
               "best_val_mpjpe": metrics.get("val_mpjpe"),
               "wall_s_this_session": time.time() - started, "training_data": training_data,
               "machine": machine_info(), "command": " ".join(sys.argv)}
    if write:
        out = opt.out_dir
        save_checkpoint(out / "last.pt", ckpt)
        save_checkpoint(out / "best.pt", ckpt)
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
        print(json.dumps(metrics))
    return summary


def trivial_from_checkpoint(ckpt: dict) -> TrivialModel:
    model = TrivialModel()
    model.load_state_dict(ckpt["model_state"])
    return model.eval()
