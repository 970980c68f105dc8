"""Regression tests for the attacks 8-12 of issue 13 on `bpg serve` (loopback, bounded).

Each test runs one attack of bench/server_abuse.py against a server with short timeouts
while a well-behaved client streams at 90 Hz, and checks that every one of the good client's
replies arrives and is exactly right, that the attack was dealt with as documented (closed
with the right NOTICE, refused, or held to its share), and that the server keeps running.
No test asserts a timing.
"""

from __future__ import annotations

import errno
import gc
import os
import socket
import sys
import threading
import time

import numpy as np
import pytest
from _server_fakes import (
    FakeEstimator,
    check_reply,
    cli_server,
    connect,
    poses_at,
    running,
    stop_server,
    write_server_model,
)
from bpg.bench import server_abuse as atk
from bpg.bench import serving
from bpg.runtime.serve import server as srv
from bpg.runtime.serve import wire
from bpg.runtime.serve.client import PoseClient, ServerError

FAST = dict(idle_timeout=1.0, handshake_timeout=0.4, frame_timeout=0.3)


class GoodClient(threading.Thread):
    """Streams ``n`` frames at ``rate`` Hz lock-step with the benchmarks' client
    (bench/serving.py's ``Stream``) and checks every reply exactly."""

    def __init__(self, s: srv.PoseServer, n: int = 120, rate: float = 90.0,
                 secret: bytes | None = None) -> None:
        frames = range(1, n + 1)
        self.stream = serving.Stream(np.array([i / 90.0 for i in frames]),
                                     np.stack([poses_at(i) for i in frames]))
        super().__init__(target=self.stream.run, daemon=True,
                         args=(s.address[1], rate, time.perf_counter(), secret))

    def finish(self) -> None:
        self.join(60)
        assert not self.is_alive()
        st = self.stream
        assert st.errors == [] and len(st.replies) == len(st.t)
        for i, rep in enumerate(st.replies):
            check_reply(rep, st.t[i], st.poses[i], i + 1)


def _under_attack(attack_cls, n: int = 120, server_kw=None, client_kw=None, hold: float = 0.2,
                  **attack_kw):
    """(server, the attack's counts, good client) after one attack ran beside a good stream."""
    kw = {**FAST, **(server_kw or {})}
    with running(**kw) as s:
        good = GoodClient(s, n, **(client_kw or {}))
        good.start()
        time.sleep(0.05)  # the good client holds its session first
        a = attack_cls(s.address[1], max_s=30.0, **attack_kw).start()
        good.finish()
        time.sleep(hold)  # the attack goes on a little, to see it dealt with
        counts = a.stop()
        with connect(s, **(client_kw or {})) as probe:  # the server still serves newcomers
            check_reply(probe.estimate(1.0, poses_at(1)), 1.0, poses_at(1), 1)
        return s, counts, good


def test_attack8_non_readers_are_closed_when_their_replies_stall():
    s, c, _ = _under_attack(atk.NonReader, connections=6, hold=1.0,
                            server_kw={"max_sessions": 8, "idle_timeout": 0.6})
    assert c["got a session"] >= 6
    # reaped (not held forever, not left "closing"): TCP stops their requests once the
    # replies fill the buffers, so the idle, stall or frame deadline closes every one
    n = s.notice_codes
    assert n.get("STALLED", 0) + n.get("IDLE_TIMEOUT", 0) + n.get("FRAME_TIMEOUT", 0) >= 6


def test_attack8_byte_tricklers_hit_the_per_frame_deadline():
    s, c, _ = _under_attack(atk.Trickler, connections=6, interval=0.1)
    assert c.get("FRAME_TIMEOUT", 0) >= 1
    assert c["closed by server"] >= 1 and s.notice_codes["FRAME_TIMEOUT"] >= 1


def test_attack8_silent_connections_never_lock_out_a_client():
    # every slot of the connection table taken by silent connections, refilled as they go
    s, c, _ = _under_attack(atk.SlotHolder, connections=25,
                            server_kw={"max_sessions": 4, "max_connections": 10})
    assert c.get("EVICTED", 0) + c.get("HANDSHAKE_TIMEOUT", 0) >= 1
    assert s.notice_codes.get("EVICTED", 0) >= 1  # the probe got in by evicting one


