"""Training augmentations: names, parsing and the recipe check (the batch code is in dataset.py).

``--augment`` takes a comma-separated list of :data:`AUGMENTATIONS` (or ``none``); the order
written does not matter, the canonical form sorts them in the order below.
"""

from __future__ import annotations

#: Known augmentations in canonical order (docs/training.md, "Augmentations").
AUGMENTATIONS: tuple[str, ...] = ("yaw",)


def normalise_augment(value: str | bool | None) -> str:
    """Canonical comma-separated form; True/False (checkpoints before 2026-12-16) = yaw/none."""
    if value is True:
        return "yaw"
    if value is False or value is None:
        return "none"
    names = {v.strip() for v in str(value).split(",") if v.strip()}
    names.discard("none")
    known = [a for a in AUGMENTATIONS if a in names]
    unknown = sorted(names - set(AUGMENTATIONS))
    return ",".join(known + unknown) or "none"


def check_augment(value: str) -> tuple[str, ...]:
    """The augmentations of a normalised spec; ValueError naming any unknown one."""
    names = tuple(v for v in normalise_augment(value).split(",") if v != "none")
    unknown = [n for n in names if n not in AUGMENTATIONS]
    if unknown:
        raise ValueError(f"--augment: unknown {unknown}; choose from {list(AUGMENTATIONS)} "
                         "or none")
    return names
