"""``bpg bench install-size``: disk size of a runtime-only installation, from what is
installed (docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any

from . import env
from .reliability_report import reliability_markdown
from .report import add_options, out_path, write_run

RUNTIME_ROOTS = ("onnxruntime", "numpy")


def _req_names(dist: metadata.Distribution) -> list[str]:
    out = []
    for req in dist.requires or []:
        if ";" in req and "extra" in req.split(";", 1)[1]:
            continue
        m = re.match(r"\s*([A-Za-z0-9_.\-]+)", req)
        if m:
            out.append(m.group(1))
    return out


def closure(roots: tuple[str, ...] = RUNTIME_ROOTS) -> list[metadata.Distribution]:
    seen: dict[str, metadata.Distribution] = {}
    todo = list(roots)
    while todo:
        name = todo.pop()
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in seen:
            continue
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue
        seen[key] = dist
        todo += _req_names(dist)
    return list(seen.values())


def dist_bytes(dist: metadata.Distribution) -> int:
    total = 0
    for f in dist.files or []:
        p = Path(dist.locate_file(f))
        try:
            total += p.stat().st_size
        except OSError:
            pass
    return total


def dir_bytes(path: Path) -> int:
    total = 0
    for root, dirs, files in os.walk(path):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        for f in files:
            try:
                total += (Path(root) / f).lstat().st_size
            except OSError:
                pass
    return total


def measure() -> dict[str, Any]:
    dists = closure()
    rows = [{"name": d.metadata["Name"], "version": d.version, "bytes": dist_bytes(d)}
            for d in dists]
    rows.sort(key=lambda r: -r["bytes"])
    runtime_dir = Path(__file__).resolve().parent.parent / "runtime"
    with tempfile.TemporaryDirectory(prefix="bpg-venv-") as tmp:
        subprocess.run([sys.executable, "-m", "venv", "--without-pip", tmp], check=True)
        bare = dir_bytes(Path(tmp))
    deps = sum(r["bytes"] for r in rows)
    code = dir_bytes(runtime_dir)
    return {"method": "importlib.metadata RECORD sizes of the runtime closure + runtime/ dir "
                      "+ bare venv", "distributions": rows, "deps_bytes": deps,
            "bpg_runtime_dir_bytes": code, "bare_venv_bytes": bare,
            "total_bytes": deps + code + bare}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_options(parser)


def run(args: argparse.Namespace) -> int:
    rec = {**env.describe_run(args.command_line), **measure()}
    md, js = write_run(out_path(args.out), "reliability", rec, reliability_markdown, "install_size")
    print(f"runtime install: {rec['total_bytes'] / 1e6:.1f} MB; wrote {md} and {js}")
    return 0
