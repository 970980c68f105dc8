"""Packaging: everything installs under the one `bpg` namespace; the CLI lists its commands."""

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_only_bpg_namespace_packages():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    st = cfg["tool"]["setuptools"]
    assert st["packages"] and all(p.startswith("bpg.") for p in st["packages"])
    assert set(st["package-dir"]) == set(st["packages"])
    for pkg, folder in st["package-dir"].items():
        assert (ROOT / folder / "__init__.py").is_file(), pkg
    assert not (ROOT / "__init__.py").exists()
    extras = cfg["project"]["optional-dependencies"]
    assert "torch==2.13.0" in extras["train"]
    assert not any(d.split(">")[0].split("=")[0] in {"torch", "smplx"} for d in extras["runtime"])


def test_cli_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "bpg.runtime.tools.cli", "--help"],
                         capture_output=True, text=True, check=True).stdout
    for cmd in ("run", "data", "train", "eval", "export", "bench", "serve", "client"):
        assert f"    {cmd}" in out
