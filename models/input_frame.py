"""What every network does to its input window first, and to its output last.

Two optional steps, switched by fields of the model's config and shared by BPG and AvatarPoser
so that a comparison treats every model alike:

- **Heading frame** (``canonical_heading``): the window from
  :func:`bpg.runtime.features.canonicalize_window` (positions relative to the last frame's
  horizontal head position) is turned about +Y by the inverse of the head's yaw in its last
  frame, so the network always sees the user facing +Z. The root orientation it predicts is
  turned back by the same yaw, and so are root-relative positions. The yaw is that of
  :func:`bpg.runtime.rotations.heading_angle` on the head's rotation (parity tested). Yaw
  augmentation then changes nothing the network sees but keeps its root targets honest.
- **Standardisation** (``standardize``): per-channel ``(x - mean) / std`` of the 54 features,
  with ``mean`` and ``std`` buffers fitted once on training windows before training
  (:func:`fit_standardizer`) and saved in the checkpoint, so they travel inside the exported
  graph and its metadata.

Both live inside the model so that every runtime that runs the model file (Python, Node, an
app) gets them for free; the numpy feature contract in ``bpg.runtime.features`` is unchanged.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
from bpg.runtime.features import FEATURE_DIM, NUM_SENSORS, SENSOR_DIM

# column offsets inside one sensor's 18 values (runtime/features.py)
_COL0, _COL1, _POS, _VEL = 0, 3, 12, 15


def _yaw_cos_sin(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """cos and sin of the head's last-frame yaw, (B, W, 54) -> two (B, 1).

    Forward axis = R @ (0, 0, 1) = third column = col0 x col1 of the head's 6D. A head that
    looks straight up or down has no heading: yaw 0 is used (as arctan2(0, 0) in numpy).
    """
    c0 = x[:, -1, _COL0:_COL0 + 3]
    c1 = x[:, -1, _COL1:_COL1 + 3]
    fx = c0[:, 1:2] * c1[:, 2:3] - c0[:, 2:3] * c1[:, 1:2]
    fz = c0[:, 0:1] * c1[:, 1:2] - c0[:, 1:2] * c1[:, 0:1]
    n = torch.sqrt(fx * fx + fz * fz)
    ok = n > 1e-6
    safe = torch.where(ok, n, torch.ones_like(n))
    cos = torch.where(ok, fz / safe, torch.ones_like(n))
    sin = torch.where(ok, fx / safe, torch.zeros_like(n))
    return cos, sin


def _turn(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 3) vectors about +Y by the yaw with ``cos``/``sin`` broadcast over (...)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([cos * x + sin * z, y, -sin * x + cos * z], -1)


class HeadingFrame(nn.Module):
    """Turn the window into the head's heading frame, and the outputs back to the world."""

    def to_heading(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """(B, W, 54) -> same in the heading frame, and the yaw (cos, sin) of shape (B, 1).

        Rotation columns, positions and velocities are turned by yaw^-1; the rotation
        velocity R_{t-1}^T R_t is the same in every frame turned about the same axis.
        """
        cos, sin = _yaw_cos_sin(x)
        w = x.shape[1]
        per = x.reshape(-1, w, NUM_SENSORS, SENSOR_DIM)
        vecs = torch.stack([per[..., _COL0:_COL0 + 3], per[..., _COL1:_COL1 + 3],
                            per[..., _POS:_POS + 3], per[..., _VEL:_VEL + 3]], 3)
        turned = _turn(vecs, cos[:, :, None, None], -sin[:, :, None, None])  # yaw^-1
        out = torch.cat([turned[..., 0, :], turned[..., 1, :], per[..., 6:12],
                         turned[..., 2, :], turned[..., 3, :]], -1)
        return out.reshape(-1, w, FEATURE_DIM), (cos, sin)

    @staticmethod
    def to_world(out: dict[str, torch.Tensor], yaw: tuple[torch.Tensor, ...]
                 ) -> dict[str, torch.Tensor]:
        """Root orientation (joint 0's 6D columns) and root-relative positions turned back."""
        cos, sin = yaw
        rot = out["rot6d"]
        root = _turn(rot[:, 0].reshape(-1, 2, 3), cos, sin).reshape(-1, 1, 6)
        res = dict(out)
        res["rot6d"] = torch.cat([root, rot[:, 1:]], 1)
        if "aux_pos" in out:
            res["aux_pos"] = _turn(out["aux_pos"], cos, sin)
        return res


class Standardizer(nn.Module):
    """(x - mean) / std per feature channel, buffers saved with the weights."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(FEATURE_DIM))
        self.register_buffer("std", torch.ones(FEATURE_DIM))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class InputFrame(nn.Module):
    """The optional heading frame and standardisation around a network's forward."""

    def __init__(self, canonical_heading: bool, standardize: bool) -> None:
        super().__init__()
        self.heading = HeadingFrame() if canonical_heading else None
        self.standardizer = Standardizer() if standardize else None

    def prepare(self, x: torch.Tensor):
        """Window -> network input, and the yaw needed by :meth:`finish` (or None)."""
        yaw = None
        if self.heading is not None:
            x, yaw = self.heading.to_heading(x)
        if self.standardizer is not None:
            x = self.standardizer(x)
        return x, yaw

    def finish(self, out: dict[str, torch.Tensor], yaw) -> dict[str, torch.Tensor]:
        return out if yaw is None else HeadingFrame.to_world(out, yaw)


def input_frame_of(cfg) -> InputFrame | None:
    """The :class:`InputFrame` a config asks for, None when it asks for neither step."""
    heading = bool(getattr(cfg, "canonical_heading", False))
    std = bool(getattr(cfg, "standardize", False))
    return InputFrame(heading, std) if (heading or std) else None


@torch.no_grad()
def fit_standardizer(model: nn.Module, windows: np.ndarray, floor: float = 1e-3) -> bool:
    """Set the model's standardisation buffers from training windows (N, W, 54).

    Statistics are over every frame of every window, after the heading frame if the model
    uses it; ``std`` is floored so a constant channel (e.g. the last frame's centred head x)
    cannot blow up. Returns False when the model has no standardiser.
    """
    frame = getattr(model, "input_frame", None)
    if frame is None or frame.standardizer is None:
        return False
    x = torch.as_tensor(np.asarray(windows, dtype=np.float32))
    if frame.heading is not None:
        x, _ = frame.heading.to_heading(x)
    flat = x.reshape(-1, FEATURE_DIM).double()
    frame.standardizer.mean.copy_(flat.mean(0).float())
    frame.standardizer.std.copy_(flat.std(0).clamp_min(floor).float())
    return True
