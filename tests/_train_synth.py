"""Synthetic motion caches and a tiny stand-in network for the training/evaluation tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from bpg.bench.fixtures import REST_OFFSETS
from bpg.runtime.io.motion import Motion
from bpg.runtime.rotations import axis_angle_to_quat
from bpg.runtime.skeleton import NUM_JOINTS
from torch import nn


def synthetic_motion(frames: int, seed: int, fps: float = 30.0, name: str = "") -> Motion:
    """Smooth random motion: sinusoidal joint angles, a walking root, a scaled skeleton."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / fps
    amp = rng.uniform(0.0, 0.5, size=(1, NUM_JOINTS, 3))
    freq = rng.uniform(0.3, 1.5, size=(1, NUM_JOINTS, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, NUM_JOINTS, 3))
    aa = amp * np.sin(2 * np.pi * freq * t + phase)
    turn = rng.uniform(-1, 1) * t[:, 0] + rng.uniform(-3, 3)
    aa[:, 0] = np.array([0.0, 1.0, 0.0]) * turn + aa[:, 0] * 0.2
    trans = np.cumsum(rng.normal(0, 0.01, size=(frames, 3)), 0) + [0, 0.95, 0]
    offsets = REST_OFFSETS * rng.uniform(0.9, 1.1)  # the fixtures' rest skeleton, scaled
    return Motion(local_quat=axis_angle_to_quat(aa), root_trans=trans, offsets=offsets, fps=fps,
                  source="synthetic", licence="test data", name=name)


def write_cache(root: Path, n_train: int = 4, n_val: int = 2, n_test: int = 2,
                frames: int = 60) -> dict[str, Path]:
    """A cache ``root/bandai/dataset-1/*.npz`` and split lists; returns {split: list path}."""
    base = root / "bandai" / "dataset-1"
    lists = {}
    seed = 0
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        stems = []
        for i in range(n):
            stem = f"{split}_{i:02d}"
            synthetic_motion(frames + 7 * i, seed, name=stem).save(base / f"{stem}.npz")
            stems.append(stem)
            seed += 1
        lists[split] = root / f"{split}.txt"
        lists[split].write_text("\n".join(stems) + "\n")
    return lists


class TinyNet(nn.Module):
    """A few thousand weights: mean over time, linear, dropout, linear -> 22x6 (+ identity)."""

    def __init__(self) -> None:
        super().__init__()
        self.inp = nn.Linear(54 * 2, 32)
        self.drop = nn.Dropout(0.2)
        self.out = nn.Linear(32, NUM_JOINTS * 6)
        self.register_buffer("eye6", torch.tensor([1.0, 0, 0, 0, 1, 0]))
        self.config = {"name": "tiny"}

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        h = torch.cat([x.mean(1), x[:, -1]], -1)
        h = self.drop(torch.relu(self.inp(h)))
        return {"rot6d": self.out(h).view(-1, NUM_JOINTS, 6) * 0.1 + self.eye6}


def tiny_factory(name: str) -> nn.Module:
    return TinyNet()


def tiny_loss(out: dict, batch: dict):
    from bpg.models.torch_geometry import forward_kinematics, sixd_to_matrix

    rot = (out["rot6d"] - batch["rot6d"]).abs().mean()
    pos = forward_kinematics(sixd_to_matrix(out["rot6d"]), batch["offsets"])
    pos_l = (pos - batch["pos"]).abs().mean()
    return rot + pos_l, {"rot": rot.detach(), "pos": pos_l.detach()}
