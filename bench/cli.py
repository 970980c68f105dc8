"""``bpg bench``: every benchmark a subcommand; each module has ``add_arguments(parser)`` and
``run(args) -> int`` (``args.command_line``: the command as typed, quoted in the results)."""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys

#: sub-subcommand -> (module, help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "latency": ("bpg.bench.latency", "per-frame latency of every model and execution mode"),
    "soak": ("bpg.bench.soak", "memory growth and latency drift over a long stream"),
    "fuzz": ("bpg.bench.fuzz", "random malformed inputs to step() and the file loaders"),
    "tracking-loss": ("bpg.bench.tracking_loss", "error during/after a controller loss"),
    "install-size": ("bpg.bench.install_size", "size of a runtime-only installation"),
    "int8-report": ("bpg.bench.int8_report", "int8 against fp32: accuracy cost and speed-up"),
    "server-load": ("bpg.bench.server_load", "N clients at R Hz against bpg serve"),
    "server-abuse": ("bpg.bench.server_abuse",
                     "a 90 Hz client's rate and correctness while each attack on bpg serve runs"),
    "train-throughput": ("bpg.bench.train_throughput",
                         "training samples/s of registry models, fp32 and bf16 autocast"),
    "loader-throughput": ("bpg.bench.loader_throughput",
                          "samples/s of the training data loader per augmentation setting"),
    "held-still": ("bpg.bench.held_still",
                   "feet of simulated users standing still in real poses, a split's clips"),
    "accuracy": ("bpg.bench.accuracy", "gather `bpg eval` reports into accuracy.md/.json"),
    "sweep-report": ("bpg.bench.sweep_report", "mean ± std over seeds of a variant sweep"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        importlib.import_module(module).add_arguments(p)
        p.set_defaults(_bench_module=module)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "command_line", None) is None:
        args.command_line = "bpg " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    return int(importlib.import_module(args._bench_module).run(args) or 0)
