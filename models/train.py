"""``bpg train``: train BPG, AvatarPoser, an ablation or the trivial baseline on the motion cache.

One recipe for every network (see docs/training.md): Adam, a global batch of 128, linear warm-up
then cosine decay of the learning rate (``--schedule cosine``, the default for short budgets) or
the paper's MultiStepLR halving every 60k steps (``--schedule multistep``), gradient-norm clip 1,
yaw augmentation. The budget is counted in training samples seen (``--samples``).

Checkpoints (``last.pt`` every ``--ckpt-every`` steps and at the end, ``best.pt`` at the best
validation MPJPE) are written atomically and hold everything ``--resume`` needs to continue
exactly: model, optimizer, scheduler, the RNG states of every rank and the sampler position.

Launched with ``torchrun`` (RANK / WORLD_SIZE in the environment) it runs DistributedDataParallel
(gloo on CPU, nccl on CUDA); each rank reads its shard of the sampler, rank 0 writes the files.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import platform
import random
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from bpg.runtime.io_utils import atomic_write, atomic_write_text
from bpg.runtime.metrics import head_pinned
from bpg.runtime.rotations import sixd_to_matrix
from bpg.runtime.skeleton import SENSOR_JOINTS

CHECKPOINT_FORMAT = "bpg-checkpoint"
CHECKPOINT_VERSION = 1
HEAD = SENSOR_JOINTS[0]

#: Defaults of the shared recipe (docs/training.md explains the choice).
DEFAULT_LR = 1e-3
DEFAULT_BATCH = 128
DEFAULT_SAMPLES = 2_000_000
PAPER_LR = 1e-4
PAPER_MILESTONE_STEPS = 60_000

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
}
VAL_SELECTS = ("domains", "frames")


@dataclass
class TrainOptions:
    config: str
    data: str = "cache"
    out: str | None = None
    samples: int | None = None
    batch: int = DEFAULT_BATCH
    lr: float = DEFAULT_LR
    schedule: str = "cosine"
    warmup: float = 0.02
    clip: float = 1.0
    weight_decay: float = 0.0
    threads: int | None = None
    resume: bool = False
    ckpt_every: int = 500
    seed: int = 0
    #: comma-separated augmentations (bpg.models.augment), "none"; True/False = "yaw"/"none"
    augment: str | bool | None = None
    window: int = 40
    val_every: int = 1000
    val_samples: int = 4096
    log_every: int = 20
    train_split: str | None = None  # default train_v2 (RECIPE_DEFAULTS)
    val_split: str | None = None  # default val_v2
    #: best.pt follows the mean of the per-domain val MPJPEs ("domains") or the frame mean
    val_select: str | None = None
    sampler: str | None = None  # uniform | balanced (bpg.models.sampling)
    group_power: float | None = None  # balanced: group mass = frames ** group_power
    domain_shares: str | None = None  # balanced: "dataset-1=0.3" fixes domain shares
    device: str = "auto"
    amp: str = "off"  # "bf16": forward under torch.autocast (bfloat16 matmuls), loss in fp32
    stop_after: int | None = None  # stop after this step without a final checkpoint (tests)
    progress: bool = True
    model_set: dict = field(default_factory=dict)  # config fields replaced (--set KEY=VALUE)
    extra: dict = field(default_factory=dict)

    @property
    def out_dir(self) -> Path:
        return Path(self.out or os.path.join("runs", self.config))


# --------------------------------------------------------------------------- distributed


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    enabled: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> Dist:
    """Initialise torch.distributed when launched by torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return Dist(rank=rank, world=world, local_rank=local, enabled=True)


def _pick_device(opt: TrainOptions, local_rank: int):
    import torch

    kind = opt.device
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cuda":
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device(kind)


# --------------------------------------------------------------------------- model and loss


ModelFactory = Callable[[str], Any]
LossFn = Callable[[dict, dict], tuple]


def default_model_factory(name: str):
    from bpg.models.registry import build_model

    return build_model(name)


