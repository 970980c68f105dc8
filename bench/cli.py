"""``bpg bench``: every benchmark and results report, one subcommand each.

Each module has ``add_arguments(parser)`` and ``run(args) -> int``; the ones that also run as
``python -m bpg.bench.NAME`` get their ``main(argv)`` from :func:`standalone`. ``run`` finds
the command line that started it in ``args.command_line`` (results quote it). The modules of
:data:`MAIN_ONLY` have only ``main(argv)``: their arguments go to it unparsed, and they are
imported only when they run (int8-report needs the ``train`` extra).
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys
from collections.abc import Callable

#: sub-subcommand -> (module, help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "latency": ("bpg.bench.latency", "per-frame latency of every model and execution mode"),
    "train-throughput": ("bpg.bench.train_throughput",
                         "training samples/s of registry models, fp32 and bf16 autocast"),
    "loader-throughput": ("bpg.bench.loader_throughput",
                          "samples/s of the training data loader per augmentation setting"),
    "accuracy": ("bpg.bench.accuracy", "gather `bpg eval` reports into accuracy.md/.json"),
    "sweep-report": ("bpg.bench.sweep_report", "mean ± std over seeds of a variant sweep"),
    "soak": ("bpg.bench.soak", "memory growth and latency drift over a long stream"),
    "fuzz": ("bpg.bench.fuzz", "random malformed inputs to step() and the file loaders"),
    "tracking-loss": ("bpg.bench.tracking_loss", "error during/after a controller loss"),
    "install-size": ("bpg.bench.install_size", "size of a runtime-only installation"),
    "server-abuse": ("bpg.bench.server_abuse",
                     "a 90 Hz client's rate and correctness while each attack on bpg serve runs"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        importlib.import_module(module).add_arguments(p)
        p.set_defaults(_bench_module=module)
    for name, (module, help_text) in MAIN_ONLY.items():
        p = sub.add_parser(name, help=help_text, add_help=False, prefix_chars="\0")
        p.add_argument("argv", nargs="*", help="the arguments of " + module)
        p.set_defaults(_bench_module=module)


#: sub-subcommand -> (module with only ``main(argv)``, help)
MAIN_ONLY: dict[str, tuple[str, str]] = {
    "int8-report": ("bpg.bench.int8_report", "int8 against fp32: accuracy cost and speed-up"),
    "step-cpu": ("bpg.bench.step_cpu", "CPU per step() against model-only onnxruntime"),
}


def _quoted(argv: list[str]) -> str:
    return " ".join(shlex.quote(a) for a in argv)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "command_line", None) is None:
        args.command_line = f"bpg {_quoted(sys.argv[1:])}"
    module = importlib.import_module(args._bench_module)
    if args._bench_module in {m for m, _ in MAIN_ONLY.values()}:
        return int(module.main(args.argv) or 0)
    return int(module.run(args) or 0)


def standalone(module: str, description: str, add: Callable[[argparse.ArgumentParser], None],
               run_fn: Callable[[argparse.Namespace], int],
               argv: list[str] | None = None) -> int:
    """``python -m bpg.bench.MODULE ARGS``: the same arguments and run as ``bpg bench``."""
    prog = f"python -m bpg.bench.{module}"
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add(parser)
    args = parser.parse_args(argv)
    args.command_line = f"{prog} {_quoted(sys.argv[1:] if argv is None else argv)}".rstrip()
    return int(run_fn(args) or 0)
