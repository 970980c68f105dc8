"""`bpg client`: the reference client of `bpg serve`, and a small blocking Python API.

``bpg client --input REC --out pred.npz`` streams a recording (any input `bpg run` reads) to
a running server at ``--rate`` frames per second and writes the replies as `bpg run` writes
its output, so the two files can be compared. :class:`PoseClient` is the same protocol as a
library: one TCP connection, one session (handshake, then lock-step request/reply).
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..device_input import DEVICE_NAMES
from ..rotations import matrix_to_quat
from . import wire
from .wire import ErrorCode

DEFAULT_PORT = wire.DEFAULT_PORT


class ServerError(RuntimeError):
    """The server answered a request with an ERROR frame, or closed with a NOTICE."""

    def __init__(self, reply: wire.ErrorReply | wire.Notice) -> None:
        enum_t = wire.NoticeCode if isinstance(reply, wire.Notice) else ErrorCode
        try:
            name = enum_t(reply.code).name
        except ValueError:
            name = f"code {reply.code}"
        kind = "notice" if isinstance(reply, wire.Notice) else "error"
        super().__init__(f"server {kind} {name} (seq {reply.seq}): {reply.reason}")
        self.reply = reply
        self.code = reply.code
        self.notice = isinstance(reply, wire.Notice)


def read_secret_file(path: str | Path) -> bytes:
    """A shared secret as `bpg serve --secret-file` reads it (surrounding whitespace off)."""
    return Path(path).read_bytes().strip()


class PoseClient:
    """A blocking client: connects, does the handshake, then ``estimate()`` sends one frame
    and waits for its reply.

    ``token`` (from an earlier client's ``.token``) resumes that session; ``reset=True``
    with it restarts the stream but keeps the session (and its body fit). ``secret`` answers
    the server's challenge when it has one. After connecting, ``.welcome`` holds the
    server's WELCOME (``.resumed``, ``.convention_name``, timeouts).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 token: bytes | None = None, secret: bytes | str | None = None,
                 reset: bool = False, timeout: float = 5.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        try:
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.reader = wire.FrameReader()
            self.seq = 0
            self._pending: list[wire.Message | wire.WireError] = []
            self.welcome = self._handshake(token, secret, reset)
        except BaseException:
            self.sock.close()
            raise
        self.token = self.welcome.token
        self.session_number = self.welcome.session_id

    def _handshake(self, token: bytes | None, secret: bytes | str | None,
                   reset: bool) -> wire.Welcome:
        tok = bytes(wire.TOKEN_SIZE) if token is None else bytes(token)
        seq = self._next_seq()
        self.sock.sendall(wire.pack_hello(seq, tok, wire.HELLO_RESET if reset else 0))
        msg = self._expect(seq, (wire.Welcome, wire.Challenge))
        if isinstance(msg, wire.Welcome):
            return msg
        if secret is None:
            raise ConnectionError("the server requires a shared secret (its --secret-file); "
                                  "pass secret=...")
        key = secret.encode("utf-8") if isinstance(secret, str) else bytes(secret)
        seq = self._next_seq()
        self.sock.sendall(wire.pack_auth(seq, wire.auth_mac(key, msg.nonce, tok)))
        return self._expect(seq, wire.Welcome)

    @property
    def resumed(self) -> bool:
        return self.welcome.resumed

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send_raw(self, data: bytes) -> None:
        self.sock.sendall(data)

    def receive(self) -> wire.Message:
        """The next frame from the server (blocking). Raises ConnectionError on EOF."""
        while not self._pending:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("server closed the connection")
            self._pending.extend(self.reader.feed(data))
        item = self._pending.pop(0)
        if isinstance(item, wire.WireError):
            raise ConnectionError(f"malformed frame from server: {item}")
        return item

    def _next_seq(self) -> int:
        self.seq = (self.seq + 1) & 0xFFFFFFFF or 1
        return self.seq

    def send_pose(self, timestamp: float, poses: np.ndarray, valid_mask: int = wire.VALID_ALL,
                  reset: bool = False) -> int:
        seq = self._next_seq()
        self.sock.sendall(wire.pack_pose_request(
            0, seq, timestamp, poses, valid_mask, wire.REQ_RESET if reset else 0))
        return seq

    def estimate(self, timestamp: float, poses: np.ndarray, valid_mask: int = wire.VALID_ALL,
                 reset: bool = False) -> wire.PoseReply:
        """One frame: ``poses`` (3, 7) head, left, right as px,py,pz,qw,qx,qy,qz."""
        seq = self.send_pose(timestamp, poses, valid_mask, reset)
        return self._expect(seq, wire.PoseReply)

    def stats(self) -> wire.StatsReply:
        """Server totals and this connection's own session."""
        seq = self._next_seq()
        self.sock.sendall(wire.pack_stats_request(0, seq))
        return self._expect(seq, wire.StatsReply)

    def body(self, height_m: float, arm_span_m: float | None = None) -> wire.BodyReply:
        """Fit this session's rest skeleton to the user; the reply carries the new offsets."""
        seq = self._next_seq()
        self.sock.sendall(wire.pack_body(seq, height_m, arm_span_m))
        return self._expect(seq, wire.BodyReply)

    def _expect(self, seq: int, kind) -> wire.Message:
        msg = self.receive()
        if isinstance(msg, (wire.ErrorReply, wire.Notice)):
            raise ServerError(msg)
        if not isinstance(msg, kind) or msg.seq != seq:
            name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
            raise ConnectionError(f"expected {name} seq {seq}, got {msg!r:.120}")
        return msg


def valid_mask(valid: Sequence[bool]) -> int:
    return sum(1 << i for i, v in enumerate(valid) if v)


def stream(client: PoseClient, timestamps: np.ndarray, poses: np.ndarray,
           valid: np.ndarray | None = None, rate: float = 0.0
           ) -> tuple[list[wire.PoseReply], np.ndarray]:
    """Send every frame at ``rate`` Hz (0 = as fast as replies come); replies and RTTs (s)."""
    n = len(timestamps)
    replies: list[wire.PoseReply] = []
    rtt = np.zeros(n)
    start = time.perf_counter()
    for i in range(n):
        if rate > 0:
            delay = start + i / rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        mask = wire.VALID_ALL if valid is None else valid_mask(valid[i])
        t0 = time.perf_counter()
        replies.append(client.estimate(float(timestamps[i]), poses[i], mask, reset=(i == 0)))
        rtt[i] = time.perf_counter() - t0
    return replies, rtt


def replies_to_arrays(replies: Sequence[wire.PoseReply]) -> dict[str, np.ndarray]:
    """Stack replies into the arrays of the `bpg run` output (pred.npz)."""
    return {
        "timestamps": np.array([r.timestamp for r in replies], dtype=np.float64),
        "joints": np.stack([r.joints for r in replies]).astype(np.float32),
        "local_rot": np.stack([r.local_quat for r in replies]).astype(np.float32),
        "root_trans": np.stack([r.root_trans for r in replies]).astype(np.float32),
        "flags": np.array([r.flags for r in replies], dtype=np.int32),
    }


# --- command line -------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--input", required=True, help="recording, in any format `bpg run` reads")
    parser.add_argument("--out", required=True, help="output .npz, in the `bpg run` format")
    parser.add_argument("--host", default="127.0.0.1", help="server address (default loopback)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"server port (default {DEFAULT_PORT})")
    parser.add_argument("--rate", type=float, default=90.0,
                        help="frames per second to send (0 = as fast as replies come)")
    parser.add_argument("--secret-file", default=None,
                        help="file holding the server's shared secret (its --secret-file)")
    parser.add_argument("--secret", default=None,
                        help="the shared secret itself (visible in the process list)")
    parser.add_argument("--height", type=float, default=None,
                        help="the user's height in metres: fit the session's skeleton first")
    parser.add_argument("--arm-span", type=float, default=None,
                        help="the user's arm span in metres (with --height)")
    parser.add_argument("--stats", action="store_true", help="print the server's stats at the end")


def run(args: argparse.Namespace) -> int:
    from ..tools import run_cli

    try:
        dev, truth = run_cli.load_input(Path(args.input))
        t, poses, valid = device_arrays(dev)
    except (OSError, ValueError) as e:
        print(f"bpg client: cannot read {args.input}: {e}", file=sys.stderr)
        return 2
    if truth is not None:
        print("bpg client: note: a full-body input; the server does FK on the model's rest "
              "skeleton, `bpg run` on the recording's, so joints/root_trans may differ from "
              "`bpg run` (local_rot does not)", file=sys.stderr)
    if args.arm_span is not None and args.height is None:
        print("bpg client: --arm-span needs --height", file=sys.stderr)
        return 2
    try:
        secret = (read_secret_file(args.secret_file) if args.secret_file is not None
                  else args.secret)
    except OSError as e:
        print(f"bpg client: cannot read --secret-file: {e}", file=sys.stderr)
        return 2
    try:
        client = PoseClient(args.host, args.port, secret=secret)
    except ServerError as e:
        print(f"bpg client: {e}", file=sys.stderr)
        return 2
    except (OSError, ConnectionError) as e:
        print(f"bpg client: cannot connect to {args.host}:{args.port}: {e} "
              "(is `bpg serve` running?)", file=sys.stderr)
        return 2
    with client:
        try:
            served = client.welcome.convention_name
            if served != dev.get("convention", "bpg"):
                print(f"bpg client: the recording's poses are in the {dev['convention']!r} "
                      f"convention, the server expects {served!r}: run `bpg serve --convention "
                      f"{dev['convention']}`", file=sys.stderr)
                return 2
            if args.height is not None:
                client.body(args.height, args.arm_span)
            replies, rtt = stream(client, t, poses, valid, args.rate)
            stats = client.stats() if args.stats else None
        except (ServerError, ConnectionError, OSError) as e:
            print(f"bpg client: {e}", file=sys.stderr)
            return 1
    arrays = replies_to_arrays(replies)
    fps = output_fps(arrays["timestamps"], truth)
    run_cli.write_prediction(
        args.out, joints=arrays["joints"], local_rot=arrays["local_rot"],
        root_trans=arrays["root_trans"], timestamps=arrays["timestamps"],
        flags=arrays["flags"], fps=fps)
    ms = rtt * 1000.0
    print(f"bpg client: wrote {args.out}: {len(replies)} frames; round trip ms p50 "
          f"{np.percentile(ms, 50):.3f} p99 {np.percentile(ms, 99):.3f} max {ms.max():.3f}")
    if stats is not None:
        print(format_stats(stats))
    return 0


def device_arrays(dev: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """`bpg run`'s device dict -> timestamps (T,), poses (T, 3, 7) float32, valid or None."""
    t = np.asarray(dev["timestamps"], dtype=np.float64)
    cols = []
    for name in DEVICE_NAMES:
        a = np.asarray(dev[name], dtype=np.float64)
        if a.shape[1:] == (4, 4):  # matrices: position and (w, x, y, z) quaternion
            a = np.concatenate([a[:, :3, 3], matrix_to_quat(a[:, :3, :3])], -1)
        if a.shape != (len(t), 7):
            raise ValueError(f"{name}: expected ({len(t)}, 7) or ({len(t)}, 4, 4), got {a.shape}")
        cols.append(a)
    valid = None if dev.get("valid") is None else np.asarray(dev["valid"], dtype=bool)
    return t, np.stack(cols, 1).astype(np.float32), valid


def output_fps(timestamps: np.ndarray, truth) -> float:
    """The ``fps`` `bpg run` records: the motion's rate, else the median input rate."""
    if truth is not None:
        return float(truth.fps)
    dt = np.diff(timestamps)
    return float(1.0 / np.median(dt)) if len(dt) else 0.0


def format_stats(s: wire.StatsReply) -> str:
    t, sl = s.total_latency, s.session_latency
    return (f"server: uptime {s.uptime_s:.1f} s, sessions {s.active_sessions}/{s.max_sessions}, "
            f"connections {s.connections}, frames {s.total_frames}, rejects {s.total_rejects}, "
            f"processing us p50 {t.p50:.0f} p99 {t.p99:.0f}\n"
            f"this session ({s.session_id}): frames {s.session_frames}, "
            f"rejects {s.session_rejects}, "
            f"processing us p50 {sl.p50:.0f} p99 {sl.p99:.0f}")
