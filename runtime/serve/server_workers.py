"""`bpg serve --workers N`: N worker processes accepting on one listening socket.

The parent binds and listens once, then starts N workers (``python -m bpg.runtime.tools.cli serve
... --listen-fd FD``) that inherit that one socket and all accept from it; no process sets
``SO_REUSEPORT``, so no other process (of any user) can bind the port and take a share of
the connections. Whichever idle worker accepts first gets a new connection, so a busy worker
takes fewer. Each worker is a complete single-process server (its own loop, sessions,
limits, metrics); a session lives in the worker that created it, and a connection resuming a
session of another worker is passed to that worker (``handoff_pairs``: one Unix datagram
socket per worker, file descriptors sent with SCM_RIGHTS).

The parent holds no connection: it hands each worker the shared secret on its stdin (never
on a command line, which other users can read), prints one ``listening on`` line once all of
them listen, and on SIGINT/SIGTERM sends SIGTERM to each worker, waits, and prints each
worker's shutdown metrics and a total (latency histograms merged exactly). A worker whose
parent disappears (even by SIGKILL) sees its stdin close and shuts down, so no orphan keeps
the socket. If one worker dies the others go on.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from . import wire
from .quantiles import LatencyHistogram

MAX_WORKERS = 64
WORKER_START_TIMEOUT = 300.0  # seconds for a worker to load its model and listen
WORKER_STOP_TIMEOUT = 30.0  # seconds for a worker to finish after SIGTERM, then SIGKILL
WORKER_METRICS = "bpg-serve-worker-metrics "  # prefix of a worker's last stdout line


def read_parent_secret() -> bytes | None:
    """A worker's first stdin line: the secret in hex, or empty for none."""
    line = b""
    fd = sys.stdin.fileno()
    while not line.endswith(b"\n"):
        chunk = os.read(fd, 1)
        if not chunk:
            break
        line += chunk
    text = line.decode("ascii", "replace").strip()
    return bytes.fromhex(text) if text else None


def stop_when_parent_goes(stop) -> None:
    """A worker stops when its stdin (a pipe from the parent, never written after the
    secret) reaches EOF, i.e. when the parent is gone however it died."""

    fd = sys.stdin.fileno()  # raw reads: a buffered reader's lock would trouble exit

    def watch() -> None:
        try:
            while os.read(fd, 4096):
                pass
        except OSError:
            pass
        stop()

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


def handoff_pairs(n: int) -> list[tuple[socket.socket, socket.socket]]:
    """One datagram socket pair per worker: worker k reads its inbox (pair k's first end);
    every worker sends connections to worker j on pair j's second end (SCM_RIGHTS)."""
    return [socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM) for _ in range(n)]


def _worker_command(args: argparse.Namespace, fd: int, index: int,
                    handoff: list[int] | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "bpg.runtime.tools.cli", "serve",
           "--model", str(args.model), "--host", args.host, "--port", "0",
           "--max-sessions", str(args.max_sessions), "--idle-timeout", repr(args.idle_timeout),
           "--handshake-timeout", repr(args.handshake_timeout),
           "--frame-timeout", repr(args.frame_timeout), "--max-rate", repr(args.max_rate),
           "--threads", str(args.threads), "--convention", args.convention,
           "--worker-index", str(index), "--listen-fd", str(fd)]
    if handoff:
        cmd += ["--handoff-fds", ",".join(str(f) for f in handoff)]
    if args.height is not None:
        cmd += ["--height", repr(args.height)]
    if args.arm_span is not None:
        cmd += ["--arm-span", repr(args.arm_span)]
    return cmd


def total_report(metrics: list[dict[str, Any]], n_workers: int, uptime: float) -> str:
    frames = sum(m["frames"] for m in metrics)
    rejects = sum(m["rejects"] for m in metrics)
    codes: dict[str, int] = {}
    for m in metrics:
        for k, v in m["reject_codes"].items():
            codes[k] = codes.get(k, 0) + v
    hist = LatencyHistogram()
    for m in metrics:
        hist.merge(LatencyHistogram.from_dict(m["latency"]))
    t = hist.stats()
    missing = n_workers - len(metrics)
    return "\n".join([
        f"bpg serve: total of {n_workers} workers: uptime {uptime:.1f} s, frames {frames}, "
        f"rejects {rejects}" + (f" {codes}" if codes else "")
        + (f" ({missing} worker(s) gave no metrics)" if missing else ""),
        f"  processing latency us: p50 {t.p50:.0f}  p90 {t.p90:.0f}  p99 {t.p99:.0f}  "
        f"max {t.max:.0f}  (all frames of all workers)",
    ])


def run_workers(args: argparse.Namespace, listener: socket.socket,
                secret: bytes | None) -> int:
    """Start ``args.workers`` workers on ``listener``, forward SIGINT/SIGTERM, wait, report."""
    n = args.workers
    host, port = listener.getsockname()[:2]
    fd = listener.fileno()
    os.set_inheritable(fd, True)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    started = time.monotonic()
    workers: list[_Worker] = []
    rc = 0
    pairs = handoff_pairs(n)
    outboxes = [b.fileno() for _, b in pairs]
    try:
        for k in range(n):
            handoff = [pairs[k][0].fileno(), *outboxes]
            for f in handoff:
                os.set_inheritable(f, True)
            # Own session: a terminal's Ctrl-C reaches the parent only, which forwards it as
            # SIGTERM; stdin carries the secret, then its EOF tells the worker the parent left.
            proc = subprocess.Popen(_worker_command(args, fd, k, handoff), stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True, start_new_session=True,
                                    pass_fds=(fd, *handoff),
                                    env={**os.environ, "PYTHONUNBUFFERED": "1"})
            assert proc.stdin is not None
            proc.stdin.write((secret.hex() if secret else "") + "\n")
            proc.stdin.flush()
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
        listener.close()  # the workers hold it; once they are gone the port is free
        for a, b in pairs:  # and their handoff sockets
            a.close()
            b.close()
        if rc == 0 and not stop.is_set():
            print(f"bpg serve: listening on {host}:{port} (wire v{wire.VERSION}, convention "
                  f"{args.convention}, {n} workers accepting on one socket, max sessions "
                  f"{args.max_sessions} per worker, idle timeout {args.idle_timeout:g} s"
                  + (", shared secret" if secret else "") + ")", flush=True)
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
        listener.close()
        for a, b in pairs:
            a.close()
            b.close()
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
                try:
                    w.proc.stdin.close()
                except OSError:
                    pass
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if rc:
        return rc
    out = []
    for w in workers:
        out.append(f"--- worker {w.index} (pid {w.proc.pid}, exit code {w.proc.returncode})")
        out.extend(w.report())
    got = [m for m in (w.metrics() for w in workers) if m is not None]
    out.append(total_report(got, len(workers), time.monotonic() - started))
    print("\n".join(out), flush=True)
    return 0 if all(w.proc.returncode == 0 for w in workers) else 1