def default_loss(name: str) -> LossFn:
    """The project's loss (bpg.models.losses) adapted to ``loss(out, batch) -> (total, parts)``."""
    from bpg.models import losses

    return losses.make_loss(name) if hasattr(losses, "make_loss") else losses.loss_for(name)


def model_config_of(model) -> dict:
    """The JSON-able config that ``registry.build_model(name, **config)`` rebuilds from."""
    try:
        from bpg.models.registry import model_spec

        return dict(model_spec(model)["model_config"])
    except (ImportError, AttributeError, TypeError, KeyError):
        cfg = getattr(model, "config", {}) or {}
        return dict(cfg.to_dict() if hasattr(cfg, "to_dict") else cfg)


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


# --------------------------------------------------------------------------- checkpoints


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


# --------------------------------------------------------------------------- validation


def predict_rot6d(model, x: np.ndarray, device, batch: int = 512) -> np.ndarray:
    """Run a model (eval mode, no grad) on windows (N, window, 54) -> (N, 22, 6) numpy."""
    import torch

    was_training = model.training
    model.eval()
    outs = []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            xb = torch.from_numpy(np.ascontiguousarray(x[i : i + batch])).to(device)
            outs.append(model(xb)["rot6d"].float().cpu().numpy())
    model.train(was_training)
    return np.concatenate(outs) if outs else np.zeros((0, 22, 6), np.float32)


def head_pinned_error_cm(rot6d: np.ndarray, batch: dict) -> np.ndarray:
    """Per-frame MPJPE [cm] of predictions vs targets, root translation by head pinning."""
    local = sixd_to_matrix(rot6d.astype(np.float64))
    true = batch["pos"].astype(np.float64)
    pos, _ = head_pinned(local, batch["offsets"].astype(np.float64), true[:, HEAD])
    return np.linalg.norm(pos - true, axis=-1).mean(-1) * 100.0


@dataclass
class ValPlan:
    """The fixed validation frames and how their errors become the selection criterion.

    ``select="frames"``: one subsample of ``count`` frames over the whole set, criterion =
    its frame mean (the version-1 rule). ``"domains"``: a subsample of up to ``count`` frames
    of each domain (dataset-1, dataset-2, ...), criterion = the mean of the domains' frame
    means, so the small dataset-1 weighs as much as dataset-2. Either way every domain's own
    frame mean is reported as ``val_mpjpe_<domain>``.
    """

    idx: np.ndarray  # sorted sample indices
    domain: np.ndarray  # domain name of each of them
    domains: tuple[str, ...]
    select: str

    @property
    def columns(self) -> list[str]:
        return ["val_mpjpe"] + [f"val_mpjpe_{d}" for d in self.domains]


def validation_plan(val_ds, count: int, select: str = "domains") -> ValPlan:
    from bpg.models.dataset import fixed_subsample
    from bpg.models.splits import domain_of

    if select not in VAL_SELECTS:
        raise ValueError(f"--val-select {select!r}: expected one of {VAL_SELECTS}")
    seq_dom = np.array([domain_of(n) for n in val_ds.names])
    frame_dom = seq_dom[val_ds.seq_of_frame]
    domains = tuple(sorted(set(seq_dom.tolist())))
    if select == "frames":
        idx = fixed_subsample(len(val_ds), count)
    else:
        parts = []
        for d in domains:
            where = np.flatnonzero(frame_dom == d)
            parts.append(where[fixed_subsample(len(where), count)])
        idx = np.sort(np.concatenate(parts))
    return ValPlan(idx=idx, domain=frame_dom[idx], domains=domains, select=select)


