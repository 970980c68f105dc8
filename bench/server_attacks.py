"""Bounded attacks on `bpg serve` over loopback (issue 13, 8-12), for the tests and
server-abuse: threads until ``stop()`` or ``max_s``, only to 127.0.0.1, no secret, counting
what the server did (``result()``)."""

from __future__ import annotations

import contextlib
import os
import secrets
import socket
import threading
import time
from typing import Any

import numpy as np
from bpg.runtime.serve import wire

HOST = "127.0.0.1"  # the attacks never leave this machine


def _pose(i: int) -> np.ndarray:
    p = np.zeros((3, 7), np.float32)
    p[:, 3] = 1.0
    p[0, :3] = (0.0, 1.6, 0.0)
    p[1, :3] = (0.25, 1.0, 0.2)
    p[2, :3] = (-0.25, 1.0, 0.2)
    p[0, 0] = 0.001 * (i % 100)
    return p


def _connect(port: int, timeout: float = 2.0) -> socket.socket | None:
    try:
        return socket.create_connection((HOST, port), timeout=timeout)
    except OSError:
        return None


def _drain(sock: socket.socket, reader: wire.FrameReader, count, name=None) -> bool:
    """Read what is there (non-blocking) and ``count`` each message's ``name`` (default: the
    code of notices and errors, other messages not counted); False once closed."""
    try:
        while True:
            data = sock.recv(65536, socket.MSG_DONTWAIT)
            if not data:
                return False
            for label in filter(None, map(name or _code_name, reader.feed(data))):
                count(label)
    except (BlockingIOError, InterruptedError):
        return True
    except OSError:
        return False


def _code_name(m: wire.Message) -> str | None:
    """The code's name of a NOTICE or ERROR from the server; None for other messages."""
    if not isinstance(m, (wire.Notice, wire.ErrorReply)):
        return None
    try:
        return (wire.NoticeCode if isinstance(m, wire.Notice) else wire.ErrorCode)(m.code).name
    except ValueError:
        return f"code {m.code}"


def _hello(sock: socket.socket, token: bytes = bytes(16)) -> wire.Message | None:
    """Send HELLO, return the server's answer (WELCOME, CHALLENGE or an error) or None."""
    try:
        sock.sendall(wire.pack_hello(1, token))
        reader = wire.FrameReader()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            data = sock.recv(4096)
            if not data:
                return None
            for m in reader.feed(data):
                return m
    except OSError:
        return None
    return None


class Attack:
    """Threads that run ``_loop(k)`` until stopped or ``max_s`` passed."""

    name = "attack"
    threads_n = 1

    def __init__(self, port: int, *, connections: int = 1, max_s: float = 60.0) -> None:
        self.port = port
        self.connections = max(1, int(connections))
        self.deadline = time.monotonic() + max_s
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def count(self, key: str, n: int = 1) -> None:
        with self.lock:
            self.counts[key] = self.counts.get(key, 0) + n

    @property
    def running(self) -> bool:
        return not self._stop.is_set() and time.monotonic() < self.deadline

    def start(self) -> Attack:
        for k in range(self.threads_n):
            th = threading.Thread(target=self._safe_loop, args=(k,), daemon=True,
                                  name=f"{self.name}-{k}")
            th.start()
            self._threads.append(th)
        return self

    def _safe_loop(self, k: int) -> None:
        try:
            self._loop(k)
        except Exception as e:  # noqa: BLE001 - an attack never takes the harness down
            self.count(f"attack error {type(e).__name__}")

    def _loop(self, k: int) -> None:
        raise NotImplementedError

    def greet(self, s: socket.socket, token: bytes = bytes(16),
              welcome: str | None = "got a session") -> wire.Message | None:
        """HELLO with ``token``; counts the server's answer (a WELCOME as ``welcome``)."""
        w = _hello(s, token)
        if isinstance(w, wire.Welcome):
            if welcome:
                self.count(welcome)
        elif isinstance(w, wire.Challenge):
            self.count("challenged (no secret)")
        elif isinstance(w, wire.ErrorReply):
            self.count(_code_name(w))
        return w

    def _each_connection(self, visit) -> None:
        """Connect again and again until stopped: ``visit(sock)``, then close it."""
        while self.running:
            s = _connect(self.port)
            if s is None:
                time.sleep(0.05)
                continue
            try:
                visit(s)
            finally:
                s.close()

    def stop(self) -> dict[str, Any]:
        self._stop.set()
        for th in self._threads:
            th.join(10)
        return self.result()

    def result(self) -> dict[str, Any]:
        with self.lock:
            return {"attack": self.name, "connections": self.connections,
                    "counts": dict(sorted(self.counts.items()))}


