"""What a training run leaves beside its checkpoints: ``log.csv`` rows, the progress bar, and
``summary.json`` with the machine description that it (and ``bpg eval``'s report) carry."""

from __future__ import annotations

import csv
import io
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bpg.runtime.io.atomic import atomic_write_text

if TYPE_CHECKING:
    from bpg.models.checkpoint import RunRecord, TrainState
    from bpg.models.distributed import Dist
    from bpg.models.train import TrainOptions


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


def machine_info() -> dict:
    """CPU model, core count, Python, platform, torch version and GPU (if any)."""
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


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def log_row(state: TrainState, total: Any, samples_per_s: float,
            parts: dict | None = None) -> dict:
    """A log.csv row of the step just taken (without the validation columns)."""
    row = {"step": state.step, "samples": state.samples_seen, "loss": _fmt(float(total.detach()))}
    row.update({k: _fmt(float(v.detach() if hasattr(v, "detach") else v))
                for k, v in (parts or {}).items()})
    row.update({"lr": _fmt(state.scheduler.get_last_lr()[0]),
                "samples_per_s": f"{samples_per_s:.1f}"})
    return row


class TrainingLog:
    """A training session's ``log.csv`` (a row every ``log_every`` steps, at each validation
    and at the last step), its progress bar and its throughput. Rank 0 writes; the others
    only count."""

    def __init__(self, opt: TrainOptions, state: TrainState, total_steps: int,
                 val_columns: list[str], resumed: bool, main: bool) -> None:
        out = opt.out_dir
        if main:
            out.mkdir(parents=True, exist_ok=True)
        self.csv = CsvLog(out / "log.csv", state.step if resumed else None) if main else None
        self.bar = None
        if opt.progress and main:
            from tqdm import tqdm

            self.bar = tqdm(total=total_steps, initial=state.step, desc=f"train {opt.config}",
                            unit="step", dynamic_ncols=True, file=sys.stderr)
        self.every, self.batch, self.total_steps = opt.log_every, opt.batch, total_steps
        self.val_columns = val_columns
        self.window_start, self.window_samples, self.samples_per_s = time.time(), 0, 0.0
        self.train_seconds, self.samples_at_start = 0.0, state.samples_seen
        self.row: dict | None = None
        self.total: Any = None

    def step(self, state: TrainState, total: Any, parts: dict, seconds: float) -> None:
        """Count the step just taken (``seconds`` of batch and update); start its row on a
        logging step."""
        self.window_samples += self.batch
        self.train_seconds += seconds
        self.row, self.total = None, total
        if state.step % self.every == 0 or state.step == self.total_steps:
            now = time.time()
            self.samples_per_s = self.window_samples / max(now - self.window_start, 1e-9)
            self.window_start, self.window_samples = now, 0
            self.row = {**log_row(state, total, self.samples_per_s, parts),
                        **{c: "" for c in self.val_columns}}
            if self.bar is not None:
                self.bar.set_postfix(loss=f"{float(total.detach()):.4f}",
                                     sps=f"{self.samples_per_s:.0f}")

    def validated(self, state: TrainState) -> None:
        """Add this step's validation metrics (rank 0 has them) to its row."""
        if self.csv is not None:
            self.row = self.row or log_row(state, self.total, self.samples_per_s)
            self.row.update({c: f"{state.metrics[c]:.4f}" for c in self.val_columns})

    def end_step(self) -> None:
        if self.row is not None and self.csv is not None:
            self.csv.write(self.row)
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def session_samples_per_s(self, state: TrainState) -> float:
        """Training samples per second of this session, batch and update time only."""
        return (state.samples_seen - self.samples_at_start) / max(self.train_seconds, 1e-9)


def run_summary(opt: TrainOptions, state: TrainState, run: RunRecord, dist: Dist, device: Any,
                samples_per_s: float, wall_s: float) -> dict:
    """``summary.json`` of a finished run (its keys are what bench/ and docs read)."""
    import torch

    return {
        "config": opt.config,
        "steps": state.step,
        "samples_seen": state.samples_seen,
        "budget_samples": opt.samples,
        "batch": opt.batch,
        "lr": opt.lr,
        "schedule": opt.schedule,
        "amp": opt.amp,
        "train_split": opt.train_split,
        "val_split": opt.val_split,
        "val_select": opt.val_select,
        "sampler": opt.sampler,
        "sampler_info": run.sampler_info,
        "augment": opt.augment,
        "world_size": dist.world,
        "device": str(device),
        "threads": torch.get_num_threads(),
        "best_val_mpjpe": state.best_val if math.isfinite(state.best_val) else None,
        "metrics": state.metrics,
        "train_samples_per_s_this_session": samples_per_s,
        "wall_s_this_session": wall_s,
        "training_data": run.training_data,
        "machine": machine_info(),
        "command": " ".join(sys.argv),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
