"""Samples/s of the training data loader alone (no network), per augmentation setting.

``python -m bpg.bench.loader_throughput [--data cache] [--split train_v2] [--sequences 300]
[--batches 40] [--batch 128] [--augment yaw yaw,mirror,proportions,mounting,speed ...]``

Each setting builds ``--batches`` batches exactly as ``bpg train`` does (sampler, yaw angles,
augmentation draw, ``WindowDataset.batch``) on the first ``--sequences`` sequences of the split
(loading all of them takes a while and does not change the per-batch cost); the settings take
turns batch by batch so load from other processes hits them alike, and the median batch time
is reported. Prints a table; nothing is written (timings on a shared machine are indicative).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

DEFAULT_SETTINGS = ("none", "yaw", "yaw,mirror", "yaw,proportions", "yaw,mounting", "yaw,speed",
                    "yaw,mirror,proportions,mounting,speed")


def main(argv: list[str] | None = None) -> int:
    import numpy as np
    from bpg.models.augment import check_augment, draw
    from bpg.models.dataset import ResumableSampler, WindowDataset, load_sequences, random_yaw

    p = argparse.ArgumentParser(prog="python -m bpg.bench.loader_throughput",
                                description=__doc__)
    p.add_argument("--data", default="cache")
    p.add_argument("--split", default="train_v2")
    p.add_argument("--sequences", type=int, default=300)
    p.add_argument("--batches", type=int, default=40)
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--augment", nargs="+", default=list(DEFAULT_SETTINGS))
    args = p.parse_args(argv)
    from bpg.models.dataset import load_split_stems

    stems = load_split_stems(args.split)
    t0 = time.time()
    seqs = load_sequences(args.data, None, stems[: args.sequences] if stems else None)
    ds = WindowDataset(seqs)
    load_s = time.time() - t0
    names = {s: check_augment(s) for s in args.augment}
    samplers = {s: ResumableSampler(len(ds), seed=0) for s in args.augment}
    times: dict[str, list[float]] = {s: [] for s in args.augment}
    for _ in range(args.batches):
        for s in args.augment:
            t = time.perf_counter()
            idx, (ep, pos) = samplers[s].next_batch(args.batch)
            yaw = random_yaw(0, ep, pos, 0, len(idx)) if "yaw" in names[s] else None
            b = ds.batch(idx, yaw, draw(names[s], 0, ep, pos, 0, len(idx), ds.window))
            assert np.isfinite(b["x"]).all()
            times[s].append(time.perf_counter() - t)
    rows = {s: {"median_ms": 1e3 * statistics.median(v),
                "samples_per_s": args.batch / statistics.median(v)} for s, v in times.items()}
    print(f"# data loader alone: {len(seqs)} sequences ({len(ds)} frames) of {args.split} "
          f"loaded in {load_s:.1f} s; batch {args.batch}, {args.batches} batches per setting, "
          "median batch time")
    print("| --augment | ms / batch | samples/s |\n|---|---:|---:|")
    for s, r in rows.items():
        print(f"| {s} | {r['median_ms']:.1f} | {r['samples_per_s']:.0f} |")
    print(json.dumps({"command": " ".join(sys.argv), "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