class _PerConnection(Attack):
    """One thread looping over ``connections`` sockets, reconnecting those closed."""

    def _loop(self, k: int) -> None:
        socks: list[tuple[socket.socket, wire.FrameReader, dict]] = []
        try:
            while self.running:
                while len(socks) < self.connections and self.running:
                    s = _connect(self.port)
                    if s is None:
                        self.count("connect failed")
                        time.sleep(0.05)
                        break
                    self.count("connected")
                    st: dict = {"i": 0, "t": time.monotonic()}
                    if not self._opened(s, st):
                        s.close()
                        continue
                    socks.append((s, wire.FrameReader(), st))
                alive = []
                for s, r, st in socks:
                    if self._tick(s, st) and (
                            _drain(s, r, self.count) if self._reads else _alive(s)):
                        alive.append((s, r, st))
                    else:
                        self.count("closed by server")
                        s.close()
                socks = alive
                time.sleep(self._period)
        finally:
            for s, _, _ in socks:
                s.close()

    _reads = True
    _period = 0.01

    def _opened(self, s: socket.socket, st: dict) -> bool:
        return True

    def _tick(self, s: socket.socket, st: dict) -> bool:
        return True


def _alive(s: socket.socket) -> bool:
    """Without reading replies: is the socket still open on the server's side?"""
    if hasattr(socket, "TCP_INFO"):  # Linux: the TCP state, 1 = ESTABLISHED
        try:
            return s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 1)[0] == 1
        except OSError:
            return False
    try:
        data = s.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        return bool(data)
    except (BlockingIOError, InterruptedError):
        return True
    except OSError:
        return False


class NonReader(_PerConnection):
    """Handshake, then pose requests that are never read (the server must close them)."""

    name = "8 non-readers"
    _reads = False
    _period = 0.005

    def _opened(self, s: socket.socket, st: dict) -> bool:
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.greet(s)
        s.settimeout(0.0)
        return True

    def _tick(self, s: socket.socket, st: dict) -> bool:
        frames = b"".join(wire.pack_pose_request(0, st["i"] + j, 1.0 + (st["i"] + j) / 90.0,
                                                 _pose(st["i"] + j)) for j in range(8))
        st["i"] += 8
        try:
            s.send(frames)
            self.count("requests sent", 8)
        except (BlockingIOError, InterruptedError):
            self.count("send blocked")
        except OSError:
            return False
        return True


class _Paced(_PerConnection):
    """One small piece (:meth:`_piece`) every ``interval`` seconds on each connection."""

    interval = 1.0
    sent_label = ""  # counted per piece sent, if set

    def _start(self, s: socket.socket, st: dict) -> bool:
        return True

    def _opened(self, s: socket.socket, st: dict) -> bool:
        if not self._start(s, st):
            return False
        st["next"] = time.monotonic()
        s.settimeout(0.0)
        return True

    def _piece(self, st: dict) -> bytes:
        raise NotImplementedError

    def _tick(self, s: socket.socket, st: dict) -> bool:
        now = time.monotonic()
        if now >= st["next"]:
            st["next"] = now + self.interval
            try:
                s.send(self._piece(st))
                if self.sent_label:
                    self.count(self.sent_label)
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                return False
        return True


class Trickler(_Paced):
    """One byte of a frame every ``interval`` seconds, never finishing a frame."""

    name = "8 byte tricklers"
    sent_label = "bytes trickled"

    def __init__(self, port: int, *, interval: float = 0.5, handshake: bool = True, **kw):
        super().__init__(port, **kw)
        self.interval = interval
        self.handshake = handshake
        self._period = min(0.05, interval / 4)

    def _start(self, s: socket.socket, st: dict) -> bool:
        if self.handshake:
            self.greet(s)
        st["frame"] = wire.pack_pose_request(0, 1, 1.0, _pose(0))
        return True

    def _piece(self, st: dict) -> bytes:
        b = st["frame"][st["i"] % len(st["frame"])]
        st["i"] += 1
        return bytes([b])


class SlotHolder(_PerConnection):
    """Connect and stay silent: no HELLO, no byte."""

    name = "8 silent slot holders"
    _period = 0.02


class SessionFiller(_Paced):
    """Take a session per connection and keep it alive with 1.9 pose requests per second."""

    name = "8 session fillers"
    _period = 0.02

    def __init__(self, port: int, *, rate: float = 1.9, **kw):
        super().__init__(port, **kw)
        self.interval = 1.0 / rate

    def _start(self, s: socket.socket, st: dict) -> bool:
        return not isinstance(self.greet(s), wire.ErrorReply)

    def _piece(self, st: dict) -> bytes:
        st["i"] += 1
        return wire.pack_pose_request(0, st["i"], 1.0 + st["i"], _pose(st["i"]))


class Flooder(Attack):
    """Pipeline as many STATS and pose requests as the server takes, reading the replies
    (so it is a heavy but legal client), on each of ``connections`` sessions."""

    name = "9 request flood"

    @property
    def threads_n(self) -> int:  # type: ignore[override]
        return self.connections

    def _loop(self, k: int) -> None:
        self._each_connection(self._session)

    def _session(self, s: socket.socket) -> None:
        if isinstance(_hello(s), wire.Welcome):
            self._flood(s)
        else:
            self.count("no session")
            time.sleep(0.2)

    def _flood(self, s: socket.socket) -> None:
        s.settimeout(0.0)
        reader = wire.FrameReader()
        i, pending = 0, b""
        burst = b"".join(wire.pack_stats_request(0, j) for j in range(64))
        while self.running:
            if not pending:
                poses = b"".join(wire.pack_pose_request(0, i + j, 1.0 + (i + j) / 1000.0,
                                                        _pose(i + j)) for j in range(16))
                i += 16
                pending = burst + poses
            try:
                n = s.send(pending)
                pending = pending[n:]
                self.count("bytes sent", n)
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                return
            if not _drain(s, reader, self.count, lambda m: _code_name(m) or type(m).__name__):
                self.count("closed by server")
                return
            time.sleep(0.0005)


