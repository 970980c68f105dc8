"""``bpg bench server-abuse``: a 90 Hz client while each attack of issue 13 (8-12; also run by
tests/test_server_abuse.py) hits `bpg serve` from its own process; docs/benchmarks.md."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from bpg.runtime.serve import wire
from bpg.runtime.serve.client import PoseClient, ServerError

from . import env
from .fixtures import synthetic_recording
from .model_under_test import resolve_model
from .report import add_options, comma_list, header, out_path, table, write_run
from .serving import HOST, LockstepClients, launch_server, stop_server

# --------------------------------------------------------------------------- the attacks


def _pose(i: int) -> np.ndarray:
    """Valid device poses (head, left, right; identity rotations), the head moving with ``i``."""
    p = np.zeros((3, 7), np.float32)
    p[:, :3] = ((0.001 * (i % 100), 1.6, 0.0), (0.25, 1.0, 0.2), (-0.25, 1.0, 0.2))
    p[:, 3] = 1.0
    return p


def _requests(first: int, count: int, rate: float) -> bytes:
    """``count`` pipelined pose requests from sequence number ``first``, ``rate`` Hz apart."""
    return b"".join(wire.pack_pose_request(0, i, 1.0 + i / rate, _pose(i))
                    for i in range(first, first + count))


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


def _ask(sock: socket.socket, request: bytes) -> wire.Message | None:
    """Send ``request`` and return the server's first message (None: closed, or not in 2 s);
    socket errors are raised."""
    sock.sendall(request)
    reader = wire.FrameReader()
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        data = sock.recv(4096)
        if not data:
            return None
        for m in reader.feed(data):
            return m
    return None


class Attack:
    """Threads that run ``_loop(k)`` until stopped or ``max_s`` passed, only to 127.0.0.1 and
    without the secret, counting what the server did."""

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
            th = threading.Thread(target=self._safe_loop, args=(k,), daemon=True)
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
        """HELLO with ``token``: the server's answer (None: closed, not in 2 s, a socket
        error), counted (a WELCOME as ``welcome``)."""
        try:
            w = _ask(s, wire.pack_hello(1, token))
        except OSError:
            w = None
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

    def stop(self) -> dict[str, int]:
        """Stop the threads: what the attack counted, by name."""
        self._stop.set()
        for th in self._threads:
            th.join(10)
        with self.lock:
            return dict(sorted(self.counts.items()))


class _PerConnection(Attack):
    """One thread keeping ``connections`` sockets open, reconnecting those the server closed:
    each is set up by ``_opened`` (False: drop it), made non-blocking and sent ``_piece(st)``
    every ``interval`` seconds; what the server sends is read and counted, or with ``reads``
    False only the socket's TCP state is watched."""

    reads = True
    period = 0.01  # seconds between two passes over the sockets
    interval: float | None = None  # seconds between two pieces (None: nothing sent)
    sent_label = ""  # counted per piece sent, if set
    piece_count = 1  # what one piece adds to the sent_label count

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
                    st: dict = {"i": 0, "next": time.monotonic()}
                    if not self._opened(s, st):
                        s.close()
                        continue
                    s.settimeout(0.0)
                    socks.append((s, wire.FrameReader(), st))
                alive = []
                for s, r, st in socks:
                    if self._tick(s, st) and (
                            _drain(s, r, self.count) if self.reads else _alive(s)):
                        alive.append((s, r, st))
                    else:
                        self.count("closed by server")
                        s.close()
                socks = alive
                time.sleep(self.period)
        finally:
            for s, _, _ in socks:
                s.close()

    def _opened(self, s: socket.socket, st: dict) -> bool:
        return True

    def _piece(self, st: dict) -> bytes:
        raise NotImplementedError

    def _tick(self, s: socket.socket, st: dict) -> bool:
        """Send the next piece if it is due; False once the socket failed."""
        now = time.monotonic()
        if self.interval is None or now < st["next"]:
            return True
        st["next"] = now + self.interval
        try:
            s.send(self._piece(st))
            if self.sent_label:
                self.count(self.sent_label, self.piece_count)
        except (BlockingIOError, InterruptedError):
            self.count("send blocked")
        except OSError:
            return False
        return True


def _alive(s: socket.socket) -> bool:
    """Without reading replies: is the socket still open on the server's side (its TCP state
    is 1, ESTABLISHED; the bench runs on Linux)?"""
    try:
        return s.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 1)[0] == 1
    except OSError:
        return False


