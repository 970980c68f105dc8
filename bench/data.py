"""Benchmark inputs, built before any timing: device streams and network windows.

Real data when present: the test split (``models/data_split/bandai_test.txt``) of the motion
cache (``cache/bandai/<dataset-N>/<stem>.npz``); the head and both wrists are taken from
forward kinematics of each sequence (what the controllers would report). Otherwise a
synthetic, smooth motion (sinusoidal joint rotations, a walking root) on the default rest
skeleton, so the harness runs anywhere; results say which (``inputs``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bpg.runtime.features import DEFAULT_WINDOW, sequence_features, sequence_windows
from bpg.runtime.kinematics import forward_kinematics
from bpg.runtime.rotations import axis_angle_to_matrix, matrix_to_quat
from bpg.runtime.skeleton import NUM_JOINTS, SENSOR_JOINTS

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CACHE = REPO_ROOT / "cache"
TEST_SPLIT = REPO_ROOT / "models" / "data_split" / "bandai_test.txt"


@dataclass
class Sequence:
    """One motion: ground-truth joints and the three device poses per frame."""

    name: str
    fps: float
    joints: np.ndarray  # (T, 22, 3) world positions, metres
    devices: np.ndarray  # (T, 3, 7) [px, py, pz, qw, qx, qy, qz] for head, left, right
    sensor_rot: np.ndarray  # (T, 3, 3, 3)
    sensor_pos: np.ndarray  # (T, 3, 3)

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    def windows(self, window: int = DEFAULT_WINDOW) -> np.ndarray:
        """All causal network inputs (T, window, 54) float32, as the runtime builds them."""
        feats = sequence_features(self.sensor_rot, self.sensor_pos)
        return sequence_windows(feats, window).astype(np.float32)


def _from_pose(name: str, fps: float, g_rot: np.ndarray, pos: np.ndarray) -> Sequence:
    idx = list(SENSOR_JOINTS)
    s_rot, s_pos = g_rot[:, idx], pos[:, idx]
    dev = np.concatenate([s_pos, matrix_to_quat(s_rot)], axis=-1)
    return Sequence(name, fps, pos.astype(np.float32), dev.astype(np.float64),
                    s_rot.astype(np.float64), s_pos.astype(np.float64))


def synthetic_sequence(num_frames: int = 3000, fps: float = 30.0, seed: int = 0) -> Sequence:
    """A smooth pseudo-motion: every joint swings on its own sinusoids; the root walks."""
    from .models import default_rest_offsets

    rng = np.random.default_rng(seed)
    t = np.arange(num_frames) / fps
    amp = rng.uniform(0.05, 0.4, size=(NUM_JOINTS, 3))
    freq = rng.uniform(0.2, 1.5, size=(NUM_JOINTS, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(NUM_JOINTS, 3))
    aa = amp * np.sin(2 * np.pi * freq * t[:, None, None] + phase)
    aa[:, 0, 1] = 0.3 * t  # slow turn of the whole body
    local = axis_angle_to_matrix(aa)
    root = np.stack([0.5 * np.sin(0.2 * t), 0.93 + 0.02 * np.sin(3 * t), 0.3 * t], -1)
    g_rot, pos = forward_kinematics(local, default_rest_offsets(), root)
    return _from_pose(f"synthetic-{seed}", fps, g_rot, pos)


def test_split_stems(path: Path = TEST_SPLIT) -> list[str] | None:
    if not path.is_file():
        return None
    return [s.strip() for s in path.read_text().splitlines()
            if s.strip() and not s.startswith("#")]


def real_test_sequences(cache: Path = DEFAULT_CACHE, limit: int | None = None,
                        min_frames: int = 200) -> list[Sequence]:
    """Test-split sequences from the cache, or [] if the cache or the split is absent."""
    stems = test_split_stems()
    if stems is None or not Path(cache).is_dir():
        return []
    try:
        from bpg.models.dataset import find_motion_files
        from bpg.runtime.motion import Motion
    except ImportError:
        return []
    try:
        files = find_motion_files(cache, stems)
    except FileNotFoundError:
        return []
    out = []
    for f in files:
        m = Motion.load(f)
        if m.num_frames < min_frames:
            continue
        g_rot, pos = m.global_pose(np.float64)
        out.append(_from_pose(f"{f.parent.name}/{f.stem}", float(m.fps), g_rot, pos))
        if limit is not None and len(out) >= limit:
            break
    return out


def benchmark_inputs(cache: Path = DEFAULT_CACHE, pool: int = 2048,
                     seed: int = 0) -> tuple[str, np.ndarray, Sequence]:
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