class Takeover(Attack):
    """Try to reach other sessions: guessed tokens, v1 frames naming 32-bit ids, STATS."""

    name = "10 session takeover"

    def __init__(self, port: int, *, victim_numbers: tuple[int, ...] = (), **kw):
        super().__init__(port, **kw)
        self.victim_numbers = victim_numbers

    def _loop(self, k: int) -> None:
        self._tries = 0
        self._each_connection(self._try)

    def _try(self, s: socket.socket) -> None:
        self._tries += 1
        i = self._tries
        try:
            if i % 3 == 0:  # an old v1 resume naming a small session id
                sid = self.victim_numbers[i % len(self.victim_numbers)] if \
                    self.victim_numbers else i
                s.sendall(wire.HEADER.pack(wire.MAGIC, 1, 1, 124, sid, 1, 0) + bytes(100))
                data = s.recv(4096)
                ok = len(data) >= 28 and data[4:6] == b"\x01\x00"
                self.count("v1 frame refused" if ok and data[24] == 2 else "v1 other")
                return
            w = self.greet(s, secrets.token_bytes(wire.TOKEN_SIZE), welcome=None)
            if isinstance(w, wire.Welcome):
                self.count("resumed another session" if w.resumed else "new session")
                if not w.resumed:  # its STATS must show its own (empty) session only
                    s.sendall(wire.pack_stats_request(0, 2))
                    r = wire.FrameReader()
                    st = None
                    while st is None:
                        data = s.recv(4096)
                        if not data:
                            break
                        st = next(iter(r.feed(data)), None)
                    if isinstance(st, wire.StatsReply):
                        self.count("stats leaked other session" if st.session_frames
                                   else "stats own session only")
        except OSError:
            self.count("connection error")
        time.sleep(0.002)


class DescriptorHog(Attack):
    """Open up to ``connections`` sockets and hold them until stopped."""

    name = "11 descriptor exhaustion"

    def _loop(self, k: int) -> None:
        held: list[socket.socket] = []
        try:
            while self.running and len(held) < self.connections:
                s = _connect(self.port, timeout=0.5)
                if s is None:
                    self.count("connect failed")
                    time.sleep(0.01)
                    continue
                held.append(s)
            self.count("held", len(held))
            while self.running:
                time.sleep(0.05)
        finally:
            for s in held:
                s.close()


class PortThief(Attack):
    """Try to bind and listen on the server's port, as a same-user process could."""

    name = "12 port thief"

    def _loop(self, k: int) -> None:
        while self.running:
            for opt in ("SO_REUSEPORT", "SO_REUSEADDR"):
                s = socket.socket()
                try:
                    if hasattr(socket, opt):
                        s.setsockopt(socket.SOL_SOCKET, getattr(socket, opt), 1)
                    s.bind((HOST, self.port))
                    s.listen(8)
                    s.settimeout(0.2)
                    self.count(f"bound with {opt}")
                    with contextlib.suppress(OSError):
                        c, _ = s.accept()
                        self.count("stole a connection")
                        c.close()
                except OSError:
                    self.count(f"bind refused ({opt})")
                finally:
                    s.close()
            time.sleep(0.1)


ATTACKS = {"non_reader": NonReader, "trickler": Trickler, "slot_holder": SlotHolder,
           "session_filler": SessionFiller, "flood": Flooder, "takeover": Takeover,
           "descriptors": DescriptorHog, "port_thief": PortThief}


def fd_limit_preexec(n: int):
    """A preexec_fn that caps the child's descriptors at ``n`` (to provoke EMFILE)."""

    def cap() -> None:
        import resource

        resource.setrlimit(resource.RLIMIT_NOFILE, (n, n))
        os.setpgrp()

    return cap


def main(argv: list[str] | None = None) -> int:
    """Run one attack in this process until stdin closes (its threads stop themselves at
    --max-s), then print its counts as JSON: server-abuse runs each attack in its own process,
    so that it does not share the good client's interpreter lock."""
    import argparse
    import json
    import sys

    ap = argparse.ArgumentParser(prog="python -m bpg.bench.server_attacks")
    ap.add_argument("attack", choices=sorted(ATTACKS))
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--max-s", type=float, default=60.0)
    ap.add_argument("--kw", default="{}", help="JSON keyword arguments of the attack class")
    args = ap.parse_args(argv)
    a = ATTACKS[args.attack](args.port, max_s=min(args.max_s, 600.0), **json.loads(args.kw))
    a.start()
    print("started", flush=True)
    sys.stdin.read()
    print(json.dumps(a.stop()), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
