"""The ``bpg`` command: one entry point, subcommands imported only when used.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; importing ``bpg`` for ``bpg run`` therefore never pulls in torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: name -> (module, one-line help). Training-side commands need the ``train`` extra.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("bpg.runtime.tools.run_cli", "estimate full-body pose for a recording (the main job)"),
    "data": ("bpg.models.data_cli", "prepare datasets (Bandai Namco BVH, AMASS) into the cache"),
    "train": ("bpg.models.train", "train BPG, AvatarPoser or a baseline"),
    "eval": ("bpg.models.evaluate", "evaluate a checkpoint or ONNX model on the test split"),
    "export": ("bpg.export.onnx_export", "export a BPG checkpoint to a static-shape ONNX file"),
    "bench": ("bpg.bench.cli", "benchmarks and results reports (docs/benchmarks.md)"),
    "serve": ("bpg.runtime.serve.serve_cli",
              "serve the runtime to companion apps over a local socket"),
    "client": ("bpg.runtime.serve.client", "reference client: stream a recording to `bpg serve`"),
}


#: top-level module -> the extra of pyproject.toml that installs it
EXTRA_OF_MODULE: dict[str, str] = {
    "torch": "train", "onnx": "train", "onnxscript": "train", "smplx": "train",
    "tqdm": "train", "matplotlib": "render", "PIL": "render", "onnxruntime": "runtime",
    "hypothesis": "dev",
}


#: optional packages a subcommand cannot start without (checked after its arguments parse)
NEEDS: dict[str, tuple[str, ...]] = {
    "train": ("torch",), "eval": ("torch",), "export": ("torch", "onnx"),
    "run": ("onnxruntime",), "serve": ("onnxruntime",), "client": (),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpg",
        description="bpg-edge: full-body pose from a headset and two controllers.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    name = argv[0]
    if name not in COMMANDS:
        parser.error(f"unknown command {name!r}; choose from {', '.join(COMMANDS)}")
    module_name, help_text = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:  # ModuleNotFoundError, or a blocked/broken optional package
        missing = (e.name or "?").split(".")[0]
        if missing not in EXTRA_OF_MODULE:
            raise  # not an optional dependency: a real bug, keep the traceback
        return _missing(name, missing)
    sub = argparse.ArgumentParser(prog=f"bpg {name}", description=help_text)
    module.add_arguments(sub)
    args = sub.parse_args(argv[1:])
    for needed in NEEDS.get(name, ()):  # before the command reads or writes anything
        if not _importable(needed):
            return _missing(name, needed)
    try:
        return int(module.run(args) or 0)
    except ImportError as e:  # an optional package imported late, inside the command
        missing = (e.name or "?").split(".")[0]
        if missing not in EXTRA_OF_MODULE:
            raise
        return _missing(name, missing)


def _importable(module: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def _missing(command: str, module: str) -> int:
    extra = EXTRA_OF_MODULE[module]
    print(f"bpg {command}: needs {module!r} from the {extra!r} extra: "
          f"pip install 'bpg-edge[{extra}]'", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
