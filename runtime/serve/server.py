"""`bpg serve`'s event loop: the pose runtime over TCP, fair and bounded per connection.

One single-threaded ``selectors`` loop serves every connection of a process (see
``docs/wire-format.md`` for the protocol). Why not threads or asyncio: a frame's cost is the
estimator's compute on one core (measured in docs/benchmarks.md), the work is a plain
read-estimate-write loop, and one thread keeps sessions isolated by construction (no shared
mutable state besides the counters) with a deterministic order.

Fairness and bounds, per connection (the numbers are module constants or options):

- the loop works in *turns*: each turn handles at most one complete frame of every
  connection that has one buffered, so one client's burst delays another's frame by at most
  one frame per other connection; with ``max_rate`` a connection is also held to that many
  frames a second (bursts of ``RATE_BURST``), which bounds what one flooding client takes
  of the core;
- at most ``IN_LIMIT`` bytes of requests are buffered (reading stops beyond it: TCP pushes
  back on a client that pipelines deeply) and at most ``OUT_LIMIT`` bytes of replies wait
  unsent (its requests are not processed beyond it); a connection whose replies stay over the
  limit for ``frame_timeout`` seconds stopped reading and is closed;
- deadlines: the handshake must finish within ``handshake_timeout`` of connecting, every
  frame must arrive whole within ``frame_timeout`` of its first byte (a byte trickler cannot
  hold a slot), a session with no pose request for ``idle_timeout`` is closed, and a closing
  connection that cannot flush its last frame is dropped after ``frame_timeout``;
- the connection table keeps room for clients: when it is full, the oldest connection still
  in its handshake is evicted for the new one;
- ``accept()`` failures: out of descriptors (EMFILE, ENFILE), the oldest connection still in
  its handshake is closed to free one; otherwise (none such, ENOBUFS, ...) accepting pauses
  for ``ACCEPT_PAUSE`` seconds; the loop never exits on load. An exception while handling
  one frame closes that connection only.

Sessions (``server_sessions``) are named by a 128-bit token issued in WELCOME; a reconnect
that presents it resumes the stream, and nothing else can. With a shared secret every
connection proves it knows the secret (HMAC challenge) before it gets a session.
"""

from __future__ import annotations

import contextlib
import errno
import hmac
import math
import os
import secrets
import selectors
import socket
import struct
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..resample import TimestampError
from . import wire
from .quantiles import LatencyHistogram
from .server_sessions import (
    NO_TOKEN,
    Estimator,
    EstimatorFactory,
    Session,
    SessionTable,
)
from .wire import ErrorCode, MsgType, NoticeCode, WireError

__all__ = ["PoseServer", "Connection", "Estimator", "EstimatorFactory", "is_loopback"]

DEFAULT_PORT = wire.DEFAULT_PORT
READ_SIZE = 16384
IN_LIMIT = 4096  # request bytes buffered per connection (about 33 pose requests)
OUT_LIMIT = 65536  # reply bytes waiting per connection before its requests wait
SNDBUF = 131072  # kernel send buffer per connection
ACCEPT_BATCH = 32  # connections accepted per readiness event
ACCEPT_PAUSE = 0.1  # seconds without accept() after it failed for lack of resources
CLOSING_EXTRA = 64  # closing connections allowed beyond max_connections
RATE_BURST = 16.0  # frames a connection may send at once above its max_rate
MIN_FRAME_INTERVAL = wire.MIN_FRAME_INTERVAL
_RESOURCE_ERRNOS = {errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM}
_REPLY_TYPES = {wire.PoseReply: MsgType.POSE_REPLY, wire.ErrorReply: MsgType.ERROR,
                wire.StatsReply: MsgType.STATS_REPLY, wire.Challenge: MsgType.CHALLENGE,
                wire.Welcome: MsgType.WELCOME, wire.BodyReply: MsgType.BODY_REPLY,
                wire.Notice: MsgType.NOTICE}
HELLO, AUTH, READY = "hello", "auth", "ready"  # handshake states of a connection


@dataclass(eq=False)
class Connection:
    sock: socket.socket
    peer: str
    accepted: float
    reader: wire.FrameReader = field(default_factory=wire.FrameReader)
    out: bytearray = field(default_factory=bytearray)
    state: str = HELLO
    session: Session | None = None
    hello: wire.Hello | None = None  # kept between HELLO and AUTH
    nonce: bytes = b""
    closing: bool = False  # close once ``out`` is flushed (or at close_deadline)
    close_deadline: float = math.inf
    read_eof: bool = False
    frame_started: float | None = None  # first byte of the incomplete frame buffered
    blocked_since: float | None = None  # replies over OUT_LIMIT since then
    events: int = 0
    rejects: int = 0
    credit: float = 0.0  # frames this connection may send now (token bucket, max_rate)
    credit_t: float = 0.0
    handed: bool = False  # passed to us by another worker (never passed on again)

    @property
    def fd(self) -> int:
        return self.sock.fileno()


