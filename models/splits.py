"""Deterministic train / val / test split of sequences, by a seeded hash of the name.

Every sequence name has a fixed side whether or not its file is present here (the project
owner keeps some files aside), so adding or removing files never moves another sequence:

- ``test``: 10 % of all sequences (``hash(seed, "test", name) < 0.10``); never used for
  tuning or model selection;
- ``val``: about 5 % of the remaining 90 %, by a second hash; the model-selection set;
- ``train``: the rest. ``train``, ``val`` and ``test`` are disjoint; ``train + val`` is the
  90 % training portion.

The committed lists ``models/data_split/bandai_{train,val,test}.txt`` name the sequences
present when they were written (``bpg data split``); :func:`split_of` is the rule itself.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

SEED = 2024
TEST_FRACTION = 0.10
VAL_FRACTION = 0.05
SPLITS = ("train", "val", "test")
SPLIT_DIR = Path(__file__).resolve().parent / "data_split"


def sequence_name(name: str) -> str:
    """Normalise a path or file name to its sequence stem (``a/b/x.bvh.gz`` -> ``x``)."""
    stem = Path(str(name)).name
    for suf in (".gz", ".bvh", ".npz"):
        if stem.lower().endswith(suf):
            stem = stem[: -len(suf)]
    return stem


def _unit(seed: int, tag: str, name: str) -> float:
    """A uniform number in [0, 1) fixed by (seed, tag, name); stable across machines."""
    h = hashlib.sha256(f"{seed}\x00{tag}\x00{name}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0**64


def split_of(name: str, seed: int = SEED) -> str:
    """"train", "val" or "test" for a sequence name (a stem, file name or path)."""
    stem = sequence_name(name)
    if not stem:
        raise ValueError(f"empty sequence name from {name!r}")
    if _unit(seed, "test", stem) < TEST_FRACTION:
        return "test"
    if _unit(seed, "val", stem) < VAL_FRACTION:
        return "val"
    return "train"


def assign(names: list[str], seed: int = SEED) -> dict[str, list[str]]:
    """Sorted, de-duplicated stems per split."""
    out: dict[str, list[str]] = {s: [] for s in SPLITS}
    for stem in sorted({sequence_name(n) for n in names}):
        out[split_of(stem, seed)].append(stem)
    return out


def load_split(split: str, dataset: str = "bandai", split_dir: Path | None = None) -> list[str]:
    """The committed list of present sequences of one split (``train``, ``val``, ``test``)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose from {SPLITS}")
    path = (split_dir or SPLIT_DIR) / f"{dataset}_{split}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no split list (write it with `bpg data split`)")
    lines = path.read_text(encoding="utf-8").splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]
