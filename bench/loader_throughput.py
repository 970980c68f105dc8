"""``bpg bench loader-throughput``: samples/s of the training data loader per augmentation,
batches as ``bpg train`` builds them; printed only (docs/training.md)."""

from __future__ import annotations

import argparse
import json
import time

from .report import table
from .timing import Samples, summarize, time_block

DEFAULT_SETTINGS = ("none", "yaw", "yaw,mirror", "yaw,proportions", "yaw,mounting", "yaw,speed",
                    "yaw,mirror,proportions,mounting,speed")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default="cache")
    p.add_argument("--split", default="train_v2")
    p.add_argument("--sequences", type=int, default=300)
    p.add_argument("--batches", type=int, default=40)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--augment", nargs="+", default=list(DEFAULT_SETTINGS))


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from bpg.models.augment import check_augment, draw
    from bpg.models.dataset import (
        ResumableSampler,
        WindowDataset,
        load_sequences,
        load_split_stems,
        random_yaw,
    )

    stems = load_split_stems(args.split)
    t0 = time.time()
    seqs = load_sequences(args.data, None, stems[: args.sequences] if stems else None)
    ds = WindowDataset(seqs)
    load_s = time.time() - t0
    names = {s: check_augment(s) for s in args.augment}
    samplers = {s: ResumableSampler(len(ds), seed=0) for s in args.augment}
    times = {s: Samples() for s in args.augment}

    def build_batch(setting: str) -> None:
        idx, (ep, pos) = samplers[setting].next_batch(args.batch)
        aug = names[setting]
        yaw = random_yaw(0, ep, pos, 0, len(idx)) if "yaw" in aug else None
        b = ds.batch(idx, yaw, draw(aug, 0, ep, pos, 0, len(idx), ds.window))
        assert np.isfinite(b["x"]).all()

    for i in range(args.batches):
        for s in args.augment:
            time_block(lambda _, s=s: build_batch(s), i, 1, times[s])
    rows = {}
    for s, samples in times.items():
        median_s = summarize(samples)["p50_us"] / 1e6
        rows[s] = {"median_ms": 1e3 * median_s, "samples_per_s": args.batch / median_s}
    print(f"# data loader alone: {len(seqs)} sequences ({len(ds)} frames) of {args.split} "
          f"loaded in {load_s:.1f} s; batch {args.batch}, {args.batches} batches per setting, "
          "median batch time")
    print("\n".join(table(["--augment", "ms / batch", "samples/s"],
                           [[s, f"{r['median_ms']:.1f}", f"{r['samples_per_s']:.0f}"]
                            for s, r in rows.items()], "lrr")))
    print(json.dumps({"command": args.command_line, "rows": rows}))
    return 0
