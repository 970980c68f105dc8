"""What the server benchmarks share: start and stop `bpg serve` as its own process, stream a
recording lock-step from one client, and check every reply against ``estimate_sequence``."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from bpg.runtime.serve import wire
from bpg.runtime.serve.client import PoseClient, ServerError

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
    """What one lock-step client saw: a reply per frame (None when its sequence number,
    session or timestamp was wrong), round trips, ticks sent late, errors."""

    replies: list = field(default_factory=list)
    rtt_us: list = field(default_factory=list)
    late: int = 0  # ticks sent more than one period late
    errors: list = field(default_factory=list)
    wall: float = 0.0

    @property
    def sent(self) -> int:
        return len(self.rtt_us)


def stream_lockstep(port: int, t: np.ndarray, poses: np.ndarray, rate: float,
                    start_at: float | None = None, secret: bytes | None = None,
                    out: Stream | None = None) -> Stream:
    """Send frame i at ``start_at + i / rate`` and wait for its reply before the next."""
    out = out if out is not None else Stream()
    try:
        with PoseClient(HOST, port, secret=secret, timeout=10.0) as c:
            period = 1.0 / rate
            start = time.perf_counter() if start_at is None else start_at
            for i in range(len(t)):
                due = start + i * period
                now = time.perf_counter()
                if due > now:
                    time.sleep(due - now)
                elif now - due > period:
                    out.late += 1
                t0 = time.perf_counter_ns()
                seq = c.send_pose(float(t[i]), poses[i], reset=(i == 0))
                msg = c.receive()
                out.rtt_us.append((time.perf_counter_ns() - t0) / 1000.0)
                if isinstance(msg, (wire.ErrorReply, wire.Notice)):
                    err = ServerError(msg)
                    out.errors.append(f"frame {i}: {err}")
                    if err.notice or err.reply.fatal:
                        break
                    continue
                ok = (isinstance(msg, wire.PoseReply) and msg.seq == seq
                      and msg.session_id == c.session_number and msg.timestamp == float(t[i]))
                out.replies.append(msg if ok else None)
            out.wall = time.perf_counter() - start
    except (OSError, ConnectionError) as e:
        out.errors.append(f"connection: {e}")
    return out


def count_wrong(replies: list, est, t: np.ndarray, poses: np.ndarray) -> int:
    """Replies to the recording (``t``, ``poses`` (n, 3, 7)) that were wrong or differ from the
    estimator ``est``'s ``estimate_sequence`` of it."""
    ref = est.estimate_sequence(t, *poses.swapaxes(0, 1))
    return sum(rep is None or not (
        np.allclose(rep.joints, ref.joints[i], atol=ATOL)
        and np.allclose(rep.local_quat, ref.local_quat[i], atol=ATOL)
        and np.allclose(rep.root_trans, ref.root_trans[i], atol=ATOL)
        and rep.flags == ref.flags[i]) for i, rep in enumerate(replies))
