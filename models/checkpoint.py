"""Training checkpoints: what ``bpg train --resume`` needs to continue a run exactly.

A checkpoint (``last.pt``, ``best.pt``) is one ``torch.save``d dict, written atomically,
loadable with ``weights_only=True``: model, optimizer and scheduler state, the RNG states of
every rank, the sampler position, the counters, and the run's options. Its keys are fixed by
a test (tests/test_train.py resumes a checkpoint written before this module existed), because
running sweeps resume from them: add keys, never rename or drop one.

On ``--resume`` the recipe must be the one the run started with: options left unset (None)
are taken from the checkpoint, an explicit different value is refused (:func:`resolve_recipe`,
:func:`check_resume`).
"""

from __future__ import annotations

import io
import math
import os
import random
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from bpg.models.distributed import Dist, gather
from bpg.runtime.io.atomic import atomic_write

if TYPE_CHECKING:
    from bpg.models.train import TrainOptions

CHECKPOINT_FORMAT = "bpg-checkpoint"
CHECKPOINT_VERSION = 1
#: Number of training samples of a run that names no budget (docs/training.md).
DEFAULT_SAMPLES = 2_000_000
#: Options outside the checkpoint's ``options`` record (how to run, not what is trained).
NOT_RECORDED = ("resume", "stop_after", "progress")
#: Options an exact resume needs unchanged, compared as stored.
FIXED_ON_RESUME = ("batch", "lr", "schedule", "seed", "warmup", "samples", "amp", "model_set")

#: Recipe keys whose default changed with the version-2 split (2026-12-16): the default of a
#: new run, and the value a checkpoint written before the key existed was trained with.
#: ``None`` in TrainOptions means "the default, or the checkpoint's value on --resume".
RECIPE_DEFAULTS: dict[str, tuple[Any, Any]] = {
    "train_split": ("train_v2", "train"),
    "val_split": ("val_v2", "val"),
    "val_select": ("domains", "frames"),
    "sampler": ("uniform", "uniform"),
    "group_power": (0.5, 0.5),
    "domain_shares": ("", ""),
    "augment": ("yaw", "yaw"),
    "pos_frame": ("root", "root"),
    "pos_weight": (1.0, 1.0),
}


# --------------------------------------------------------------------------- RNG state