class NonReader(_PerConnection):
    """Attack 8: handshake, then pose requests that are never read (the server must close
    them)."""

    reads = False
    period = 0.005
    interval = 0.0  # every pass
    sent_label = "requests sent"
    piece_count = 8

    def _opened(self, s: socket.socket, st: dict) -> bool:
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.greet(s)
        return True

    def _piece(self, st: dict) -> bytes:
        st["i"] += 8
        return _requests(st["i"] - 8, 8, 90.0)


class Trickler(_PerConnection):
    """Attack 8: one byte of a frame every ``interval`` seconds, never finishing a frame."""

    sent_label = "bytes trickled"
    frame = wire.pack_pose_request(0, 1, 1.0, _pose(0))

    def __init__(self, port: int, *, interval: float = 0.5, handshake: bool = True, **kw):
        super().__init__(port, **kw)
        self.interval = interval
        self.handshake = handshake
        self.period = min(0.05, interval / 4)

    def _opened(self, s: socket.socket, st: dict) -> bool:
        if self.handshake:
            self.greet(s)
        return True

    def _piece(self, st: dict) -> bytes:
        b = self.frame[st["i"] % len(self.frame)]
        st["i"] += 1
        return bytes([b])


class SlotHolder(_PerConnection):
    """Attack 8: connect and stay silent: no HELLO, no byte."""

    period = 0.02


class SessionFiller(_PerConnection):
    """Attack 8: take a session per connection and keep it alive with 1.9 pose requests per
    second."""

    period = 0.02
    interval = 1.0 / 1.9

    def _opened(self, s: socket.socket, st: dict) -> bool:
        return not isinstance(self.greet(s), wire.ErrorReply)

    def _piece(self, st: dict) -> bytes:
        st["i"] += 1
        return _requests(st["i"], 1, 1.0)


class Flooder(Attack):
    """Attack 9: pipeline as many STATS and pose requests as the server takes, reading the
    replies (so it is a heavy but legal client), on each of ``connections`` sessions."""

    @property
    def threads_n(self) -> int:  # type: ignore[override]
        return self.connections

    def _loop(self, k: int) -> None:
        self._each_connection(self._flood)

    def _flood(self, s: socket.socket) -> None:
        if not isinstance(self.greet(s, welcome=None), wire.Welcome):
            self.count("no session")
            time.sleep(0.2)
            return
        s.settimeout(0.0)
        reader = wire.FrameReader()
        i, pending = 0, b""
        burst = b"".join(wire.pack_stats_request(0, j) for j in range(64))
        while self.running:
            if not pending:
                pending = burst + _requests(i, 16, 1000.0)
                i += 16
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
    """Attack 10: try to reach other sessions: guessed tokens, v1 frames naming 32-bit ids,
    STATS."""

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
                numbers = self.victim_numbers or (i,)
                sid = numbers[i % len(numbers)]
                s.sendall(wire.HEADER.pack(wire.MAGIC, 1, 1, 124, sid, 1, 0) + bytes(100))
                data = s.recv(4096)
                ok = len(data) >= 28 and data[4:6] == b"\x01\x00"
                self.count("v1 frame refused" if ok and data[24] == 2 else "v1 other")
                return
            w = self.greet(s, secrets.token_bytes(wire.TOKEN_SIZE), welcome=None)
            if isinstance(w, wire.Welcome):
                self.count("resumed another session" if w.resumed else "new session")
                if not w.resumed:  # its STATS must show its own (empty) session only
                    st = _ask(s, wire.pack_stats_request(0, 2))
                    if isinstance(st, wire.StatsReply):
                        self.count("stats leaked other session" if st.session_frames
                                   else "stats own session only")
        except OSError:
            self.count("connection error")
        time.sleep(0.002)


class DescriptorHog(Attack):
    """Attack 11: open up to ``connections`` sockets and hold them until stopped."""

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
    """Attack 12: try to bind and listen on the server's port, as a same-user process could."""

    def _loop(self, k: int) -> None:
        while self.running:
            for opt in ("SO_REUSEPORT", "SO_REUSEADDR"):
                s = socket.socket()
                try:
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


# --------------------------------------------------------------------------- the benchmark


GOAL_HZ = 85.0
RATE = 90.0
SECRET = b"bench-server-abuse-shared-secret"


