"""AvatarPoser (Jiang et al., ECCV 2022), the main baseline, as its paper and code describe it.

Linear 54 -> 256, a 3-layer Transformer encoder (8 heads, feed-forward 2048) over the 40-frame
window, the last token, and two MLP heads: 6 values of root orientation, 126 for the other 21
joints (its size: docs/model.md). Same input and output convention as models/bpg.py, without
the auxiliary position head (no ``aux_pos`` key).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn as nn
from bpg.models.input_frame import input_frame_of
from bpg.runtime.features import FEATURE_DIM
from bpg.runtime.skeleton import NUM_JOINTS


@dataclass
class AvatarPoserConfig:
    """Widths of the published model."""

    window: int = 40
    width: int = 256
    layers: int = 3
    heads: int = 8
    feedforward: int = 2048
    dropout: float = 0.1  # torch's TransformerEncoderLayer default, as the original uses
    canonical_heading: bool = False  # as BPGConfig: the shared input frame (input_frame.py)
    standardize: bool = False

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _last_token(layer: nn.TransformerEncoderLayer, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)[:, -1]`` computed for the last token only (post-norm layer, no mask).

    Only the last token's output is used, so the final layer needs its query alone; keys and
    values still come from the whole window. Same result, fewer FLOPs per sample (docs/model.md).
    """
    q = x[:, -1:]
    a = layer.self_attn(q, x, x, need_weights=False)[0]
    h = layer.norm1(q + layer.dropout1(a))
    ff = layer.linear2(layer.dropout(layer.activation(layer.linear1(h))))
    return layer.norm2(h + layer.dropout2(ff))[:, 0]


class AvatarPoser(nn.Module):
    """Sensor window (B, W, 54) -> {"rot6d": (B, 22, 6)}."""

    def __init__(self, cfg: AvatarPoserConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or AvatarPoserConfig()
        self.config = cfg
        w = cfg.width
        self.embed = nn.Linear(FEATURE_DIM, w)
        layer = nn.TransformerEncoderLayer(w, cfg.heads, cfg.feedforward, cfg.dropout,
                                           batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.layers, enable_nested_tensor=False)
        self.root_head = nn.Sequential(nn.Linear(w, w), nn.ReLU(), nn.Linear(w, 6))
        self.joint_head = nn.Sequential(nn.Linear(w, w), nn.ReLU(),
                                        nn.Linear(w, 6 * (NUM_JOINTS - 1)))
        self.input_frame = input_frame_of(cfg)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        yaw = None
        if self.input_frame is not None:
            x, yaw = self.input_frame.prepare(x)
        h = self.embed(x)
        layers = self.encoder.layers
        for layer in layers[:-1]:
            h = layer(h)
        h = _last_token(layers[-1], h)  # the current (last) frame's token
        rot = torch.cat([self.root_head(h), self.joint_head(h)], 1)
        out = {"rot6d": rot.reshape(-1, NUM_JOINTS, 6)}
        return out if self.input_frame is None else self.input_frame.finish(out, yaw)