def rng_state() -> dict:
    """torch / numpy / python RNG states, as plain tensors, lists and ints (weights_only-safe)."""
    import torch

    np_state = np.random.get_state()
    py = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]),
                  float(np_state[4])],
        "python": [py[0], list(py[1]), py[2]],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    import torch

    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], np.array(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    p = state["python"]
    random.setstate((p[0], tuple(p[1]), p[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# --------------------------------------------------------------------------- files


def save_checkpoint(path: str | os.PathLike, ckpt: dict) -> Path:
    """torch.save to a temporary file beside ``path`` and rename (never a half-written file)."""
    import torch

    def write(f) -> None:
        buf = io.BytesIO()
        torch.save(ckpt, buf)
        f.write(buf.getvalue())

    return atomic_write(path, write)


def load_checkpoint_dict(path: str | os.PathLike, map_location: str = "cpu") -> dict:
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - re-raised with the path
        raise ValueError(f"{path}: unreadable checkpoint ({e})") from e
    if not isinstance(ckpt, dict) or "model_state" not in ckpt:
        raise ValueError(f"{path}: not a bpg checkpoint (no model_state)")
    return ckpt


# --------------------------------------------------------------------------- the run's state


@dataclass
class TrainState:
    """What a training step changes and a checkpoint restores."""

    model: Any
    optimizer: Any
    scheduler: Any
    sampler: Any
    step: int = 0
    samples_seen: int = 0
    best_val: float = float("inf")
    metrics: dict = field(default_factory=dict)


@dataclass
class RunRecord:
    """What a checkpoint says about its run that no step changes."""

    model_name: str
    model_config: dict
    total_steps: int
    rest_offsets: np.ndarray
    fps: float
    window: int
    training_data: str
    options: dict
    world_size: int
    sampler_info: dict


def checkpoint_dict(state: TrainState, run: RunRecord, dist: Dist) -> dict:
    """The checkpoint of ``state``; a collective when distributed (every rank calls it)."""
    import torch

    states = gather(dist, rng_state())
    rng = dict(states[0])
    rng["per_rank"] = states
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "model_name": run.model_name,
        "model_config": run.model_config,
        "model_state": {k: v.detach().cpu() for k, v in state.model.state_dict().items()},
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict(),
        "rng": rng,
        "sampler": state.sampler.state_dict(),
        "step": state.step,
        "total_steps": run.total_steps,
        "samples_seen": state.samples_seen,
        "best_val_mpjpe": state.best_val,
        "rest_offsets": torch.from_numpy(run.rest_offsets.copy()),
        "fps": run.fps,
        "window": run.window,
        "training_data": run.training_data,
        "metrics": state.metrics,
        "options": run.options,
        "world_size": run.world_size,
        "sampler_info": run.sampler_info,
    }


def write_checkpoint(path: Path, state: TrainState, run: RunRecord, dist: Dist) -> None:
    """Every rank calls it (the RNG states are gathered); rank 0 writes the file."""
    ckpt = checkpoint_dict(state, run, dist)
    if dist.main:
        save_checkpoint(path, ckpt)


def restore(state: TrainState, ckpt: dict, dist: Dist) -> None:
    """Load a checkpoint into ``state``: weights, optimizer, schedule, sampler, counters and
    this rank's RNG state (the run must have as many ranks as the one that wrote it)."""
    state.model.load_state_dict(ckpt["model_state"])
    state.optimizer.load_state_dict(ckpt["optimizer"])
    state.scheduler.load_state_dict(ckpt["scheduler"])
    state.sampler.load_state_dict(ckpt["sampler"])
    state.step = int(ckpt["step"])
    state.samples_seen = int(ckpt["samples_seen"])
    state.best_val = float(ckpt.get("best_val_mpjpe", float("inf")))
    state.metrics = dict(ckpt.get("metrics", {}))
    ranks = ckpt["rng"].get("per_rank")
    if ranks is not None and len(ranks) != dist.world:
        raise ValueError(f"checkpoint has {len(ranks)} ranks, this run {dist.world}")
    set_rng_state(ranks[dist.rank] if ranks else ckpt["rng"])


# --------------------------------------------------------------------------- the recipe


def _normalise_recipe(key: str, value: Any) -> Any:
    """Comparable form of a recipe value (old checkpoints stored augment as a bool)."""
    if key == "augment":
        from bpg.models.augment import normalise_augment

        return normalise_augment(value)
    if key in ("train_split", "val_split") and value is not None:
        from bpg.models.splits import canonical_split

        return canonical_split(value)
    if key in ("group_power", "pos_weight") and value is not None:
        return float(value)
    if key == "domain_shares":
        from bpg.models.sampling import parse_shares

        return sorted(parse_shares(value or "").items())
    return value


def resolve_recipe(opt: TrainOptions, saved: dict | None) -> None:
    """Fill the options left at None (RECIPE_DEFAULTS) from the checkpoint on --resume, or the
    defaults for a new run; refuse an explicit value that differs from the checkpoint's."""
    from bpg.models.augment import normalise_augment
    from bpg.models.sampling import SAMPLERS, parse_shares
    from bpg.models.validation import VAL_SELECTS

    for key, (default, legacy) in RECIPE_DEFAULTS.items():
        mine = getattr(opt, key)
        if saved is None:
            value = default if mine is None else mine
        else:
            before = saved.get(key, legacy)
            if before is None:
                before = legacy
            if mine is not None and _normalise_recipe(key, mine) != _normalise_recipe(
                    key, before):
                raise ValueError(
                    f"--resume with {key}={mine!r} but the run was started with {before!r}: "
                    "an exact resume needs the same recipe")
            value = before
        if key == "augment":
            value = normalise_augment(value)
        setattr(opt, key, value)
    if opt.val_select not in VAL_SELECTS:
        raise ValueError(f"--val-select {opt.val_select!r}: expected one of {VAL_SELECTS}")
    if opt.sampler not in SAMPLERS:
        raise ValueError(f"--sampler {opt.sampler!r}: expected one of {SAMPLERS}")
    from bpg.models.losses import POS_FRAMES

    if opt.pos_frame not in POS_FRAMES:
        raise ValueError(f"--pos-frame {opt.pos_frame!r}: expected one of {sorted(POS_FRAMES)}")
    if not (math.isfinite(float(opt.pos_weight)) and float(opt.pos_weight) > 0):
        raise ValueError(f"--pos-weight {opt.pos_weight!r}: expected a finite number > 0")
    if opt.domain_shares and opt.sampler != "balanced":
        raise ValueError("--domain-shares needs --sampler balanced")
    parse_shares(opt.domain_shares)


def check_resume(opt: TrainOptions, ckpt: dict, path: Path) -> None:
    """Refuse to continue ``ckpt`` with another model or another fixed option; an unset
    budget (``--samples``) is the run's own."""
    if ckpt.get("model_name") != opt.config:
        raise ValueError(f"{path} is a {ckpt.get('model_name')!r} run, not {opt.config!r}")
    saved = ckpt.get("options", {})
    if opt.samples is None:
        opt.samples = int(saved.get("samples") or DEFAULT_SAMPLES)
    for key in FIXED_ON_RESUME:
        if key in saved and saved[key] != getattr(opt, key):
            raise ValueError(
                f"--resume with {key}={getattr(opt, key)!r} but the run was started with "
                f"{saved[key]!r}: an exact resume needs the same recipe"
            )


def open_run(opt: TrainOptions, last_path: Path, verbose: bool = True) -> dict | None:
    """The checkpoint ``--resume`` continues (None: a new run), after the checks that it may;
    every option left unset is then filled in, from that checkpoint or the defaults."""
    ckpt = load_checkpoint_dict(last_path) if opt.resume and last_path.is_file() else None
    resolve_recipe(opt, ckpt.get("options", {}) if ckpt is not None else None)
    if ckpt is not None:
        check_resume(opt, ckpt, last_path)
    elif opt.resume and verbose:
        print(f"bpg train: --resume but no {last_path}; starting a new run", file=sys.stderr)
    if opt.samples is None:
        opt.samples = DEFAULT_SAMPLES
    return ckpt
