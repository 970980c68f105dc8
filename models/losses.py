"""Training losses (paper, Training and Loss: L_final = L_rot + L_pos + L_bone), made well-posed.

Parts and weights (``LossWeights``; every weight is documented in docs/model.md):

- ``rot``  1.0   L1 on the raw predicted 6D of all 22 joints vs the target 6D (paper, AvatarPoser).
- ``root`` 0.02  extra L1 on joint 0's 6D, the global root orientation (the BPG authors' code
                 and AvatarPoser; docs/model.md).
- ``pos``  1.0   L1 on joint positions from torch FK of the (Gram-Schmidt decoded) predicted
                 rotations on the sample's own rest offsets vs the target positions, both
                 root-relative (pelvis at the origin), in metres; ``pos_frame="head"``:
                 head-relative instead (the joint the metrics pin, docs/evaluation.md), so
                 an error along the pelvis-to-head chain costs what it costs in MPJPE.
- ``bone`` 1.0   bone symmetry on the auxiliary head's positions: mean over SYMMETRIC_BONES of
                 | ||p_i - p_j|| (right) - ||p_k - p_l|| (left) |. With |.| (the paper's
                 signed sum is unbounded below) and on positions the network predicts directly
                 (on FK of a fixed skeleton bone lengths are constant: no gradient);
                 docs/model.md. Off with ``no_bone_loss``.
- ``aux``  1.0   L1 of the auxiliary positions vs the target positions (root-relative), so the
                 auxiliary head is supervised and the bone term acts on meaningful positions.

Models without an auxiliary head (AvatarPoser) get only rot, root and pos.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn as nn
from bpg.models.torch_geometry import forward_kinematics, sixd_to_matrix
from bpg.runtime.skeleton import HEAD_JOINT, SYMMETRIC_BONES

#: ``pos_frame`` -> the joint whose position is subtracted before the position L1
POS_FRAMES = {"root": 0, "head": HEAD_JOINT}

_RIGHT = [bone[0] for bone in SYMMETRIC_BONES]
_LEFT = [bone[1] for bone in SYMMETRIC_BONES]


@dataclass
class LossWeights:
    rot: float = 1.0
    root: float = 0.02
    pos: float = 1.0
    bone: float = 1.0
    aux: float = 1.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _bone_lengths(p: torch.Tensor, bones: list[tuple[int, int]]) -> torch.Tensor:
    """(B, 22, 3) -> (B, len(bones)); the sqrt floor keeps the gradient finite at length 0."""
    i = [a for a, _ in bones]
    j = [b for _, b in bones]
    d = p[:, i] - p[:, j]
    return torch.sqrt((d * d).sum(-1) + 1e-12)


def bone_symmetry_loss(pos: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference of right and left bone lengths, (B, 22, 3) -> scalar."""
    return (_bone_lengths(pos, _RIGHT) - _bone_lengths(pos, _LEFT)).abs().mean()


def bpg_loss(
    output: dict[str, torch.Tensor],
    target_rot6d: torch.Tensor,
    target_pos: torch.Tensor,
    offsets: torch.Tensor,
    weights: LossWeights | None = None,
    no_bone_loss: bool = False,
    pos_frame: str = "root",
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Total loss and its unweighted parts.

    output: the model's dict (``rot6d`` (B, 22, 6), optional ``aux_pos`` (B, 22, 3));
    target_rot6d (B, 22, 6) local 6D (joint 0 global root); target_pos (B, 22, 3) joint
    positions in any frame that differs from the body frame by a translation (made
    root-relative here); offsets (B or 1, 22, 3) the sample's rest skeleton; pos_frame (a
    POS_FRAMES key) the joint both position sets are made relative to for ``pos``.
    """
    if pos_frame not in POS_FRAMES:
        raise ValueError(f"pos_frame {pos_frame!r}: expected one of {sorted(POS_FRAMES)}")
    w = weights or LossWeights()
    pred = output["rot6d"]
    target = target_pos - target_pos[:, :1]
    pred_pos = forward_kinematics(sixd_to_matrix(pred), offsets)
    j = POS_FRAMES[pos_frame]
    parts = {
        "rot": (pred - target_rot6d).abs().mean(),
        "root": (pred[:, 0] - target_rot6d[:, 0]).abs().mean(),
        "pos": ((pred_pos - pred_pos[:, j:j + 1]) - (target - target[:, j:j + 1])).abs().mean(),
    }
    total = w.rot * parts["rot"] + w.root * parts["root"] + w.pos * parts["pos"]
    aux = output.get("aux_pos")
    if aux is not None:
        parts["aux"] = (aux - target).abs().mean()
        parts["bone"] = bone_symmetry_loss(aux)
        total = total + w.aux * parts["aux"]
        if not no_bone_loss:
            total = total + w.bone * parts["bone"]
    return total, parts


def model_loss(
    model: nn.Module,
    output: dict[str, torch.Tensor],
    target_rot6d: torch.Tensor,
    target_pos: torch.Tensor,
    offsets: torch.Tensor,
    weights: LossWeights | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """:func:`bpg_loss` with ``no_bone_loss`` read from the model's config (ablation flag)."""
    flag = bool(getattr(getattr(model, "config", None), "no_bone_loss", False))
    return bpg_loss(output, target_rot6d, target_pos, offsets, weights, no_bone_loss=flag)


def make_loss(
    name: str, weights: LossWeights | None = None, pos_frame: str = "root"
) -> Callable[[dict[str, torch.Tensor], dict[str, torch.Tensor]], tuple[torch.Tensor, dict]]:
    """``loss(output, batch) -> (total, parts)`` for the registry model ``name``.

    ``batch`` holds ``rot6d`` (B, 22, 6), ``pos`` (B, 22, 3) and ``offsets`` (B, 22, 3) (the
    keys of models/dataset.py). ``no_bone_loss`` is on for names ending in ``no_bone_loss``.
    """
    no_bone = name.endswith("no_bone_loss")

    def loss(output: dict[str, torch.Tensor],
             batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        return bpg_loss(output, batch["rot6d"], batch["pos"], batch["offsets"], weights,
                        no_bone_loss=no_bone, pos_frame=pos_frame)

    return loss
