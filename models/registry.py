"""Named models, and the checkpoint format that rebuilds them.

Checkpoint: ``{"model_name": str, "model_config": dict, "model_state": state_dict, ...}``;
``model_spec`` gives the first two, so a checkpoint alone is enough to rebuild the network.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
from bpg.models.avatarposer import AvatarPoser, AvatarPoserConfig
from bpg.models.bpg import BPG, EDGE, EDGE_LARGE, PAPER, BPGConfig

_ABLATIONS = ("no_spatial", "no_temporal", "no_pyramid", "no_feature_integration",
              "vanilla_gcn", "no_bone_loss")


def _bpg(base: BPGConfig, **flags: bool) -> tuple[type, Callable[[], Any]]:
    return BPG, lambda: dataclasses.replace(base, **flags)


#: name -> (model class, default config factory)
MODELS: dict[str, tuple[type, Callable[[], Any]]] = {
    "edge": _bpg(EDGE),
    "paper": _bpg(PAPER),
    "edge-large": _bpg(EDGE_LARGE),
    "avatarposer": (AvatarPoser, AvatarPoserConfig),
    **{f"edge-{a}": _bpg(EDGE, **{a: True}) for a in _ABLATIONS},
}


def build_model(name: str, **overrides: Any) -> nn.Module:
    """The named model, with config fields replaced by ``overrides``."""
    if name not in MODELS:
        raise KeyError(f"unknown model {name!r}; known: {sorted(MODELS)}")
    cls, default = MODELS[name]
    base = default()
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(base)})
    if unknown:
        raise ValueError(f"{name}: unknown config field(s) {unknown}; known: "
                         f"{[f.name for f in dataclasses.fields(base)]}")
    cfg = dataclasses.replace(base, **overrides)
    model = cls(cfg)
    model.model_name = name
    return model


def model_spec(model: nn.Module) -> dict[str, Any]:
    """{"model_name", "model_config"} (JSON-able) that ``build_model`` turns back into it."""
    return {"model_name": model.model_name, "model_config": model.config.to_dict()}


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


def load_checkpoint(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild a model from a checkpoint file; returned in eval mode with the dict."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    model = build_model(ckpt["model_name"], **ckpt["model_config"])
    model.load_state_dict(ckpt["model_state"])
    return model.eval(), ckpt


def parameter_table(name: str) -> dict[str, int]:
    """Parameter count of a registry model, in total and per top-level part."""
    model = build_model(name)
    table = {"total": count_parameters(model)}
    table.update({part: count_parameters(m) for part, m in model.named_children()})
    return table


if __name__ == "__main__":  # python -m bpg.models.registry [names...]: the documented counts
    import sys

    for name in sys.argv[1:] or list(MODELS):
        print(name, parameter_table(name))
