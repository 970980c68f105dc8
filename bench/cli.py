"""``bpg bench``: latency, soak, fuzz, tracking-loss and install-size benchmarks."""

from __future__ import annotations

import argparse
import importlib

#: sub-subcommand -> (module, help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "latency": ("bpg.bench.latency", "per-frame latency of every model and execution mode"),
    "soak": ("bpg.bench.soak", "memory growth and latency drift over a long stream"),
    "fuzz": ("bpg.bench.fuzz", "random malformed inputs to step() and the file loaders"),
    "tracking-loss": ("bpg.bench.tracking_loss", "error during/after a controller loss"),
    "install-size": ("bpg.bench.install_size", "size of a runtime-only installation"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        importlib.import_module(module).add_arguments(p)
        p.set_defaults(_bench_module=module)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(args._bench_module).run(args) or 0)