def test_attack8_session_fillers_are_kept_out_by_the_secret():
    key = b"a-shared-secret-of-the-good-client"
    s, c, _ = _under_attack(atk.SessionFiller, connections=8, server_kw={"secret": key},
                            client_kw={"secret": key})
    assert "got a session" not in c and c["challenged (no secret)"] >= 8
    assert len(s.table) <= 2  # the good client's and the probe's


def test_attack8_session_fillers_without_a_secret_hold_only_free_sessions():
    with running(**FAST, max_sessions=3) as s:
        good = GoodClient(s, 60)
        good.start()
        time.sleep(0.05)
        a = atk.SessionFiller(s.address[1], connections=5, max_s=30.0).start()
        good.finish()  # the live good session is never taken from it
        c = a.stop()
    assert c["got a session"] >= 2 and c.get("SESSION_LIMIT", 0) >= 1


class TurnLog(srv.PoseServer):
    """Records which connection each handled frame came from, turn by turn."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.turns = 0
        self.log: list[tuple[int, int]] = []

    def _turn(self):
        self.turns += 1
        super()._turn()

    def _handle(self, conn, msg):
        self.log.append((self.turns, id(conn)))
        super()._handle(conn, msg)


def test_attack9_a_flood_gets_one_frame_per_turn_and_cheap_stats():
    with running(TurnLog, **FAST) as s:
        good = GoodClient(s, 90)
        good.start()
        time.sleep(0.05)
        a = atk.Flooder(s.address[1], connections=2, max_s=30.0).start()
        good.finish()
        c = a.stop()
    per_turn: dict[tuple[int, int], int] = {}
    for key in s.log:
        per_turn[key] = per_turn.get(key, 0) + 1
    assert max(per_turn.values()) == 1  # never two frames of one connection in one turn
    assert c["StatsReply"] > 20 and c["PoseReply"] > 5  # it flooded
    # STATS come from running histograms: no window of samples is sorted per request
    assert not hasattr(s.total_latency, "samples")


def test_running_quantiles_match_exact_percentiles():
    from bpg.runtime.serve.quantiles import LatencyHistogram

    rng = np.random.default_rng(3)
    x = rng.lognormal(7.0, 0.6, 20000)
    h = LatencyHistogram()
    for v in x:
        h.add(float(v))
    for q, got in zip((50, 90, 99), h.quantiles((0.5, 0.9, 0.99)), strict=True):
        assert abs(got / np.percentile(x, q) - 1) < 0.02
    assert h.stats().max == x.max()
    h2 = LatencyHistogram.from_dict(h.to_dict())
    h2.merge(h)
    assert h2.count == 2 * len(x) and h2.quantiles((0.5,)) == h.quantiles((0.5,))


def test_attack10_no_session_is_reachable_without_its_token():
    with running(**FAST) as s:
        good = GoodClient(s, 120)
        good.start()
        time.sleep(0.1)
        numbers = tuple(x.number for x in s.table)
        a = atk.Takeover(s.address[1], victim_numbers=numbers, max_s=30.0).start()
        good.finish()  # never SESSION_MOVED, never a foreign frame in its stream
        c = a.stop()
    assert "resumed another session" not in c and "stats leaked other session" not in c
    assert c["new session"] >= 5 and c["v1 frame refused"] >= 2
    tokens = [x.token for x in list(s.finished) + list(s.table)]
    assert len(set(tokens)) == len(tokens) and all(len(t) == 16 for t in tokens)


def test_attack11_accept_errors_pause_accepting_and_never_stop_the_server():
    class Flaky:
        """A listener whose accept() fails with EMFILE three times, then works."""

        def __init__(self, real: socket.socket) -> None:
            self.real, self.fails = real, 3

        def accept(self):
            if self.fails:
                self.fails -= 1
                raise OSError(errno.EMFILE, "Too many open files")
            return self.real.accept()

        def __getattr__(self, name):
            return getattr(self.real, name)

    logs: list[str] = []
    real = srv.bind_listener("127.0.0.1", 0)
    s = srv.PoseServer(FakeEstimator, listener=real, log=logs.append, **FAST)
    s.start()
    s._listener = Flaky(real)
    th = threading.Thread(target=s.serve_forever, daemon=True)
    th.start()
    try:
        with connect(s) as c:
            check_reply(c.estimate(1.0, poses_at(1)), 1.0, poses_at(1), 1)
        assert s.accept_errors == 3 and th.is_alive()
        assert any("pausing new connections" in m for m in logs)
    finally:
        s.stop()
        th.join(5)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_NOFILE, Linux")
def test_attack11_descriptor_exhaustion_with_a_real_server(tiny_model):
    with cli_server(tiny_model, "--max-sessions", "30",
                    preexec_fn=atk.fd_limit_preexec(40)) as (proc, port):
        hog = atk.DescriptorHog(port, connections=80, max_s=20.0).start()
        time.sleep(1.0)
        assert proc.poll() is None  # EMFILE did not kill it
        hog.stop()
        time.sleep(0.3)
        with PoseClient("127.0.0.1", port) as c:  # and it serves again once they are gone
            c.estimate(1.0, poses_at(1))
        out, err = stop_server(proc)
    assert proc.returncode == 0, err
    assert "accept() out of resources" in err and "accept errors" in out


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    return write_server_model(tmp_path_factory)


def test_attack12_nobody_can_bind_the_port():
    with running(**FAST) as s:
        good = GoodClient(s, 45)
        good.start()
        a = atk.PortThief(s.address[1], max_s=30.0).start()
        good.finish()
        c = a.stop()
    assert c["bind refused (SO_REUSEPORT)"] >= 1 and c["bind refused (SO_REUSEADDR)"] >= 1
    assert not any(k.startswith("bound") for k in c) and "stole a connection" not in c


def test_attack9_max_rate_holds_a_pipelining_client_to_its_rate():
    rate = 50.0
    with running(**FAST, max_rate=rate) as s, connect(s) as c:
        t0 = time.monotonic()
        c.send_raw(b"".join(wire.pack_stats_request(0, i) for i in range(1, 31)))
        got = [c.receive() for _ in range(30)]  # every request is answered, in order
        elapsed = time.monotonic() - t0
        assert [m.seq for m in got] == list(range(1, 31))
        # at most the burst allowance at once, then max_rate: 30 frames take >= 0.28 s
        assert elapsed >= 0.99 * (30 - srv.RATE_BURST) / rate


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="counts descriptors in /proc")
def test_held_many_connections_and_connect_cycles_leak_nothing():
    def fds() -> int:
        return len(os.listdir("/proc/self/fd"))

    with running(**FAST) as s:
        good = GoodClient(s, 90)
        good.start()
        time.sleep(0.05)
        base = fds()
        many = [socket.create_connection(s.address, timeout=5.0) for _ in range(300)]
        for k in many:
            k.close()
        for _ in range(500):  # connect / disconnect cycles, some mid-handshake
            k = socket.create_connection(s.address, timeout=5.0)
            if _ % 2:
                k.sendall(wire.pack_hello(1)[:30])
            k.close()
        good.finish()
        deadline = time.monotonic() + 5.0
        while len(s.conns) > 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(s.conns) == 0  # the good client has left too
        # every descriptor the 800 attack connections cost is back; other threads of the test
        # process (garbage of earlier tests, library pools) may hold a few of their own, so
        # wait for stragglers and allow that small slack: a leak here is hundreds
        deadline = time.monotonic() + 5.0
        while fds() > base + 32 and time.monotonic() < deadline:
            gc.collect()
            time.sleep(0.05)
        assert fds() <= base + 32, (fds(), base)


def test_a_bug_while_serving_one_connection_closes_only_that_one():
    logs: list[str] = []
    with running(log=logs.append, **FAST) as s:
        good = GoodClient(s, 30)
        good.start()
        with connect(s) as bad:
            orig = s._handle_pose

            def explode(conn, req):  # a bug in the server itself, for this connection only
                if conn.session is not None and conn.session.number == bad.session_number:
                    raise RuntimeError("simulated bug")
                return orig(conn, req)

            s._handle_pose = explode
            with pytest.raises(ServerError) as ei:
                bad.estimate(1.0, poses_at(1))
            assert "simulated bug" in str(ei.value)
        good.finish()
    assert s.internal_errors == 1 and any("simulated bug" in m for m in logs)
