"""BVH motion files: a reader (``.bvh`` / ``.bvh.gz``), forward kinematics, and a writer.

Why our own reader: none in our dependency set (numpy only on the runtime side) reads gzip
input, keeps per-joint position channels (the Bandai Namco files give every joint 6 channels
and the position channels *replace* the OFFSET as the joint's local translation), and reports
a malformed or truncated file by file name and line number. The MOTION block is parsed in
bulk with numpy, so a file costs about as much as reading its text.

Conventions: channel values are kept as read (BVH units, usually centimetres; angles in
degrees). Rotation channels compose in the listed order, the first listed outermost
(``Zrotation Xrotation Yrotation`` -> ``R = Rz @ Rx @ Ry``), as in
:func:`bpg.runtime.rotations.euler_to_matrix`.
"""

from __future__ import annotations

import gzip
import io
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..rotations import euler_to_matrix, matrix_to_euler, quat_to_matrix
from ..skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS
from .atomic import atomic_write_text
from .motion import Motion

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
_VALID_CHANNELS = frozenset(POSITION_CHANNELS + ROTATION_CHANNELS)


class BVHError(ValueError):
    """A BVH file is malformed or truncated; the message names the file and line."""

    def __init__(self, path: str | os.PathLike, line: int | None, message: str) -> None:
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