def validate(model, val_ds, plan: ValPlan | np.ndarray, device,
             chunk: int = 1024) -> dict[str, float]:
    """Head-pinned MPJPE [cm] on the plan's fixed validation frames: ``val_mpjpe`` (the
    selection criterion), ``val_mpjpe_<domain>`` (each domain's frame mean), ``val_frames``.
    A bare index array is the version-1 plan (one frame mean)."""
    if not isinstance(plan, ValPlan):
        idx = np.asarray(plan)
        plan = ValPlan(idx=idx, domain=np.full(len(idx), "all"), domains=(), select="frames")
    errs = []
    for i in range(0, len(plan.idx), chunk):
        b = val_ds.batch(plan.idx[i : i + chunk])
        errs.append(head_pinned_error_cm(predict_rot6d(model, b["x"], device), b))
    e = np.concatenate(errs)
    per = {d: float(e[plan.domain == d].mean()) for d in plan.domains}
    crit = float(np.mean(list(per.values()))) if plan.select == "domains" else float(e.mean())
    out = {"val_mpjpe": crit, "val_frames": int(len(e)), "val_select": plan.select}
    out.update({f"val_mpjpe_{d}": v for d, v in per.items()})
    return out


# --------------------------------------------------------------------------- CSV log


class CsvLog:
    """Append-only CSV; on resume, rows after the resumed step are dropped (they were lost)."""

    def __init__(self, path: Path, resume_step: int | None) -> None:
        self.path = path
        self.fields: list[str] | None = None
        if resume_step is not None and path.is_file():
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
                fields = rows[0].keys() if rows else None
            if fields:
                self.fields = list(fields)
                kept = [r for r in rows if int(r["step"]) <= resume_step]
                buf = io.StringIO()
                w = csv.DictWriter(buf, fieldnames=self.fields)
                w.writeheader()
                w.writerows(kept)
                atomic_write_text(path, buf.getvalue())
        elif path.exists():
            path.unlink()

    def write(self, row: dict) -> None:
        if self.fields is None:
            self.fields = list(row)
            with open(self.path, "w", newline="") as f:
                csv.DictWriter(f, fieldnames=self.fields).writeheader()
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(
                {k: row.get(k, "") for k in self.fields}
            )


# --------------------------------------------------------------------------- training


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform()}
    try:
        import torch

        info["torch"] = torch.__version__
        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return info


def _normalise_recipe(key: str, value: Any) -> Any:
    """Comparable form of a recipe value (old checkpoints stored augment as a bool)."""
    if key == "augment":
        from bpg.models.augment import normalise_augment

        return normalise_augment(value)
    if key in ("train_split", "val_split") and value is not None:
        from bpg.models.splits import canonical_split

        return canonical_split(value)
    if key == "group_power" and value is not None:
        return float(value)
    if key == "domain_shares":
        from bpg.models.sampling import parse_shares

        return sorted(parse_shares(value or "").items())
    return value


def resolve_recipe(opt: TrainOptions, saved: dict | None) -> None:
    """Fill the options left at None (RECIPE_DEFAULTS) from the checkpoint on --resume, or the
    defaults for a new run; refuse an explicit value that differs from the checkpoint's."""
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
            from bpg.models.augment import normalise_augment

            value = normalise_augment(value)
        setattr(opt, key, value)
    if opt.val_select not in VAL_SELECTS:
        raise ValueError(f"--val-select {opt.val_select!r}: expected one of {VAL_SELECTS}")
    from bpg.models.sampling import SAMPLERS, parse_shares

    if opt.sampler not in SAMPLERS:
        raise ValueError(f"--sampler {opt.sampler!r}: expected one of {SAMPLERS}")
    if opt.domain_shares and opt.sampler != "balanced":
        raise ValueError("--domain-shares needs --sampler balanced")
    parse_shares(opt.domain_shares)


