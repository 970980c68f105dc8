"""Benchmark inputs, built before any timing: test-split windows and device streams from the
motion cache, else a synthetic motion of bench/fixtures.py (results say which)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .env import REPO_ROOT
from .fixtures import TrackedMotion, synthetic_sequence, tracked_motion

DEFAULT_CACHE = REPO_ROOT / "cache"
TEST_SPLIT = REPO_ROOT / "models" / "data_split" / "bandai_test.txt"


def real_test_sequences(cache: Path | str | None = None, limit: int | None = None,
                        min_frames: int = 200, split: Path = TEST_SPLIT) -> list[TrackedMotion]:
    """Test-split sequences from the cache (default ./cache), or [] if it or the split is absent."""
    from bpg.models.dataset import find_motion_files, load_split_stems  # numpy + runtime only
    from bpg.runtime.io.motion import Motion

    cache = Path(cache or DEFAULT_CACHE)
    if not Path(split).is_file() or not cache.is_dir():
        return []
    try:
        files = find_motion_files(cache, load_split_stems(str(split)))
    except FileNotFoundError:
        return []
    out = []
    for f in files:
        m = Motion.load(f)
        if m.num_frames >= min_frames:
            g_rot, pos = m.global_pose(np.float64)
            out.append(tracked_motion(f"{f.parent.name}/{f.stem}", float(m.fps), g_rot, pos))
        if limit is not None and len(out) >= limit:
            break
    return out


def benchmark_inputs(cache: Path = DEFAULT_CACHE, pool: int = 2048,
                     seed: int = 0) -> tuple[str, np.ndarray, TrackedMotion]:
    """(description, window pool (pool, 1, 40, 54) float32, a stream sequence)."""
    seqs = real_test_sequences(cache, limit=8)
    if seqs:
        wins = np.concatenate([s.windows() for s in seqs])
        desc = f"real test windows ({len(seqs)} test sequences from {cache})"
        stream = max(seqs, key=lambda s: s.num_frames)
    else:
        stream = synthetic_sequence(seed=seed)
        wins = stream.windows()
        desc = "synthetic motion (no motion cache/test split found)"
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(wins), size=min(pool, len(wins)), replace=False)
    return desc, np.ascontiguousarray(wins[pick][:, None]), stream
