"""The canonical motion sequence and its one on-disk format.

A :class:`Motion` is a body animation on the SMPL 22-joint skeleton:

- ``local_quat`` (T, 22, 4) float32, local joint rotations as (w, x, y, z); joint 0 is the
  global root (pelvis) orientation;
- ``root_trans`` (T, 3) float32, the pelvis world position in metres;
- ``offsets`` (22, 3) float32, the rest skeleton: joint j relative to its parent in the
  parent's frame, metres; ``offsets[0]`` is zero (the pelvis sits at ``root_trans``);
- ``fps``, ``source`` (e.g. "bandai-namco/dataset-1/..."), ``licence``, ``name``.

World frame: right-handed, metres, +Y up, the body facing +Z and its left on +X in the rest
pose. Rest pose = all local rotations identity: a T-pose with every joint frame aligned with
the world axes (SMPL's convention), so a rotation's meaning matches SMPL/AMASS data.

On disk: one ``.npz`` (numpy's zip of arrays, no pickle) with exactly those keys plus
``format`` = "bpg-motion" and ``format_version`` = 1. Written atomically.
"""

from __future__ import annotations

import io
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io_utils import atomic_write_bytes
from .kinematics import forward_kinematics
from .rotations import quat_to_matrix
from .skeleton import NUM_JOINTS

FORMAT = "bpg-motion"
FORMAT_VERSION = 1


class MotionFormatError(ValueError):
    """A motion file is missing, corrupt, or not in the bpg-motion format."""


@dataclass
class Motion:
    local_quat: np.ndarray
    root_trans: np.ndarray
    offsets: np.ndarray
    fps: float
    source: str = ""
    licence: str = ""
    name: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.local_quat = np.ascontiguousarray(self.local_quat, dtype=np.float32)
        self.root_trans = np.ascontiguousarray(self.root_trans, dtype=np.float32)
        self.offsets = np.ascontiguousarray(self.offsets, dtype=np.float32)
        self.validate()

    def validate(self) -> None:
        t = self.local_quat.shape[0] if self.local_quat.ndim else 0
        if self.local_quat.shape != (t, NUM_JOINTS, 4):
            raise MotionFormatError(f"local_quat must be (T, 22, 4), got {self.local_quat.shape}")
        if self.root_trans.shape != (t, 3):
            raise MotionFormatError(f"root_trans must be ({t}, 3), got {self.root_trans.shape}")
        if self.offsets.shape != (NUM_JOINTS, 3):
            raise MotionFormatError(f"offsets must be (22, 3), got {self.offsets.shape}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise MotionFormatError(f"fps must be positive, got {self.fps}")
        for k in ("local_quat", "root_trans", "offsets"):
            if not np.isfinite(getattr(self, k)).all():
                raise MotionFormatError(f"{k} contains NaN or inf")

    @property
    def num_frames(self) -> int:
        return int(self.local_quat.shape[0])

    def local_matrices(self, dtype=np.float64) -> np.ndarray:
        return quat_to_matrix(self.local_quat.astype(dtype))

    def global_pose(self, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (T, 22, 3, 3) and joint positions (T, 22, 3) by FK."""
        return forward_kinematics(
            self.local_matrices(dtype), self.offsets.astype(dtype), self.root_trans.astype(dtype)
        )

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            format=np.array(FORMAT),
            format_version=np.array(FORMAT_VERSION),
            local_quat=self.local_quat,
            root_trans=self.root_trans,
            offsets=self.offsets,
            fps=np.array(self.fps, dtype=np.float64),
            source=np.array(self.source),
            licence=np.array(self.licence),
            name=np.array(self.name),
        )
        return buf.getvalue()

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_write_bytes(path, self.to_bytes())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Motion:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z or str(z["format"]) != FORMAT:
                    raise MotionFormatError(f"{path}: not a {FORMAT} file (no 'format' key)")
                ver = int(z["format_version"])
                if ver != FORMAT_VERSION:
                    raise MotionFormatError(
                        f"{path}: format_version {ver}, this code reads {FORMAT_VERSION}"
                    )
                return cls(
                    local_quat=z["local_quat"],
                    root_trans=z["root_trans"],
                    offsets=z["offsets"],
                    fps=float(z["fps"]),
                    source=str(z["source"]),
                    licence=str(z["licence"]),
                    name=str(z["name"]),
                )
        except MotionFormatError:
            raise
        except FileNotFoundError as e:
            raise MotionFormatError(f"{path}: no such file") from e
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error,
                NotImplementedError) as e:  # corrupt zip/deflate data, odd compression
            raise MotionFormatError(f"{path}: unreadable motion file ({e})") from e
