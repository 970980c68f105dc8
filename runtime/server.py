"""`bpg serve`: the pose runtime over a local TCP socket, for apps that cannot embed Python.

One single-threaded ``selectors`` event loop serves every connection (see
``docs/wire-format.md`` for the protocol). Why not threads or asyncio: inference is about
0.5 ms a frame, so 8 clients at 90 Hz need ~0.4 s of one core per second; the machine has two
cores shared with other work, so threads would only add GIL hand-offs and locking, and
asyncio would add a framework for what is a plain read-estimate-write loop. One thread keeps
sessions isolated by construction (no shared mutable state besides the counters) and makes
latency deterministic: a frame waits at most for the frames already queued before it.

Each session (client-chosen id) owns one estimator state; it survives a dropped connection
until it has had no pose request for ``--idle-timeout`` seconds, so a reconnect with the same
id within that time resumes the stream (the request flag RESET starts it afresh).

Memory per connection is bounded: the reader holds at most one partial frame plus one read,
and reading stops while more than ``OUT_LIMIT`` bytes of replies wait to be sent.

``--workers N`` (N > 1) runs N worker processes, each this same loop with its own
estimators, sessions and metrics, all listening on one address with ``SO_REUSEPORT`` so the
kernel spreads new connections across them: no shared state, no locks, no hand-off of
sockets between processes. The parent only starts them, forwards SIGINT/SIGTERM, waits and
prints their metrics. A session lives in the worker that accepted its connection (see
docs/wire-format.md, "Several workers").
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from . import default_model_path, wire
from .resample import TimestampError
from .wire import ErrorCode, MsgType, WireError

DEFAULT_PORT = wire.DEFAULT_PORT
READ_SIZE = 16384
OUT_LIMIT = 65536  # reading pauses while more replies than this wait
SNDBUF = 131072  # kernel send buffer per connection
LATENCY_WINDOW = 4096  # per-session latency samples kept (a ring)
TOTAL_LATENCY_WINDOW = 65536
FINISHED_KEPT = 64  # expired sessions remembered for the shutdown report
MAX_WORKERS = 64
WORKER_START_TIMEOUT = 300.0  # seconds for a worker to load its models and listen
WORKER_STOP_TIMEOUT = 30.0  # seconds for a worker to finish after SIGTERM, then SIGKILL
WORKER_METRICS = "bpg-serve-worker-metrics "  # prefix of a worker's last stdout line
#: Frames closer than this are refused, which bounds the estimator's per-session history
#: (it keeps the input frames of the last model period) whatever timestamps a client sends.
MIN_FRAME_INTERVAL = 1e-4


class Estimator(Protocol):
    """What the server needs of an estimator (bpg.runtime.estimator.PoseEstimator fits)."""

    def step(self, timestamp: float, head: Any, left: Any, right: Any, *,
             valid: tuple[bool, bool, bool] = (True, True, True)) -> Any: ...

    def reset(self) -> None: ...


EstimatorFactory = Callable[[], Estimator]
_REPLY_TYPES = {wire.PoseReply: MsgType.POSE_REPLY, wire.ErrorReply: MsgType.ERROR,
                wire.StatsReply: MsgType.STATS_REPLY}




class LatencyRing:
    """The last ``capacity`` latencies (microseconds) and the all-time count and maximum."""

    def __init__(self, capacity: int) -> None:
        self._buf = np.zeros(capacity, dtype=np.float64)
        self._n = 0
        self.max = math.nan

    def add(self, us: float) -> None:
        self._buf[self._n % len(self._buf)] = us
        self._n += 1
        self.max = us if not self.max >= us else self.max

    def stats(self) -> wire.LatencyStats:
        if self._n == 0:
            return wire.LatencyStats()
        p50, p90, p99 = np.percentile(self._buf[: min(self._n, len(self._buf))], [50, 90, 99])
        return wire.LatencyStats(float(p50), float(p90), float(p99), float(self.max))

    def samples(self) -> np.ndarray:
        """The latencies kept (at most ``capacity``), in no particular order."""
        return self._buf[: min(self._n, len(self._buf))].copy()


@dataclass
class Session:
    session_id: int
    estimator: Estimator
    created: float
    last_frame: float
    conn: Connection | None = None
    last_ts: float | None = None
    frames: int = 0
    rejects: int = 0
    latency: LatencyRing = field(default_factory=lambda: LatencyRing(LATENCY_WINDOW))
    ended: str = ""


@dataclass
class Connection:
    sock: socket.socket
    peer: str
    last_rx: float
    reader: wire.FrameReader = field(default_factory=wire.FrameReader)
    out: bytearray = field(default_factory=bytearray)
    session: Session | None = None
    closing: bool = False  # close once ``out`` is flushed
    rejects: int = 0


class PoseServer:
    """The event loop. ``start()`` binds, ``serve_forever()`` runs until ``stop()``."""

    def __init__(self, factory: EstimatorFactory, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, *, max_sessions: int = 8,
                 idle_timeout: float = 10.0, max_connections: int | None = None,
                 convention: str = "bpg", reuse_port: bool = False) -> None:
        if max_sessions < 1:
            raise ValueError("max_sessions must be >= 1")
        if not idle_timeout > 0:
            raise ValueError("idle_timeout must be > 0")
        self.factory = factory
        if convention not in wire.CONVENTIONS:
            raise ValueError(f"unknown convention {convention!r}; choose from {wire.CONVENTIONS}")
        self.convention = convention
        self.host, self.port = host, port
        self.reuse_port = reuse_port  # share the address with sibling workers (Linux)
        self.max_sessions = max_sessions
        self.idle_timeout = float(idle_timeout)
        self.max_connections = max_connections or 2 * max_sessions + 2
        self.sessions: dict[int, Session] = {}
        self.finished: deque[Session] = deque(maxlen=FINISHED_KEPT)
        self._spare: list[Estimator] = []  # reset estimators of ended sessions, for reuse
        self.conns: dict[int, Connection] = {}
        self.total_frames = 0
        self.total_rejects = 0
        self.reject_codes: dict[str, int] = {}
        self.total_latency = LatencyRing(TOTAL_LATENCY_WINDOW)
        self.started = time.monotonic()
        self._sel = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._listener: socket.socket | None = None
        self.address: tuple[str, int] | None = None

    # --- lifecycle ------------------------------------------------------------------------

    def start(self) -> tuple[str, int]:
        infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM)
        family, _, _, _, addr = infos[0]
        ls = socket.socket(family, socket.SOCK_STREAM)
        if sys.platform == "win32":  # there SO_REUSEADDR would let another process share it
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_EXCLUSIVEADDRUSE, 1)
        else:  # rebind at once after a restart (TIME_WAIT)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if self.reuse_port:
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        ls.bind(addr)
        ls.listen(64)
        ls.setblocking(False)
        self._listener = ls
        self.address = ls.getsockname()[:2]
        self._sel.register(ls, selectors.EVENT_READ, "listen")
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        return self.address

    def preload(self, n: int) -> None:
        """Build ``n`` estimators now, so that a new session never waits for a model load
        (which would stall every other session of the loop meanwhile)."""
        while len(self._spare) < min(n, self.max_sessions):
            self._spare.append(self.factory())

    def stop(self) -> None:
        """Ask the loop to finish; safe from a signal handler or another thread."""
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def serve_forever(self) -> None:
        if self._listener is None:
            self.start()
        tick = min(0.25, self.idle_timeout / 4)
        try:
            while not self._stop.is_set():
                for key, mask in self._sel.select(timeout=tick):
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        try:
                            self._wake_r.recv(64)
                        except OSError:
                            pass
                    else:
                        conn = self.conns.get(key.fd)
                        if conn is None:
                            continue
                        if mask & selectors.EVENT_READ:
                            self._on_readable(conn)
                        if mask & selectors.EVENT_WRITE and conn.sock.fileno() != -1:
                            self._flush(conn)
                self._expire(time.monotonic())
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        for conn in list(self.conns.values()):
            self._send_error(conn, 0, ErrorCode.SHUTTING_DOWN, "server is shutting down")
            self._flush(conn)
            self._close(conn, "server shutdown")
        for s in list(self.sessions.values()):
            self._end_session(s, "server shutdown")
        if self._listener is not None:
            self._sel.unregister(self._listener)
            self._listener.close()
            self._listener = None
        self._sel.close()
        self._wake_r.close()
        self._wake_w.close()

    # --- sockets --------------------------------------------------------------------------

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            sock, peer = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF)  # bounded kernel buffer
        conn = Connection(sock, f"{peer[0]}:{peer[1]}", time.monotonic())
        self.conns[sock.fileno()] = conn
        self._sel.register(sock, selectors.EVENT_READ, "conn")
        if len(self.conns) > self.max_connections:
            self._reject(conn, WireError(ErrorCode.SERVER_FULL,
                                         f"server has {self.max_connections} connections"))
            self._flush(conn)

    def _on_readable(self, conn: Connection) -> None:
        try:
            data = conn.sock.recv(READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(conn, "connection reset")
            return
        now = time.monotonic()
        if not data:
            err = conn.reader.eof()
            if err is not None:
                self._reject(conn, err)
                self._flush(conn)
            self._close(conn, "peer closed")
            return
        conn.last_rx = now
        for item in conn.reader.feed(data):
            if isinstance(item, WireError):
                self._reject(conn, item)
            elif not conn.closing:
                self._handle(conn, item)
        self._flush(conn)

    def _flush(self, conn: Connection) -> None:
        if conn.sock.fileno() == -1:
            return
        if conn.out:
            try:
                n = conn.sock.send(conn.out)
                del conn.out[:n]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                conn.out.clear()
                self._close(conn, "send failed")
                return
        if conn.closing and not conn.out:
            self._close(conn, "closed after error")
            return
        want_read = not conn.closing and len(conn.out) <= OUT_LIMIT
        events = (selectors.EVENT_READ if want_read else 0) | (
            selectors.EVENT_WRITE if conn.out else 0)
        if events == 0:  # closing with nothing to read; wait for the write side
            events = selectors.EVENT_WRITE
        self._sel.modify(conn.sock, events, "conn")

    def _close(self, conn: Connection, why: str) -> None:
        fd = conn.sock.fileno()
        if fd == -1:
            return
        self.conns.pop(fd, None)
        try:
            self._sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()
        if conn.session is not None:
            conn.session.conn = None  # detached: resumable until it expires
            conn.session = None

    # --- messages -------------------------------------------------------------------------

    def _send_error(self, conn: Connection, seq: int, code: ErrorCode, reason: str,
                    msg_type: int = 0, session_id: int = 0) -> None:
        sid = session_id or (conn.session.session_id if conn.session else 0)
        conn.out += wire.pack_error(sid, seq, code, reason, msg_type)

    def _reject(self, conn: Connection, err: WireError) -> None:
        self.total_rejects += 1
        self.reject_codes[err.code.name] = self.reject_codes.get(err.code.name, 0) + 1
        conn.rejects += 1
        if conn.session is not None:
            conn.session.rejects += 1
        self._send_error(conn, err.seq, err.code, err.reason, err.msg_type, err.session_id)
        if err.fatal:
            conn.closing = True
            if conn.session is not None:  # free the session for a reconnect right away
                conn.session.conn = None
                conn.session = None

    def _handle(self, conn: Connection, msg: wire.Message) -> None:
        if isinstance(msg, wire.PoseRequest):
            self._handle_pose(conn, msg)
        elif isinstance(msg, wire.StatsRequest):
            conn.out += wire.pack_stats_reply(self.stats(msg.session_id, msg.seq))
        else:
            mt = _REPLY_TYPES[type(msg)]
            self._reject(conn, WireError(ErrorCode.WRONG_DIRECTION,
                                         f"{MsgType(mt).name} is a server-to-client message",
                                         seq=msg.seq, msg_type=mt))

    def _bind(self, conn: Connection, req: wire.PoseRequest, now: float) -> Session:
        sid = req.session_id
        ids = {"seq": req.seq, "session_id": sid, "msg_type": MsgType.POSE_REQUEST}
        if conn.session is not None:
            if conn.session.session_id != sid:
                raise WireError(ErrorCode.SESSION_MISMATCH,
                                f"connection is bound to session {conn.session.session_id}",
                                **ids)
            return conn.session
        s = self.sessions.get(sid)
        if s is not None and s.conn is not None:
            raise WireError(ErrorCode.SESSION_BUSY,
                            f"session {sid} is in use by another connection", **ids)
        if s is None:
            self._expire(now)
            if len(self.sessions) >= self.max_sessions:
                raise WireError(ErrorCode.SESSION_LIMIT,
                                f"server holds its maximum of {self.max_sessions} sessions",
                                **ids)
            try:
                est = self._spare.pop() if self._spare else self.factory()
            except Exception as e:  # noqa: BLE001 - reported to the client, server goes on
                raise WireError(ErrorCode.INTERNAL, f"cannot create estimator: {e}",
                                **ids) from e
            s = Session(sid, est, created=now, last_frame=now)
            self.sessions[sid] = s
        s.conn = conn
        conn.session = s
        return s

    def _handle_pose(self, conn: Connection, req: wire.PoseRequest) -> None:
        t0 = time.perf_counter_ns()
        now = time.monotonic()
        try:
            wire.check_pose_request(req)
            s = self._bind(conn, req, now)
        except WireError as e:
            self._reject(conn, e)
            return
        ids = {"seq": req.seq, "session_id": s.session_id, "msg_type": MsgType.POSE_REQUEST}
        if req.request_flags & wire.REQ_RESET:
            s.estimator.reset()
            s.last_ts = None
        if s.last_ts is not None and not req.timestamp >= s.last_ts + MIN_FRAME_INTERVAL:
            self._reject(conn, WireError(
                ErrorCode.BAD_TIMESTAMP, f"timestamp {req.timestamp!r} is not at least "
                f"{MIN_FRAME_INTERVAL:g} s after the previous frame's {s.last_ts!r}", **ids))
            return
        try:
            p = req.poses.astype(np.float64)
            res = s.estimator.step(req.timestamp, p[0], p[1], p[2], valid=req.valid)
            us = (time.perf_counter_ns() - t0) / 1000.0
            reply = wire.pack_pose_reply(s.session_id, req.seq, res.timestamp, int(res.flags),
                                         res.local_quat, res.joints, res.root_trans, int(us))
        except ValueError as e:
            bad_t = isinstance(e, TimestampError)
            code = ErrorCode.BAD_TIMESTAMP if bad_t else ErrorCode.INVALID_INPUT
            self._reject(conn, WireError(code, str(e), **ids))
            return
        except Exception as e:  # noqa: BLE001 - one session's failure must not stop the server
            s.estimator.reset()
            s.last_ts = None
            self._reject(conn, WireError(ErrorCode.INTERNAL,
                                         f"{type(e).__name__}: {e}; estimator reset", **ids))
            return
        conn.out += reply
        s.last_ts = req.timestamp
        s.frames += 1
        s.last_frame = now
        s.latency.add(us)
        self.total_frames += 1
        self.total_latency.add(us)

    # --- expiry and metrics ---------------------------------------------------------------

    def _expire(self, now: float) -> None:
        limit = now - self.idle_timeout
        for conn in list(self.conns.values()):
            if conn.closing:
                continue
            s = conn.session
            if (s.last_frame if s is not None else conn.last_rx) < limit:
                self._send_error(conn, 0, ErrorCode.IDLE_TIMEOUT,
                                 f"no pose request for {self.idle_timeout:g} s")
                conn.closing = True
                if s is not None:
                    s.conn = None
                    conn.session = None
                    self._end_session(s, "idle timeout")
                self._flush(conn)
        for s in list(self.sessions.values()):
            if s.conn is None and s.last_frame < limit:
                self._end_session(s, "idle timeout")

    def _end_session(self, s: Session, why: str) -> None:
        if self.sessions.get(s.session_id) is s:
            del self.sessions[s.session_id]
            s.ended = why
            self.finished.append(s)
            est, s.estimator = s.estimator, None  # type: ignore[assignment]
            if len(self._spare) < self.max_sessions:
                try:
                    est.reset()
                    self._spare.append(est)
                except Exception:  # noqa: BLE001 - a broken estimator is just dropped
                    pass

    def stats(self, session_id: int = 0, seq: int = 0) -> wire.StatsReply:
        s = self.sessions.get(session_id) if session_id else None
        return wire.StatsReply(
            session_id=session_id, seq=seq, uptime_s=time.monotonic() - self.started,
            active_sessions=len(self.sessions), max_sessions=self.max_sessions,
            total_frames=self.total_frames, total_rejects=self.total_rejects,
            session_frames=s.frames if s else 0, session_rejects=s.rejects if s else 0,
            total_latency=self.total_latency.stats(),
            session_latency=s.latency.stats() if s else wire.LatencyStats(),
            connections=len(self.conns), convention=wire.CONVENTIONS.index(self.convention),
        )

    def report(self) -> str:
        """Human-readable metrics: totals, then each live and recently ended session."""
        t = self.total_latency.stats()
        lines = [
            f"bpg serve: uptime {time.monotonic() - self.started:.1f} s, "
            f"frames {self.total_frames}, rejects {self.total_rejects}"
            + (f" {self.reject_codes}" if self.reject_codes else ""),
            f"  processing latency us: p50 {t.p50:.0f}  p90 {t.p90:.0f}  p99 {t.p99:.0f}  "
            f"max {t.max:.0f}",
        ]
        rows = list(self.finished) + list(self.sessions.values())
        if rows:
            lines.append("  session     frames  rejects   p50us   p99us   maxus  ended")
        for s in rows:
            ls = s.latency.stats()
            lines.append(f"  {s.session_id:<10d} {s.frames:7d} {s.rejects:8d} {ls.p50:7.0f} "
                         f"{ls.p99:7.0f} {ls.max:7.0f}  {s.ended or 'live'}")
        return "\n".join(lines)

    def metrics(self) -> dict[str, Any]:
        """The totals as plain data (what a worker hands its parent at shutdown)."""
        return {"uptime_s": time.monotonic() - self.started, "frames": self.total_frames,
                "rejects": self.total_rejects, "reject_codes": dict(self.reject_codes),
                "max_us": None if math.isnan(self.total_latency.max) else self.total_latency.max,
                "latency_us": [round(float(v), 1) for v in self.total_latency.samples()]}


# --- command line -------------------------------------------------------------------------

def is_loopback(host: str) -> bool:
    """True when every address ``host`` resolves to is a loopback address."""
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return False
    return all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=str(default_model_path()),
                        help="ONNX model (bpg export output; default: the shipped model, "
                             "bpg.runtime.default_model_path())")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default loopback; anything else is exposed to "
                             "the network without authentication)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"TCP port (default {DEFAULT_PORT}; 0 = any free port)")
    parser.add_argument("--max-sessions", type=int, default=8,
                        help="sessions (estimator states) held at once (default 8)")
    parser.add_argument("--idle-timeout", type=float, default=10.0,
                        help="seconds without a pose request before a session expires")
    parser.add_argument("--threads", type=int, default=1,
                        help="onnxruntime intra-op threads per session (default 1)")
    parser.add_argument("--no-preload", action="store_true",
                        help="build each session's estimator when the session starts, not all "
                             "--max-sessions at startup (less memory, a stall per new session)")
    parser.add_argument("--convention", default="bpg", choices=wire.CONVENTIONS,
                        help="coordinate convention of the poses on the wire, in and out "
                             "(default bpg)")
    parser.add_argument("--workers", type=int, default=1,
                        help="server processes sharing the port with SO_REUSEPORT, Linux only "
                             "(default 1); each holds its own sessions, up to --max-sessions, "
                             "so a reconnect resumes only if it reaches the same worker "
                             "(docs/wire-format.md)")
    # Internal: set by the parent of --workers N on each worker it starts.
    parser.add_argument("--worker-index", type=int, default=None, help=argparse.SUPPRESS)


def estimator_factory(model: str, threads: int = 1, convention: str = "bpg") -> EstimatorFactory:
    """A factory of real PoseEstimators; the first is built now so a bad model fails early."""
    from .estimator import PoseEstimator

    def new() -> Estimator:
        return PoseEstimator(model, threads=threads, convention=convention)

    first: list[Estimator] = [new()]

    def make() -> Estimator:
        return first.pop() if first else new()

    return make


def run(args: argparse.Namespace) -> int:
    if args.max_sessions < 1 or not args.idle_timeout > 0 or not 0 <= args.port <= 65535:
        print("bpg serve: need --max-sessions >= 1, --idle-timeout > 0, 0 <= --port <= 65535",
              file=sys.stderr)
        return 2
    workers = getattr(args, "workers", 1)
    worker_index = getattr(args, "worker_index", None)
    if not 1 <= workers <= MAX_WORKERS:
        print(f"bpg serve: need 1 <= --workers <= {MAX_WORKERS}", file=sys.stderr)
        return 2
    if workers > 1 and worker_index is None:
        return run_workers(args)
    early: list[int] = []  # a worker's SIGTERM before its loop runs: stop once it does
    if worker_index is not None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, _frame: early.append(signum))
    if worker_index is None and not is_loopback(args.host):
        print(f"bpg serve: WARNING: binding to {args.host}, not loopback: any machine that can "
              "reach it can stream poses; the protocol has no authentication or encryption.",
              file=sys.stderr, flush=True)
    try:
        factory = estimator_factory(args.model, args.threads, args.convention)
    except (OSError, ValueError) as e:
        print(f"bpg serve: cannot load model {args.model}: {e}", file=sys.stderr)
        return 2
    server = PoseServer(factory, args.host, args.port, max_sessions=args.max_sessions,
                        idle_timeout=args.idle_timeout, convention=args.convention,
                        reuse_port=worker_index is not None)
    try:
        host, port = server.start()
    except OSError as e:
        print(f"bpg serve: cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2
    try:  # connections arriving meanwhile wait in the listen backlog
        server.preload(1 if args.no_preload else args.max_sessions)
    except (OSError, ValueError) as e:
        print(f"bpg serve: cannot load model {args.model}: {e}", file=sys.stderr)
        return 2

    print(f"bpg serve: listening on {host}:{port} (wire v{wire.VERSION}, convention "
          f"{args.convention}, max sessions {args.max_sessions}, idle timeout "
          f"{args.idle_timeout:g} s)", flush=True)
    if worker_index is not None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, _frame: server.stop())
        if early:
            server.stop()
        _stop_when_parent_goes(server)
    serve_until_signal(server)
    if worker_index is not None:
        print(WORKER_METRICS + json.dumps(server.metrics()), flush=True)
    return 0


def serve_until_signal(server: PoseServer) -> None:
    """Run the loop in this (main) thread until SIGINT or SIGTERM, then print the metrics."""

    def on_signal(signum: int, _frame: object) -> None:
        server.stop()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.serve_forever()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    print(server.report(), flush=True)


# --- several workers (--workers N) --------------------------------------------------------

def _stop_when_parent_goes(server: PoseServer) -> None:
    """A worker stops when its stdin (a pipe from the parent, never written) reaches EOF, i.e.
    when the parent is gone however it died, so a killed parent leaves no orphan worker."""

    fd = sys.stdin.fileno()  # raw reads: a buffered reader's lock would trouble exit

    def watch() -> None:
        try:
            while os.read(fd, 4096):
                pass
        except OSError:
            pass
        server.stop()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


@dataclass
class _Worker:
    index: int
    proc: subprocess.Popen
    lines: list[str] = field(default_factory=list)
    ready: threading.Event = field(default_factory=threading.Event)
    reader: threading.Thread | None = None
    reported_exit: bool = False
    listening: bool = False

    def read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if not self.listening and "listening on" in line:
                self.listening = True
                self.ready.set()
        self.ready.set()  # EOF: it exited (or closed stdout); the caller checks which

    def metrics(self) -> dict[str, Any] | None:
        for line in reversed(self.lines):
            if line.startswith(WORKER_METRICS):
                return json.loads(line[len(WORKER_METRICS):])
        return None

    def report(self) -> list[str]:
        return [ln for ln in self.lines if "listening on" not in ln
                and not ln.startswith(WORKER_METRICS)]


def _worker_command(args: argparse.Namespace, port: int, index: int) -> list[str]:
    cmd = [sys.executable, "-m", f"{__package__ or 'bpg.runtime'}.cli", "serve",
           "--model", str(args.model), "--host", args.host, "--port", str(port),
           "--max-sessions", str(args.max_sessions), "--idle-timeout", repr(args.idle_timeout),
           "--threads", str(args.threads), "--convention", args.convention,
           "--worker-index", str(index)]
    if args.no_preload:
        cmd.append("--no-preload")
    return cmd


def _total_report(workers: list[_Worker], uptime: float) -> str:
    got = [m for m in (w.metrics() for w in workers) if m is not None]
    frames = sum(m["frames"] for m in got)
    rejects = sum(m["rejects"] for m in got)
    codes: dict[str, int] = {}
    for m in got:
        for k, v in m["reject_codes"].items():
            codes[k] = codes.get(k, 0) + v
    samples = np.array([v for m in got for v in m["latency_us"]], dtype=np.float64)
    maxes = [m["max_us"] for m in got if m["max_us"] is not None]
    if len(samples):
        p50, p90, p99 = np.percentile(samples, [50, 90, 99])
    else:
        p50 = p90 = p99 = math.nan
    mx = max(maxes) if maxes else math.nan
    missing = len(workers) - len(got)
    return "\n".join([
        f"bpg serve: total of {len(workers)} workers: uptime {uptime:.1f} s, frames {frames}, "
        f"rejects {rejects}" + (f" {codes}" if codes else "")
        + (f" ({missing} worker(s) gave no metrics)" if missing else ""),
        f"  processing latency us: p50 {p50:.0f}  p90 {p90:.0f}  p99 {p99:.0f}  max {mx:.0f}"
        f"  (over each worker's last {TOTAL_LATENCY_WINDOW} frames)",
    ])


def run_workers(args: argparse.Namespace) -> int:
    """``--workers N``: start N copies of this server on one address (SO_REUSEPORT), forward
    SIGINT/SIGTERM to them, wait, print each one's metrics and the total."""
    n = args.workers
    if not sys.platform.startswith("linux") or not hasattr(socket, "SO_REUSEPORT"):
        # elsewhere SO_REUSEPORT does not spread connections across the listeners
        print("bpg serve: --workers > 1 needs Linux (SO_REUSEPORT load balancing)",
              file=sys.stderr)
        return 2
    if not is_loopback(args.host):
        print(f"bpg serve: WARNING: binding to {args.host}, not loopback: any machine that can "
              "reach it can stream poses; the protocol has no authentication or encryption.",
              file=sys.stderr, flush=True)
    if not os.path.isfile(args.model):
        print(f"bpg serve: cannot load model {args.model}: no such file", file=sys.stderr)
        return 2
    # Hold the address (port 0: pick the port) in the same SO_REUSEPORT group until every
    # worker listens; this socket never listens, so the kernel routes nothing to it.
    hold: socket.socket | None = None
    try:
        infos = socket.getaddrinfo(args.host, args.port, type=socket.SOCK_STREAM)
        family, _, _, _, addr = infos[0]
        hold = socket.socket(family, socket.SOCK_STREAM)
        hold.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        hold.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        hold.bind(addr)
    except OSError as e:
        if hold is not None:
            hold.close()
        print(f"bpg serve: cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2
    host, port = hold.getsockname()[:2]
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    started = time.monotonic()
    workers: list[_Worker] = []
    rc = 0
    try:
        for k in range(n):
            # Own session: a terminal's Ctrl-C reaches the parent only, which forwards it as
            # SIGTERM; stdin is the pipe a worker watches to notice the parent is gone.
            proc = subprocess.Popen(_worker_command(args, port, k), stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True, start_new_session=True,
                                    env={**os.environ, "PYTHONUNBUFFERED": "1"})
            w = _Worker(k, proc)
            w.reader = threading.Thread(target=w.read, name=f"worker-{k}", daemon=True)
            w.reader.start()
            workers.append(w)
        deadline = time.monotonic() + WORKER_START_TIMEOUT
        for w in workers:
            while not w.ready.wait(0.1) and not stop.is_set() and time.monotonic() < deadline:
                pass
            if stop.is_set():
                break
            if not w.listening:
                code = w.proc.poll()
                print(f"bpg serve: worker {w.index} did not start ("
                      + ("timed out" if code is None else f"exit code {code}")
                      + "); stopping the others", file=sys.stderr, flush=True)
                rc = 2
                break
        hold.close()
        if rc == 0 and not stop.is_set():
            print(f"bpg serve: listening on {host}:{port} (wire v{wire.VERSION}, convention "
                  f"{args.convention}, {n} workers sharing the port (SO_REUSEPORT), max sessions "
                  f"{args.max_sessions} per worker, idle timeout {args.idle_timeout:g} s)",
                  flush=True)
            while not stop.wait(0.2):
                alive = 0
                for w in workers:
                    code = w.proc.poll()
                    if code is None:
                        alive += 1
                    elif not w.reported_exit:
                        w.reported_exit = True
                        print(f"bpg serve: worker {w.index} (pid {w.proc.pid}) exited with "
                              f"code {code}; its sessions are lost, the other workers go on",
                              file=sys.stderr, flush=True)
                if alive == 0:
                    break
    finally:
        hold.close()
        for w in workers:  # forward the stop (SIGTERM: each worker's clean shutdown)
            if w.proc.poll() is None:
                w.proc.send_signal(signal.SIGTERM)
        for w in workers:
            try:
                w.proc.wait(WORKER_STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait()
            if w.reader is not None:
                w.reader.join(10)
            if w.proc.stdin is not None:
                w.proc.stdin.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if rc:
        return rc
    out = []
    for w in workers:
        out.append(f"--- worker {w.index} (pid {w.proc.pid}, exit code {w.proc.returncode})")
        out.extend(w.report())
    out.append(_total_report(workers, time.monotonic() - started))
    print("\n".join(out), flush=True)
    return 0 if all(w.proc.returncode == 0 for w in workers) else 1
