"""``bpg bench held-still MODEL``: the feet of users standing still in the poses of real motion.

Each clip's double-support frame is held still for 3 s and fed, as simulated 1.50 / 1.70 /
1.90 m users after ``fit_body``, to the model (``runtime/tools/body_measure.py floor
--hold-still``); printed per clip with the mean, median and worst clip per height. The clips:
every dataset-1 sequence of the split, every 10th dataset-2 take (its repeated takes), every
CMU take. The validation clips are the shipping condition and the tests' standing-still check
(docs/decisions.md, "Held-still feet on many clips"); the test clips are only reported."""

from __future__ import annotations

import argparse
from pathlib import Path

#: every this-many-th dataset-2 take of the split (its takes repeat ten motions)
DATASET2_EVERY = 10


def clip_names(split: str = "val") -> list[tuple[str, str]]:
    """(source, sequence) of the held-still clips of version 2's ``split`` (val or test);
    source ``bandai`` or ``cmu``."""
    from bpg.models.splits import load_split

    names = load_split(f"{split}_v2")
    d1 = [n for n in names if n.startswith("dataset-1_")]
    d2 = [n for n in names if n.startswith("dataset-2_")][::DATASET2_EVERY]
    return [("bandai", n) for n in d1 + d2] + [("cmu", n) for n in load_split(f"cmu_{split}")]


def cache_files(cache: Path, split: str) -> list[Path]:
    """The clips' motion files in a prepared cache (``bpg data prepare``), in clip order;
    SystemExit naming the first missing one."""
    from bpg.models.dataset import find_motion_files

    names = [n for _, n in clip_names(split)]
    try:
        files = find_motion_files(cache, names)
    except FileNotFoundError:
        files = []
    missing = [n for n in names if n not in {f.stem for f in files}]
    if missing:
        raise SystemExit(f"{cache}: clip {missing[0]} not in the cache ({len(missing)} of "
                         f"{len(names)} clips missing; run `bpg data prepare`)")
    return files


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", type=Path, help="a model file (.onnx)")
    parser.add_argument("--cache", type=Path, default=Path("cache"),
                        help="prepared motion cache (default: cache)")
    parser.add_argument("--split", choices=["val", "test"], default="val",
                        help="val (the shipping condition, default) or test (reported only)")
    parser.add_argument("--heights", type=float, nargs="+", default=[1.5, 1.7, 1.9])


def run(args: argparse.Namespace) -> int:
    from bpg.runtime.tools import body_measure

    files = cache_files(args.cache, args.split)
    return body_measure.main(["floor", *map(str, files), "--hold-still", "3",
                              "--model", str(args.model),
                              "--heights", *map(str, args.heights)])