@dataclass
class BVH:
    """A parsed BVH file: the joint hierarchy and the raw per-frame channel values.

    ``frames[:, channel_index[j]:channel_index[j] + len(channels[j])]`` are joint j's
    channels, in the order ``channels[j]`` lists them. Joints are in file order, so a parent
    always precedes its children. End Sites are not joints (their offsets are in
    ``end_sites``, keyed by the joint that carries them).
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    channel_index: np.ndarray
    frames: np.ndarray
    frame_time: float
    path: str = ""
    end_sites: dict[int, np.ndarray] | None = None

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.path}: no joint named {name!r}") from None

    def local_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame local rotations (T, J, 3, 3) and translations (T, J, 3), float64.

        A joint's translation is its OFFSET with each position channel replacing the
        matching component; its rotation is the product of its rotation channels.
        """
        t, nj = self.num_frames, self.num_joints
        rot = np.broadcast_to(np.eye(3), (t, nj, 3, 3)).copy()
        trans = np.broadcast_to(self.offsets, (t, nj, 3)).copy()
        for j, chans in enumerate(self.channels):
            base = int(self.channel_index[j])
            rot_axes, rot_cols = "", []
            for k, ch in enumerate(chans):
                if ch in POSITION_CHANNELS:
                    trans[:, j, POSITION_CHANNELS.index(ch)] = self.frames[:, base + k]
                else:
                    rot_axes += ch[0]
                    rot_cols.append(base + k)
            if rot_axes:
                rot[:, j] = euler_to_matrix(self.frames[:, rot_cols], rot_axes)
        return rot, trans

    def world(self) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: world rotations (T, J, 3, 3) and positions (T, J, 3)."""
        rot, trans = self.local_transforms()
        g_rot = np.empty_like(rot)
        pos = np.empty_like(trans)
        for j in range(self.num_joints):
            p = int(self.parents[j])
            if p < 0:
                g_rot[:, j] = rot[:, j]
                pos[:, j] = trans[:, j]
            else:
                g_rot[:, j] = g_rot[:, p] @ rot[:, j]
                pos[:, j] = pos[:, p] + np.einsum("tij,tj->ti", g_rot[:, p], trans[:, j])
        return g_rot, pos


#: Largest BVH file read (bytes on disk) and largest text it may decompress to; a file
#: beyond either raises BVHError before it is read whole. The biggest Bandai Namco file is
#: 2.4 MB of text. Change these module constants for longer recordings.
MAX_BVH_FILE_BYTES = 32 << 20
MAX_BVH_TEXT_BYTES = 32 << 20
#: Most channel values (frames x channels) a BVH may declare (32 MB as float64; 15x the
#: largest Bandai file, 32 min of a 69-channel SMPL-22 BVH at 30 fps).
MAX_BVH_VALUES = 4 << 20
#: Most joints in a hierarchy.
MAX_BVH_JOINTS = 1000
#: Most lines in a file (4.6 h of frames at 30 fps, 70 min at 120 fps).
MAX_BVH_LINES = 500_000
#: Accepted ``Frame Time`` range, seconds (10 000 fps down to 0.1 fps).
FRAME_TIME_RANGE = (1e-4, 10.0)


def _gunzip(path: Path, raw: bytes) -> bytes:
    """Decompress every gzip member of ``raw`` (linear in the size: the gzip module streams
    members), at most MAX_BVH_TEXT_BYTES; trailing zero padding is ignored."""
    out = bytearray()
    try:
        with gzip.GzipFile(fileobj=io.BytesIO(raw)) as g:
            while True:
                chunk = g.read(1 << 20)
                if not chunk:
                    break
                out += chunk
                if len(out) > MAX_BVH_TEXT_BYTES:
                    raise BVHError(path, None, f"decompresses to more than MAX_BVH_TEXT_BYTES = "
                                   f"{MAX_BVH_TEXT_BYTES} bytes (a gzip bomb, or too long a "
                                   "recording for this reader)")
    except EOFError as e:
        raise BVHError(path, out.count(b"\n") + 1,
                       "gzip stream is truncated (file cut off here)") from e
    except (OSError, zlib.error) as e:  # BadGzipFile is an OSError
        raise BVHError(path, out.count(b"\n") + 1, f"corrupt gzip data ({e})") from e
    return bytes(out)


def _read_text(path: Path) -> str:
    """File text; a truncated gzip stream raises BVHError at the last line that arrived."""
    size = path.stat().st_size
    if size > MAX_BVH_FILE_BYTES:
        raise BVHError(path, None, f"file is {size} bytes, more than MAX_BVH_FILE_BYTES = "
                       f"{MAX_BVH_FILE_BYTES}")
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = _gunzip(path, raw)
    elif len(raw) > MAX_BVH_TEXT_BYTES:
        raise BVHError(path, None, f"more than MAX_BVH_TEXT_BYTES = {MAX_BVH_TEXT_BYTES} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise BVHError(path, line, "not a text file (invalid UTF-8)") from e


def read_bvh(path: str | os.PathLike) -> BVH:
    """Parse a ``.bvh`` or ``.bvh.gz`` file (gzip detected by content, not by name)."""
    path = Path(path)
    if not path.is_file():
        raise BVHError(path, None, "no such file")
    try:
        text = _read_text(path)
    except OSError as e:
        raise BVHError(path, None, f"cannot read ({e})") from e
    return parse_bvh(text, path)


def parse_bvh(text: str, path: str | os.PathLike = "<string>") -> BVH:
    """Parse BVH text; ``path`` only names the source in error messages."""
    n_lines = text.count("\n") + 1
    if n_lines > MAX_BVH_LINES:  # before splitting: each line costs a Python string
        raise BVHError(path, None, f"{n_lines} lines, more than MAX_BVH_LINES = {MAX_BVH_LINES}")
    lines = text.splitlines()
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []  # joint index per open brace; -2 marks an End Site block
    pending: int | None = None  # joint declared, brace not yet opened
    in_end_site = False
    motion_line = None
    i = 0

    def err(msg: str, line: int | None = None) -> BVHError:
        return BVHError(path, (i + 1) if line is None else line, msg)

    def floats(toks: list[str], n: int, what: str) -> list[float]:
        if len(toks) != n:
            raise err(f"{what} needs {n} numbers, got {len(toks)}")
        try:
            vals = [float(x) for x in toks]
        except ValueError as e:
            raise err(f"{what}: not a number ({e})") from e
        if not all(np.isfinite(vals)):
            raise err(f"{what}: non-finite value")
        return vals

    while i < len(lines) and not lines[i].strip():
        i += 1
    if i >= len(lines) or lines[i].split()[0] != "HIERARCHY":
        raise err("not a BVH file: the first line must be 'HIERARCHY'", min(i + 1, len(lines)))
    i += 1
    while i < len(lines):
        toks = lines[i].split()
        if not toks:
            i += 1
            continue
        key = toks[0]
        if key in ("ROOT", "JOINT"):
            if pending is not None or in_end_site:
                raise err(f"{key} where '{{' was expected")
            if key == "ROOT" and stack:
                raise err("ROOT inside another joint")
            if key == "JOINT" and not stack:
                raise err("JOINT outside any ROOT")
            if len(toks) < 2:
                raise err(f"{key} without a name")
            name = " ".join(toks[1:])
            if name in names:
                raise err(f"duplicate joint name {name!r}")
            if len(names) >= MAX_BVH_JOINTS:
                raise err(f"more than MAX_BVH_JOINTS = {MAX_BVH_JOINTS} joints")
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append([np.nan] * 3)
            channels.append(())
            pending = len(names) - 1
        elif key == "End":
            if pending is not None or not stack or stack[-1] < 0:
                raise err("End Site outside a joint")
            pending = -2
        elif key == "{":
            if pending is None:
                raise err("unexpected '{'")
            stack.append(pending)
            in_end_site = pending == -2
            pending = None
        elif key == "}":
            if not stack or pending is not None:
                raise err("unexpected '}'")
            top = stack.pop()
            if top >= 0 and not np.isfinite(offsets[top]).all():
                raise err(f"joint {names[top]!r} has no OFFSET")
            in_end_site = False
        elif key == "OFFSET":
            if not stack or pending is not None:
                raise err("OFFSET outside a joint block")
            vals = floats(toks[1:], 3, "OFFSET")
            if stack[-1] == -2:
                end_sites[stack[-2]] = np.array(vals)
            else:
                offsets[stack[-1]] = vals
        elif key == "CHANNELS":
            if not stack or stack[-1] < 0 or pending is not None:
                raise err("CHANNELS outside a joint block")
            try:
                n = int(toks[1])
            except (IndexError, ValueError):
                raise err("CHANNELS needs a count") from None
            chans = tuple(toks[2:])
            if len(chans) != n:
                raise err(f"CHANNELS says {n} but lists {len(chans)}")
            bad = [c for c in chans if c not in _VALID_CHANNELS]
            if bad or len(set(chans)) != len(chans):
                raise err(f"bad channel list {list(chans)}")
            channels[stack[-1]] = chans
        elif key == "MOTION":
            if stack or pending is not None:
                raise err("MOTION before the hierarchy is closed (missing '}')")
            motion_line = i
            break
        else:
            raise err(f"unexpected {key!r} in the hierarchy")
        i += 1
    if motion_line is None:
        if stack or pending is not None:
            raise err("file ends inside the hierarchy (truncated)", len(lines))
        raise err("no MOTION section", len(lines))
    if not names:
        raise err("no joints in the hierarchy")

    # "Frames: N" then "Frame Time: t"
    def header(idx: int, label: str) -> tuple[int, str]:
        while idx < len(lines) and not lines[idx].strip():
            idx += 1
        if idx >= len(lines):
            raise BVHError(path, len(lines), f"file ends before '{label}' (truncated)")
        line = lines[idx].strip()
        if not line.startswith(label):
            raise BVHError(path, idx + 1, f"expected '{label}', got {line[:40]!r}")
        return idx, line[len(label):].strip()

    k, val = header(motion_line + 1, "Frames:")
    try:
        n_frames = int(val)
    except ValueError:
        raise BVHError(path, k + 1, f"bad frame count {val!r}") from None
    if n_frames < 0:
        raise BVHError(path, k + 1, "negative frame count")
    k, val = header(k + 1, "Frame Time:")
    try:
        frame_time = float(val)
    except ValueError:
        raise BVHError(path, k + 1, f"bad frame time {val!r}") from None
    lo, hi = FRAME_TIME_RANGE
    if not (np.isfinite(frame_time) and lo <= frame_time <= hi):
        raise BVHError(path, k + 1, f"frame time must be in [{lo:g}, {hi:g}] s, got {val!r}")
    first = k + 1

    sizes = [len(c) for c in channels]
    n_ch = int(sum(sizes))
    if n_frames * max(n_ch, 1) > MAX_BVH_VALUES:
        raise BVHError(path, motion_line + 2, f"{n_frames} frames x {n_ch} channels is more than "
                       f"MAX_BVH_VALUES = {MAX_BVH_VALUES}")
    channel_index = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    n_data = sum(1 for ln in lines[first:] if not ln.isspace() and ln)
    if n_data < n_frames:
        raise BVHError(path, len(lines),
                       f"file declares {n_frames} frames but has {n_data} (truncated)")
    frames = np.empty((n_frames, n_ch))
    got = 0  # frames parsed so far, in blocks so the token lists stay small
    block: list[list[str]] = []
    block_lines: list[int] = []

    def flush() -> None:
        nonlocal got
        for r, ln in zip(block, block_lines, strict=True):
            if len(r) != n_ch:
                raise BVHError(path, ln, f"frame has {len(r)} values, expected {n_ch}")
        try:
            vals = np.array(block, dtype=np.float64).reshape(len(block), n_ch)
        except ValueError:
            for r, ln in zip(block, block_lines, strict=True):
                try:
                    np.array(r, dtype=np.float64)
                except ValueError as e:
                    raise BVHError(path, ln, f"not a number ({e})") from None
            raise
        fin = np.isfinite(vals).all(axis=1)
        if not fin.all():
            raise BVHError(path, block_lines[int(np.argmin(fin))], "non-finite value in frame")
        frames[got:got + len(block)] = vals
        got += len(block)
        block.clear()
        block_lines.clear()

    for k in range(first, len(lines)):
        r = lines[k].split()
        if not r:
            continue
        if got + len(block) >= n_frames:
            raise BVHError(path, k + 1, f"more frame lines than the declared {n_frames}")
        block.append(r)
        block_lines.append(k + 1)
        if len(block) >= 4096:
            flush()
    if block:
        flush()
    if got < n_frames:
        raise BVHError(path, len(lines),
                       f"file declares {n_frames} frames but has {got} (truncated)")
    return BVH(
        names=names,
        parents=np.array(parents, dtype=np.int64),
        offsets=np.array(offsets, dtype=np.float64),
        channels=channels,
        channel_index=channel_index,
        frames=frames,
        frame_time=frame_time,
        path=str(path),
        end_sites=end_sites,
    )


# ----------------------------------------------------------------------------- writing

#: End Site offsets (metres, in the joint's T-pose frame) for the SMPL-22 leaf joints, so a
#: viewer draws the head, hands and toes with a visible bone.
_SMPL_END_SITES = {
    10: (0.0, 0.0, 0.05),
    11: (0.0, 0.0, 0.05),
    15: (0.0, 0.10, 0.0),
    20: (0.08, 0.0, 0.0),
    21: (-0.08, 0.0, 0.0),
}
_ROT_ORDER = "ZXY"


def write_bvh(path: str | os.PathLike, motion: Motion, scale: float = 100.0) -> Path:
    """Write a bpg ``Motion`` (SMPL-22) as BVH, atomically.

    Joints carry SMPL names and T-pose offsets (metres x ``scale``, centimetres by default);
    the root has ``Xposition Yposition Zposition Zrotation Xrotation Yrotation`` (position =
    ``root_trans``, the pelvis), every other joint ``Zrotation Xrotation Yrotation``. The rest
    pose is the Motion's T-pose, so the rotation channels are the local rotations as-is.
    """
    children: dict[int, list[int]] = {j: [] for j in range(NUM_JOINTS)}
    for j in range(1, NUM_JOINTS):
        children[PARENTS[j]].append(j)
    off = motion.offsets.astype(np.float64) * scale
    out = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        kind = "ROOT" if j == 0 else "JOINT"
        out.append(f"{ind}{kind} {JOINT_NAMES[j]}")
        out.append(f"{ind}{{")
        o = off[j] if j else np.zeros(3)
        out.append(f"{ind}  OFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}")
        if j == 0:
            out.append(f"{ind}  CHANNELS 6 Xposition Yposition Zposition "
                       "Zrotation Xrotation Yrotation")
        else:
            out.append(f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            e = np.asarray(_SMPL_END_SITES.get(j, (0.0, 0.0, 0.0))) * scale
            out.append(f"{ind}  End Site")
            out.append(f"{ind}  {{")
            out.append(f"{ind}    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}")
            out.append(f"{ind}  }}")
        out.append(f"{ind}}}")

    emit(0, 0)
    order = [0]
    stack = list(reversed(children[0]))
    while stack:  # same depth-first order as emit()
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    rot = quat_to_matrix(motion.local_quat.astype(np.float64))
    eul = matrix_to_euler(rot, _ROT_ORDER)  # (T, 22, 3) degrees
    cols = [motion.root_trans.astype(np.float64) * scale]
    cols += [eul[:, j] for j in order]
    table = np.concatenate(cols, axis=1)
    out.append("MOTION")
    out.append(f"Frames: {motion.num_frames}")
    out.append(f"Frame Time: {1.0 / motion.fps:.8f}")
    body = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in table)
    return atomic_write_text(path, "\n".join(out) + "\n" + body + ("\n" if len(table) else ""))


def smpl_bvh_to_motion(bvh: BVH, scale: float = 0.01) -> Motion:
    """Read back a BVH written by :func:`write_bvh` (SMPL joint names, T-pose rest)."""
    try:
        idx = [bvh.index(n) for n in JOINT_NAMES]
    except KeyError as e:
        raise BVHError(bvh.path, None, f"not an SMPL-22 BVH ({e})") from None
    rot, trans = bvh.local_transforms()
    offsets = bvh.offsets[idx] * scale
    offsets[0] = 0.0
    from ..rotations import matrix_to_quat

    return Motion(
        local_quat=matrix_to_quat(rot[:, idx]),
        root_trans=trans[:, idx[0]] * scale,
        offsets=offsets,
        fps=bvh.fps,
        source=bvh.path,
        name=Path(bvh.path).name,
    )
