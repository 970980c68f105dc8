"""The bpg wire format: fixed-size little-endian binary frames between an app and `bpg serve`.

Version 1. The normative description (offsets, types, ordering, errors, session rules) is
``docs/wire-format.md``; this module is its reference implementation and the doc's hex
samples are generated from :func:`sample_frames` (a test keeps them in step).

Every frame starts with the same 24-byte header::

    offset size type   field
    0      4    bytes  magic       b"BPGW"
    4      2    u16    version     1
    6      2    u16    type        MsgType
    8      4    u32    length      total frame size in bytes, header included
    12     4    u32    session_id  client-chosen session id (0 = none)
    16     4    u32    seq         sequence number, echoed in the reply
    20     4    u32    reserved    0

Each message type has exactly one size (``FRAME_SIZE``). Only the standard library and numpy
are used, so an app-side Python client needs nothing else.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

MAGIC = b"BPGW"
DEFAULT_PORT = 8790  # TCP, loopback
VERSION = 1
NUM_JOINTS = 22
NUM_DEVICES = 3
POSE_FLOATS = 7  # px, py, pz, qw, qx, qy, qz
HEADER = struct.Struct("<4sHHIIII")
HEADER_SIZE = HEADER.size  # 24
#: No valid frame is larger; a header announcing more is rejected as oversized.
MAX_FRAME_SIZE = 1024
REASON_SIZE = 96
#: Coordinate conventions by their code in a STATS_REPLY (bpg.runtime.conventions names).
CONVENTIONS = ("bpg", "openxr", "unity")

#: Bits of a pose request's ``valid_mask``.
VALID_HEAD, VALID_LEFT, VALID_RIGHT = 1, 2, 4
VALID_ALL = VALID_HEAD | VALID_LEFT | VALID_RIGHT
#: Bits of a pose request's ``request_flags``.
REQ_RESET = 1  # reset this session's estimator before estimating this frame
REQ_FLAGS_KNOWN = REQ_RESET


class MsgType(enum.IntEnum):
    POSE_REQUEST = 1
    POSE_REPLY = 2
    ERROR = 3
    STATS_REQUEST = 4
    STATS_REPLY = 5


class ErrorCode(enum.IntEnum):
    """Codes of an ERROR frame. ``FATAL_CODES`` are followed by the server closing the socket."""

    BAD_MAGIC = 1  # fatal: the byte stream cannot be re-synchronised
    BAD_VERSION = 2  # fatal
    BAD_LENGTH = 3  # length != size of the type (frame skipped); fatal if < header size
    OVERSIZED = 4  # fatal: length > MAX_FRAME_SIZE
    UNKNOWN_TYPE = 5  # frame skipped
    INVALID_INPUT = 6  # non-finite value, bad quaternion, unknown mask/flag bits, ...
    BAD_TIMESTAMP = 7  # not finite or not strictly after the session's previous frame
    SESSION_LIMIT = 8  # the server already holds --max-sessions sessions
    SESSION_BUSY = 9  # this session id is attached to another connection
    SESSION_MISMATCH = 10  # connection already bound to another session id
    BAD_SESSION = 11  # session id 0 in a pose request
    INTERNAL = 12  # estimator failure; the session's estimator is reset
    TRUNCATED = 13  # fatal: the peer half-closed in the middle of a frame
    SERVER_FULL = 14  # fatal: too many connections
    IDLE_TIMEOUT = 15  # fatal: nothing received for --idle-timeout seconds
    SHUTTING_DOWN = 16  # fatal: the server is stopping
    WRONG_DIRECTION = 17  # a server-to-client type was sent to the server (frame skipped)


FATAL_CODES = frozenset(
    {
        ErrorCode.BAD_MAGIC,
        ErrorCode.BAD_VERSION,
        ErrorCode.OVERSIZED,
        ErrorCode.TRUNCATED,
        ErrorCode.SERVER_FULL,
        ErrorCode.IDLE_TIMEOUT,
        ErrorCode.SHUTTING_DOWN,
    }
)

# Bodies, following the header (offsets below are from the frame start).
_REQ_BODY = struct.Struct("<dII21f")  # 24 timestamp, 32 valid_mask, 36 request_flags, 40 poses
_REPLY_HEAD = struct.Struct("<dII")  # 24 timestamp, 32 flags, 36 server_us; 40.. f32 arrays
_ERROR_BODY = struct.Struct(f"<II{REASON_SIZE}s")  # 24 code, 28 offending type, 32 reason
_STATS_BODY = struct.Struct("<dIIQQQQ8fII")
_REPLY_FLOATS = NUM_JOINTS * 4 + NUM_JOINTS * 3 + 3  # 157

FRAME_SIZE: dict[int, int] = {
    MsgType.POSE_REQUEST: HEADER_SIZE + _REQ_BODY.size,  # 124
    MsgType.POSE_REPLY: HEADER_SIZE + _REPLY_HEAD.size + 4 * _REPLY_FLOATS,  # 668
    MsgType.ERROR: HEADER_SIZE + _ERROR_BODY.size,  # 128
    MsgType.STATS_REQUEST: HEADER_SIZE,  # 24
    MsgType.STATS_REPLY: HEADER_SIZE + _STATS_BODY.size,  # 112
}
CLIENT_TO_SERVER = frozenset({MsgType.POSE_REQUEST, MsgType.STATS_REQUEST})


class WireError(ValueError):
    """A frame that breaks the format; ``code`` says how, ``fatal`` whether the stream is lost."""

    def __init__(self, code: ErrorCode, reason: str, *, seq: int = 0, session_id: int = 0,
                 msg_type: int = 0, skip: int = 0) -> None:
        super().__init__(f"{code.name}: {reason}")
        self.code = code
        self.reason = reason
        self.seq = seq
        self.session_id = session_id
        self.msg_type = msg_type
        self.skip = skip  # bytes to drop to reach the next frame (0 when fatal)

    @property
    def fatal(self) -> bool:
        return self.code in FATAL_CODES or (self.code == ErrorCode.BAD_LENGTH and self.skip == 0)


@dataclass(frozen=True)
class Header:
    msg_type: int
    length: int
    session_id: int
    seq: int
    version: int = VERSION


@dataclass
class PoseRequest:
    """One frame of device poses. ``poses`` is (3, 7): head, left, right; px,py,pz,qw,qx,qy,qz."""

    session_id: int
    seq: int
    timestamp: float
    poses: np.ndarray
    valid_mask: int = VALID_ALL
    request_flags: int = 0

    @property
    def valid(self) -> tuple[bool, bool, bool]:
        m = self.valid_mask
        return (bool(m & VALID_HEAD), bool(m & VALID_LEFT), bool(m & VALID_RIGHT))


@dataclass
class PoseReply:
    session_id: int
    seq: int
    timestamp: float
    flags: int
    local_quat: np.ndarray  # (22, 4) w, x, y, z
    joints: np.ndarray  # (22, 3)
    root_trans: np.ndarray  # (3,)
    server_us: int = 0


@dataclass
class ErrorReply:
    session_id: int
    seq: int
    code: int
    reason: str
    msg_type: int = 0  # type of the offending frame, 0 if unknown

    @property
    def fatal(self) -> bool:
        return self.code in FATAL_CODES


@dataclass
class StatsRequest:
    session_id: int = 0
    seq: int = 0


@dataclass
class LatencyStats:
    """Server-side processing time percentiles in microseconds (NaN when no frame yet)."""

    p50: float = math.nan
    p90: float = math.nan
    p99: float = math.nan
    max: float = math.nan


@dataclass
class StatsReply:
    session_id: int = 0
    seq: int = 0
    uptime_s: float = 0.0
    active_sessions: int = 0
    max_sessions: int = 0
    total_frames: int = 0
    total_rejects: int = 0
    session_frames: int = 0
    session_rejects: int = 0
    total_latency: LatencyStats = field(default_factory=LatencyStats)
    session_latency: LatencyStats = field(default_factory=LatencyStats)
    connections: int = 0
    convention: int = 0  # index into CONVENTIONS: the frame of the poses on the wire

    @property
    def convention_name(self) -> str:
        return CONVENTIONS[self.convention] if self.convention < len(CONVENTIONS) else "?"


Message = PoseRequest | PoseReply | ErrorReply | StatsRequest | StatsReply


def _header(msg_type: MsgType, session_id: int, seq: int) -> bytes:
    return HEADER.pack(MAGIC, VERSION, int(msg_type), FRAME_SIZE[msg_type],
                       session_id & 0xFFFFFFFF, seq & 0xFFFFFFFF, 0)


def pack_pose_request(session_id: int, seq: int, timestamp: float, poses,
                      valid_mask: int = VALID_ALL, request_flags: int = 0) -> bytes:
    """Frame a pose request; ``poses`` is anything reshapeable to (3, 7)."""
    p = np.asarray(poses, dtype=np.float64).reshape(NUM_DEVICES * POSE_FLOATS)
    return _header(MsgType.POSE_REQUEST, session_id, seq) + _REQ_BODY.pack(
        float(timestamp), valid_mask, request_flags, *p.tolist()
    )


def pack_pose_reply(session_id: int, seq: int, timestamp: float, flags: int, local_quat,
                    joints, root_trans, server_us: int = 0) -> bytes:
    arrays = np.concatenate([
        np.asarray(local_quat, dtype="<f4").reshape(-1),
        np.asarray(joints, dtype="<f4").reshape(-1),
        np.asarray(root_trans, dtype="<f4").reshape(-1),
    ])
    if arrays.size != _REPLY_FLOATS:
        raise ValueError(f"reply arrays hold {arrays.size} floats, expected {_REPLY_FLOATS}")
    return (_header(MsgType.POSE_REPLY, session_id, seq)
            + _REPLY_HEAD.pack(float(timestamp), int(flags), min(int(server_us), 0xFFFFFFFF))
            + arrays.tobytes())


def pack_error(session_id: int, seq: int, code: int, reason: str, msg_type: int = 0) -> bytes:
    raw = reason.encode("ascii", "replace")[: REASON_SIZE - 1]  # always NUL-terminated
    return _header(MsgType.ERROR, session_id, seq) + _ERROR_BODY.pack(int(code), msg_type, raw)


def pack_stats_request(session_id: int = 0, seq: int = 0) -> bytes:
    return _header(MsgType.STATS_REQUEST, session_id, seq)


def pack_stats_reply(s: StatsReply) -> bytes:
    t, sl = s.total_latency, s.session_latency
    return _header(MsgType.STATS_REPLY, s.session_id, s.seq) + _STATS_BODY.pack(
        s.uptime_s, s.active_sessions, s.max_sessions, s.total_frames, s.total_rejects,
        s.session_frames, s.session_rejects, t.p50, t.p90, t.p99, t.max,
        sl.p50, sl.p90, sl.p99, sl.max, s.connections, s.convention,
    )


def pack(msg: Message) -> bytes:
    """Frame any message object."""
    if isinstance(msg, PoseRequest):
        return pack_pose_request(msg.session_id, msg.seq, msg.timestamp, msg.poses,
                                 msg.valid_mask, msg.request_flags)
    if isinstance(msg, PoseReply):
        return pack_pose_reply(msg.session_id, msg.seq, msg.timestamp, msg.flags,
                               msg.local_quat, msg.joints, msg.root_trans, msg.server_us)
    if isinstance(msg, ErrorReply):
        return pack_error(msg.session_id, msg.seq, msg.code, msg.reason, msg.msg_type)
    if isinstance(msg, StatsRequest):
        return pack_stats_request(msg.session_id, msg.seq)
    if isinstance(msg, StatsReply):
        return pack_stats_reply(msg)
    raise TypeError(f"not a wire message: {type(msg).__name__}")


def parse_header(buf: bytes | bytearray | memoryview) -> Header:
    """Check the first 24 bytes of a frame; raise WireError saying what is wrong.

    The order of checks is part of the spec: magic, version, length bounds, type, length
    matching the type.
    """
    if len(buf) < HEADER_SIZE:
        raise WireError(ErrorCode.TRUNCATED, f"{len(buf)} bytes, a header needs {HEADER_SIZE}")
    magic, version, msg_type, length, session_id, seq, _ = HEADER.unpack_from(buf, 0)
    ids = {"seq": seq, "session_id": session_id, "msg_type": msg_type}
    if magic != MAGIC:
        raise WireError(ErrorCode.BAD_MAGIC, f"magic {magic!r}, expected {MAGIC!r}",
                        session_id=0, seq=0, msg_type=0)
    if version != VERSION:
        raise WireError(ErrorCode.BAD_VERSION,
                        f"wire version {version}, this server speaks {VERSION}", **ids)
    if length > MAX_FRAME_SIZE:
        raise WireError(ErrorCode.OVERSIZED, f"length {length} > {MAX_FRAME_SIZE}", **ids)
    if length < HEADER_SIZE:
        raise WireError(ErrorCode.BAD_LENGTH, f"length {length} < header size {HEADER_SIZE}",
                        **ids)
    if msg_type not in FRAME_SIZE:
        raise WireError(ErrorCode.UNKNOWN_TYPE, f"unknown message type {msg_type}",
                        skip=length, **ids)
    if length != FRAME_SIZE[msg_type]:
        raise WireError(ErrorCode.BAD_LENGTH,
                        f"{MsgType(msg_type).name} is {FRAME_SIZE[msg_type]} bytes, "
                        f"header says {length}", skip=length, **ids)
    return Header(msg_type, length, session_id, seq, version)


def decode(frame: bytes | bytearray | memoryview) -> Message:
    """Decode one complete frame (exactly ``length`` bytes). Raises WireError."""
    h = parse_header(frame)
    if len(frame) != h.length:
        raise WireError(ErrorCode.TRUNCATED if len(frame) < h.length else ErrorCode.BAD_LENGTH,
                        f"frame has {len(frame)} bytes, header says {h.length}",
                        seq=h.seq, session_id=h.session_id, msg_type=h.msg_type)
    t = h.msg_type
    if t == MsgType.POSE_REQUEST:
        ts, mask, rflags, *vals = _REQ_BODY.unpack_from(frame, HEADER_SIZE)
        poses = np.array(vals, dtype=np.float32).reshape(NUM_DEVICES, POSE_FLOATS)
        return PoseRequest(h.session_id, h.seq, ts, poses, mask, rflags)
    if t == MsgType.POSE_REPLY:
        ts, flags, us = _REPLY_HEAD.unpack_from(frame, HEADER_SIZE)
        a = np.frombuffer(frame, dtype="<f4", count=_REPLY_FLOATS,
                          offset=HEADER_SIZE + _REPLY_HEAD.size).astype(np.float32)
        q = a[: NUM_JOINTS * 4].reshape(NUM_JOINTS, 4)
        j = a[NUM_JOINTS * 4: NUM_JOINTS * 7].reshape(NUM_JOINTS, 3)
        return PoseReply(h.session_id, h.seq, ts, flags, q, j, a[NUM_JOINTS * 7:].copy(), us)
    if t == MsgType.ERROR:
        code, mtype, raw = _ERROR_BODY.unpack_from(frame, HEADER_SIZE)
        reason = raw.split(b"\0", 1)[0].decode("ascii", "replace")
        return ErrorReply(h.session_id, h.seq, code, reason, mtype)
    if t == MsgType.STATS_REQUEST:
        return StatsRequest(h.session_id, h.seq)
    v = _STATS_BODY.unpack_from(frame, HEADER_SIZE)
    return StatsReply(h.session_id, h.seq, v[0], v[1], v[2], v[3], v[4], v[5], v[6],
                      LatencyStats(*v[7:11]), LatencyStats(*v[11:15]), v[15], v[16])


def check_pose_request(req: PoseRequest) -> None:
    """Checks a server applies before estimation: session id, bits, timestamp. Raises WireError."""
    ids = {"seq": req.seq, "session_id": req.session_id, "msg_type": MsgType.POSE_REQUEST}
    if req.session_id == 0:
        raise WireError(ErrorCode.BAD_SESSION, "session id 0 is reserved", **ids)
    if req.valid_mask & ~VALID_ALL:
        raise WireError(ErrorCode.INVALID_INPUT, f"unknown valid_mask bits {req.valid_mask:#x}",
                        **ids)
    if req.request_flags & ~REQ_FLAGS_KNOWN:
        raise WireError(ErrorCode.INVALID_INPUT,
                        f"unknown request_flags bits {req.request_flags:#x}", **ids)
    if not math.isfinite(req.timestamp):
        raise WireError(ErrorCode.BAD_TIMESTAMP, "timestamp is not finite", **ids)
    # Non-finite pose values are not an error: the estimator treats them as tracking loss.


class FrameReader:
    """Incremental splitter of a byte stream into messages, with a bounded buffer.

    ``feed(data)`` yields decoded messages, or :class:`WireError` objects for rejected frames
    (yielded, not raised, so the caller can count and answer them). After a fatal error the
    reader is ``broken`` and ignores further input. The buffer never holds more than
    ``MAX_FRAME_SIZE`` bytes beyond the bytes of one ``feed`` call.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._skip = 0
        self.broken = False

    @property
    def pending(self) -> int:
        """Bytes of an incomplete frame held."""
        return len(self._buf)

    def feed(self, data: bytes) -> Iterator[Message | WireError]:
        if self.broken:
            return
        if self._skip:
            n = min(self._skip, len(data))
            data = data[n:]
            self._skip -= n
        self._buf += data
        while not self.broken and len(self._buf) >= HEADER_SIZE:
            try:
                h = parse_header(self._buf)
            except WireError as e:
                if e.fatal:
                    self.broken = True
                    self._buf.clear()
                else:
                    n = min(e.skip, len(self._buf))
                    del self._buf[:n]
                    self._skip = e.skip - n
                    if self._skip:  # rest of the skipped frame is still to come
                        self._buf.clear()
                yield e
                continue
            if len(self._buf) < h.length:
                return
            frame = bytes(self._buf[: h.length])
            del self._buf[: h.length]
            try:
                yield decode(frame)
            except WireError as e:  # cannot happen after parse_header, kept for safety
                yield e

    def eof(self) -> WireError | None:
        """The peer closed its side: a half-received frame is a TRUNCATED error."""
        if not self.broken and (self._buf or self._skip):
            n = len(self._buf) + self._skip
            self._buf.clear()
            self._skip = 0
            self.broken = True
            return WireError(ErrorCode.TRUNCATED, f"stream ended inside a frame ({n} bytes)")
        return None


