"""Named models, and the checkpoint format that rebuilds them.

Checkpoint: ``{"model_name": str, "model_config": dict, "model_state": state_dict, ...}``;
``model_spec`` gives the first two, so a checkpoint alone is enough to rebuild the network.
"""

from __future__ import annotations

import dataclasses
import json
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


#: BPG config fields added after checkpoints were written with them absent: field -> (the
#: stored config -> the value that checkpoint was built with). A field is only filled in when
#: absent, so every checkpoint rebuilds the network it was trained as.
_FIELDS_ADDED_LATER: dict[str, Callable[[dict], Any]] = {
    # 2026-12-16: no_temporal became one SCI extractor of the pyramid's size; before, it was
    # the plain CNN (docs/model.md, "Ablation switches")
    "temporal_ablation": lambda cfg: "plain" if cfg.get("no_temporal") else "sci_matched",
}


def checkpoint_config(ckpt: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint's ``model_config`` with the fields added since it was written set to
    what it was built with; ``build_model(ckpt["model_name"], **result)`` rebuilds it."""
    cfg = dict(ckpt["model_config"])
    if MODELS.get(ckpt["model_name"], (None,))[0] is BPG:
        for key, value_of in _FIELDS_ADDED_LATER.items():
            if key not in cfg:
                cfg[key] = value_of(cfg)
    return cfg


def load_checkpoint(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild a model from a checkpoint file; returned in eval mode with the dict."""
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    model = build_model(ckpt["model_name"], **checkpoint_config(ckpt))
    model.load_state_dict(ckpt["model_state"])
    return model.eval(), ckpt


def parse_variant(spec: str) -> tuple[str, dict[str, Any]]:
    """"edge@channels=24,node_steps=8" -> ("edge", {"channels": 24, "node_steps": 8})."""
    name, _, rest = spec.partition("@")
    overrides: dict[str, Any] = {}
    for key, _, value in (kv.partition("=") for kv in rest.split(",") if kv):
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:  # a bare word is a string: temporal_ablation=plain
            overrides[key] = value
    return name, overrides


class TupleOutputs(nn.Module):
    """A model whose dict output is returned as a tuple of its values (what torch.onnx.export
    takes)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.model(x).values())


def parameter_table(spec: str) -> dict[str, int]:
    """Parameter count of a registry model (``name[@field=value,...]``), in total and per
    top-level part."""
    name, overrides = parse_variant(spec)
    model = build_model(name, **overrides)
    table = {"total": count_parameters(model)}
    table.update({part: count_parameters(m) for part, m in model.named_children()})
    return table


if __name__ == "__main__":  # python -m bpg.models.registry [name[@field=value,...] ...]
    import sys

    for name in sys.argv[1:] or list(MODELS):
        print(name, parameter_table(name))
