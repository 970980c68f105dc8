"""A small random-weight network with the BPG model interface, for exporter tests.

Used only while (or where) the real model registry is unavailable: it has the same
``forward(x (B, window, 54)) -> {"rot6d": (B, 22, 6), "aux_pos": (B, 22, 3)}`` contract and
the layer kinds the real networks use (Linear, Conv1d, BatchNorm, LayerNorm, a fixed joint
adjacency matmul), so export, checks and parity are exercised on realistic graphs.
"""

from __future__ import annotations

import torch
from bpg.runtime.features import DEFAULT_WINDOW, FEATURE_DIM
from bpg.runtime.skeleton import NUM_JOINTS, adjacency
from torch import nn


class StandInPoseNet(nn.Module):
    """Temporal conv encoder + per-joint graph mixing; random weights unless trained."""

    def __init__(self, window: int = DEFAULT_WINDOW, hidden: int = 32, joint_dim: int = 16):
        super().__init__()
        self.window = window
        self.joint_dim = joint_dim
        self.inp = nn.Linear(FEATURE_DIM, hidden)
        self.conv = nn.Conv1d(hidden, hidden, kernel_size=5, padding=2)
        self.bn = nn.BatchNorm1d(hidden)
        self.to_joints = nn.Linear(hidden, NUM_JOINTS * joint_dim)
        adj = torch.as_tensor(adjacency(self_loops=True), dtype=torch.float32)
        self.register_buffer("adj", adj / adj.sum(-1, keepdim=True))
        self.graph = nn.Linear(joint_dim, joint_dim)
        self.norm = nn.LayerNorm(joint_dim)
        self.rot_head = nn.Linear(joint_dim, 6)
        self.pos_head = nn.Linear(joint_dim, 3)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        h = torch.relu(self.inp(x))  # (B, T, H)
        h = self.bn(self.conv(h.transpose(1, 2)))  # (B, H, T)
        h = torch.relu(h).mean(dim=2)  # (B, H)
        j = self.to_joints(h).reshape(x.shape[0], NUM_JOINTS, self.joint_dim)
        j = self.norm(j + torch.relu(self.graph(self.adj @ j)))
        # bias towards identity so decoded rotations are well conditioned
        ident = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], device=x.device)
        return {"rot6d": self.rot_head(j) + ident, "aux_pos": self.pos_head(j)}


def standin_model(seed: int = 0, window: int = DEFAULT_WINDOW) -> StandInPoseNet:
    """A deterministic random-weight stand-in in eval mode, with non-trivial BN statistics."""
    torch.manual_seed(seed)
    model = StandInPoseNet(window=window)
    with torch.no_grad():
        model.bn.running_mean.normal_(0.0, 0.1)
        model.bn.running_var.uniform_(0.5, 2.0)
    return model.eval()
