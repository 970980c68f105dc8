"""Shared helpers of the server tests: a deterministic fake estimator, a server thread, and
`bpg serve` in a subprocess on the tiny model."""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from bpg.bench import serving
from bpg.runtime.resample import TimestampError
from bpg.runtime.serve import server as srv
from bpg.runtime.serve import wire
from bpg.runtime.serve.client import PoseClient


class FakeEstimator:
    """Deterministic and stateful: root_trans[1] counts the frames since the last reset."""

    def __init__(self) -> None:
        self.rest_offsets = np.zeros((22, 3))
        self.reset()

    def reset(self) -> None:
        self.count = 0
        self.last: float | None = None

    def fit_body(self, height_m, arm_span_m=None):
        if not 1.0 <= height_m <= 2.5:
            raise ValueError(f"height {height_m} m is out of range")
        self.rest_offsets = np.full((22, 3), height_m / 10)
        self.rest_offsets[:, 2] = arm_span_m or 0.0
        self.reset()

    def step(self, timestamp, head, left, right, *, valid=(True, True, True)):
        if self.last is not None and timestamp <= self.last:
            raise TimestampError(f"{timestamp} after {self.last}")
        for p in (head, left, right):
            if abs(np.linalg.norm(p[3:]) - 1.0) > 1e-2:
                raise ValueError("quaternion is not unit")
        if head[0] == 666.0:
            raise RuntimeError("boom")
        self.last = timestamp
        self.count += 1
        return SimpleNamespace(**expected(timestamp, np.stack([head, left, right]), self.count,
                                          valid))


def expected(t: float, poses: np.ndarray, count: int, valid=(True, True, True)) -> dict:
    q = np.tile([1.0, 0.0, 0.0, 0.0], (22, 1))
    q[0] = poses[0, 3:]
    joints = poses[0, :3] + np.arange(22)[:, None] * 0.01
    root = np.array([poses[1, 0] + poses[2, 0], float(count), t])
    flags = sum(1 << i for i, v in enumerate(valid) if not v)
    return dict(timestamp=t, local_quat=q, joints=joints, root_trans=root, flags=flags)


def poses_at(i: int) -> np.ndarray:
    p = np.zeros((3, 7), np.float32)
    p[:, 3] = 1.0
    p[0, :3] = (0.01 * i, 1.6, 0.0)
    p[1, 0], p[2, 0] = 0.3, -0.25
    return p


@contextlib.contextmanager
def running(server_class=srv.PoseServer, **kw):
    """A server (``server_class``, fake estimators unless ``factory``) on a free port, in a
    thread; stopped on the way out."""
    kw.setdefault("idle_timeout", 5.0)
    s = server_class(kw.pop("factory", FakeEstimator), "127.0.0.1", 0, **kw)
    s.start()
    th = threading.Thread(target=s.serve_forever, daemon=True)
    th.start()
    try:
        yield s
    finally:
        s.stop()
        th.join(5)
        assert not th.is_alive()


def connect(s: srv.PoseServer, **kw) -> PoseClient:
    kw.setdefault("timeout", 5.0)
    return PoseClient(*s.address, **kw)


def raw(s: srv.PoseServer) -> socket.socket:
    return socket.create_connection(s.address, timeout=5.0)


def raw_ready(s: srv.PoseServer, token: bytes = bytes(16)) -> tuple[socket.socket, wire.Welcome]:
    """A raw socket that has done the (secret-less) handshake."""
    sock = raw(s)
    sock.sendall(wire.pack_hello(1, token))
    w = read_one(sock)
    assert isinstance(w, wire.Welcome), w
    return sock, w


def read_all(sock: socket.socket) -> list:
    """Every frame the server sends until it closes the connection."""
    r = wire.FrameReader()
    out = []
    while True:
        try:
            data = sock.recv(65536)
        except ConnectionResetError:
            return out
        if not data:
            return out
        out.extend(r.feed(data))


def read_one(sock: socket.socket):
    r = wire.FrameReader()
    while True:
        data = sock.recv(65536)
        assert data, "server closed the connection"
        got = list(r.feed(data))
        if got:
            assert len(got) == 1
            return got[0]


def check_reply(rep, t, poses, count):
    e = expected(t, poses.astype(np.float64), count)
    assert rep.timestamp == t
    np.testing.assert_allclose(rep.local_quat, e["local_quat"], atol=1e-6)
    np.testing.assert_allclose(rep.joints, e["joints"], atol=1e-6)
    np.testing.assert_allclose(rep.root_trans, e["root_trans"].astype(np.float32), atol=1e-6)


def write_server_model(tmp_path_factory) -> Path:
    """The tiny model file the end-to-end server tests serve (skips without onnx)."""
    pytest.importorskip("onnx")
    from bpg.bench.fixtures import write_tiny_model

    return write_tiny_model(tmp_path_factory.mktemp("model") / "tiny.onnx")


@contextlib.contextmanager
def cli_server(model: Path, *extra: str, preexec_fn=None):
    """`bpg serve --model MODEL --port 0 EXTRA...` in a subprocess (bench/serving.py's
    launch_server): yields (process, port); a server still running is stopped on the way out."""
    proc, port = serving.launch_server(model, *extra, preexec_fn=preexec_fn)
    try:
        yield proc, port
    finally:
        serving.stop_server(proc)


def stop_server(proc: subprocess.Popen, sig: int = signal.SIGTERM,
                timeout: float = 30.0) -> tuple[str, str]:
    """Send ``sig`` and wait for the server to exit: its (stdout, stderr)."""
    proc.send_signal(sig)
    return proc.communicate(timeout=timeout)