# --- documentation samples ----------------------------------------------------------------

def sample_frames() -> dict[str, bytes]:
    """The sample frames printed in docs/wire-format.md, built from fixed values."""
    poses = np.array(
        [[0.0, 1.6, 0.0, 1.0, 0.0, 0.0, 0.0],
         [0.25, 1.0, 0.25, 0.5, 0.5, 0.5, 0.5],
         [-0.25, 1.0, 0.25, 0.5, -0.5, -0.5, -0.5]], dtype=np.float32)
    quat = np.zeros((NUM_JOINTS, 4), dtype=np.float32)
    quat[:, 0] = 1.0
    joints = np.zeros((NUM_JOINTS, 3), dtype=np.float32)
    joints[:, 1] = np.linspace(0.0, 1.05, NUM_JOINTS, dtype=np.float32)
    root = np.array([0.0, 0.95, 0.0], dtype=np.float32)
    return {
        "pose_request": pack_pose_request(0x2A, 7, 1.5, poses),
        "pose_reply": pack_pose_reply(0x2A, 7, 1.5, 0, quat, joints, root, server_us=480),
        "error": pack_error(0x2A, 8, ErrorCode.BAD_TIMESTAMP,
                            "timestamp 1.5 is not after the previous frame 1.5",
                            MsgType.POSE_REQUEST),
        "stats_request": pack_stats_request(0x2A, 9),
        "stats_reply": pack_stats_reply(StatsReply(
            0x2A, 9, uptime_s=12.5, active_sessions=1, max_sessions=8, total_frames=1125,
            total_rejects=1, session_frames=1125, session_rejects=1,
            total_latency=LatencyStats(480.0, 520.0, 900.0, 1500.0),
            session_latency=LatencyStats(480.0, 520.0, 900.0, 1500.0), connections=1)),
    }


def hexdump(data: bytes, width: int = 16) -> str:
    """Offset-prefixed hex lines, as printed in the doc."""
    return "\n".join(
        f"{i:04x}: " + " ".join(f"{b:02x}" for b in data[i: i + width])
        for i in range(0, len(data), width)
    )


if __name__ == "__main__":  # print the doc samples
    for name, frame in sample_frames().items():
        print(f"{name} ({len(frame)} bytes)\n{hexdump(frame)}\n")
