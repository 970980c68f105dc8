"""Training samples from the motion cache: causal windows exactly as the runtime builds them.

Per sequence (a :class:`bpg.runtime.io.motion.Motion`) we precompute once:

- the sensor global rotations (T, 3, 3, 3) and positions (T, 3, 3) by FK (head, left and right
  wrist, :data:`bpg.runtime.skeleton.SENSOR_JOINTS`);
- the 54 per-frame features by :func:`bpg.runtime.features.sequence_features` (the only
  implementation of the features);
- the targets: the 22 local rotations as 6D (joint 0 = global root orientation) and the joint
  positions relative to the root translation (T, 22, 3);
- the rest offsets (22, 3) of the sequence's own skeleton.

A sample is one frame ``t`` of one sequence; its input is the causal window of ``window`` frames
ending at ``t``, padded at the stream start by :func:`bpg.runtime.features.window_indices` and
normalised by :func:`bpg.runtime.features.canonicalize_window`, identical to what the streaming
runtime feeds the network.

Yaw augmentation (on by default for training): each sample draws an angle ``a`` uniformly in
[-pi, pi) and the rotation ``Y = yaw_matrix(a)`` about +Y (through the world origin) is applied to
the raw sensor poses of the window (``R -> Y R``, ``p -> Y p``) and to the targets (root
orientation ``R0 -> Y R0``, root-relative positions ``q -> Y q``) *before* the features are
computed with the runtime code. The other local rotations do not change. Because the window is
canonicalised by the last head position afterwards, a rotation about the origin equals one about
the user. The angles come from a generator seeded by (seed, epoch, position, rank) of the batch,
so they need no saved state and a resumed run sees the same angles.

The other augmentations (mirror, body proportions, sensor mounting, playback speed) change the
motion itself and recompute FK and the features: :mod:`bpg.models.augment`, reached through
``batch(idx, yaw, aug)``.

:class:`ResumableSampler` gives every epoch a permutation drawn from (seed, epoch); its whole
state is (epoch, position), saved in checkpoints. With several ranks each rank reads its own
shard ``perm[rank::world]`` of every epoch's permutation.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from bpg.runtime.features import (
    DEFAULT_WINDOW,
    canonicalize_window,
    frame_features,
    sequence_features,
)
from bpg.runtime.io.motion import Motion
from bpg.runtime.rotations import matrix_to_6d, yaw_matrix
from bpg.runtime.skeleton import HEAD_JOINT, NUM_JOINTS, SENSOR_JOINTS


@dataclass
class SequenceData:
    """Everything precomputed for one motion sequence (float32 arrays)."""

    name: str
    fps: float
    offsets: np.ndarray  # (22, 3)
    sensor_rot: np.ndarray  # (T, 3, 3, 3)
    sensor_pos: np.ndarray  # (T, 3, 3)
    features: np.ndarray  # (T, 54)
    target_rot6d: np.ndarray  # (T, 22, 6)
    target_pos: np.ndarray  # (T, 22, 3), relative to the root translation
    local_rot: np.ndarray  # (T, 22, 3, 3)
    root_trans: np.ndarray  # (T, 3)

    @property
    def num_frames(self) -> int:
        return int(self.features.shape[0])

    @classmethod
    def from_motion(cls, motion: Motion, name: str | None = None) -> SequenceData:
        g_rot, pos = motion.global_pose(np.float64)
        local = motion.local_matrices(np.float64)
        idx = list(SENSOR_JOINTS)
        s_rot, s_pos = g_rot[:, idx], pos[:, idx]
        feats = sequence_features(s_rot, s_pos)
        root = motion.root_trans.astype(np.float64)
        return cls(
            name=name or motion.name,
            fps=float(motion.fps),
            offsets=motion.offsets.astype(np.float32),
            sensor_rot=s_rot.astype(np.float32),
            sensor_pos=s_pos.astype(np.float32),
            features=feats.astype(np.float32),
            target_rot6d=matrix_to_6d(local).astype(np.float32),
            target_pos=(pos - root[:, None, :]).astype(np.float32),
            local_rot=local.astype(np.float32),
            root_trans=root.astype(np.float32),
        )


def bvh_dataset_dirs(root: Path) -> list[Path]:
    """``<data>/<name>/`` folders written by ``bpg data prepare --source bvh`` (e.g. cmu)."""
    import json

    out = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        try:
            if json.loads((d / "summary.json").read_text()).get("source") == "bvh":
                out.append(d)
        except (OSError, ValueError, AttributeError):
            continue
    return out


def find_motion_files(data_dir: str | os.PathLike, stems: Sequence[str] | None) -> list[Path]:
    """Motion files of the cache: Bandai (``<data>/bandai/<dataset-N>/<stem>.npz``) and any
    BVH dataset prepared next to it (``<data>/cmu/<stem>.npz``, ``bpg data prepare --source
    bvh``).

    ``stems`` selects files by stem or by ``<folder>/<stem>`` (``dataset-1/x``, ``cmu/salsa_01``);
    ``None`` takes every file. Listed stems that are absent are skipped (the project owner
    keeps some files aside); if none is found a FileNotFoundError says where we looked.
    """
    root = Path(data_dir)
    extra = bvh_dataset_dirs(root)
    base = root / "bandai" if (root / "bandai").is_dir() or extra else root
    files = sorted(base.glob("*/*.npz")) + sorted(base.glob("*.npz"))
    for d in extra:
        files += sorted(d.glob("*/*.npz")) + sorted(d.glob("*.npz"))
    if stems is None:
        found = files
    else:
        by_key: dict[str, list[Path]] = {}
        for f in files:
            by_key.setdefault(f.stem, []).append(f)
            by_key.setdefault(f"{f.parent.name}/{f.stem}", []).append(f)
        found, seen = [], set()
        for s in stems:
            key = s.strip()
            for suffix in (".npz", ".bvh.gz", ".bvh"):
                if key.endswith(suffix):
                    key = key[: -len(suffix)]
            for f in by_key.get(key, by_key.get(Path(key).name, [])):
                if f not in seen:
                    seen.add(f)
                    found.append(f)
    if not found:
        raise FileNotFoundError(
            f"no motion files found under {base} (expected <dataset-N>/<stem>.npz; "
            "run `bpg data prepare --source bandai --out cache`)"
        )
    return found


def load_split_stems(split: str) -> list[str] | None:
    """The stems of a split: a name (bpg.models.splits), a ``.txt`` list, or ``"all"`` (None)."""
    if split == "all":
        return None
    if split.endswith(".txt") or os.path.sep in split:
        path = Path(split)
        if not path.is_file():
            raise FileNotFoundError(f"split list {path} does not exist")
        lines = path.read_text(encoding="utf-8").splitlines()
        return [ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")]
    from bpg.models.splits import load_split

    return list(load_split(split))


def load_sequences(
    data_dir: str | os.PathLike,
    split: str | None = "train",
    stems: Sequence[str] | None = None,
    min_frames: int = 2,
) -> list[SequenceData]:
    """Load and precompute the sequences of a split (or of explicit stems) from the cache."""
    if stems is None and split is not None:
        stems = load_split_stems(split)
    seqs = []
    for f in find_motion_files(data_dir, stems):
        m = Motion.load(f)
        if m.num_frames < min_frames:
            continue
        seqs.append(SequenceData.from_motion(m, name=f"{f.parent.name}/{f.stem}"))
    if not seqs:
        raise FileNotFoundError(f"no usable sequences for split {split!r} under {data_dir}")
    return seqs


def load_train_val(data: str, train_split: str, val_split: str, window: int,
                   verbose: bool = True) -> tuple[WindowDataset, WindowDataset | None, str]:
    """(training windows, validation windows or None when the split has none, the training
    data's one-line description that checkpoints and summaries carry)."""
    train_ds = WindowDataset(load_sequences(data, train_split), window=window)
    val_ds = None
    try:
        val_ds = WindowDataset(load_sequences(data, val_split), window=window)
    except (FileNotFoundError, KeyError, ValueError) as e:
        if verbose:
            print(f"bpg train: no validation data ({e}); best.pt follows the last step",
                  file=sys.stderr)
    training_data = (f"{Path(data)} split {train_split!r}: {len(train_ds.names)} sequences, "
                     f"{len(train_ds)} frames at {train_ds.fps:g} fps")
    return train_ds, val_ds, training_data


def mean_rest_offsets(seqs: Sequence[SequenceData]) -> np.ndarray:
    """Frame-weighted mean rest skeleton (22, 3) of a set of sequences."""
    w = np.array([s.num_frames for s in seqs], dtype=np.float64)
    off = np.stack([s.offsets.astype(np.float64) for s in seqs])
    return (off * w[:, None, None]).sum(0) / w.sum()


class WindowDataset:
    """All frames of all sequences as samples; ``batch(indices, ...)`` builds a numpy batch."""

    def __init__(self, seqs: Sequence[SequenceData], window: int = DEFAULT_WINDOW) -> None:
        if not seqs:
            raise ValueError("WindowDataset needs at least one sequence")
        fps = {s.fps for s in seqs}
        if len(fps) != 1:
            raise ValueError(f"sequences have different frame rates {sorted(fps)}")
        self.fps = float(fps.pop())
        self.window = int(window)
        self.names = [s.name for s in seqs]
        lengths = np.array([s.num_frames for s in seqs], dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self.lengths = lengths
        cat = np.concatenate
        self.features = cat([s.features for s in seqs])
        self.sensor_rot = cat([s.sensor_rot for s in seqs])
        self.sensor_pos = cat([s.sensor_pos for s in seqs])
        self.target_rot6d = cat([s.target_rot6d for s in seqs])
        self.target_pos = cat([s.target_pos for s in seqs])
        self.root_trans = cat([s.root_trans for s in seqs])
        self.seq_offsets = np.stack([s.offsets for s in seqs])
        self.seq_of_frame = np.repeat(np.arange(len(seqs)), lengths)
        self.rest_offsets = mean_rest_offsets(seqs).astype(np.float32)

    def __len__(self) -> int:
        return int(self.features.shape[0])

    def _window_frames(self, idx: np.ndarray) -> np.ndarray:
        """Flat frame indices (B, window) of the causal windows ending at flat frames ``idx``."""
        seq = self.seq_of_frame[idx]
        start = self.starts[seq]
        t = idx - start
        rel = t[:, None] + np.arange(-self.window + 1, 1)[None, :]
        return start[:, None] + np.maximum(rel, 0)

    def batch(
        self, idx: np.ndarray, yaw: np.ndarray | None = None, aug=None
    ) -> dict[str, np.ndarray]:
        """Inputs and targets of flat frame indices ``idx``; ``yaw`` (B,) radians to augment;
        ``aug`` a :class:`bpg.models.augment.Draw` for the motion augmentations (FK path).

        Returns float32 arrays: ``x`` (B, window, 54), ``rot6d`` (B, 22, 6), ``pos`` (B, 22, 3)
        root-relative, ``offsets`` (B, 22, 3), and ``head_pos`` (B, 3) root-relative.
        """
        if aug is not None:
            from bpg.models.augment import motion_batch

            return motion_batch(self, idx, yaw, aug)
        idx = np.asarray(idx, dtype=np.int64)
        win = self._window_frames(idx)
        rot6d = self.target_rot6d[idx].copy()
        pos = self.target_pos[idx].copy()
        if yaw is None:
            x = self.features[win]
        else:
            yaw_m = yaw_matrix(np.asarray(yaw, dtype=np.float64)).astype(np.float32)  # (B,3,3)
            start = self.starts[self.seq_of_frame[idx]]
            prev = np.maximum(win - 1, start[:, None])
            rot = _rotate(yaw_m, self.sensor_rot[win], axis=-2)
            prot = _rotate(yaw_m, self.sensor_rot[prev], axis=-2)
            p = _rotate(yaw_m, self.sensor_pos[win], axis=-1)
            pp = _rotate(yaw_m, self.sensor_pos[prev], axis=-1)
            x = frame_features(rot, p, prot, pp).astype(np.float32)
            # root orientation target R0 -> Y R0 (6D = its first two columns, so rotate them)
            rot6d[:, 0] = _rotate(yaw_m, rot6d[:, 0].reshape(-1, 2, 3), axis=-1).reshape(-1, 6)
            pos = _rotate(yaw_m, pos, axis=-1)
        x = canonicalize_window(x).astype(np.float32, copy=False)
        offsets = self.seq_offsets[self.seq_of_frame[idx]]
        return {
            "x": x,
            "rot6d": rot6d.astype(np.float32, copy=False),
            "pos": pos.astype(np.float32, copy=False),
            "offsets": offsets.astype(np.float32, copy=False),
            "head_pos": pos[:, HEAD_JOINT].astype(np.float32, copy=False),
        }


def _rotate(rot: np.ndarray, v: np.ndarray, axis: int) -> np.ndarray:
    """Apply per-sample rotations (B, 3, 3) to the 3-vectors along ``axis`` of v (B, ...)."""
    moved = np.moveaxis(v, axis, 1)
    flat = moved.reshape(moved.shape[0], 3, -1)
    return np.moveaxis((rot @ flat).reshape(moved.shape), 1, axis)


def random_yaw(seed: int, epoch: int, position: int, rank: int, n: int) -> np.ndarray:
    """Augmentation angles of one batch, a pure function of where the batch is in the run."""
    rng = np.random.default_rng([int(seed), 0xA06, int(epoch), int(position), int(rank)])
    return rng.uniform(-np.pi, np.pi, size=n)


class ResumableSampler:
    """Deterministic epoch permutations from (seed, epoch); state = (epoch, position).

    ``position`` counts the samples of the current epoch already handed out *by this rank*
    (an index into its shard). Batches have a constant size and run on into the next epoch
    when an epoch's shard is exhausted. Every rank's shard has the same length
    (``num_samples // world`` samples; the remainder of a permutation is left out that epoch).
    """

    def __init__(self, num_samples: int, seed: int = 0, rank: int = 0, world: int = 1) -> None:
        if num_samples < world:
            raise ValueError(f"{num_samples} samples cannot be shared by {world} ranks")
        if not 0 <= rank < world:
            raise ValueError(f"rank {rank} outside world of {world}")
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.rank = int(rank)
        self.world = int(world)
        self.epoch = 0
        self.position = 0
        self._cache: tuple[int, np.ndarray] | None = None

    @property
    def shard_size(self) -> int:
        return self.num_samples // self.world

    def shard(self, epoch: int) -> np.ndarray:
        if self._cache is None or self._cache[0] != epoch:
            perm = np.random.default_rng([self.seed, int(epoch)]).permutation(self.num_samples)
            self._cache = (epoch, perm[: self.shard_size * self.world][self.rank :: self.world])
        return self._cache[1]

    def next_batch(self, size: int) -> tuple[np.ndarray, tuple[int, int]]:
        """The next ``size`` sample indices and the (epoch, position) the batch started at."""
        where = (self.epoch, self.position)
        parts = []
        need = int(size)
        while need:
            sh = self.shard(self.epoch)
            take = min(need, len(sh) - self.position)
            parts.append(sh[self.position : self.position + take])
            self.position += take
            need -= take
            if self.position >= len(sh):
                self.epoch += 1
                self.position = 0
        return np.concatenate(parts), where

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed,
                "num_samples": self.num_samples, "world": self.world}

    def load_state_dict(self, state: dict[str, int]) -> None:
        for key in ("seed", "num_samples", "world"):
            if key in state and int(state[key]) != getattr(self, key):
                raise ValueError(
                    f"sampler state was saved with {key}={state[key]}, this run has "
                    f"{getattr(self, key)}: resume with the same data, seed and world size"
                )
        self.epoch = int(state["epoch"])
        self.position = int(state["position"])


def fixed_subsample(num_samples: int, count: int, seed: int = 0) -> np.ndarray:
    """A fixed, sorted subsample of sample indices (all of them if ``count >= num_samples``)."""
    if count <= 0 or count >= num_samples:
        return np.arange(num_samples)
    rng = np.random.default_rng([int(seed), 0x7A1])
    return np.sort(rng.choice(num_samples, size=count, replace=False))


__all__ = [
    "NUM_JOINTS",
    "ResumableSampler",
    "SequenceData",
    "WindowDataset",
    "find_motion_files",
    "fixed_subsample",
    "load_sequences",
    "mean_rest_offsets",
    "random_yaw",
]
