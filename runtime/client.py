"""`bpg client`: the reference client of `bpg serve`, and a small blocking Python API.

``bpg client --input REC --out pred.npz`` streams a recording (any input `bpg run` reads) to
a running server at ``--rate`` frames per second and writes the replies as `bpg run` writes
its output, so the two files can be compared. :class:`PoseClient` is the same protocol as a
library: one TCP connection, one session, lock-step request/reply.
"""

from __future__ import annotations

import argparse
import random
import socket
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import wire
from .rotations import matrix_to_quat
from .wire import ErrorCode

DEFAULT_PORT = wire.DEFAULT_PORT


class ServerError(RuntimeError):
    """The server answered a request with an ERROR frame."""

    def __init__(self, reply: wire.ErrorReply) -> None:
        try:
            name = ErrorCode(reply.code).name
        except ValueError:
            name = f"code {reply.code}"
        super().__init__(f"server error {name} (seq {reply.seq}): {reply.reason}")
        self.reply = reply
        self.code = reply.code


class PoseClient:
    """A blocking client: ``estimate()`` sends one frame and waits for its reply."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 session_id: int | None = None, timeout: float = 5.0) -> None:
        self.session_id = session_id or random.randint(1, 0xFFFFFFFF)
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.reader = wire.FrameReader()
        self.seq = 0
        self._pending: list[wire.Message | wire.WireError] = []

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
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        return self.seq

    def send_pose(self, timestamp: float, poses: np.ndarray, valid_mask: int = wire.VALID_ALL,
                  reset: bool = False) -> int:
        seq = self._next_seq()
        self.sock.sendall(wire.pack_pose_request(
            self.session_id, seq, timestamp, poses, valid_mask,
            wire.REQ_RESET if reset else 0))
        return seq

    def estimate(self, timestamp: float, poses: np.ndarray, valid_mask: int = wire.VALID_ALL,
                 reset: bool = False) -> wire.PoseReply:
        """One frame: ``poses`` (3, 7) head, left, right as px,py,pz,qw,qx,qy,qz."""
        seq = self.send_pose(timestamp, poses, valid_mask, reset)
        return self._expect(seq, wire.PoseReply)

    def stats(self, session: bool = True) -> wire.StatsReply:
        seq = self._next_seq()
        self.sock.sendall(wire.pack_stats_request(self.session_id if session else 0, seq))
        return self._expect(seq, wire.StatsReply)

    def _expect(self, seq: int, kind: type) -> wire.Message:
        msg = self.receive()
        if isinstance(msg, wire.ErrorReply):
            raise ServerError(msg)
        if not isinstance(msg, kind) or msg.seq != seq:
            raise ConnectionError(f"expected {kind.__name__} seq {seq}, got {msg!r:.120}")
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
    parser.add_argument("--session", type=int, default=None,
                        help="session id (default: random)")
    parser.add_argument("--stats", action="store_true", help="print the server's stats at the end")


def run(args: argparse.Namespace) -> int:
    from . import run_cli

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
    try:
        client = PoseClient(args.host, args.port, session_id=args.session)
    except OSError as e:
        print(f"bpg client: cannot connect to {args.host}:{args.port}: {e} "
              "(is `bpg serve` running?)", file=sys.stderr)
        return 2
    with client:
        try:
            served = client.stats().convention_name
            if served != dev.get("convention", "bpg"):
                print(f"bpg client: the recording's poses are in the {dev['convention']!r} "
                      f"convention, the server expects {served!r}: run `bpg serve --convention "
                      f"{dev['convention']}`", file=sys.stderr)
                return 2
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
    for name in ("head", "left", "right"):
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
            f"session {s.session_id}: frames {s.session_frames}, rejects {s.session_rejects}, "
            f"processing us p50 {sl.p50:.0f} p99 {sl.p99:.0f}")
