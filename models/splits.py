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

Version 2 (2026-12-16, the default of new training runs) adds an **unseen-content** split:
every dataset-1 sequence whose content is in :data:`UNSEEN_CONTENTS` (motion types that then
never occur in training or validation), whatever its hash says; every other sequence keeps its
version-1 side (:func:`split_v2_of`). Lists ``bandai_{train,val,test}_v2.txt`` and
``bandai_unseen_content.txt``; the version-1 lists stay for reproducing earlier rows.

Other BVH datasets (``bpg data prepare --source bvh``, e.g. the CMU clips) are split *by
take* (:func:`assign_by_take`): recordings of one take (the two dancers of a CMU salsa take)
always fall on the same side, and every sub folder (style) gives takes to test and val.
Their lists are ``<dataset>_{train,val,test}.txt``; :func:`load_split` reads
``"cmu_test"`` and joins lists with ``+`` (``"train+cmu_train"``).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

SEED = 2024
TEST_FRACTION = 0.10
VAL_FRACTION = 0.05
SPLITS = ("train", "val", "test")
#: Version-2 split names (``load_split`` accepts these too).
SPLITS_V2 = ("train_v2", "val_v2", "test_v2", "unseen_content")
#: Dataset-1 contents held out of training entirely by version 2 (docs/data.md says why):
#: the six contents recorded in the "normal" style only, plus bow (15 styles) for frames.
UNSEEN_CONTENTS = ("kick", "punch", "slash", "dance-short", "call", "respond", "bow")
UNSEEN_DATASET = "dataset-1"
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


def parse_name(name: str) -> tuple[str, str, str]:
    """(dataset, content, style) of a Bandai stem ``dataset-N_content_style_take``.

    Names of another form give ``("", stem, "")``: their own group, no dataset.
    """
    stem = sequence_name(name)
    parts = stem.split("_")
    if len(parts) >= 4 and parts[0].startswith("dataset-"):
        return parts[0], parts[1], parts[2]
    return "", stem, ""


def domain_of(name: str) -> str:
    """The data domain of a sequence: ``dataset-1``/``dataset-2`` from a Bandai stem, else the
    folder above the file (``dataset-1/x`` -> ``dataset-1``, ``cmu/x`` -> ``cmu``), else
    ``"other"``. Metrics and validation are reported per domain."""
    ds = parse_name(name)[0]
    if ds:
        return ds
    parent = Path(str(name)).parent.name
    return parent or "other"


def is_unseen_content(name: str) -> bool:
    """True for a sequence of the version-2 unseen-content split."""
    ds, content, _ = parse_name(name)
    return ds == UNSEEN_DATASET and content in UNSEEN_CONTENTS


def split_v2_of(name: str, seed: int = SEED) -> str:
    """"train_v2", "val_v2", "test_v2" or "unseen_content" for a sequence name."""
    if is_unseen_content(name):
        return "unseen_content"
    return split_of(name, seed) + "_v2"


def assign(names: list[str], seed: int = SEED, version: int = 1) -> dict[str, list[str]]:
    """Sorted, de-duplicated stems per split (version 1: train/val/test; 2: ``SPLITS_V2``)."""
    rule, names_out = (split_of, SPLITS) if version == 1 else (split_v2_of, SPLITS_V2)
    out: dict[str, list[str]] = {s: [] for s in names_out}
    for stem in sorted({sequence_name(n) for n in names}):
        out[rule(stem, seed)].append(stem)
    return out


def canonical_split(split: str) -> str:
    """A split name with ``-`` accepted for ``_`` (``train-v2`` = ``train_v2``)."""
    alt = str(split).replace("-", "_")
    return alt if alt in SPLITS_V2 else str(split)


#: Fractions of the takes of each sub folder of a BVH dataset held out (at least one take
#: each once a folder has 3 or more takes).
TAKE_TEST_FRACTION = 0.20
TAKE_VAL_FRACTION = 0.10


def take_of(group: str, stem: str, dataset: str) -> str:
    """The take a recording (sub folder ``group``, file stem) belongs to, as ``group/stem``.

    CMU (../shared/data/cmu-acrnn/README.md): salsa NN and salsa NN+15 are the two dancers
    of one take (CMU subjects 60 and 61), so salsa 16 -> ``salsa/01``. Every other recording
    is its own take.
    """
    if dataset.startswith("cmu") and group == "salsa" and stem.isdigit() and int(stem) > 15:
        stem = f"{int(stem) - 15:0{len(stem)}d}"
    return f"{group}/{stem}"


def assign_by_take(items: list[tuple[str, str, str]], dataset: str,
                   seed: int = SEED) -> dict[str, list[str]]:
    """Sequence names per split, whole takes at a time, per sub folder.

    ``items`` are (sub folder, file stem, sequence name). In each sub folder the takes
    (:func:`take_of`) are ordered by a seeded hash of (dataset, take); the first
    ``round(TAKE_TEST_FRACTION * n)`` (at least 1) go to test, the next
    ``round(TAKE_VAL_FRACTION * n)`` (at least 1) to val, the rest to train. Sub folders with
    fewer than 3 takes go to train.
    """
    takes: dict[str, dict[str, list[str]]] = {}
    for group, stem, seq in sorted(set(items)):
        takes.setdefault(group, {}).setdefault(take_of(group, stem, dataset), []).append(seq)
    out: dict[str, list[str]] = {s: [] for s in SPLITS}
    for _group, by_take in sorted(takes.items()):
        order = sorted(by_take, key=lambda t: _unit(seed, f"{dataset}-take", t))
        n = len(order)
        n_test = max(1, round(TAKE_TEST_FRACTION * n)) if n >= 3 else 0
        n_val = max(1, round(TAKE_VAL_FRACTION * n)) if n >= 3 else 0
        for i, t in enumerate(order):
            side = "test" if i < n_test else "val" if i < n_test + n_val else "train"
            out[side].extend(by_take[t])
    return {k: sorted(v) for k, v in out.items()}


def load_split(split: str, dataset: str = "bandai", split_dir: Path | None = None) -> list[str]:
    """The committed list of present sequences of one split.

    ``split`` is ``train``, ``val``, ``test`` or version 2's ``train_v2``, ``val_v2``,
    ``test_v2``, ``unseen_content`` (of ``dataset``; ``-`` may stand for ``_``), or
    ``<dataset>_<split>`` (e.g. ``cmu_test``), or several joined by ``+``
    (``train+cmu_train``; order kept, no repeats).
    """
    if "+" in split:
        seen: dict[str, None] = {}
        for part in split.split("+"):
            for s in load_split(part.strip(), dataset, split_dir):
                seen.setdefault(s, None)
        return list(seen)
    split = canonical_split(split)
    if split in SPLITS + SPLITS_V2:
        stem = f"{dataset}_{split}"
    elif split.rpartition("_")[2] in SPLITS and split.rpartition("_")[0]:
        stem = split
    else:
        raise ValueError(f"unknown split {split!r}; choose from {SPLITS + SPLITS_V2}, "
                         "<dataset>_<split> (e.g. cmu_test) or parts joined by '+'")
    path = (split_dir or SPLIT_DIR) / f"{stem}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no split list (write it with `bpg data split`)")
    lines = path.read_text(encoding="utf-8").splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]
