"""What every results run records besides its numbers (machine, versions, load), and pinning."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
#: ISA flags that matter for onnxruntime's / torch's kernels; the full list is kept too.
KEY_FLAGS = (
    "sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl", "avx512_vnni",
    "avx_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_int8", "amx_bf16",
)


def cpu_info() -> dict[str, Any]:
    """CPU model name, logical core count, ISA flags and cache sizes from /proc/cpuinfo."""
    first: dict[str, str] = {}  # each key's value for the first CPU
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        key, _, val = line.partition(":")
        first.setdefault(key.strip(), val.strip())
    flags = first.get("flags", "").split()
    return {
        "model": first.get("model name", "unknown"),
        "logical_cores": os.cpu_count(),
        "cores_available": sorted(os.sched_getaffinity(0)),
        "key_flags": [f for f in KEY_FLAGS if f in flags],
        "flags": " ".join(flags),
        "cache": first.get("cache size", ""),
        "machine": platform.machine(),
        "kernel": platform.release(),
    }


def cache_bytes() -> int | None:
    """Last-level cache size as /proc/cpuinfo reports it ("cache size"), bytes."""
    text = cpu_info().get("cache", "")
    parts = text.split()
    if len(parts) == 2 and parts[0].isdigit():
        return int(parts[0]) * {"KB": 1024, "MB": 2**20}.get(parts[1].upper(), 1)
    return None


def versions() -> dict[str, str]:
    """Versions of the interpreter and of the numerical packages (absent ones omitted)."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("numpy", "onnxruntime", "onnx", "torch"):
        mod = sys.modules.get(name)
        if mod is not None:  # the loaded module is the truth
            out[name] = str(getattr(mod, "__version__", "?"))
            continue
        try:  # without importing it (the soak process must stay torch-free)
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def git_commit() -> str:
    """HEAD commit of the checkout (with ``-dirty`` if bench/ has uncommitted changes)."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT,
                              capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "bench"], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (head or "unknown") + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def other_load() -> list[str]:
    """The busiest other processes right now (``ps``), so a noisy run explains itself."""
    try:
        out = subprocess.run(["ps", "-eo", "pid,pcpu,comm", "--sort=-pcpu"],
                             capture_output=True, text=True, timeout=10).stdout.splitlines()
    except (OSError, subprocess.SubprocessError):
        return []
    rows = []
    for line in out[1:]:  # pid, %cpu, command: ps prints all three for every process
        pid, pcpu, comm = line.split(None, 2)
        if int(pid) != os.getpid() and float(pcpu) >= 5.0:
            rows.append(f"{comm} ({pcpu}% cpu)")
    return rows[:5]


def rss_bytes(pid: int | str = "self") -> int:
    """Resident set size (VmRSS) of a process, bytes."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"VmRSS not found in /proc/{pid}/status")


def pin(cores: list[int] | None) -> list[int]:
    """Pin every thread of this process (and those created later) to ``cores``, one by one
    (Linux affinity is per thread); returns the calling thread's CPU set."""
    if cores:
        for tid in [int(t) for t in os.listdir("/proc/self/task")]:
            try:
                os.sched_setaffinity(tid, cores)
            except OSError:  # a thread that exited meanwhile
                pass
        os.sched_setaffinity(0, cores)
    return sorted(os.sched_getaffinity(0))


def describe_run(command: str) -> dict[str, Any]:
    """Everything a results row needs besides its numbers (``command``: as it was typed)."""
    return {
        "command": command,
        "date": utc_now(),
        "git": git_commit(),
        "cpu": cpu_info(),
        "versions": versions(),
        "loadavg_before": load_average(),
        "busy_processes_before": other_load(),
        "pinned_to": sorted(os.sched_getaffinity(0)),
    }