class Scenario(NamedTuple):
    """One row of the benchmark: the attack class of :data:`ATTACKS` (None: the baseline), its
    keyword arguments, whether the server runs with ``--secret-file``, its descriptor cap."""

    attack: str | None
    kw: dict
    description: str
    secret: bool = False
    fd_limit: int | None = None


SCENARIOS = {
    "baseline": Scenario(None, {}, "no attack"),
    "non_reader": Scenario("non_reader", {"connections": 18}, "8: 18 connections pipelining "
                           "pose requests, never reading a reply (reconnecting when closed)"),
    "trickler": Scenario("trickler", {"connections": 18, "interval": 4.0, "handshake": False},
                         "8: 18 connections sending one byte of a frame every 4 s, no handshake "
                         "(reconnecting when closed)"),
    "slot_holder": Scenario("slot_holder", {"connections": 40}, "8: 40 silent connections (no "
                            "handshake), refilled as they are closed"),
    "session_filler": Scenario("session_filler", {"connections": 8}, "8: 8 connections taking "
                               "sessions and keeping them at 1.9 frames/s, no --secret"),
    "session_filler_secret": Scenario("session_filler", {"connections": 8}, "8: the same "
                                      "against `--secret-file` (the attacker lacks it)", True),
    "flood": Scenario("flood", {"connections": 2}, "9: 2 connections pipelining STATS and pose "
                      "requests as fast as answered"),
    "takeover": Scenario("takeover", {}, "10: guessed 128-bit tokens, v1 frames naming 32-bit "
                         "ids, STATS"),
    "descriptors": Scenario("descriptors", {"connections": 200}, "11: 200 held connections "
                            "against a server capped at 24 descriptors (RLIMIT_NOFILE; it uses "
                            "12 idle), so accept() fails with EMFILE", fd_limit=24),
    "port_thief": Scenario("port_thief", {}, "12: bind/listen on the server's port with "
                           "SO_REUSEPORT or SO_REUSEADDR"),
}


SERVER_OPTIONS = ["--max-sessions", "8", "--idle-timeout", "10"]


