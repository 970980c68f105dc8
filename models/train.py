"""``bpg train``: train BPG, AvatarPoser, an ablation or the trivial baseline on the motion cache.

One recipe for every network (see docs/training.md): Adam, a global batch of 128, linear warm-up
then cosine decay of the learning rate (``--schedule cosine``, the default for short budgets) or
the paper's MultiStepLR halving every 60k steps (``--schedule multistep``), gradient-norm clip 1,
yaw augmentation. The budget is counted in training samples seen (``--samples``).

This module holds the options, the CLI and :func:`train`, the loop: a batch, a step, a log row,
validation, checkpoints. Checkpoints (``last.pt`` every ``--ckpt-every`` steps and at the end,
``best.pt`` at the best validation MPJPE) hold everything ``--resume`` needs to continue
exactly; models/checkpoint.py writes and restores them and decides what a run continues
(``open_run``: the recipe and compatibility checks). Validation and the ``best.pt`` criterion
are models/validation.py, ``log.csv``, the progress bar and ``summary.json``
models/run_log.py, the trivial baseline's whole path models/baselines.py, one process or
several (``torchrun``: DistributedDataParallel, rank 0 writes the files) models/distributed.py.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from bpg.models import distributed
from bpg.models.checkpoint import (
    DEFAULT_SAMPLES,
    NOT_RECORDED,
    RunRecord,
    TrainState,
    open_run,
    restore,
    seed_everything,
    write_checkpoint,
)
from bpg.models.run_log import TrainingLog, run_summary
from bpg.models.validation import VAL_SELECTS, validate_and_select, validation_plan
from bpg.runtime.io.atomic import atomic_write_text

#: Defaults of the shared recipe (docs/training.md explains the choice).
DEFAULT_LR = 1e-3
DEFAULT_BATCH = 128
PAPER_LR = 1e-4
PAPER_MILESTONE_STEPS = 60_000
AMP_MODES = ("off", "bf16")


def flag(help: str, **argparse: Any) -> dict:
    """The metadata that makes a TrainOptions field a ``bpg train`` flag, ``--name-with-dashes``
    (``argparse``: the add_argument keywords besides the default, which is the field's)."""
    return {"help": help, **argparse}


@dataclass
class TrainOptions:
    """What ``bpg train`` runs; the fields with a ``flag`` are its command line, the rest are
    for callers (tests, benchmarks). Unset (None) recipe options: checkpoint.RECIPE_DEFAULTS."""

    config: str = field(metadata=flag(
        "model name: edge, paper, avatarposer, edge-no_* ablations, trivial", required=True))
    data: str = field(default="cache", metadata=flag(
        "motion cache directory (default: cache)"))
    out: str | None = field(default=None, metadata=flag(
        "run directory (default: runs/CONFIG)"))
    samples: int | None = field(default=None, metadata=flag(
        f"budget in training samples seen (default {DEFAULT_SAMPLES:,})", type=int))
    batch: int = field(default=DEFAULT_BATCH, metadata=flag(
        "global batch size, split over ranks (default 128)", type=int))
    lr: float = field(default=DEFAULT_LR, metadata=flag(
        f"peak learning rate (default {DEFAULT_LR:g}; paper {PAPER_LR:g})", type=float))
    schedule: str = field(default="cosine", metadata=flag(
        "cosine: warm-up + cosine decay (default); multistep: paper, halve every 60k steps",
        choices=["cosine", "multistep", "constant"]))
    warmup: float = field(default=0.02, metadata=flag(
        "warm-up fraction (cosine)", type=float))
    clip: float = field(default=1.0, metadata=flag(
        "gradient-norm clip (0: off)", type=float))
    weight_decay: float = 0.0
    threads: int | None = field(default=None, metadata=flag("torch CPU threads", type=int))
    resume: bool = field(default=False, metadata=flag(
        "continue OUT/last.pt exactly", action="store_true"))
    #: a fine-tune: weights (and input standardisation) from this checkpoint, of the same
    #: config; a fresh optimiser, schedule and sampler over --samples
    init: str | None = field(default=None, metadata=flag(
        "start from this checkpoint's weights (same config; fresh optimiser and schedule)"))
    ckpt_every: int = field(default=500, metadata=flag(
        "checkpoint every N steps", type=int))
    seed: int = field(default=0, metadata=flag(None, type=int))
    #: comma-separated augmentations (bpg.models.augment), "none"; True/False = "yaw"/"none"
    augment: str | bool | None = field(default=None, metadata=flag(
        "comma-separated augmentations (default yaw; none = off); docs/training.md lists "
        "them with their ranges"))
    window: int = 40
    val_every: int = field(default=1000, metadata=flag(
        "validate every N steps", type=int))
    val_samples: int = field(default=4096, metadata=flag(
        "fixed validation subsample (frames)", type=int))
    log_every: int = field(default=20, metadata=flag("CSV row every N steps", type=int))
    train_split: str | None = field(default=None, metadata=flag(
        "split name (bpg.models.splits) or a .txt list of stems (default train_v2; `train` is "
        "the version-1 list; on --resume: the run's)"))
    val_split: str | None = field(default=None, metadata=flag(
        "validation split name or .txt list (default val_v2; version 1: val)"))
    val_select: str | None = field(default=None, metadata=flag(
        "best.pt criterion: domains = mean of the per-domain val MPJPEs (default), frames = "
        "frame mean of one subsample (version-1 runs)", choices=VAL_SELECTS))
    sampler: str | None = field(default=None, metadata=flag(
        "uniform: every frame once per epoch (default); balanced: weighted by content x style "
        "group (docs/training.md)", choices=["uniform", "balanced"]))
    group_power: float | None = field(default=None, metadata=flag(
        "balanced: a group's mass = its frames ** POWER (default 0.5; 1 = uniform frames, "
        "0 = every group alike)", type=float))
    domain_shares: str | None = field(default=None, metadata=flag(
        "balanced: fixed sample shares, e.g. dataset-1=0.3 (others share the rest)"))
    pos_frame: str | None = field(default=None, metadata=flag(
        "origin of the position loss: root (pelvis, default) or head (the joint the metrics "
        "pin; docs/training.md)", choices=["root", "head"]))
    pos_weight: float | None = field(default=None, metadata=flag(
        "weight of the position loss (default 1.0)", type=float))
    device: str = field(default="auto", metadata=flag(
        "auto (CUDA if available), cpu or cuda"))
    amp: str = field(default="off", metadata=flag(
        "bf16: forward under bfloat16 autocast (AMX/tensor-core matmuls; the loss, gradients "
        "and weights stay fp32). Default off", choices=list(AMP_MODES)))
    stop_after: int | None = None  # stop after this step without a final checkpoint (tests)
    progress: bool = True  # --no-progress
    model_set: dict = field(default_factory=dict)  # config fields replaced (--set KEY=VALUE)

    def __post_init__(self) -> None:
        # the input window is the network's (``--set window=N``): the data's windows follow it
        if "window" in self.model_set:
            self.window = int(self.model_set["window"])

    @property
    def out_dir(self) -> Path:
        return Path(self.out or os.path.join("runs", self.config))


ModelFactory = Callable[[str], Any]
LossFn = Callable[[dict, dict], tuple]


def model_config_of(model) -> dict:
    """The JSON-able config that ``registry.build_model(name, **config)`` rebuilds from
    (a module outside the registry, e.g. a test's, gives its ``config`` dict)."""
    from bpg.models.registry import model_spec

    if hasattr(model, "model_name"):
        return dict(model_spec(model)["model_config"])
    cfg = getattr(model, "config", {}) or {}
    return dict(cfg.to_dict() if hasattr(cfg, "to_dict") else cfg)


def make_scheduler(optimizer, opt: TrainOptions, total_steps: int):
    """LambdaLR of the chosen schedule (a pure function of the step, so it resumes exactly)."""
    import torch

    if opt.schedule == "multistep":
        milestones = list(range(PAPER_MILESTONE_STEPS, max(total_steps, 1), PAPER_MILESTONE_STEPS))
        return torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=milestones, gamma=0.5)
    if opt.schedule == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
    if opt.schedule != "cosine":
        raise ValueError(f"unknown schedule {opt.schedule!r} (cosine, multistep, constant)")
    warm = max(1, int(round(opt.warmup * total_steps)))
    final = 0.01

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        progress = min(1.0, (step - warm) / max(1, total_steps - warm))
        return final + (1 - final) * 0.5 * (1 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def fit_input_standardizer(model, train_ds, opt: TrainOptions, count: int = 20_000) -> None:
    """Fit the model's input standardisation (if it has one) on fixed training windows,
    augmented like training (models/input_frame.py). The yaw angles and augmentation draws
    come from their own stream (epoch 10**6), so training's are unchanged; windows with
    motion augmentations are built in chunks (their FK path needs more memory per window)."""
    from bpg.models.augment import check_augment, draw
    from bpg.models.dataset import fixed_subsample, random_yaw
    from bpg.models.input_frame import fit_standardizer

    if getattr(model, "input_frame", None) is None:
        return
    names = check_augment(opt.augment)
    idx = fixed_subsample(len(train_ds), count, seed=opt.seed)
    yaw = random_yaw(opt.seed, 10**6, 0, 0, len(idx)) if "yaw" in names else None
    if draw(names, opt.seed, 10**6, 0, 0, 1, train_ds.window) is None:
        fit_standardizer(model, train_ds.batch(idx, yaw=yaw)["x"])
        return
    chunk, parts = 1024, []
    for i in range(0, len(idx), chunk):
        sel = idx[i : i + chunk]
        aug = draw(names, opt.seed, 10**6, i, 0, len(sel), train_ds.window)
        parts.append(train_ds.batch(sel, None if yaw is None else yaw[i : i + chunk], aug)["x"])
    fit_standardizer(model, np.concatenate(parts))


# --------------------------------------------------------------------------- training


def start_process(opt: TrainOptions):
    """This process's (Dist, device, per-rank batch), after the option checks that need no
    data: the AMP mode, the thread count, the batch's split over the ranks."""
    import torch

    if opt.amp not in AMP_MODES:
        raise ValueError(f"--amp {opt.amp!r}: expected off or bf16")
    if opt.threads:
        torch.set_num_threads(int(opt.threads))
    dist = distributed.init_distributed(distributed.device_kind(opt.device))
    device = distributed.pick_device(opt.device, dist.local_rank)
    if opt.batch % dist.world:
        raise ValueError(f"--batch {opt.batch} is not divisible by the world size {dist.world}")
    return dist, device, opt.batch // dist.world


def build_network(opt: TrainOptions, model_factory: ModelFactory | None,
                  resume_ckpt: dict | None):
    """The network to train: the factory's (tests), the one a resumed run was started as
    (its checkpoint's config, registry.checkpoint_config), or the registry's with --set."""
    from bpg.models.registry import build_model, checkpoint_config

    if model_factory is not None:
        return model_factory(opt.config)
    if resume_ckpt is not None:
        return build_model(opt.config, **checkpoint_config(resume_ckpt))
    if opt.init:
        return init_network(opt)
    return build_model(opt.config, **opt.model_set)


def init_network(opt: TrainOptions):
    """The network of the checkpoint ``opt.init`` with its weights, for a fine-tune: the same
    registry config (``--set`` must not change it), standardisation statistics included."""
    from bpg.models.registry import build_model, load_checkpoint

    model, ckpt = load_checkpoint(opt.init)
    if ckpt.get("model_name") != opt.config:
        raise ValueError(f"--init {opt.init}: a {ckpt.get('model_name')!r} checkpoint, the run "
                         f"trains {opt.config!r}")
    wanted = build_model(opt.config, **opt.model_set)
    if model_config_of(wanted) != model_config_of(model):
        raise ValueError(f"--init {opt.init}: its network config differs from this run's "
                         "(--set must give the checkpoint's config)")
    return model.train()


def start_or_resume(opt: TrainOptions, train_ds, training_data: str, dist, device,
                    model_factory: ModelFactory | None, loss_fn: LossFn | None,
                    resume_ckpt: dict | None):
    """Model, optimiser, schedule and sampler, fresh (seeded, input standardisation fitted)
    or restored from ``resume_ckpt``; returns (TrainState, RunRecord, loss function)."""
    import torch
    from bpg.models.losses import LossWeights, make_loss
    from bpg.models.sampling import make_sampler, parse_shares

    seed_everything(opt.seed)
    model = build_network(opt, model_factory, resume_ckpt).to(device)
    loss = loss_fn or make_loss(opt.config, LossWeights(pos=float(opt.pos_weight)),
                                pos_frame=opt.pos_frame)
    optimizer = torch.optim.Adam(model.parameters(), lr=opt.lr, weight_decay=opt.weight_decay)
    total_steps = max(1, math.ceil(opt.samples / opt.batch))
    sampler, sampler_info = make_sampler(
        opt.sampler, train_ds.names, train_ds.lengths, seed=opt.seed, rank=dist.rank,
        world=dist.world, group_power=float(opt.group_power),
        domain_shares=parse_shares(opt.domain_shares))
    if dist.main and opt.progress:
        print("bpg train: sampler " + opt.sampler + ": " + ", ".join(
            f"{d} {v['frame_share']:.1%} of frames -> {v['sampled_share']:.1%} of samples"
            for d, v in sampler_info.items()), file=sys.stderr)
    state = TrainState(model, optimizer, make_scheduler(optimizer, opt, total_steps), sampler)
    if resume_ckpt is not None:
        restore(state, resume_ckpt, dist)
    else:
        if not opt.init:  # a fine-tune keeps the statistics it was trained with
            fit_input_standardizer(model, train_ds, opt)
        # dropout streams differ per rank; the weights are identical (DDP broadcasts rank 0's)
        torch.manual_seed(opt.seed * 1000 + 1 + dist.rank)
    run = RunRecord(
        model_name=opt.config, model_config=model_config_of(model), total_steps=total_steps,
        rest_offsets=train_ds.rest_offsets, fps=train_ds.fps, window=opt.window,
        training_data=training_data, world_size=dist.world, sampler_info=sampler_info,
        options={k: v for k, v in asdict(opt).items()  # init only where given (the v1 layout)
                 if k not in NOT_RECORDED and not (k == "init" and v is None)})
    return state, run, loss


def next_batch(sampler, train_ds, aug_names, opt: TrainOptions, rank: int, size: int,
               device) -> dict:
    """The next training batch of this rank, augmented, as tensors on ``device``."""
    import torch
    from bpg.models.augment import draw
    from bpg.models.dataset import random_yaw

    idx, (ep, pos) = sampler.next_batch(size)
    yaw = random_yaw(opt.seed, ep, pos, rank, len(idx)) if "yaw" in aug_names else None
    aug = draw(aug_names, opt.seed, ep, pos, rank, len(idx), opt.window)
    return {k: torch.from_numpy(v).to(device, non_blocking=True)
            for k, v in train_ds.batch(idx, yaw, aug).items()}


def train_step(net, state: TrainState, batch: dict, loss, opt: TrainOptions) -> tuple[Any, dict]:
    """One optimisation step on a batch of tensors, counted in ``state``; (total loss, loss
    parts). A non-finite loss stops the run."""
    import torch

    bf16 = opt.amp == "bf16"
    with torch.autocast(batch["x"].device.type, dtype=torch.bfloat16, enabled=bf16):
        out = net(batch["x"])
    if bf16:
        out = {k: v.float() for k, v in out.items()}
    total, parts = loss(out, batch)
    state.optimizer.zero_grad(set_to_none=True)
    total.backward()
    if opt.clip and opt.clip > 0:
        torch.nn.utils.clip_grad_norm_(state.model.parameters(), opt.clip)
    state.optimizer.step()
    state.scheduler.step()
    state.step += 1
    state.samples_seen += opt.batch
    if not math.isfinite(float(total.detach())):
        raise FloatingPointError(f"loss is {float(total)} at step {state.step}; lower --lr")
    return total, parts


def due(step: int, every: int, total_steps: int) -> bool:
    return step % every == 0 or step == total_steps


def train(
    opt: TrainOptions,
    model_factory: ModelFactory | None = None,
    loss_fn: LossFn | None = None,
    return_model: bool = False,
) -> dict:
    """Train one configuration; returns the summary dict (also written as summary.json).

    ``return_model`` adds the trained module under ``"model"`` to the returned dict (tests).
    """
    from bpg.models.augment import check_augment
    from bpg.models.baselines import TRIVIAL, train_trivial
    from bpg.models.dataset import load_train_val

    t_start = time.time()
    dist, device, local_batch = start_process(opt)
    if opt.config == TRIVIAL:  # fitted from training statistics, not trained
        return train_trivial(opt, started=t_start, write=dist.main)
    last_path, best_path = opt.out_dir / "last.pt", opt.out_dir / "best.pt"
    resume_ckpt = open_run(opt, last_path, verbose=dist.main)
    aug_names = check_augment(opt.augment)
    train_ds, val_ds, training_data = load_train_val(opt.data, opt.train_split, opt.val_split,
                                                     opt.window, verbose=dist.main)
    state, run, loss = start_or_resume(opt, train_ds, training_data, dist, device,
                                       model_factory, loss_fn, resume_ckpt)
    net = distributed.wrap(state.model, dist, device)
    val_plan = None if val_ds is None else validation_plan(val_ds, opt.val_samples,
                                                           opt.val_select)
    log = TrainingLog(opt, state, run.total_steps, val_plan.columns if val_plan else
                      ["val_mpjpe"], resumed=resume_ckpt is not None, main=dist.main)

    net.train()
    while state.step < run.total_steps:
        t0 = time.time()
        batch = next_batch(state.sampler, train_ds, aug_names, opt, dist.rank, local_batch,
                           device)
        total, parts = train_step(net, state, batch, loss, opt)
        log.step(state, total, parts, seconds=time.time() - t0)
        if val_plan is not None and due(state.step, opt.val_every, run.total_steps):
            if validate_and_select(state, val_ds, val_plan, device, dist):
                write_checkpoint(best_path, state, run, dist)
            log.validated(state)
        log.end_step()
        if state.step % opt.ckpt_every == 0 and state.step < run.total_steps:
            write_checkpoint(last_path, state, run, dist)
        if opt.stop_after is not None and state.step >= opt.stop_after:  # a "kill" (tests)
            distributed.barrier(dist)
            log.close()
            return {"stopped_at": state.step}
    log.close()

    write_checkpoint(last_path, state, run, dist)
    if val_plan is None:
        write_checkpoint(best_path, state, run, dist)
    distributed.barrier(dist)
    summary = run_summary(opt, state, run, dist, device, log.session_samples_per_s(state),
                          time.time() - t_start)
    if dist.main:
        atomic_write_text(opt.out_dir / "summary.json", json.dumps(summary, indent=2))
    return {**summary, "model": state.model} if return_model else summary


# --------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Every TrainOptions field with a ``flag``, then the three flags that set a field
    indirectly (``--no-augment``, ``--no-progress``, ``--set``)."""
    for f in fields(TrainOptions):
        if f.metadata:
            kw = dict(f.metadata)
            if not kw.get("required"):
                kw["default"] = f.default
            p.add_argument("--" + f.name.replace("_", "-"), **kw)
    p.add_argument("--no-augment", action="store_true", help="same as --augment none")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="replace a field of the model's config (repeatable; JSON values), "
                        "e.g. --set res_blocks=2 --set non_local=true")


def parse_model_set(items: list[str] | None) -> dict:
    """``["res_blocks=2", "non_local=true"]`` -> {"res_blocks": 2, "non_local": True}.

    Values are JSON (numbers, true/false); anything else is taken as a string.
    """
    out: dict = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def options_from_args(args: argparse.Namespace) -> TrainOptions:
    values = {f.name: getattr(args, f.name) for f in fields(TrainOptions) if f.metadata}
    if args.no_augment:
        values["augment"] = "none"
    return TrainOptions(**values, progress=not args.no_progress,
                        model_set=parse_model_set(args.set))


def run(args: argparse.Namespace) -> int:
    try:
        summary = train(options_from_args(args))
    except (FileNotFoundError, ValueError) as e:
        print(f"bpg train: {e}", file=sys.stderr)
        return 2
    finally:
        distributed.shutdown()
    if int(os.environ.get("RANK", "0")) == 0:
        keys = ("config", "steps", "samples_seen", "best_val_mpjpe",
                "train_samples_per_s_this_session", "wall_s_this_session")
        print(json.dumps({k: summary.get(k) for k in keys}))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bpg train")
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