class PoseServer:
    """The event loop. ``start()`` binds (or adopts ``listener``), ``serve_forever()`` runs
    until ``stop()``."""

    def __init__(self, factory: EstimatorFactory, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, *, max_sessions: int = 8,
                 idle_timeout: float = 10.0, handshake_timeout: float = 5.0,
                 frame_timeout: float = 2.0, max_connections: int | None = None,
                 convention: str = "bpg", secret: bytes | None = None,
                 listener: socket.socket | None = None, first_session_number: int = 1,
                 max_rate: float | None = None, worker: int | None = None,
                 handoff: tuple[socket.socket, list[socket.socket]] | None = None,
                 log=None) -> None:
        for name, v in (("idle_timeout", idle_timeout), ("handshake_timeout", handshake_timeout),
                        ("frame_timeout", frame_timeout)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if convention not in wire.CONVENTIONS:
            raise ValueError(f"unknown convention {convention!r}; choose from {wire.CONVENTIONS}")
        if secret is not None and not secret:
            raise ValueError("secret must not be empty")
        if max_rate is not None and not (math.isfinite(max_rate) and max_rate > 0):
            raise ValueError(f"max_rate must be a finite number > 0 or None, got {max_rate!r}")
        self.max_rate = max_rate  # frames per second per connection (None: unlimited)
        self._ready_at = 0.0
        self.table = SessionTable(factory, max_sessions, first_session_number,
                                  worker if handoff is not None else None)
        # --workers: our inbox of handed-over connections, and every worker's inbox (by index)
        self.worker = worker
        self._inbox, self._outboxes = handoff if handoff is not None else (None, [])
        self.handoffs_sent = 0
        self.handoffs_received = 0
        self.convention = convention
        self.host, self.port = host, port
        self.max_sessions = max_sessions
        self.idle_timeout = float(idle_timeout)
        self.handshake_timeout = float(handshake_timeout)
        self.frame_timeout = float(frame_timeout)
        # every READY connection holds a session, so at most max_sessions of them; the rest
        # of the table is for connections in their handshake (evictable, oldest first)
        self.max_connections = max_connections or 2 * max_sessions + 2
        self.secret = secret
        self.conns: dict[int, Connection] = {}
        self._ready: dict[int, Connection] = {}  # connections with bytes to process, in order
        self.total_frames = 0
        self.total_rejects = 0
        self.reject_codes: dict[str, int] = {}
        self.notice_codes: dict[str, int] = {}
        self.accept_errors = 0
        self.internal_errors = 0
        self.total_latency = LatencyHistogram()
        self.started = time.monotonic()
        self._sel = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._wake_r, self._wake_w = socket.socketpair()
        self._listener = listener
        self._listening = False
        self._accept_resume = 0.0
        self._last_accept_log = -math.inf
        self.address: tuple[str, int] | None = None
        self._log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._conv = None

    # --- lifecycle ------------------------------------------------------------------------

    @property
    def sessions(self) -> dict[bytes, Session]:
        """Live and detached sessions by token (a copy)."""
        return {s.token: s for s in self.table}

    @property
    def finished(self):
        return self.table.finished

    def start(self) -> tuple[str, int]:
        if self._listener is None:
            self._listener = bind_listener(self.host, self.port)
        listener = self._listener
        listener.setblocking(False)
        self.address = listener.getsockname()[:2]
        self._sel.register(listener, selectors.EVENT_READ, "listen")
        self._listening = True
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        if self._inbox is not None:
            self._inbox.setblocking(False)
            for box in self._outboxes:
                box.setblocking(False)
            self._sel.register(self._inbox, selectors.EVENT_READ, "handoff")
        return self.address

    def stop(self) -> None:
        """Ask the loop to finish; safe from a signal handler or another thread."""
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def serve_forever(self) -> None:
        if self._listener is None or self.address is None:
            self.start()
        tick = min(0.05, self.frame_timeout / 4, self.handshake_timeout / 4,
                   self.idle_timeout / 4)
        next_check = 0.0
        try:
            while not self._stop.is_set():
                timeout = tick
                if self._ready:  # 0 unless every waiting connection is over its rate
                    timeout = min(tick, max(0.0, self._ready_at - time.monotonic()))
                for key, mask in self._sel.select(timeout=timeout):
                    if key.data == "listen":
                        self._accept_some()
                    elif key.data == "handoff":
                        self._adopt_handoffs()
                    elif key.data == "wake":
                        try:
                            self._wake_r.recv(64)
                        except OSError:
                            pass
                    else:
                        conn = self.conns.get(key.fd)
                        if conn is None:
                            continue
                        try:
                            if mask & selectors.EVENT_READ:
                                self._read(conn)
                            if mask & selectors.EVENT_WRITE and conn.fd != -1:
                                self._flush(conn)
                        except Exception as e:  # noqa: BLE001 - never let one client stop us
                            self._internal_error(conn, e)
                self._turn()
                now = time.monotonic()
                if now >= next_check:
                    try:
                        self._check_deadlines(now)
                    except Exception as e:  # noqa: BLE001
                        self._internal_error(None, e)
                    next_check = now + tick
                if not self._listening and now >= self._accept_resume:
                    self._resume_accept()
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        for conn in list(self.conns.values()):
            self._notice(conn, NoticeCode.SHUTTING_DOWN, "server is shutting down")
            self._try_send(conn)
            self._close(conn)
        for s in self.table:
            self.table.end(s, "server shutdown")
        if self._listener is not None:
            if self._listening:
                self._sel.unregister(self._listener)
            self._listener.close()
            self._listener = None
        self._sel.close()
        self._wake_r.close()
        self._wake_w.close()

    # --- accepting ------------------------------------------------------------------------

    def _accept_some(self) -> None:
        assert self._listener is not None
        for _ in range(ACCEPT_BATCH):
            try:
                sock, peer = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionAbortedError:  # the peer gave up while queued
                continue
            except OSError as e:  # EMFILE, ENFILE, ENOBUFS, ...: wait, never exit
                if e.errno in (errno.EMFILE, errno.ENFILE) and self._evict_pending(
                        "evicted: the server ran out of descriptors for new connections"):
                    self._note_accept_error(e, "closed the oldest connection still in its "
                                               "handshake to free a descriptor")
                    continue  # a descriptor is free again: accept goes on
                self._pause_accept(e)
                return
            try:
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF)
            except OSError:  # reset before we could set it up
                sock.close()
                continue
            self._admit(sock, peer)

    def _note_accept_error(self, e: OSError, action: str) -> None:
        self.accept_errors += 1
        now = time.monotonic()
        if now - self._last_accept_log > 5.0:  # at most one line every 5 s
            self._last_accept_log = now
            kind = "out of resources" if e.errno in _RESOURCE_ERRNOS else "failed"
            self._log(f"bpg serve: accept() {kind} ({e}); {action} ({self.accept_errors} "
                      "such errors so far); connected clients are still served")

    def _pause_accept(self, e: OSError) -> None:
        if self._listening:
            self._sel.unregister(self._listener)
            self._listening = False
        self._accept_resume = time.monotonic() + ACCEPT_PAUSE
        self._note_accept_error(e, f"pausing new connections for {ACCEPT_PAUSE:g} s")

    def _resume_accept(self) -> None:
        if self._listener is not None and not self._listening:
            self._sel.register(self._listener, selectors.EVENT_READ, "listen")
            self._listening = True

    def _evict_pending(self, reason: str) -> bool:
        """Close the oldest connection still in its handshake (reset, so its descriptor is
        free at once); False when there is none."""
        pending = [c for c in self.conns.values() if not c.closing and c.state != READY]
        if not pending:
            return False
        victim = min(pending, key=lambda c: c.accepted)
        self._count_notice(NoticeCode.EVICTED)
        victim.out += wire.pack_notice(0, NoticeCode.EVICTED, reason)
        self._try_send(victim)
        self._close(victim, abort=not victim.out)
        return True

    def _adopt_handoffs(self) -> None:
        """Connections another worker passed us (their HELLO names a session of ours)."""
        assert self._inbox is not None
        for _ in range(ACCEPT_BATCH):
            try:
                data, fds, _, _ = socket.recv_fds(self._inbox, IN_LIMIT + 1024, 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                self._log(f"bpg serve: handoff receive failed: {e}")
                return
            if not fds:
                continue
            try:
                sock = socket.socket(fileno=fds[0])
                sock.setblocking(False)
                peer = sock.getpeername()
            except OSError:
                for fd in fds:
                    with contextlib.suppress(OSError):
                        os.close(fd)
                continue
            self.handoffs_received += 1
            conn = self._admit(sock, peer, handed=True)
            if conn is not None and not conn.closing:
                conn.reader.push(data)
                self._ready[conn.fd] = conn

    def _hand_off(self, conn: Connection, hello: wire.Hello) -> bool:
        """Pass ``conn`` (with its HELLO and what follows it) to the worker the token names;
        False when it cannot be (then this worker treats the token as unknown)."""
        k = hello.token[0]
        if conn.handed or k == self.worker or k >= len(self._outboxes):
            return False
        data = wire.pack_hello(hello.seq, hello.token, hello.hello_flags) + conn.reader.rest()
        try:
            socket.send_fds(self._outboxes[k], [data], [conn.fd])
        except OSError:  # that worker is gone or its inbox is full
            return False
        self.handoffs_sent += 1
        self.conns.pop(conn.fd, None)  # our copy of the descriptor goes; the peer's stays
        self._ready.pop(conn.fd, None)
        if conn.events:
            self._sel.unregister(conn.sock)
            conn.events = 0
        conn.sock.close()
        return True

    def _admit(self, sock: socket.socket, peer: Any, handed: bool = False) -> Connection | None:
        now = time.monotonic()
        peer_s = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        conn = Connection(sock, peer_s, now, credit=RATE_BURST, credit_t=now, handed=handed)
        live = [c for c in self.conns.values() if not c.closing]
        if len(live) >= self.max_connections:
            if self._evict_pending("evicted for a newer connection: the server is full of "
                                   "connections that have not finished their handshake"):
                pass  # room made: the oldest connection still in its handshake went
            else:
                full = wire.pack_notice(0, NoticeCode.SERVER_FULL,
                                        f"server has {self.max_connections} connections")
                self._count_notice(NoticeCode.SERVER_FULL)
                if len(self.conns) >= self.max_connections + CLOSING_EXTRA:
                    sock.close()  # too many already closing: no courtesy frame
                    return None
                conn.out += full
                conn.closing = True
                conn.close_deadline = now + self.frame_timeout
        self.conns[sock.fileno()] = conn
        conn.events = selectors.EVENT_READ
        self._sel.register(sock, conn.events, "conn")
        if conn.closing:
            self._flush(conn)
        return conn

    # --- reading, turns, writing ----------------------------------------------------------

    def _read(self, conn: Connection) -> None:
        room = IN_LIMIT - conn.reader.buffered
        if room <= 0 or conn.closing or conn.read_eof:
            self._update_events(conn)
            return
        try:
            data = conn.sock.recv(min(READ_SIZE, room))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(conn)
            return
        if not data:
            conn.read_eof = True  # frames already buffered are still answered
        else:
            conn.reader.push(data)
            if conn.frame_started is None:
                conn.frame_started = time.monotonic()
        self._ready[conn.fd] = conn
        self._update_events(conn)

    def _turn(self) -> None:
        """One frame of every connection that has one (round robin), then flush."""
        now = time.monotonic()
        self._ready_at = math.inf
        for fd, conn in list(self._ready.items()):
            if conn.fd == -1 or conn.closing or conn.blocked_since is not None:
                self._ready.pop(fd, None)
                continue
            if self.max_rate is not None:  # token bucket: at most max_rate frames a second
                conn.credit = min(RATE_BURST, conn.credit + (now - conn.credit_t) * self.max_rate)
                conn.credit_t = now
                if conn.credit < 1.0:
                    self._ready_at = min(self._ready_at,
                                         now + (1.0 - conn.credit) / self.max_rate)
                    continue
            item = conn.reader.pop()
            if item is None:
                self._ready.pop(fd, None)
                if not conn.reader.pending:  # a partial frame keeps its first byte's time
                    conn.frame_started = None
                if conn.read_eof:
                    self._on_eof(conn)
                else:
                    self._update_events(conn)
                continue
            conn.frame_started = time.monotonic() if conn.reader.pending else None
            conn.credit -= 1.0
            self._ready_at = now
            try:
                if isinstance(item, WireError):
                    self._reject(conn, item)
                else:
                    self._handle(conn, item)
            except Exception as e:  # noqa: BLE001 - one connection's failure, not the server's
                self._internal_error(conn, e)
                continue
            try:
                self._flush(conn)
            except Exception as e:  # noqa: BLE001
                self._internal_error(conn, e)

    def _internal_error(self, conn: Connection | None, e: Exception) -> None:
        """A bug or resource failure while serving ``conn``: log it, drop that connection."""
        self.internal_errors += 1
        where = f"on {conn.peer}, closing it" if conn is not None else "in the deadline check"
        self._log(f"bpg serve: internal error {where}: {type(e).__name__}: {e}\n"
                  f"{traceback.format_exc(limit=4)}")
        if conn is None or conn.fd == -1:
            return
        try:
            if not conn.closing:
                self._send_error(conn, 0, ErrorCode.INTERNAL, f"{type(e).__name__}: {e}")
            self._try_send(conn)
        except Exception:  # noqa: BLE001 - closing it is all that is left
            pass
        try:
            self._close(conn, abort=True)
        except Exception:  # noqa: BLE001
            self.conns.pop(conn.fd, None)

    def _on_eof(self, conn: Connection) -> None:
        err = conn.reader.eof()
        if err is not None:
            self._reject(conn, err)
        self._begin_close(conn)
        self._flush(conn)

    def _try_send(self, conn: Connection) -> bool:
        """Send what the socket takes now; False when the connection broke."""
        if conn.out and conn.fd != -1:
            try:
                n = conn.sock.send(conn.out)
                del conn.out[:n]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                conn.out.clear()
                return False
        return True

    def _flush(self, conn: Connection) -> None:
        if conn.fd == -1:
            return
        if not self._try_send(conn):
            self._close(conn)
            return
        if conn.closing and not conn.out:
            self._close(conn)
            return
        if len(conn.out) > OUT_LIMIT:
            if conn.blocked_since is None:
                conn.blocked_since = time.monotonic()
        elif conn.blocked_since is not None:
            conn.blocked_since = None
            if conn.reader.buffered or conn.read_eof:
                self._ready[conn.fd] = conn
        self._update_events(conn)

    def _update_events(self, conn: Connection) -> None:
        if conn.fd == -1:
            return
        want_read = (not conn.closing and not conn.read_eof and conn.blocked_since is None
                     and conn.reader.buffered < IN_LIMIT)
        events = (selectors.EVENT_READ if want_read else 0) | (
            selectors.EVENT_WRITE if conn.out else 0)
        if events == 0 and conn.closing:
            events = selectors.EVENT_WRITE
        if events != conn.events:
            if events == 0:
                self._sel.unregister(conn.sock)
            elif conn.events == 0:
                self._sel.register(conn.sock, events, "conn")
            else:
                self._sel.modify(conn.sock, events, "conn")
            conn.events = events

    def _begin_close(self, conn: Connection) -> None:
        if not conn.closing:
            conn.closing = True
            conn.close_deadline = time.monotonic() + self.frame_timeout
        self._ready.pop(conn.fd, None)
        self._detach(conn)

    def _detach(self, conn: Connection) -> None:
        s = conn.session
        if s is not None:
            s.conn = None
            s.detached_at = time.monotonic()
            conn.session = None

    def _close(self, conn: Connection, abort: bool = False) -> None:
        """Close now; ``abort`` resets the connection (RST), dropping what the kernel still
        holds for a client that does not read, instead of keeping it until TCP gives up."""
        fd = conn.fd
        if fd == -1:
            return
        if abort:
            try:
                conn.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER,
                                     struct.pack("ii", 1, 0))
            except OSError:
                pass
        self.conns.pop(fd, None)
        self._ready.pop(fd, None)
        if conn.events:
            try:
                self._sel.unregister(conn.sock)
            except (KeyError, ValueError):
                pass
        conn.events = 0
        conn.sock.close()
        self._detach(conn)

    # --- replies --------------------------------------------------------------------------

    def _number(self, conn: Connection) -> int:
        return conn.session.number if conn.session is not None else 0

    def _send_error(self, conn: Connection, seq: int, code: ErrorCode, reason: str,
                    msg_type: int = 0, version: int = wire.VERSION) -> None:
        conn.out += wire.pack_error(self._number(conn), seq, code, reason, msg_type, version)

    def _count_notice(self, code: NoticeCode) -> None:
        self.notice_codes[code.name] = self.notice_codes.get(code.name, 0) + 1

    def _notice(self, conn: Connection, code: NoticeCode, reason: str) -> None:
        """Tell the client why, unprompted, and close the connection after the frame."""
        self._count_notice(code)
        if not conn.closing:
            conn.out += wire.pack_notice(self._number(conn), code, reason)
        self._begin_close(conn)
        self._flush(conn)

    def _reject(self, conn: Connection, err: WireError) -> None:
        self.total_rejects += 1
        self.reject_codes[err.code.name] = self.reject_codes.get(err.code.name, 0) + 1
        conn.rejects += 1
        if conn.session is not None:
            conn.session.rejects += 1
        self._send_error(conn, err.seq, err.code, err.reason, err.msg_type, err.reply_version)
        if err.fatal:
            self._begin_close(conn)

    # --- requests -------------------------------------------------------------------------

    def _handle(self, conn: Connection, msg: wire.Message) -> None:
        if isinstance(msg, wire.PoseRequest):
            if self._need_session(conn, msg):
                self._handle_pose(conn, msg)
        elif isinstance(msg, wire.Hello):
            self._handle_hello(conn, msg)
        elif isinstance(msg, wire.Auth):
            self._handle_auth(conn, msg)
        elif isinstance(msg, wire.StatsRequest):
            if self._need_session(conn, msg):
                conn.out += wire.pack_stats_reply(self.stats(conn.session, msg.seq))
        elif isinstance(msg, wire.BodyRequest):
            if self._need_session(conn, msg):
                self._handle_body(conn, msg)
        else:
            msg_type = _REPLY_TYPES[type(msg)]
            self._reject(conn, WireError(ErrorCode.WRONG_DIRECTION,
                                         f"{MsgType(msg_type).name} is a server-to-client message",
                                         seq=msg.seq, msg_type=msg_type))

    def _need_session(self, conn: Connection, msg: Any) -> bool:
        if conn.state == READY and conn.session is not None:
            return True
        msg_type = {wire.PoseRequest: MsgType.POSE_REQUEST,
                    wire.StatsRequest: MsgType.STATS_REQUEST,
                    wire.BodyRequest: MsgType.BODY}[type(msg)]
        self._reject(conn, WireError(
            ErrorCode.NO_SESSION, "no session on this connection: send HELLO first"
            + (" and answer the CHALLENGE" if conn.state == AUTH else ""),
            seq=msg.seq, msg_type=msg_type))
        return False

    def _handle_hello(self, conn: Connection, msg: wire.Hello) -> None:
        ids = {"seq": msg.seq, "msg_type": MsgType.HELLO}
        if conn.state == READY:
            self._reject(conn, WireError(ErrorCode.SESSION_MISMATCH,
                                         "this connection already has a session", **ids))
            return
        if conn.state != HELLO:
            self._reject(conn, WireError(ErrorCode.OUT_OF_ORDER,
                                         "HELLO while a CHALLENGE is unanswered", **ids))
            return
        if msg.hello_flags & ~wire.HELLO_FLAGS_KNOWN:
            self._reject(conn, WireError(ErrorCode.INVALID_INPUT, wire._unknown_bits(
                "hello_flags", msg.hello_flags, wire.HELLO_FLAGS_KNOWN), **ids))
            return
        if (msg.token != NO_TOKEN and self._outboxes and self.table.get(msg.token) is None
                and self._hand_off(conn, msg)):
            return  # the worker holding the session answers (and challenges) it
        if self.secret is None:
            self._welcome(conn, msg, msg.seq)
            return
        conn.state, conn.hello = AUTH, msg
        conn.nonce = secrets.token_bytes(wire.NONCE_SIZE)
        conn.out += wire.pack_challenge(msg.seq, conn.nonce)

    def _handle_auth(self, conn: Connection, msg: wire.Auth) -> None:
        ids = {"seq": msg.seq, "msg_type": MsgType.AUTH}
        if conn.state != AUTH or conn.hello is None:
            self._reject(conn, WireError(ErrorCode.OUT_OF_ORDER,
                                         "AUTH without a CHALLENGE to answer", **ids))
            return
        assert self.secret is not None
        want = wire.auth_mac(self.secret, conn.nonce, conn.hello.token)
        if not hmac.compare_digest(want, bytes(msg.mac)):
            self._reject(conn, WireError(ErrorCode.AUTH_FAILED,
                                         "AUTH proof does not match the server's secret", **ids))
            return
        self._welcome(conn, conn.hello, msg.seq)

    def _welcome(self, conn: Connection, hello: wire.Hello, seq: int) -> None:
        now = time.monotonic()
        ids = {"seq": seq, "msg_type": MsgType.HELLO if self.secret is None else MsgType.AUTH}
        s = self.table.get(hello.token) if hello.token != NO_TOKEN else None
        resumed = s is not None
        if s is not None:
            old = s.conn
            if old is not None:  # the token's holder is back on a new connection
                self._notice(old, NoticeCode.SESSION_MOVED,
                             "the session was resumed on another connection")
            if hello.hello_flags & wire.HELLO_RESET:
                s.estimator.reset()
                s.last_ts = None
            s.last_frame = now  # the idle clock restarts at a resume
        else:
            if len(self.table) >= self.max_sessions:
                stale = self.table.oldest_detached()
                if stale is None:
                    self._reject(conn, WireError(
                        ErrorCode.SESSION_LIMIT, f"server holds its maximum of "
                        f"{self.max_sessions} live sessions; retry later", **ids))
                    return
                self.table.end(stale, "evicted for a new session")
            try:
                s = self.table.create(now)
            except Exception as e:  # noqa: BLE001 - reported to the client, server goes on
                self._reject(conn, WireError(ErrorCode.INTERNAL,
                                             f"cannot create an estimator: {e}", **ids))
                self._begin_close(conn)
                return
        s.conn, s.detached_at = conn, None
        conn.session, conn.state, conn.hello = s, READY, None
        flags = (wire.WELCOME_RESUMED if resumed else 0) | (
            wire.WELCOME_AUTHENTICATED if self.secret is not None else 0)
        conn.out += wire.pack_welcome(wire.Welcome(
            s.number, seq, s.token, flags, wire.CONVENTIONS.index(self.convention),
            self.idle_timeout, self.frame_timeout))

    def _handle_pose(self, conn: Connection, req: wire.PoseRequest) -> None:
        started_ns = time.perf_counter_ns()
        now = time.monotonic()
        s = conn.session
        assert s is not None
        ids = {"seq": req.seq, "msg_type": MsgType.POSE_REQUEST}
        try:
            wire.check_pose_request(req)
        except WireError as e:
            self._reject(conn, e)
            return
        if req.request_flags & wire.REQ_RESET:
            s.estimator.reset()
            s.last_ts = None
        if s.last_ts is not None and not req.timestamp >= s.last_ts + MIN_FRAME_INTERVAL:
            self._reject(conn, WireError(
                ErrorCode.BAD_TIMESTAMP, f"timestamp {req.timestamp!r} is not at least "
                f"{MIN_FRAME_INTERVAL:g} s after the previous frame's {s.last_ts!r}", **ids))
            return
        try:
            poses = req.poses.astype(np.float64)
            res = s.estimator.step(req.timestamp, poses[0], poses[1], poses[2], valid=req.valid)
            elapsed_us = (time.perf_counter_ns() - started_ns) / 1000.0
            reply = wire.pack_pose_reply(s.number, req.seq, res.timestamp, int(res.flags),
                                         res.local_quat, res.joints, res.root_trans,
                                         int(elapsed_us))
        except ValueError as e:
            bad_t = isinstance(e, TimestampError)
            code = ErrorCode.BAD_TIMESTAMP if bad_t else ErrorCode.INVALID_INPUT
            self._reject(conn, WireError(code, str(e), **ids))
            return
        except Exception as e:  # noqa: BLE001 - one session's failure must not stop the server
            s.estimator.reset()
            s.last_ts = None
            self._reject(conn, WireError(ErrorCode.INTERNAL,
                                         f"{type(e).__name__}: {e}; stream reset", **ids))
            return
        conn.out += reply
        s.last_ts = req.timestamp
        s.frames += 1
        s.last_frame = now
        s.latency.add(elapsed_us)
        self.total_frames += 1
        self.total_latency.add(elapsed_us)

    def _handle_body(self, conn: Connection, req: wire.BodyRequest) -> None:
        s = conn.session
        assert s is not None
        ids = {"seq": req.seq, "msg_type": MsgType.BODY}
        h, span = float(req.height_m), float(req.arm_span_m)
        if not (math.isfinite(h) and h > 0 and math.isfinite(span) and span >= 0):
            self._reject(conn, WireError(
                ErrorCode.INVALID_INPUT, f"height {h!r} m must be finite and > 0, arm span "
                f"{span!r} m finite and >= 0 (0 = not given)", **ids))
            return
        fit = getattr(s.estimator, "fit_body", None)
        if fit is None:
            self._reject(conn, WireError(ErrorCode.INVALID_INPUT,
                                         "this server's estimator cannot fit a body", **ids))
            return
        try:
            fit(h, span if span > 0 else None)
            offsets = np.asarray(s.estimator.rest_offsets, dtype=np.float64)  # type: ignore
        except ValueError as e:  # out-of-range sizes: InputError is a ValueError
            self._reject(conn, WireError(ErrorCode.INVALID_INPUT, str(e), **ids))
            return
        s.body = (h, span)
        conn.out += wire.pack_body_reply(s.number, req.seq, h, span,
                                         self._to_wire_vectors(offsets))

    def _to_wire_vectors(self, v: np.ndarray) -> np.ndarray:
        """bpg-axes vectors (offsets) in the wire's convention."""
        if self._conv is None:
            from ..conventions import get_convention

            self._conv = get_convention(self.convention)
        return self._conv.from_bpg(None, v)[1]

    # --- deadlines and metrics ------------------------------------------------------------

    def _check_deadlines(self, now: float) -> None:
        for conn in list(self.conns.values()):
            if conn.fd == -1:
                continue
            if conn.closing:
                if now > conn.close_deadline:  # its last frame could not be flushed
                    self._close(conn, abort=True)
                continue
            if conn.blocked_since is not None and now - conn.blocked_since > self.frame_timeout:
                self._count_notice(NoticeCode.STALLED)  # it does not read: no frame fits
                self._close(conn, abort=True)
                continue
            if conn.state != READY and now - conn.accepted > self.handshake_timeout:
                self._notice(conn, NoticeCode.HANDSHAKE_TIMEOUT,
                             f"no handshake within {self.handshake_timeout:g} s")
                continue
            if (conn.frame_started is not None and conn.fd not in self._ready
                    and conn.events & selectors.EVENT_READ
                    and now - conn.frame_started > self.frame_timeout):
                # waiting for the rest of a frame from the client (not for its turn)
                self._notice(conn, NoticeCode.FRAME_TIMEOUT, f"a frame took more than "
                             f"{self.frame_timeout:g} s to arrive")
                continue
            s = conn.session
            if s is not None and now - s.last_frame > self.idle_timeout:
                self._notice(conn, NoticeCode.IDLE_TIMEOUT,
                             f"no pose request for {self.idle_timeout:g} s")
                self.table.end(s, "idle timeout")
        for s in self.table:
            if s.conn is None and now - s.last_frame > self.idle_timeout:
                self.table.end(s, "idle timeout")

    def stats(self, s: Session | None, seq: int = 0) -> wire.StatsReply:
        """Server totals plus the caller's own session (nothing of any other session)."""
        return wire.StatsReply(
            session_id=s.number if s else 0, seq=seq,
            uptime_s=time.monotonic() - self.started,
            active_sessions=len(self.table), max_sessions=self.max_sessions,
            total_frames=self.total_frames, total_rejects=self.total_rejects,
            session_frames=s.frames if s else 0, session_rejects=s.rejects if s else 0,
            total_latency=self.total_latency.stats(),
            session_latency=s.latency.stats() if s else wire.LatencyStats(),
            connections=len(self.conns), convention=wire.CONVENTIONS.index(self.convention),
        )

    def report(self) -> str:
        """Human-readable metrics: totals, then each live and recently ended session."""
        total = self.total_latency.stats()
        extra = {k: v for k, v in (("notices", self.notice_codes),
                                   ("accept errors", self.accept_errors),
                                   ("internal errors", self.internal_errors),
                                   ("connections handed to other workers", self.handoffs_sent),
                                   ("from other workers", self.handoffs_received)) if v}
        lines = [
            f"bpg serve: uptime {time.monotonic() - self.started:.1f} s, "
            f"frames {self.total_frames}, rejects {self.total_rejects}"
            + (f" {self.reject_codes}" if self.reject_codes else ""),
            f"  processing latency us: p50 {total.p50:.0f}  p90 {total.p90:.0f}  "
            f"p99 {total.p99:.0f}  max {total.max:.0f}",
        ]
        if extra:
            lines.append("  " + ", ".join(f"{k} {v}" for k, v in extra.items()))
        rows = list(self.finished) + list(self.table)
        if rows:
            lines.append("  session     frames  rejects   p50us   p99us   maxus  ended")
        for s in rows:
            latency = s.latency.stats()
            lines.append(f"  {s.number:<10d} {s.frames:7d} {s.rejects:8d} {latency.p50:7.0f} "
                         f"{latency.p99:7.0f} {latency.max:7.0f}  {s.ended or 'live'}")
        return "\n".join(lines)

    def metrics(self) -> dict[str, Any]:
        """The totals as plain data (what a worker hands its parent at shutdown)."""
        return {"uptime_s": time.monotonic() - self.started, "frames": self.total_frames,
                "rejects": self.total_rejects, "reject_codes": dict(self.reject_codes),
                "notice_codes": dict(self.notice_codes), "accept_errors": self.accept_errors,
                "latency": self.total_latency.to_dict()}


def bind_listener(host: str, port: int, backlog: int = 128) -> socket.socket:
    """A listening TCP socket that no other process can share (no SO_REUSEPORT)."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    family, _, _, _, addr = infos[0]
    listener = socket.socket(family, socket.SOCK_STREAM)
    try:
        if sys.platform == "win32":  # there SO_REUSEADDR would let another process share it
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_EXCLUSIVEADDRUSE, 1)
        else:  # rebind at once after a restart (TIME_WAIT); does not allow a second listener
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(addr)
        listener.listen(backlog)
    except OSError:
        listener.close()
        raise
    return listener


def is_loopback(host: str) -> bool:
    """True when every address ``host`` resolves to is a loopback address."""
    import ipaddress

    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return False
    return all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)
