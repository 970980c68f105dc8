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
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..kinematics import forward_kinematics
from ..rotations import quat_to_matrix
from ..skeleton import NUM_JOINTS
from .atomic import atomic_write_bytes

FORMAT = "bpg-motion"
FORMAT_VERSION = 1


class MotionFormatError(ValueError):
    """A motion file is missing, corrupt, or not in the bpg-motion format."""


#: Most bytes an ``.npz`` may decompress to (sum of its members' sizes) and most members;
#: beyond either :func:`load_npz` raises before reading any array. 4 h of 30 fps motion is
#: ~200 MB. Module constants: change them for longer recordings.
MAX_NPZ_BYTES = 1 << 30
MAX_NPZ_MEMBERS = 64
#: Accepted frame rates of a motion, frames per second.
FPS_RANGE = (0.1, 10000.0)
#: Largest |root_trans| component and |offset| component accepted, metres.
MAX_ROOT_TRANS = 1e4
MAX_OFFSET = 10.0


def load_npz(path: str | os.PathLike, max_bytes: int | None = None,
             error: type[ValueError] = MotionFormatError) -> dict[str, np.ndarray]:
    """Every array of a numpy ``.npz`` (no pickles), bounded: the zip directory's sizes and
    each array's header are checked before anything is decompressed, so a bomb, a lying
    header or a corrupt archive raises ``error`` (with the path) and never allocates more
    than the file's declared contents (at most ``max_bytes``, default MAX_NPZ_BYTES)."""
    path = Path(path)
    cap = MAX_NPZ_BYTES if max_bytes is None else int(max_bytes)
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except OSError as e:
        raise error(f"{path}: cannot read ({e})") from None
    if magic.startswith(b"\x93NUMPY"):
        raise error(f"{path}: a single .npy array, not an .npz archive of named arrays")
    if not magic.startswith(b"PK\x03\x04"):
        raise error(f"{path}: not an .npz file (numpy's zip of arrays); "
                    f"starts with {magic[:4]!r}")
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_NPZ_MEMBERS:
                raise error(f"{path}: {len(infos)} members, more than {MAX_NPZ_MEMBERS}")
            total = sum(i.file_size for i in infos)
            if total > cap:
                raise error(f"{path}: decompresses to {total} bytes, more than the limit "
                            f"{cap} (MAX_NPZ_BYTES)")
            for info in infos:
                out[_member_key(info.filename)] = _read_member(zf, info, path, error)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, RuntimeError,
            zlib.error, EOFError, OSError, ValueError, TypeError, KeyError, OverflowError,
            UnicodeDecodeError) as e:
        if isinstance(e, error):
            raise
        raise error(f"{path}: corrupt or unsupported .npz ({type(e).__name__}: "
                    f"{str(e)[:200]})") from None
    return out


def _member_key(name: str) -> str:
    return name[:-4] if name.endswith(".npy") else name


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path, error) -> np.ndarray:
    if info.flag_bits & 0x1:
        raise error(f"{path}: member {info.filename!r} is encrypted")
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise error(f"{path}: member {info.filename!r} uses compression method "
                    f"{info.compress_type} (numpy writes stored or deflated)")
    if not info.filename.endswith(".npy"):
        raise error(f"{path}: member {info.filename!r} is not a .npy array")
    with zf.open(info) as m:
        try:
            version = np.lib.format.read_magic(m)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(
                    m, max_header_size=10000)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(
                    m, max_header_size=10000)
            else:
                raise error(f"{path}: member {info.filename!r}: unknown .npy version {version}")
        except error:
            raise
        except Exception as e:  # numpy's header parser (a Python literal) raises many types:
            # ValueError, SyntaxError, tokenize.TokenError, TypeError, ...
            raise error(f"{path}: member {info.filename!r} has a corrupt .npy header "
                        f"({type(e).__name__})") from None
        if dtype.hasobject:
            raise error(f"{path}: member {info.filename!r} holds Python objects (pickle), "
                        "which are never loaded")
        count = math.prod(shape)
        need = count * dtype.itemsize
        if need > info.file_size:
            raise error(f"{path}: member {info.filename!r} declares shape {shape} "
                        f"({need} bytes) but holds {info.file_size} bytes")
        data = bytearray(m.read())  # to the member's end, so the CRC is checked
    if len(data) != need:
        raise error(f"{path}: member {info.filename!r} has {len(data)} data bytes, its header "
                    f"says {need}")
    arr = np.frombuffer(data, dtype=dtype, count=count)
    return arr.reshape(shape, order="F" if fortran else "C")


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
        try:
            fps = float(self.fps)
        except (TypeError, ValueError, OverflowError):
            raise MotionFormatError(f"fps must be a number, got {self.fps!r}") from None
        lo, hi = FPS_RANGE
        if not (np.isfinite(fps) and lo <= fps <= hi):
            raise MotionFormatError(f"fps must be in [{lo:g}, {hi:g}], got {self.fps!r}")
        for k in ("local_quat", "root_trans", "offsets"):
            if not np.isfinite(getattr(self, k)).all():
                raise MotionFormatError(f"{k} contains NaN or inf")
        if t and np.abs(self.root_trans).max() > MAX_ROOT_TRANS:
            raise MotionFormatError(f"root_trans beyond {MAX_ROOT_TRANS:g} m (units must be "
                                    "metres)")
        if np.abs(self.offsets).max() > MAX_OFFSET:
            raise MotionFormatError(f"offsets beyond {MAX_OFFSET:g} m per bone (units must be "
                                    "metres)")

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
    def load(cls, path: str | os.PathLike, max_bytes: int | None = None) -> Motion:
        """Read a bpg-motion ``.npz`` (bounded by :func:`load_npz`)."""
        path = Path(path)
        z = load_npz(path, max_bytes)
        return cls.from_arrays(z, path)

    @classmethod
    def from_arrays(cls, z: dict[str, np.ndarray], path: str | os.PathLike = "<arrays>"):
        """A Motion from the arrays of a bpg-motion ``.npz`` (as :func:`load_npz` returns)."""
        try:
            if "format" not in z or str(z["format"]) != FORMAT:
                raise MotionFormatError(f"{path}: not a {FORMAT} file (no 'format' key)")
            ver = z["format_version"]
            if ver.shape != () or ver.dtype.kind not in "iu" or int(ver) != FORMAT_VERSION:
                raise MotionFormatError(
                    f"{path}: format_version {ver!r:.40}, this code reads {FORMAT_VERSION}")
            fps = z["fps"]
            if fps.shape != () or fps.dtype.kind not in "fiu":
                raise MotionFormatError(f"{path}: fps must be a number, got {fps!r:.40}")
            for k in ("local_quat", "root_trans", "offsets"):
                if z[k].dtype.kind not in "fiu":
                    raise MotionFormatError(f"{path}: {k} must be numbers, dtype {z[k].dtype}")
            return cls(
                local_quat=z["local_quat"],
                root_trans=z["root_trans"],
                offsets=z["offsets"],
                fps=float(fps),
                source=str(z["source"]),
                licence=str(z["licence"]),
                name=str(z["name"]),
            )
        except MotionFormatError as e:
            if str(e).startswith(str(path)):
                raise
            raise MotionFormatError(f"{path}: {e}") from None
        except KeyError as e:
            raise MotionFormatError(f"{path}: bpg-motion file lacks {e}") from None
        except (ValueError, TypeError, OverflowError) as e:
            raise MotionFormatError(f"{path}: unreadable motion file ({e})") from None
