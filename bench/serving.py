"""What the server benchmarks share: start and stop `bpg serve` as its own process, stream
recordings lock-step from client threads, and check every reply against ``estimate_sequence``."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from bpg.runtime.serve import wire
from bpg.runtime.serve.client import PoseClient, ServerError

from .timing import percentiles

HOST = "127.0.0.1"
ATOL = 2e-5  # a reply equals estimate_sequence to float32 rounding


def launch_server(model: Path, *options: str, preexec_fn=None) -> tuple[subprocess.Popen, int]:
    """Start `bpg serve --model MODEL --port 0 OPTIONS...` (a free loopback port) and wait for
    its "listening on HOST:PORT": the benchmarks' and the server tests' one way."""
    cmd = [sys.executable, "-m", "bpg.runtime.tools.cli", "serve", "--model", str(model),
           "--port", "0", *options]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, preexec_fn=preexec_fn)
    line = proc.stdout.readline()
    m = re.search(r"listening on \S+:(\d+)", line)
    if not m:
        proc.kill()
        raise RuntimeError(f"bpg serve did not start: {line!r} {proc.stderr.read()[-2000:]}")
    return proc, int(m.group(1))


def stop_server(proc: subprocess.Popen) -> tuple[str, str]:
    """SIGTERM (if still running), then its stdout (the shutdown report) and stderr."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


@dataclass
class Stream:
    """One lock-step client's recording (``t``, ``poses`` (n, 3, 7)) and what it saw: a reply
    per frame (None when its sequence number, session or timestamp was wrong), round trips,
    ticks sent late, errors."""

    t: np.ndarray
    poses: np.ndarray
    replies: list = field(default_factory=list)
    rtt_us: list = field(default_factory=list)
    late: int = 0  # ticks sent more than one period late
    errors: list = field(default_factory=list)
    wall: float = 0.0

    @property
    def sent(self) -> int:
        return len(self.rtt_us)

    def run(self, port: int, rate: float, start_at: float, secret: bytes | None) -> None:
        """Send frame i at ``start_at + i / rate`` and wait for its reply before the next."""
        t, poses = self.t, self.poses
        try:
            with PoseClient(HOST, port, secret=secret, timeout=10.0) as c:
                period = 1.0 / rate
                for i in range(len(t)):
                    due = start_at + i * period
                    now = time.perf_counter()
                    if due > now:
                        time.sleep(due - now)
                    elif now - due > period:
                        self.late += 1
                    t0 = time.perf_counter_ns()
                    seq = c.send_pose(float(t[i]), poses[i], reset=(i == 0))
                    msg = c.receive()
                    self.rtt_us.append((time.perf_counter_ns() - t0) / 1000.0)
                    if isinstance(msg, (wire.ErrorReply, wire.Notice)):
                        err = ServerError(msg)
                        self.errors.append(f"frame {i}: {err}")
                        if err.notice or err.reply.fatal:
                            break
                        continue
                    ok = (isinstance(msg, wire.PoseReply) and msg.seq == seq
                          and msg.session_id == c.session_number
                          and msg.timestamp == float(t[i]))
                    self.replies.append(msg if ok else None)
                self.wall = time.perf_counter() - start_at
        except (OSError, ConnectionError) as e:
            self.errors.append(f"connection: {e}")

    def wrong(self, est) -> int:
        """Replies that were wrong or differ from the estimator ``est``'s
        ``estimate_sequence`` of the recording."""
        ref = est.estimate_sequence(self.t, *self.poses.swapaxes(0, 1))
        return sum(rep is None or not (
            np.allclose(rep.joints, ref.joints[i], atol=ATOL)
            and np.allclose(rep.local_quat, ref.local_quat[i], atol=ATOL)
            and np.allclose(rep.root_trans, ref.root_trans[i], atol=ATOL)
            and rep.flags == ref.flags[i]) for i, rep in enumerate(self.replies))


class LockstepClients:
    """`bpg serve --model MODEL OPTIONS...` with one lock-step client thread per recording
    (``(t, poses)``) at ``rate`` Hz, started at once: the first sends 0.2 s from now, the
    others one after another within one period, so that their frames interleave. As a context
    manager it stops the server on the way out (its output then in ``stdout``/``stderr``)."""

    def __init__(self, model: Path, options: list[str], recordings: list, rate: float,
                 secret: bytes | None = None, preexec_fn=None) -> None:
        self.proc, self.port = launch_server(model, *options, preexec_fn=preexec_fn)
        self.wall = 0.0
        self.stdout = self.stderr = ""
        try:
            self.streams = [Stream(t, poses) for t, poses in recordings]
            start_at = time.perf_counter() + 0.2
            spacing = 1.0 / (rate * len(self.streams))
            self.threads = [threading.Thread(
                target=s.run, daemon=True, args=(self.port, rate, start_at + k * spacing, secret))
                for k, s in enumerate(self.streams)]
            self.started = time.perf_counter()
            for th in self.threads:
                th.start()
        except BaseException:  # no with block yet to stop the server: stop it here
            self.stdout, self.stderr = stop_server(self.proc)
            raise

    def __enter__(self) -> LockstepClients:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stdout, self.stderr = stop_server(self.proc)

    def join(self, timeout: float) -> None:
        """Wait for every client to finish; ``wall``: seconds since they were started."""
        for th in self.threads:
            th.join(timeout)
        self.wall = time.perf_counter() - self.started

    def rtt_summary(self, qs: tuple[float, ...]) -> dict[str, float | None]:
        """Percentiles ``qs`` and the maximum of every client's round trips (µs)."""
        rtt = np.concatenate([np.asarray(s.rtt_us, dtype=np.float64) for s in self.streams])
        return {**percentiles(rtt, qs), "max": float(rtt.max()) if len(rtt) else None}
