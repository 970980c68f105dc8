"""What a training run leaves beside its checkpoints: ``log.csv`` rows and the machine
description that ``summary.json`` (and ``bpg eval``'s report) carry."""

from __future__ import annotations

import csv
import io
import os
import platform
from pathlib import Path

from bpg.runtime.io.atomic import atomic_write_text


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