@contextlib.contextmanager
def _attack_process(name: str | None, port: int, kw: dict, max_s: float) -> Iterator[dict]:
    """Attack ``name`` of :data:`ATTACKS` in its own process (its own interpreter lock:
    :func:`attack_child`) for the with block; the dict yielded gets its counts when it has
    stopped (none for no attack)."""
    counts: dict[str, Any] = {}
    if name is None:
        yield counts
        return
    code = ("import sys; from bpg.bench.server_abuse import attack_child; "
            f"sys.exit(attack_child({name!r}, {port}, {kw!r}, {max_s!r}))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.readline()  # "started"
    try:
        yield counts
    finally:
        try:
            out, err = proc.communicate(input="", timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        try:
            counts.update(json.loads(out.strip().splitlines()[-1]))
        except (ValueError, IndexError):
            counts.update({"attack process failed": 1, "stderr": err[-300:]})


def _newcomer(port: int, secret: bytes | None) -> str:
    try:
        with PoseClient(HOST, port, secret=secret, timeout=5.0) as c:
            c.estimate(1.0, synthetic_recording(1, RATE, 0.0)[1][0])
        return "served"
    except ServerError as e:
        return f"refused: {e}"
    except (OSError, ConnectionError) as e:
        return f"failed: {e}"


def run_scenario(name: str, model: Path, workers: int, duration: float, ref_est,
                 tmp: Path) -> dict[str, Any]:
    """One row of the table: the good client's stream while scenario ``name`` runs."""
    scenario = SCENARIOS[name]
    secret = SECRET if scenario.secret else None
    options = [*SERVER_OPTIONS, "--workers", str(workers)]
    if secret:
        (tmp / "secret").write_bytes(SECRET)
        options += ["--secret-file", str(tmp / "secret")]
    cap = fd_limit_preexec(scenario.fd_limit) if scenario.fd_limit else None
    recording = synthetic_recording(int(round(duration * RATE)), RATE, phase=0.3)
    out: dict[str, Any] = {"scenario": name, "workers": workers,
                           "attack": scenario.description}
    with LockstepClients(model, options, [recording], RATE, secret, cap) as run:
        time.sleep(0.5)  # the good client streams 0.3 s first, then the attack joins
        with _attack_process(scenario.attack, run.port, scenario.kw, duration + 30.0) as saw:
            time.sleep(min(duration / 2, 3.0))
            out["newcomer_during_attack"] = _newcomer(run.port, secret)
            run.join(duration + 60)
        out["attack_saw"] = saw
        out["server_running_after"] = run.proc.poll() is None
        out["newcomer_after_attack"] = _newcomer(run.port, secret)
    good = run.streams[0]
    n, got = len(good.t), len(good.replies)
    out.update({
        "frames": n, "replies": got, "dropped": n - got, "wrong": good.wrong(ref_est),
        "errors": good.errors[:10],
        "achieved_hz": round(got / good.wall, 2) if good.wall > 0 else 0.0,
        "rtt_us": run.rtt_summary((50, 99)),
        "server_exit_code": run.proc.returncode,
        "server_counters": [ln.strip() for ln in run.stdout.splitlines()
                            if "notices" in ln or "accept errors" in ln
                            or ("rejects" in ln and "uptime" in ln)],
        "server_report_tail": run.stdout.strip().splitlines()[-12:],
        "server_stderr_tail": [ln for ln in run.stderr.strip().splitlines() if ln][-4:],
    })
    out["goal_met"] = bool(out["achieved_hz"] >= GOAL_HZ and out["wrong"] == 0
                           and out["dropped"] == 0 and out["server_running_after"]
                           and out["server_exit_code"] == 0)
    return out


_SEPARATE = """
import sys
from bpg.bench.env import rss_bytes
from bpg.runtime.estimator import PoseEstimator
keep = [PoseEstimator(sys.argv[1])]
r1 = rss_bytes()
keep += [PoseEstimator(sys.argv[1]) for _ in range(8)]
print((rss_bytes() - r1) / 8 / 1024)
"""


def measure_memory(model: Path, sessions: int = 8) -> dict[str, Any]:
    """RSS growth per session of a running server (shared model), and per separately
    loaded PoseEstimator (each with its own onnxruntime session), in KiB."""
    proc, port = launch_server(model, *SERVER_OPTIONS, "--workers", "1")
    try:
        time.sleep(0.5)
        before = env.rss_bytes(proc.pid) // 1024
        t, poses = synthetic_recording(60, RATE, 0.0)
        clients = [PoseClient(HOST, port) for _ in range(sessions)]
        for c in clients:
            for i in range(len(t)):
                c.estimate(float(t[i]), poses[i])
        after = env.rss_bytes(proc.pid) // 1024
        for c in clients:
            c.close()
    finally:
        stop_server(proc)
    r = subprocess.run([sys.executable, "-c", _SEPARATE, str(model)], capture_output=True,
                       text=True, timeout=300)
    separate = float(r.stdout.strip()) if r.returncode == 0 and r.stdout.strip() else None
    return {"sessions": sessions, "server_rss_kib_before": before,
            "server_rss_kib_after": after,
            "per_session_kib_shared_model": round((after - before) / sessions, 1),
            "per_estimator_kib_own_model": separate}


def _short(outcome: str) -> str:
    """'served', or 'refused (CODE)' / 'failed' for the table."""
    m = re.search(r"server (?:error|notice) (\w+)", outcome)
    return outcome.split(":")[0] + (f" ({m.group(1)})" if m else "")


def _rtt_ms(rt: dict[str, float | None]) -> str:
    if rt["p50"] is None:
        return "-"
    return f"{rt['p50'] / 1000:.1f} / {rt['p99'] / 1000:.1f} / {rt['max'] / 1000:.1f}"


def _per_scenario(scenarios: list[dict[str, Any]], key: str, fmt: Callable) -> list[str]:
    """A bullet "N worker(s), `scenario`: ``fmt(its key)``" for each scenario with ``key``."""
    return [f"- {s['workers']} worker(s), `{s['scenario']}`: {fmt(s[key])}"
            for s in scenarios if s.get(key)]


def markdown(r: dict[str, Any]) -> str:
    """server_abuse.md: the newest run."""
    lines = [
        "# `bpg serve` under attack (issue 13, attacks 8-12)", "",
        *header(r, f"Run {r['date']}"),
        f"- model: `{r['model']}` ({r['model_source']}, sha256 {r['model_sha256'][:16]}...)",
        f"- good client: one session, lock-step, {RATE:g} Hz for {r['duration_s']:g} s per "
        f"scenario, every reply checked against `estimate_sequence`; `bpg serve "
        f"{' '.join(SERVER_OPTIONS)}` (frame timeout 2 s, handshake timeout 5 s)",
        f"- goal: >= {GOAL_HZ:g} Hz, 0 wrong, 0 dropped, server running and exit code 0", "",
    ]
    if r.get("note"):
        lines += [r["note"], ""]
    lines += table(["workers", "scenario", "good Hz", "dropped", "wrong",
                    "rtt p50 / p99 / max ms", "newcomer during / after", "server ok", "goal"],
                   [[s["workers"], s["scenario"], f"{s['achieved_hz']:.1f}", s["dropped"],
                     s["wrong"], _rtt_ms(s["rtt_us"]),
                     " / ".join(_short(s.get(k, "?"))
                                for k in ("newcomer_during_attack", "newcomer_after_attack")),
                     "yes" if s["server_running_after"] and s["server_exit_code"] == 0 else "NO",
                     "met" if s["goal_met"] else "**missed**"] for s in r["scenarios"]])
    lines += ["", "Scenarios:", ""]
    lines += [f"- `{k}`: {v.description}" for k, v in SCENARIOS.items()]
    attacked = [s for s in r["scenarios"] if s["scenario"] != "baseline"]
    lines += ["", "What each attack saw (counts from the attacking side):", ""]
    lines += _per_scenario(r["scenarios"], "attack_saw",
                           lambda saw: ", ".join(f"{k} {v}" for k, v in saw.items()))
    lines += ["", "What the server counted (from its shutdown report; per worker, then total):", ""]
    lines += _per_scenario(attacked, "server_counters", "; ".join)
    errors = _per_scenario(r["scenarios"], "errors", lambda errs: errs[:3])
    if errors:
        lines += ["", "Good-client errors:", "", *errors]
    mem = r.get("memory")
    if mem and "per_session_kib_shared_model" in mem:
        lines += ["", "Memory per session (RSS growth, KiB): "
                  f"{mem['per_session_kib_shared_model']} per session of a running server "
                  f"({mem['sessions']} sessions, 60 frames each, one shared model), against "
                  f"{mem['per_estimator_kib_own_model']} per separately loaded "
                  "`PoseEstimator` (its own onnxruntime session: what every preloaded "
                  "session cost before)."]
    lines.append("")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=8.0,
                        help="seconds of good-client streaming per scenario (default 8)")
    parser.add_argument("--workers", default="1,2", type=comma_list(int),
                        help="worker counts (default 1,2)")
    parser.add_argument("--attacks", default="all",
                        help=f"comma list of scenarios (default all: {', '.join(SCENARIOS)})")
    parser.add_argument("--no-memory", action="store_true", help="skip the memory measurement")
    add_options(parser, "model", "note", model={"type": Path})


def run(args: argparse.Namespace) -> int:
    from bpg.runtime.estimator import PoseEstimator

    names = list(SCENARIOS) if args.attacks == "all" else args.attacks.split(",")
    bad = [n for n in names if n not in SCENARIOS]
    if bad or not 0.5 <= args.duration <= 300:
        print(f"bpg bench server-abuse: unknown scenarios {bad} or --duration outside "
              "[0.5, 300]", file=sys.stderr)
        return 2
    model, info = resolve_model(args.model)
    result: dict[str, Any] = {**env.describe_run(args.command_line), "duration_s": args.duration,
                              "note": args.note, **info, "scenarios": []}
    ref_est = PoseEstimator(model)
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            for name in names:
                print(f"bpg bench server-abuse: {w} worker(s), {name} ...", flush=True)
                result["scenarios"].append(run_scenario(name, model, w, args.duration, ref_est,
                                                        Path(tmp)))
    if not args.no_memory:
        result["memory"] = measure_memory(model)
    result["all_goals_met"] = all(s["goal_met"] for s in result["scenarios"])
    md, _ = write_run(out_path(args.out), "server_abuse", result, lambda d: markdown(d["runs"][-1]))
    print(md.read_text())
    return 0 if result["all_goals_met"] else 1


def attack_child(name: str, port: int, kw: dict, max_s: float) -> int:
    """The attack process: ``name`` runs until stdin closes (or ``max_s``, at most 600 s), then
    its counts as JSON; a process of its own, so it does not share the good client's
    interpreter lock."""
    a = ATTACKS[name](port, max_s=min(max_s, 600.0), **kw)
    a.start()
    print("started", flush=True)
    sys.stdin.read()
    print(json.dumps(a.stop()), flush=True)
    return 0
