"""Validation during training: head-pinned MPJPE on fixed frames of the validation split, and
the criterion ``best.pt`` follows (docs/training.md, "Outputs")."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from bpg.models import distributed
from bpg.runtime.rotations import sixd_to_matrix
from bpg.runtime.skeleton import HEAD_JOINT, NUM_JOINTS
from bpg.runtime.tools.metrics import head_pinned

if TYPE_CHECKING:
    from bpg.models.checkpoint import TrainState
    from bpg.models.distributed import Dist

VAL_SELECTS = ("domains", "frames")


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
    return np.concatenate(outs) if outs else np.zeros((0, NUM_JOINTS, 6), np.float32)


def head_pinned_error_cm(rot6d: np.ndarray, batch: dict) -> np.ndarray:
    """Per-frame MPJPE [cm] of predictions vs targets, root translation by head pinning."""
    local = sixd_to_matrix(rot6d.astype(np.float64))
    true = batch["pos"].astype(np.float64)
    pos, _ = head_pinned(local, batch["offsets"].astype(np.float64), true[:, HEAD_JOINT])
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
    chunks = []
    for i in range(0, len(plan.idx), chunk):
        batch = val_ds.batch(plan.idx[i : i + chunk])
        chunks.append(head_pinned_error_cm(predict_rot6d(model, batch["x"], device), batch))
    errors_cm = np.concatenate(chunks)
    per_domain = {d: float(errors_cm[plan.domain == d].mean()) for d in plan.domains}
    criterion = (float(np.mean(list(per_domain.values()))) if plan.select == "domains"
                 else float(errors_cm.mean()))
    out = {"val_mpjpe": criterion, "val_frames": int(len(errors_cm)), "val_select": plan.select}
    out.update({f"val_mpjpe_{d}": v for d, v in per_domain.items()})
    return out


def validate_and_select(state: TrainState, val_ds, plan: ValPlan, device: Any,
                        dist: Dist) -> bool:
    """Validate on rank 0 and keep the best in ``state``; True (on every rank) when it
    improved, i.e. when ``best.pt`` is to be written."""
    improved = False
    if dist.main:
        state.metrics = validate(state.model, val_ds, plan, device)
        improved = state.metrics["val_mpjpe"] < state.best_val
        if improved:
            state.best_val = state.metrics["val_mpjpe"]
            state.metrics["best_val_mpjpe"] = state.best_val
    flag = distributed.broadcast(dist, [improved, state.best_val])
    state.best_val = float(flag[1])
    return bool(flag[0])