def train(
    opt: TrainOptions,
    model_factory: ModelFactory | None = None,
    loss_fn: LossFn | None = None,
    return_model: bool = False,
) -> dict:
    """Train one configuration; returns the summary dict (also written as summary.json).

    ``return_model`` adds the trained module under ``"model"`` to the returned dict (tests).
    """
    import torch
    from bpg.models.dataset import (
        WindowDataset,
        load_sequences,
        random_yaw,
    )
    from bpg.models.sampling import make_sampler, parse_shares

    t_start = time.time()
    if opt.amp not in ("off", "bf16"):  # before any data is loaded
        raise ValueError(f"--amp {opt.amp!r}: expected off or bf16")
    if opt.threads:
        torch.set_num_threads(int(opt.threads))
    kind = opt.device if opt.device != "auto" else (
        "cuda" if torch.cuda.is_available() else "cpu")
    dist_info = init_distributed(kind)
    device = _pick_device(opt, dist_info.local_rank)
    out = opt.out_dir
    last_path, best_path = out / "last.pt", out / "best.pt"
    if opt.batch % dist_info.world:
        raise ValueError(
            f"--batch {opt.batch} is not divisible by the world size {dist_info.world}")
    local_batch = opt.batch // dist_info.world
    resume_ckpt = None
    if opt.resume and last_path.is_file() and opt.config != "trivial":
        resume_ckpt = load_checkpoint_dict(last_path)
    resolve_recipe(opt, resume_ckpt.get("options", {}) if resume_ckpt is not None else None)
    from bpg.models.augment import check_augment
    from bpg.models.augment import draw as draw_augment

    aug_names = check_augment(opt.augment)

    # -- data
    train_seqs = load_sequences(opt.data, opt.train_split)
    train_ds = WindowDataset(train_seqs, window=opt.window)
    del train_seqs
    val_ds = None
    try:
        val_ds = WindowDataset(load_sequences(opt.data, opt.val_split), window=opt.window)
    except (FileNotFoundError, KeyError, ValueError) as e:
        if dist_info.main:
            print(f"bpg train: no validation data ({e}); best.pt follows the last step",
                  file=sys.stderr)
    training_data = (
        f"{Path(opt.data)} split {opt.train_split!r}: {len(train_ds.names)} sequences, "
        f"{len(train_ds)} frames at {train_ds.fps:g} fps"
    )

    if opt.config == "trivial":
        from bpg.models.baselines import fit_trivial, trivial_checkpoint

        model = fit_trivial(train_ds)
        metrics = validate(model, val_ds, validation_plan(val_ds, opt.val_samples,
                                                          opt.val_select), "cpu") \
            if val_ds is not None else {}
        ckpt = trivial_checkpoint(model, train_ds, training_data, metrics)
        summary = {"config": "trivial", "steps": 0, "samples_seen": 0, "metrics": metrics,
                   "best_val_mpjpe": metrics.get("val_mpjpe"),
                   "wall_s_this_session": time.time() - t_start, "training_data": training_data,
                   "machine": machine_info(), "command": " ".join(sys.argv)}
        if dist_info.main:
            save_checkpoint(last_path, ckpt)
            save_checkpoint(best_path, ckpt)
            atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
            print(json.dumps(metrics))
        return summary

    # -- model, optimiser, schedule
    seed_everything(opt.seed)
    if model_factory is None:
        from bpg.models.registry import build_model

        model = build_model(opt.config, **opt.model_set).to(device)
    else:
        model = model_factory(opt.config).to(device)
    model_config = model_config_of(model)
    loss = loss_fn or default_loss(opt.config)
    optimizer = torch.optim.Adam(model.parameters(), lr=opt.lr, weight_decay=opt.weight_decay)

    if resume_ckpt is not None:
        if resume_ckpt.get("model_name") != opt.config:
            raise ValueError(
                f"{last_path} is a {resume_ckpt.get('model_name')!r} run, not {opt.config!r}")
        saved = resume_ckpt.get("options", {})
        if opt.samples is None:
            opt.samples = int(saved.get("samples") or DEFAULT_SAMPLES)
        for key in ("batch", "lr", "schedule", "seed", "warmup", "samples", "amp",
                    "model_set"):
            if key in saved and saved[key] != getattr(opt, key):
                raise ValueError(
                    f"--resume with {key}={getattr(opt, key)!r} but the run was started with "
                    f"{saved[key]!r}: an exact resume needs the same recipe"
                )
    elif opt.resume and dist_info.main:
        print(f"bpg train: --resume but no {last_path}; starting a new run", file=sys.stderr)
    if opt.samples is None:
        opt.samples = DEFAULT_SAMPLES
    total_steps = max(1, math.ceil(opt.samples / opt.batch))
    scheduler = make_scheduler(optimizer, opt, total_steps)
    sampler, sampler_info = make_sampler(
        opt.sampler, train_ds.names, train_ds.lengths, seed=opt.seed, rank=dist_info.rank,
        world=dist_info.world, group_power=float(opt.group_power),
        domain_shares=parse_shares(opt.domain_shares))
    if dist_info.main and opt.progress:
        print("bpg train: sampler " + opt.sampler + ": " + ", ".join(
            f"{d} {v['frame_share']:.1%} of frames -> {v['sampled_share']:.1%} of samples"
            for d, v in sampler_info.items()), file=sys.stderr)
    step, samples_seen, best_val = 0, 0, float("inf")
    metrics: dict = {}
    if resume_ckpt is not None:
        model.load_state_dict(resume_ckpt["model_state"])
        optimizer.load_state_dict(resume_ckpt["optimizer"])
        scheduler.load_state_dict(resume_ckpt["scheduler"])
        sampler.load_state_dict(resume_ckpt["sampler"])
        step = int(resume_ckpt["step"])
        samples_seen = int(resume_ckpt["samples_seen"])
        best_val = float(resume_ckpt.get("best_val_mpjpe", float("inf")))
        metrics = dict(resume_ckpt.get("metrics", {}))
        ranks = resume_ckpt["rng"].get("per_rank")
        if ranks is not None and len(ranks) != dist_info.world:
            raise ValueError(f"checkpoint has {len(ranks)} ranks, this run {dist_info.world}")
        set_rng_state(ranks[dist_info.rank] if ranks else resume_ckpt["rng"])
    else:
        fit_input_standardizer(model, train_ds, opt)
        # dropout streams differ per rank; the weights are identical (DDP broadcasts rank 0's)
        torch.manual_seed(opt.seed * 1000 + 1 + dist_info.rank)

    net = model
    if dist_info.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(model, device_ids=[device.index] if device.type == "cuda" else None)

    val_plan = validation_plan(val_ds, opt.val_samples, opt.val_select) \
        if val_ds is not None else None
    val_cols = val_plan.columns if val_plan is not None else ["val_mpjpe"]
    if dist_info.main:
        out.mkdir(parents=True, exist_ok=True)
    log = CsvLog(out / "log.csv", step if resume_ckpt is not None else None) \
        if dist_info.main else None

    def checkpoint_dict() -> dict:
        states = [rng_state()]
        if dist_info.enabled:
            import torch.distributed as dist

            states = [None] * dist_info.world
            dist.all_gather_object(states, rng_state())
        rng = dict(states[0])
        rng["per_rank"] = states
        return {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "model_name": opt.config,
            "model_config": model_config,
            "model_state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "rng": rng,
            "sampler": sampler.state_dict(),
            "step": step,
            "total_steps": total_steps,
            "samples_seen": samples_seen,
            "best_val_mpjpe": best_val,
            "rest_offsets": torch.from_numpy(train_ds.rest_offsets.copy()),
            "fps": train_ds.fps,
            "window": opt.window,
            "training_data": training_data,
            "metrics": metrics,
            "options": {k: v for k, v in asdict(opt).items()
                        if k not in ("extra", "resume", "stop_after", "progress")},
            "world_size": dist_info.world,
            "sampler_info": sampler_info,
        }

    def write_ckpt(path: Path) -> None:
        ckpt = checkpoint_dict()  # collective when distributed: every rank calls it
        if dist_info.main:
            save_checkpoint(path, ckpt)

    def barrier() -> None:
        if dist_info.enabled:
            import torch.distributed as dist

            dist.barrier()

    bar = None
    if opt.progress and dist_info.main:
        from tqdm import tqdm

        bar = tqdm(total=total_steps, initial=step, desc=f"train {opt.config}", unit="step",
                   dynamic_ncols=True, file=sys.stderr)
    net.train()
    use_amp = opt.amp == "bf16"
    t_window, n_window = time.time(), 0
    sps = 0.0
    train_wall = 0.0
    while step < total_steps:
        t0 = time.time()
        idx, (ep, pos) = sampler.next_batch(local_batch)
        yaw = random_yaw(opt.seed, ep, pos, dist_info.rank, len(idx)) \
            if "yaw" in aug_names else None
        aug = draw_augment(aug_names, opt.seed, ep, pos, dist_info.rank, len(idx), opt.window)
        b = train_ds.batch(idx, yaw, aug)
        tb = {k: torch.from_numpy(v).to(device, non_blocking=True) for k, v in b.items()}
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp):
            out_t = net(tb["x"])
        if use_amp:
            out_t = {k: v.float() for k, v in out_t.items()}
        total, parts = loss(out_t, tb)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        if opt.clip and opt.clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), opt.clip)
        optimizer.step()
        scheduler.step()
        step += 1
        samples_seen += opt.batch
        n_window += opt.batch
        train_wall += time.time() - t0
        if not math.isfinite(float(total.detach())):
            raise FloatingPointError(f"loss is {float(total)} at step {step}; lower --lr")

        row = None
        if step % opt.log_every == 0 or step == total_steps:
            now = time.time()
            sps = n_window / max(now - t_window, 1e-9)
            t_window, n_window = now, 0
            row = {"step": step, "samples": samples_seen, "loss": _fmt(float(total.detach()))}
            row.update({k: _fmt(float(v.detach() if hasattr(v, "detach") else v))
                        for k, v in parts.items()})
            row.update({"lr": _fmt(scheduler.get_last_lr()[0]), "samples_per_s": f"{sps:.1f}"})
            row.update({c: "" for c in val_cols})
            if bar is not None:
                bar.set_postfix(loss=f"{float(total.detach()):.4f}", sps=f"{sps:.0f}")
        if val_ds is not None and (step % opt.val_every == 0 or step == total_steps):
            if dist_info.main:
                metrics = validate(model, val_ds, val_plan, device)
                if row is None:
                    row = {"step": step, "samples": samples_seen,
                           "loss": _fmt(float(total.detach())),
                           "lr": _fmt(scheduler.get_last_lr()[0]), "samples_per_s": f"{sps:.1f}"}
                row.update({c: f"{metrics[c]:.4f}" for c in val_cols})
                improved = metrics["val_mpjpe"] < best_val
                if improved:
                    best_val = metrics["val_mpjpe"]
                    metrics["best_val_mpjpe"] = best_val
            else:
                improved = False
            if dist_info.enabled:
                import torch.distributed as dist

                flag = [improved, best_val]
                dist.broadcast_object_list(flag, src=0)
                improved, best_val = bool(flag[0]), float(flag[1])
            if improved:
                write_ckpt(best_path)
        if row is not None and log is not None:
            log.write(row)
        if bar is not None:
            bar.update(1)
        if step % opt.ckpt_every == 0 and step < total_steps:
            write_ckpt(last_path)
        if opt.stop_after is not None and step >= opt.stop_after:
            barrier()
            if bar is not None:
                bar.close()
            return {"stopped_at": step}
    if bar is not None:
        bar.close()
    write_ckpt(last_path)
    if val_ds is None:
        write_ckpt(best_path)
    barrier()
    summary = {
        "config": opt.config,
        "steps": step,
        "samples_seen": samples_seen,
        "budget_samples": opt.samples,
        "batch": opt.batch,
        "lr": opt.lr,
        "schedule": opt.schedule,
        "amp": opt.amp,
        "train_split": opt.train_split,
        "val_split": opt.val_split,
        "val_select": opt.val_select,
        "sampler": opt.sampler,
        "sampler_info": sampler_info,
        "augment": opt.augment,
        "world_size": dist_info.world,
        "device": str(device),
        "threads": torch.get_num_threads(),
        "best_val_mpjpe": best_val if math.isfinite(best_val) else None,
        "metrics": metrics,
        "train_samples_per_s_this_session": (
            (samples_seen - (int(resume_ckpt["samples_seen"]) if resume_ckpt else 0))
            / max(train_wall, 1e-9)),
        "wall_s_this_session": time.time() - t_start,
        "training_data": training_data,
        "machine": machine_info(),
        "command": " ".join(sys.argv),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if dist_info.main:
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    if return_model:
        summary["model"] = model
    return summary


# --------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True,
                   help="model name: edge, paper, avatarposer, edge-no_* ablations, trivial")
    p.add_argument("--data", default="cache", help="motion cache directory (default: cache)")
    p.add_argument("--out", default=None, help="run directory (default: runs/CONFIG)")
    p.add_argument("--samples", type=int, default=None,
                   help=f"budget in training samples seen (default {DEFAULT_SAMPLES:,})")
    p.add_argument("--batch", type=int, default=DEFAULT_BATCH,
                   help="global batch size, split over ranks (default 128)")
    p.add_argument("--lr", type=float, default=DEFAULT_LR,
                   help=f"peak learning rate (default {DEFAULT_LR:g}; paper {PAPER_LR:g})")
    p.add_argument("--schedule", choices=["cosine", "multistep", "constant"], default="cosine",
                   help="cosine: warm-up + cosine decay (default); multistep: paper, halve "
                        "every 60k steps")
    p.add_argument("--warmup", type=float, default=0.02, help="warm-up fraction (cosine)")
    p.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip (0: off)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--resume", action="store_true", help="continue OUT/last.pt exactly")
    p.add_argument("--ckpt-every", type=int, default=500, help="checkpoint every N steps")
    p.add_argument("--val-every", type=int, default=1000, help="validate every N steps")
    p.add_argument("--val-samples", type=int, default=4096,
                   help="fixed validation subsample (frames)")
    p.add_argument("--log-every", type=int, default=20, help="CSV row every N steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-split", default=None,
                   help="split name (bpg.models.splits) or a .txt list of stems (default "
                        "train_v2; `train` is the version-1 list; on --resume: the run's)")
    p.add_argument("--val-split", default=None,
                   help="validation split name or .txt list (default val_v2; version 1: val)")
    p.add_argument("--val-select", choices=VAL_SELECTS, default=None,
                   help="best.pt criterion: domains = mean of the per-domain val MPJPEs "
                        "(default), frames = frame mean of one subsample (version-1 runs)")
    p.add_argument("--sampler", choices=["uniform", "balanced"], default=None,
                   help="uniform: every frame once per epoch (default); balanced: weighted "
                        "by content x style group (docs/training.md)")
    p.add_argument("--group-power", type=float, default=None,
                   help="balanced: a group's mass = its frames ** POWER (default 0.5; 1 = "
                        "uniform frames, 0 = every group alike)")
    p.add_argument("--domain-shares", default=None,
                   help="balanced: fixed sample shares, e.g. dataset-1=0.3 (others share "
                        "the rest)")
    p.add_argument("--augment", default=None,
                   help="comma-separated augmentations (default yaw; none = off); "
                        "docs/training.md lists them with their ranges")
    p.add_argument("--no-augment", action="store_true", help="same as --augment none")
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu or cuda")
    p.add_argument("--amp", choices=["off", "bf16"], default="off",
                   help="bf16: forward under bfloat16 autocast (AMX/tensor-core matmuls; the "
                        "loss, gradients and weights stay fp32). Default off")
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



def options_from_args(args: argparse.Namespace) -> TrainOptions:
    return TrainOptions(
        model_set=parse_model_set(args.set),
        config=args.config, data=args.data, out=args.out, samples=args.samples,
        batch=args.batch, lr=args.lr, schedule=args.schedule, warmup=args.warmup,
        clip=args.clip, threads=args.threads, resume=args.resume, ckpt_every=args.ckpt_every,
        seed=args.seed, augment="none" if args.no_augment else args.augment,
        val_every=args.val_every, val_select=args.val_select, sampler=args.sampler,
        group_power=args.group_power, domain_shares=args.domain_shares,
        val_samples=args.val_samples, log_every=args.log_every, device=args.device,
        progress=not args.no_progress, train_split=args.train_split, val_split=args.val_split,
        amp=args.amp,
    )


def run(args: argparse.Namespace) -> int:
    try:
        summary = train(options_from_args(args))
    except (FileNotFoundError, ValueError) as e:
        print(f"bpg train: {e}", file=sys.stderr)
        return 2
    finally:
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()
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
