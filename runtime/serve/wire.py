"""The bpg wire format: fixed-size little-endian binary frames between an app and `bpg serve`.

Version 2. The normative description (offsets, types, handshake, ordering, errors, session
rules) is ``docs/wire-format.md``; this module is its reference implementation, and the doc's
hex samples are generated from :mod:`bpg.runtime.serve.wire_samples` (a test keeps them in step).

Every frame starts with the same 24-byte header::

    offset size type   field
    0      4    bytes  magic       b"BPGW"
    4      2    u16    version     2
    6      2    u16    type        MsgType
    8      4    u32    length      total frame size in bytes, header included
    12     4    u32    session     server to client: the session's number (for logs); 0 from
                                   a client (ignored)
    16     4    u32    seq         sequence number, echoed in the reply
    20     4    u32    reserved    0

A connection starts with a handshake (HELLO, optionally CHALLENGE/AUTH, then WELCOME, which
carries the 128-bit session token that resumes the session later). Each message type has
exactly one size (``FRAME_SIZE``). Only the standard library and numpy are used, so an
app-side Python client needs nothing else. Version 1 frames are answered with one v1-format
BAD_VERSION error and the connection is closed.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

MAGIC = b"BPGW"
DEFAULT_PORT = 8790  # TCP, loopback
VERSION = 2
LEGACY_VERSION = 1  # refused with a v1-format BAD_VERSION error
NUM_JOINTS = 22
NUM_DEVICES = 3
POSE_FLOATS = 7  # px, py, pz, qw, qx, qy, qz
HEADER = struct.Struct("<4sHHIIII")
HEADER_SIZE = HEADER.size  # 24
#: No valid frame is larger; a header announcing more is rejected as oversized.
MAX_FRAME_SIZE = 1024
REASON_SIZE = 96  # UTF-8, NUL-terminated: at most 95 bytes of text
TOKEN_SIZE = 16  # 128-bit session token, issued by the server
NONCE_SIZE = 16
MAC_SIZE = 32  # HMAC-SHA256
AUTH_CONTEXT = b"bpg-wire-v2 auth\0"
#: Coordinate conventions by their code in WELCOME and STATS_REPLY (bpg.runtime.conventions).
CONVENTIONS = ("bpg", "openxr", "unity")
#: Frames of one session must be at least this far apart (seconds); bounds the history.
MIN_FRAME_INTERVAL = 1e-4
#: |timestamp| above this is refused (Unix-time seconds fit), as the estimator does.
MAX_TIMESTAMP = 1e11  # = bpg.runtime.estimator.MAX_TIMESTAMP (a test checks)

#: Bits of a pose request's ``valid_mask``.
VALID_HEAD, VALID_LEFT, VALID_RIGHT = 1, 2, 4
VALID_ALL = VALID_HEAD | VALID_LEFT | VALID_RIGHT
#: Bits of a pose request's ``request_flags``.
REQ_RESET = 1  # reset this session's stream before estimating this frame
REQ_FLAGS_KNOWN = REQ_RESET
#: Bits of HELLO's ``hello_flags``.
HELLO_RESET = 1  # resuming: forget the stream (the body fit is kept)
HELLO_FLAGS_KNOWN = HELLO_RESET
#: Bits of WELCOME's ``welcome_flags``.
WELCOME_RESUMED = 1  # the token named a session this server holds: its stream goes on
WELCOME_AUTHENTICATED = 2  # the server checked a shared secret (--secret)


class MsgType(enum.IntEnum):
    POSE_REQUEST = 1
    POSE_REPLY = 2
    ERROR = 3
    STATS_REQUEST = 4
    STATS_REPLY = 5
    HELLO = 6
    CHALLENGE = 7
    AUTH = 8
    WELCOME = 9
    BODY = 10
    BODY_REPLY = 11
    NOTICE = 12


class ErrorCode(enum.IntEnum):
    """Codes of an ERROR frame (a reply to one request). ``FATAL_CODES`` are followed by the
    server closing the connection. Numbers 9, 14, 15, 16 were v1 codes and are not sent."""

    BAD_MAGIC = 1  # fatal: the byte stream cannot be re-synchronised
    BAD_VERSION = 2  # fatal
    BAD_LENGTH = 3  # length != size of the type (frame skipped); fatal if < header size
    OVERSIZED = 4  # fatal: length > MAX_FRAME_SIZE
    UNKNOWN_TYPE = 5  # frame skipped
    INVALID_INPUT = 6  # bad quaternion/position/body size, unknown mask/flag bits
    BAD_TIMESTAMP = 7  # not finite, out of range, or < 0.1 ms after the previous frame
    SESSION_LIMIT = 8  # fatal: the server holds --max-sessions live sessions
    SESSION_MISMATCH = 10  # HELLO on a connection that already has a session
    NO_SESSION = 11  # a pose, body or stats request before the handshake finished
    INTERNAL = 12  # estimator failure; the session's stream was reset
    TRUNCATED = 13  # fatal: the peer half-closed in the middle of a frame
    WRONG_DIRECTION = 17  # a server-to-client type was sent to the server (frame skipped)
    AUTH_FAILED = 18  # fatal: the AUTH proof does not match the server's secret
    OUT_OF_ORDER = 19  # fatal: a handshake message at the wrong point of the handshake


class NoticeCode(enum.IntEnum):
    """Codes of a NOTICE: a frame the server sends unprompted (seq 0), always followed by the
    server closing the connection."""

    IDLE_TIMEOUT = 1  # no pose request for --idle-timeout seconds
    SHUTTING_DOWN = 2  # the server is stopping
    SERVER_FULL = 3  # too many connections
    HANDSHAKE_TIMEOUT = 4  # no WELCOME reached within --handshake-timeout of connecting
    FRAME_TIMEOUT = 5  # a frame did not arrive whole within --frame-timeout of its first byte
    STALLED = 6  # replies were not read: unsent bytes over the limit for --frame-timeout
    SESSION_MOVED = 7  # the session's token was presented on a newer connection
    EVICTED = 8  # a connection still in its handshake, closed to admit a newer one


FATAL_CODES = frozenset({
    ErrorCode.BAD_MAGIC, ErrorCode.BAD_VERSION, ErrorCode.OVERSIZED, ErrorCode.TRUNCATED,
    ErrorCode.SESSION_LIMIT, ErrorCode.AUTH_FAILED, ErrorCode.OUT_OF_ORDER,
})

# Bodies, following the header (offsets below are from the frame start).
_REQ_BODY = struct.Struct("<dII21f")  # 24 timestamp, 32 valid_mask, 36 request_flags, 40 poses
_REPLY_HEAD = struct.Struct("<dII")  # 24 timestamp, 32 flags, 36 server_us; 40.. f32 arrays
_ERROR_BODY = struct.Struct(f"<II{REASON_SIZE}s")  # 24 code, 28 offending type, 32 reason
_STATS_BODY = struct.Struct("<dIIQQQQ8fII")
_HELLO_BODY = struct.Struct(f"<II{TOKEN_SIZE}s")  # 24 hello_flags, 28 reserved, 32 token
_CHALLENGE_BODY = struct.Struct(f"<{NONCE_SIZE}s")  # 24 nonce
_AUTH_BODY = struct.Struct(f"<{MAC_SIZE}s")  # 24 mac
_WELCOME_BODY = struct.Struct(f"<{TOKEN_SIZE}sIIff")  # 24 token, 40 flags, 44 conv, 48, 52
_BODY_BODY = struct.Struct("<ff")  # 24 height_m, 28 arm_span_m (0 = not given)
_BODY_REPLY_BODY = struct.Struct(f"<ff{NUM_JOINTS * 3}f")  # 24, 28, 32 rest offsets
_NOTICE_BODY = struct.Struct(f"<II{REASON_SIZE}s")  # 24 code, 28 reserved, 32 reason
_REPLY_FLOATS = NUM_JOINTS * 4 + NUM_JOINTS * 3 + 3  # 157

FRAME_SIZE: dict[int, int] = {
    MsgType.POSE_REQUEST: HEADER_SIZE + _REQ_BODY.size,  # 124
    MsgType.POSE_REPLY: HEADER_SIZE + _REPLY_HEAD.size + 4 * _REPLY_FLOATS,  # 668
    MsgType.ERROR: HEADER_SIZE + _ERROR_BODY.size,  # 128
    MsgType.STATS_REQUEST: HEADER_SIZE,  # 24
    MsgType.STATS_REPLY: HEADER_SIZE + _STATS_BODY.size,  # 112
    MsgType.HELLO: HEADER_SIZE + _HELLO_BODY.size,  # 48
    MsgType.CHALLENGE: HEADER_SIZE + _CHALLENGE_BODY.size,  # 40
    MsgType.AUTH: HEADER_SIZE + _AUTH_BODY.size,  # 56
    MsgType.WELCOME: HEADER_SIZE + _WELCOME_BODY.size,  # 56
    MsgType.BODY: HEADER_SIZE + _BODY_BODY.size,  # 32
    MsgType.BODY_REPLY: HEADER_SIZE + _BODY_REPLY_BODY.size,  # 296
    MsgType.NOTICE: HEADER_SIZE + _NOTICE_BODY.size,  # 128
}


class WireError(ValueError):
    """A frame that breaks the format; ``code`` says how, ``fatal`` whether the stream is lost.

    ``reply_version`` is the version the ERROR answering it must carry (1 for a v1 frame, so
    that a v1 client can read why it is refused)."""

    def __init__(self, code: ErrorCode, reason: str, *, seq: int = 0, session_id: int = 0,
                 msg_type: int = 0, skip: int = 0, reply_version: int = VERSION) -> None:
        super().__init__(f"{code.name}: {reason}")
        self.code = code
        self.reason = reason
        self.seq = seq
        self.session_id = session_id
        self.msg_type = msg_type
        self.skip = skip  # bytes to drop to reach the next frame (0 when fatal)
        self.reply_version = reply_version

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
    version: int = VERSION

    @property
    def fatal(self) -> bool:
        return self.code in FATAL_CODES


@dataclass
class _Addressed:
    """The header fields every message below carries; 0 where the sender leaves them unset."""

    session_id: int = 0
    seq: int = 0


class _WithConvention:
    """``convention_name`` of a message whose ``convention`` field indexes CONVENTIONS."""

    @property
    def convention_name(self) -> str:
        i = self.convention
        return CONVENTIONS[i] if i < len(CONVENTIONS) else "?"


@dataclass
class StatsRequest(_Addressed):
    pass


@dataclass
class LatencyStats:
    """Server-side processing time quantiles in microseconds (NaN when no frame yet)."""

    p50: float = math.nan
    p90: float = math.nan
    p99: float = math.nan
    max: float = math.nan


@dataclass
class StatsReply(_Addressed, _WithConvention):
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


@dataclass
class Hello(_Addressed):
    token: bytes = bytes(TOKEN_SIZE)  # all zero: a new session
    hello_flags: int = 0


@dataclass
class Challenge(_Addressed):
    nonce: bytes = bytes(NONCE_SIZE)


@dataclass
class Auth(_Addressed):
    mac: bytes = bytes(MAC_SIZE)


@dataclass
class Welcome(_Addressed, _WithConvention):
    token: bytes = bytes(TOKEN_SIZE)
    welcome_flags: int = 0
    convention: int = 0
    idle_timeout_s: float = 0.0
    frame_timeout_s: float = 0.0

    @property
    def resumed(self) -> bool:
        return bool(self.welcome_flags & WELCOME_RESUMED)


@dataclass
class BodyRequest(_Addressed):
    height_m: float = 0.0
    arm_span_m: float = 0.0  # 0: not given (proportions from the model's skeleton)


@dataclass
class BodyReply(_Addressed):
    height_m: float = 0.0
    arm_span_m: float = 0.0
    rest_offsets: np.ndarray = field(default_factory=lambda: np.zeros((NUM_JOINTS, 3),
                                                                      np.float32))


@dataclass
class Notice(_Addressed):
    code: int = 0
    reason: str = ""


Message = (PoseRequest | PoseReply | ErrorReply | StatsRequest | StatsReply | Hello | Challenge
           | Auth | Welcome | BodyRequest | BodyReply | Notice)


def _header(msg_type: MsgType, session_id: int, seq: int, version: int = VERSION) -> bytes:
    return HEADER.pack(MAGIC, version, int(msg_type), FRAME_SIZE[msg_type],
                       session_id & 0xFFFFFFFF, seq & 0xFFFFFFFF, 0)


def encode_reason(reason: str) -> bytes:
    """UTF-8, cut at a character boundary to at most REASON_SIZE - 1 bytes (NUL follows)."""
    raw = reason.encode("utf-8", "replace")
    if len(raw) < REASON_SIZE:
        return raw
    return raw[: REASON_SIZE - 1].decode("utf-8", "ignore").encode("utf-8")


def _decode_reason(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def auth_mac(secret: bytes, nonce: bytes, token: bytes) -> bytes:
    """The AUTH proof: HMAC-SHA256(secret, "bpg-wire-v2 auth\\0" + nonce + HELLO's token)."""
    return hmac.new(secret, AUTH_CONTEXT + bytes(nonce) + bytes(token), hashlib.sha256).digest()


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


def pack_error(session_id: int, seq: int, code: int, reason: str, msg_type: int = 0,
               version: int = VERSION) -> bytes:
    """An ERROR; ``version=1`` gives the v1 frame (same layout) a v1 client can read."""
    return _header(MsgType.ERROR, session_id, seq, version) + _ERROR_BODY.pack(
        int(code), msg_type, encode_reason(reason))


def pack_notice(session_id: int, code: int, reason: str) -> bytes:
    return _header(MsgType.NOTICE, session_id, 0) + _NOTICE_BODY.pack(
        int(code), 0, encode_reason(reason))


def pack_stats_request(session_id: int = 0, seq: int = 0) -> bytes:
    return _header(MsgType.STATS_REQUEST, session_id, seq)


def pack_stats_reply(s: StatsReply) -> bytes:
    total, own = s.total_latency, s.session_latency
    return _header(MsgType.STATS_REPLY, s.session_id, s.seq) + _STATS_BODY.pack(
        s.uptime_s, s.active_sessions, s.max_sessions, s.total_frames, s.total_rejects,
        s.session_frames, s.session_rejects, total.p50, total.p90, total.p99, total.max,
        own.p50, own.p90, own.p99, own.max, s.connections, s.convention,
    )


def _bytes(b: bytes, n: int, what: str) -> bytes:
    b = bytes(b)
    if len(b) != n:
        raise ValueError(f"{what} must be {n} bytes, got {len(b)}")
    return b


def pack_hello(seq: int = 0, token: bytes = bytes(TOKEN_SIZE), hello_flags: int = 0) -> bytes:
    return _header(MsgType.HELLO, 0, seq) + _HELLO_BODY.pack(
        hello_flags, 0, _bytes(token, TOKEN_SIZE, "token"))


def pack_challenge(seq: int, nonce: bytes) -> bytes:
    return _header(MsgType.CHALLENGE, 0, seq) + _CHALLENGE_BODY.pack(
        _bytes(nonce, NONCE_SIZE, "nonce"))


def pack_auth(seq: int, mac: bytes) -> bytes:
    return _header(MsgType.AUTH, 0, seq) + _AUTH_BODY.pack(_bytes(mac, MAC_SIZE, "mac"))


def pack_welcome(w: Welcome) -> bytes:
    return _header(MsgType.WELCOME, w.session_id, w.seq) + _WELCOME_BODY.pack(
        _bytes(w.token, TOKEN_SIZE, "token"), w.welcome_flags, w.convention,
        w.idle_timeout_s, w.frame_timeout_s)


def pack_body(seq: int, height_m: float, arm_span_m: float | None = None) -> bytes:
    return _header(MsgType.BODY, 0, seq) + _BODY_BODY.pack(
        float(height_m), 0.0 if arm_span_m is None else float(arm_span_m))


def pack_body_reply(session_id: int, seq: int, height_m: float, arm_span_m: float,
                    rest_offsets) -> bytes:
    off = np.asarray(rest_offsets, dtype=np.float64).reshape(NUM_JOINTS * 3)
    return _header(MsgType.BODY_REPLY, session_id, seq) + _BODY_REPLY_BODY.pack(
        float(height_m), float(arm_span_m), *off.tolist())


def pack(msg: Message) -> bytes:
    """Frame any message object."""
    if isinstance(msg, PoseRequest):
        return pack_pose_request(msg.session_id, msg.seq, msg.timestamp, msg.poses,
                                 msg.valid_mask, msg.request_flags)
    if isinstance(msg, PoseReply):
        return pack_pose_reply(msg.session_id, msg.seq, msg.timestamp, msg.flags,
                               msg.local_quat, msg.joints, msg.root_trans, msg.server_us)
    if isinstance(msg, ErrorReply):
        return pack_error(msg.session_id, msg.seq, msg.code, msg.reason, msg.msg_type,
                          msg.version)
    if isinstance(msg, StatsRequest):
        return pack_stats_request(msg.session_id, msg.seq)
    if isinstance(msg, StatsReply):
        return pack_stats_reply(msg)
    if isinstance(msg, Hello):
        return pack_hello(msg.seq, msg.token, msg.hello_flags)
    if isinstance(msg, Challenge):
        return pack_challenge(msg.seq, msg.nonce)
    if isinstance(msg, Auth):
        return pack_auth(msg.seq, msg.mac)
    if isinstance(msg, Welcome):
        return pack_welcome(msg)
    if isinstance(msg, BodyRequest):
        return pack_body(msg.seq, msg.height_m, msg.arm_span_m)
    if isinstance(msg, BodyReply):
        return pack_body_reply(msg.session_id, msg.seq, msg.height_m, msg.arm_span_m,
                               msg.rest_offsets)
    if isinstance(msg, Notice):
        return pack_notice(msg.session_id, msg.code, msg.reason)
    raise TypeError(f"not a wire message: {type(msg).__name__}")


def parse_header(buf: bytes | bytearray | memoryview) -> Header:
    """Check the first 24 bytes of a frame; raise WireError saying what is wrong.

    The order of checks is part of the spec: magic, version, length bounds, type, length
    matching the type.
    """
    if len(buf) < HEADER_SIZE:
        raise WireError(ErrorCode.TRUNCATED, f"{len(buf)} bytes, a header needs {HEADER_SIZE}")
    magic, version, msg_type, length, session_id, seq, _ = HEADER.unpack_from(buf, 0)
    ids = {"seq": seq, "session_id": 0, "msg_type": msg_type}
    if magic != MAGIC:
        raise WireError(ErrorCode.BAD_MAGIC, f"magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version == LEGACY_VERSION:
        raise WireError(ErrorCode.BAD_VERSION, "wire v1 is no longer served; this server "
                        "speaks v2 (docs/wire-format.md)", reply_version=LEGACY_VERSION, **ids)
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
    header = parse_header(frame)
    if len(frame) != header.length:
        raise WireError(ErrorCode.TRUNCATED if len(frame) < header.length else ErrorCode.BAD_LENGTH,
                        f"frame has {len(frame)} bytes, header says {header.length}",
                        seq=header.seq, msg_type=header.msg_type)
    msg_type, sid, seq = header.msg_type, header.session_id, header.seq
    if msg_type == MsgType.POSE_REQUEST:
        ts, mask, rflags, *vals = _REQ_BODY.unpack_from(frame, HEADER_SIZE)
        poses = np.array(vals, dtype=np.float32).reshape(NUM_DEVICES, POSE_FLOATS)
        return PoseRequest(sid, seq, ts, poses, mask, rflags)
    if msg_type == MsgType.POSE_REPLY:
        ts, flags, us = _REPLY_HEAD.unpack_from(frame, HEADER_SIZE)
        floats = np.frombuffer(frame, dtype="<f4", count=_REPLY_FLOATS,
                               offset=HEADER_SIZE + _REPLY_HEAD.size).astype(np.float32)
        local_quat = floats[: NUM_JOINTS * 4].reshape(NUM_JOINTS, 4)
        joints = floats[NUM_JOINTS * 4: NUM_JOINTS * 7].reshape(NUM_JOINTS, 3)
        root = floats[NUM_JOINTS * 7:].copy()
        return PoseReply(sid, seq, ts, flags, local_quat, joints, root, us)
    if msg_type == MsgType.ERROR:
        code, mtype, raw = _ERROR_BODY.unpack_from(frame, HEADER_SIZE)
        return ErrorReply(sid, seq, code, _decode_reason(raw), mtype, header.version)
    if msg_type == MsgType.STATS_REQUEST:
        return StatsRequest(sid, seq)
    if msg_type == MsgType.STATS_REPLY:
        fields = _STATS_BODY.unpack_from(frame, HEADER_SIZE)
        return StatsReply(sid, seq, *fields[:7], LatencyStats(*fields[7:11]),
                          LatencyStats(*fields[11:15]), *fields[15:17])
    if msg_type == MsgType.HELLO:
        flags, _, token = _HELLO_BODY.unpack_from(frame, HEADER_SIZE)
        return Hello(sid, seq, token, flags)
    if msg_type == MsgType.CHALLENGE:
        return Challenge(sid, seq, _CHALLENGE_BODY.unpack_from(frame, HEADER_SIZE)[0])
    if msg_type == MsgType.AUTH:
        return Auth(sid, seq, _AUTH_BODY.unpack_from(frame, HEADER_SIZE)[0])
    if msg_type == MsgType.WELCOME:
        token, flags, conv, idle, ft = _WELCOME_BODY.unpack_from(frame, HEADER_SIZE)
        return Welcome(sid, seq, token, flags, conv, idle, ft)
    if msg_type == MsgType.BODY:
        height, span = _BODY_BODY.unpack_from(frame, HEADER_SIZE)
        return BodyRequest(sid, seq, height, span)
    if msg_type == MsgType.BODY_REPLY:
        height, span, *off = _BODY_REPLY_BODY.unpack_from(frame, HEADER_SIZE)
        return BodyReply(sid, seq, height, span,
                         np.array(off, dtype=np.float32).reshape(NUM_JOINTS, 3))
    code, _, raw = _NOTICE_BODY.unpack_from(frame, HEADER_SIZE)
    return Notice(sid, seq, code, _decode_reason(raw))


def _unknown_bits(name: str, value: int, known: int) -> str:
    return (f"{name} {value:#x} has unknown bits {value & ~known:#x} (the known bits are "
            f"{known:#x})")


def check_pose_request(req: PoseRequest) -> None:
    """Checks a server applies before estimation: bits and timestamp. Raises WireError."""
    ids = {"seq": req.seq, "msg_type": MsgType.POSE_REQUEST}
    if req.valid_mask & ~VALID_ALL:
        raise WireError(ErrorCode.INVALID_INPUT,
                        _unknown_bits("valid_mask", req.valid_mask, VALID_ALL), **ids)
    if req.request_flags & ~REQ_FLAGS_KNOWN:
        raise WireError(ErrorCode.INVALID_INPUT,
                        _unknown_bits("request_flags", req.request_flags, REQ_FLAGS_KNOWN),
                        **ids)
    if not math.isfinite(req.timestamp):
        raise WireError(ErrorCode.BAD_TIMESTAMP, "timestamp is not finite", **ids)
    if abs(req.timestamp) > MAX_TIMESTAMP:
        raise WireError(ErrorCode.BAD_TIMESTAMP,
                        f"|timestamp| {req.timestamp!r} is above {MAX_TIMESTAMP:g} s", **ids)
    # Non-finite pose values are not an error: the estimator treats them as tracking loss.


class FrameReader:
    """Incremental splitter of a byte stream into messages, with a bounded buffer.

    ``push(data)`` stores bytes; ``pop()`` returns the next decoded message, a
    :class:`WireError` for a rejected frame (returned, not raised, so the caller can count
    and answer it), or None when no complete frame is buffered. ``feed(data)`` does both and
    yields every complete item. After a fatal error the reader is ``broken`` and ignores
    further input. The caller bounds what it pushes; the reader holds no more than that.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._pos = 0  # start of the unread part of _buf
        self._skip = 0
        self.broken = False

    @property
    def pending(self) -> int:
        """Bytes of incomplete frames held, plus bytes still to skip of a rejected frame."""
        return len(self._buf) - self._pos + self._skip

    @property
    def buffered(self) -> int:
        """Bytes held in memory."""
        return len(self._buf) - self._pos

    def push(self, data: bytes) -> None:
        if self.broken:
            return
        if self._skip:
            n = min(self._skip, len(data))
            data = data[n:]
            self._skip -= n
        if self._pos and self._pos >= len(self._buf) // 2:  # compact: amortised O(1) per byte
            del self._buf[: self._pos]
            self._pos = 0
        self._buf += data

    def pop(self) -> Message | WireError | None:
        if self.broken or len(self._buf) - self._pos < HEADER_SIZE:
            return None
        avail = len(self._buf) - self._pos
        try:
            h = parse_header(bytes(self._buf[self._pos: self._pos + HEADER_SIZE]))
        except WireError as e:
            if e.fatal:
                self.broken = True
                self._buf.clear()
                self._pos = 0
            else:
                n = min(e.skip, avail)
                self._pos += n
                self._skip = e.skip - n  # rest of the skipped frame is still to come
            return e
        if avail < h.length:
            return None
        frame = bytes(self._buf[self._pos: self._pos + h.length])
        self._pos += h.length
        return decode(frame)

    def rest(self) -> bytes:
        """The bytes held and not yet returned (to hand a connection on)."""
        return bytes(self._buf[self._pos:])

    def feed(self, data: bytes) -> Iterator[Message | WireError]:
        self.push(data)
        while (item := self.pop()) is not None:
            yield item

    def eof(self) -> WireError | None:
        """The peer closed its side: a half-received frame is a TRUNCATED error."""
        if not self.broken and self.pending:
            n = self.pending
            self._buf.clear()
            self._pos = 0
            self._skip = 0
            self.broken = True
            return WireError(ErrorCode.TRUNCATED, f"stream ended inside a frame ({n} bytes)")
        return None


def hexdump(data: bytes, width: int = 16) -> str:
    """Offset-prefixed hex lines, as printed in the doc."""
    return "\n".join(
        f"{i:04x}: " + " ".join(f"{b:02x}" for b in data[i: i + width])
        for i in range(0, len(data), width)
    )
