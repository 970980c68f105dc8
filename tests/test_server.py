"""`bpg serve` / `bpg client`: sessions, rejects, limits, expiry, shutdown, client == run."""

from __future__ import annotations

import contextlib
import functools
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from bpg.runtime.serve import server as srv
from bpg.runtime.serve import wire
from bpg.runtime.serve.client import PoseClient, ServerError, replies_to_arrays, stream
from bpg.runtime.serve.wire import ErrorCode, NoticeCode

REPO = Path(__file__).resolve().parents[1]


from _server_fakes import (  # noqa: E402
    check_reply,
    cli_server,
    connect,
    poses_at,
    raw,
    raw_ready,
    read_all,
    read_one,
    running,
    stop_server,
    write_server_model,
)


def test_round_trip_and_stats():
    with running() as s, connect(s) as c:
        assert len(c.token) == 16 and c.token != bytes(16) and not c.resumed
        assert c.welcome.convention_name == "bpg" and c.welcome.idle_timeout_s == 5.0
        for i in range(1, 21):
            rep = c.estimate(i / 90, poses_at(i))
            assert rep.seq == c.seq and rep.session_id == c.session_number
            assert rep.server_us >= 0
            check_reply(rep, i / 90, poses_at(i), i)
        st = c.stats()
        assert (st.total_frames, st.session_frames, st.total_rejects) == (20, 20, 0)
        assert st.active_sessions == 1 and st.max_sessions == 8 and st.connections == 1
        assert 0 < st.session_latency.p50 <= st.session_latency.p99 <= st.session_latency.max
    assert "frames 20, rejects 0" in s.report()


def test_pipelined_requests_get_in_order_replies_with_bounded_buffers():
    n = 3000
    # a generous --frame-timeout: the test is about order and bounds, and on a loaded machine
    # the client thread can be starved past the default 2 s before it starts reading
    with running(frame_timeout=10.0) as s, connect(s) as c:
        c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
        data = b"".join(wire.pack_pose_request(0, i, i / 90, poses_at(i)) for i in range(1, n + 1))
        sender = threading.Thread(target=c.send_raw, args=(data,))
        sender.start()
        time.sleep(0.5)  # the server fills its output buffer and stops taking requests
        conn = next(iter(s.conns.values()))
        assert s.total_frames < n  # the client reads nothing yet
        assert len(conn.out) <= srv.OUT_LIMIT + wire.FRAME_SIZE[wire.MsgType.POSE_REPLY]
        assert conn.reader.buffered <= srv.IN_LIMIT
        for i in range(1, n + 1):  # reading within --frame-timeout: nothing is lost
            rep = c.receive()
            assert isinstance(rep, wire.PoseReply) and rep.seq == i
            check_reply(rep, i / 90, poses_at(i), i)
        sender.join()


def _v1(msg_type: int, length: int, sid: int = 3, seq: int = 1) -> bytes:
    return wire.HEADER.pack(wire.MAGIC, 1, msg_type, length, sid, seq, 0)


def _v2(msg_type: int, length: int, seq: int = 1) -> bytes:
    return wire.HEADER.pack(wire.MAGIC, 2, msg_type, length, 0, seq, 0)


BAD_FRAMES = {
    "wrong_magic": (b"XXXX" + wire.pack_stats_request()[4:], ErrorCode.BAD_MAGIC, True),
    "v1_frame": (_v1(4, 24), ErrorCode.BAD_VERSION, True),
    "wrong_version": (wire.pack_stats_request()[:4] + b"\x03\x00" + wire.pack_stats_request()[6:],
                      ErrorCode.BAD_VERSION, True),
    "oversized": (_v2(1, 100000) + b"\0" * 1000, ErrorCode.OVERSIZED, True),
    "garbage": (bytes(np.random.default_rng(1).integers(0, 256, 500, dtype=np.uint8)),
                ErrorCode.BAD_MAGIC, True),
    "bad_length": (_v2(1, 60) + b"\0" * 36, ErrorCode.BAD_LENGTH, False),
    "unknown_type": (_v2(77, 24), ErrorCode.UNKNOWN_TYPE, False),
    "reply_sent_to_server": (wire.pack_error(3, 1, 1, "x"), ErrorCode.WRONG_DIRECTION, False),
    "pose_before_hello": (wire.pack_pose_request(0, 1, 1.0, poses_at(1)), ErrorCode.NO_SESSION,
                          False),
    "stats_before_hello": (wire.pack_stats_request(0, 1), ErrorCode.NO_SESSION, False),
    "auth_without_challenge": (wire.pack_auth(1, bytes(32)), ErrorCode.OUT_OF_ORDER, True),
}


def test_rejects_are_counted_answered_and_leave_other_clients_unaffected():
    with running() as s, connect(s) as good:
        n_good = 0

        def good_frame():
            nonlocal n_good
            n_good += 1
            check_reply(good.estimate(n_good / 90, poses_at(n_good)), n_good / 90,
                        poses_at(n_good), n_good)

        good_frame()
        for name, (data, code, fatal) in BAD_FRAMES.items():
            sock = raw(s)
            sock.sendall(data)
            if name == "v1_frame":  # answered in v1 layout so that a v1 client can read it
                got = b"".join(iter(functools.partial(sock.recv, 4096), b""))
                assert len(got) == 128 and struct.unpack_from("<4sHHI", got) == (
                    b"BPGW", 1, wire.MsgType.ERROR, 128)
                assert struct.unpack_from("<I", got, 24)[0] == code
                assert b"speaks v2" in got[32:]
            elif fatal:
                msgs = read_all(sock)  # the server answers, then closes
                assert [m.code for m in msgs] == [code], name
                assert msgs[0].fatal
            else:
                msg = read_one(sock)
                assert msg.code == code and not msg.fatal, name
                # the connection is still usable
                sock.sendall(wire.pack_hello(42))
                w = read_one(sock)
                assert isinstance(w, wire.Welcome) and w.seq == 42, name
            sock.close()
            good_frame()
        # truncated: half a frame, then the client half-closes
        sock = raw(s)
        sock.sendall(wire.pack_pose_request(0, 1, 0.0, poses_at(0))[:50])
        sock.shutdown(socket.SHUT_WR)
        assert [m.code for m in read_all(sock)] == [ErrorCode.TRUNCATED]
        sock.close()
        good_frame()
        st = good.stats()
        assert st.total_rejects == len(BAD_FRAMES) + 1
        assert st.session_rejects == 0 and st.session_frames == n_good == st.total_frames
    assert sum(s.reject_codes.values()) == len(BAD_FRAMES) + 1
    assert s.reject_codes["BAD_MAGIC"] == 2


def test_invalid_input_and_timestamp_errors_keep_the_session():
    with running() as s, connect(s) as c:
        c.estimate(1.0, poses_at(1))
        with pytest.raises(ServerError) as ei:
            c.estimate(1.0, poses_at(2))  # not after the previous frame
        assert ei.value.code == ErrorCode.BAD_TIMESTAMP and ei.value.reply.seq == c.seq
        bad = poses_at(2)
        bad[1, 3] = 2.0
        with pytest.raises(ServerError) as ei:
            c.estimate(2.0, bad)
        assert ei.value.code == ErrorCode.INVALID_INPUT
        with pytest.raises(ServerError) as ei:
            c.estimate(2.0, poses_at(2), valid_mask=0xF0)
        assert ei.value.code == ErrorCode.INVALID_INPUT and "unknown bits 0xf0" in str(ei.value)
        boom = poses_at(2)
        boom[0, 0] = 666.0
        with pytest.raises(ServerError) as ei:
            c.estimate(2.0, boom)
        assert ei.value.code == ErrorCode.INTERNAL and "reset" in ei.value.reply.reason
        rep = c.estimate(3.0, poses_at(3))  # the stream was reset after INTERNAL
        check_reply(rep, 3.0, poses_at(3), 1)
        with pytest.raises(ServerError) as ei:  # closer than MIN_FRAME_INTERVAL
            c.estimate(3.0 + srv.MIN_FRAME_INTERVAL / 2, poses_at(3))
        assert ei.value.code == ErrorCode.BAD_TIMESTAMP
        with pytest.raises(ServerError) as ei:  # beyond the timestamp range
            c.estimate(1e300, poses_at(3))
        assert ei.value.code == ErrorCode.BAD_TIMESTAMP
        st = c.stats()
        assert (st.session_frames, st.session_rejects, st.total_rejects) == (2, 6, 6)
        c.sock.sendall(wire.pack_hello(99))  # one connection, one session
        with pytest.raises(ServerError) as ei:
            c._expect(99, wire.Welcome)
        assert ei.value.code == ErrorCode.SESSION_MISMATCH
        check_reply(c.estimate(4.0, poses_at(4)), 4.0, poses_at(4), 2)


def test_tokens_resume_move_and_limit():
    with running(max_sessions=2, idle_timeout=1.5) as s:
        a, b = connect(s), connect(s)
        for i in (1, 2, 3):
            a.estimate(float(i), poses_at(i))
        b.estimate(1.0, poses_at(1))
        with pytest.raises(ServerError) as ei:  # two live sessions: a third is refused
            connect(s)
        assert ei.value.code == ErrorCode.SESSION_LIMIT and ei.value.reply.fatal
        a.close()
        time.sleep(0.1)
        with connect(s, token=a.token) as a2:  # the token resumes the stream
            assert a2.resumed and a2.token == a.token
            check_reply(a2.estimate(4.0, poses_at(4)), 4.0, poses_at(4), 4)
            # the token on a new connection while a2 is open: the session moves, a2 is told
            with connect(s, token=a.token) as a3:
                assert a3.resumed
                msg = a2.receive()
                assert isinstance(msg, wire.Notice) and msg.code == NoticeCode.SESSION_MOVED
                check_reply(a3.estimate(5.0, poses_at(5)), 5.0, poses_at(5), 5)
        with connect(s, token=a.token, reset=True) as a4:  # resume with a fresh stream
            assert a4.resumed
            check_reply(a4.estimate(1.0, poses_at(1)), 1.0, poses_at(1), 1)
        b.close()
        time.sleep(2.0)  # both detached sessions expire
        with connect(s, token=a.token) as a5, connect(s) as c:
            assert not a5.resumed and a5.token != a.token  # unknown token: a new session
            check_reply(a5.estimate(1.0, poses_at(1)), 1.0, poses_at(1), 1)
            check_reply(c.estimate(1.0, poses_at(1)), 1.0, poses_at(1), 1)
            assert c.stats().active_sessions == 2


def test_a_full_table_evicts_the_oldest_detached_session_for_a_new_one():
    with running(max_sessions=1, idle_timeout=5.0) as s:
        a = connect(s)
        a.estimate(1.0, poses_at(1))
        a.close()
        time.sleep(0.1)
        with connect(s) as b:  # a is detached: it makes room
            check_reply(b.estimate(1.0, poses_at(1)), 1.0, poses_at(1), 1)
        assert s.finished[-1].ended == "evicted for a new session"


def test_idle_connections_and_sessions_expire():
    with running(idle_timeout=0.3, handshake_timeout=0.3) as s:
        sock, _ = raw_ready(s)
        sock.sendall(wire.pack_pose_request(0, 1, 0.0, poses_at(0)))
        assert isinstance(read_one(sock), wire.PoseReply)
        idle = raw(s)  # never sends anything
        t0 = time.monotonic()
        msgs = read_all(sock)
        assert [(type(m), m.code, m.seq) for m in msgs] == [
            (wire.Notice, NoticeCode.IDLE_TIMEOUT, 0)]
        assert 0.2 < time.monotonic() - t0 < 3.0
        assert [m.code for m in read_all(idle)] == [NoticeCode.HANDSHAKE_TIMEOUT]
        with connect(s) as c:
            assert c.stats().active_sessions == 1  # only its own
        assert s.finished[-1].ended == "idle timeout"


def test_connection_limit_evicts_handshaking_connections_first():
    with running(max_sessions=1, max_connections=2) as s:
        p1, p2 = raw(s), raw(s)  # two connections that never say HELLO
        time.sleep(0.1)
        with connect(s) as c:  # the table is full of handshakes: the oldest is evicted
            assert [m.code for m in read_all(p1)] == [NoticeCode.EVICTED]
            check_reply(c.estimate(1.0, poses_at(1)), 1.0, poses_at(1), 1)
            p3 = raw(s)  # p2 evicted for p3
            assert [m.code for m in read_all(p2)] == [NoticeCode.EVICTED]
            p3.sendall(wire.pack_hello(1))  # no session left: refused, closed
            assert [m.code for m in read_all(p3)] == [ErrorCode.SESSION_LIMIT]
            time.sleep(0.1)  # p3 is closed
            p4, p5 = raw(s), raw(s)  # p4 takes the free place, p5 evicts p4
            assert [m.code for m in read_all(p4)] == [NoticeCode.EVICTED]
            check_reply(c.estimate(2.0, poses_at(2)), 2.0, poses_at(2), 2)
        for k in (p1, p2, p3, p4, p5):
            k.close()


def test_server_full_when_every_connection_holds_a_session():
    with running(max_sessions=2, max_connections=2) as s, connect(s) as a, connect(s) as b:
        extra = raw(s)
        assert [m.code for m in read_all(extra)] == [NoticeCode.SERVER_FULL]
        a.estimate(1.0, poses_at(1))
        b.estimate(1.0, poses_at(1))


def test_shutdown_tells_clients():
    with running() as s:
        c = connect(s)
        c.estimate(1.0, poses_at(1))
        s.stop()
        msg = c.receive()
        assert isinstance(msg, wire.Notice) and msg.code == NoticeCode.SHUTTING_DOWN
        assert msg.seq == 0
        c.close()


def test_body_message_fits_the_session_only():
    with running() as s, connect(s) as a, connect(s) as b:
        a.estimate(1.0, poses_at(1))
        rep = a.body(1.8, 1.85)
        assert isinstance(rep, wire.BodyReply) and (rep.height_m, rep.arm_span_m) == (
            pytest.approx(1.8), pytest.approx(1.85))
        np.testing.assert_allclose(rep.rest_offsets[:, 0], 0.18, atol=1e-6)
        # BODY starts a new stream; b's estimator is untouched
        check_reply(a.estimate(2.0, poses_at(2)), 2.0, poses_at(2), 1)
        assert not np.any(s.sessions[b.token].estimator.rest_offsets)
        with pytest.raises(ServerError) as ei:
            a.body(7.0)
        assert ei.value.code == ErrorCode.INVALID_INPUT and "out of range" in str(ei.value)
        with pytest.raises(ServerError) as ei:
            a.body(float("nan"))
        assert ei.value.code == ErrorCode.INVALID_INPUT
        check_reply(a.estimate(3.0, poses_at(3)), 3.0, poses_at(3), 2)


def test_shared_secret_handshake():
    key = b"0123456789abcdef-secret"
    with running(secret=key) as s:
        with connect(s, secret=key) as c:
            assert c.welcome.welcome_flags & wire.WELCOME_AUTHENTICATED
            check_reply(c.estimate(1.0, poses_at(1)), 1.0, poses_at(1), 1)
            token = c.token
        with pytest.raises(ServerError) as ei:
            connect(s, secret=b"wrong-secret-wrong-secret")
        assert ei.value.code == ErrorCode.AUTH_FAILED
        with pytest.raises(ConnectionError, match="requires a shared secret"):
            connect(s)
        # the token alone is not enough: a resume still proves the secret
        with pytest.raises(ServerError):
            connect(s, token=token, secret=b"guess-guess-guess-guess")
        with connect(s, token=token, secret=key) as c2:
            assert c2.resumed
        sock = raw(s)  # poses or stats before the proof: refused, nothing leaks
        sock.sendall(wire.pack_hello(1))
        assert isinstance(read_one(sock), wire.Challenge)
        sock.sendall(wire.pack_stats_request(0, 2))
        msg = read_one(sock)
        assert msg.code == ErrorCode.NO_SESSION
        sock.close()
    assert s.reject_codes["AUTH_FAILED"] == 2


def test_nonloopback_host_detection():
    assert srv.is_loopback("127.0.0.1") and srv.is_loopback("localhost")
    assert not srv.is_loopback("0.0.0.0")


# --- end to end with the real estimator and a tiny ONNX model ---------------------------------

@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    return write_server_model(tmp_path_factory)


def _recording(n: int = 90) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A synthetic 90 Hz stream: (t, poses (n, 3, 7) float32, valid (n, 3))."""
    t = np.arange(n) / 90.0 + 0.5
    poses = np.stack([poses_at(i) for i in range(n)])
    ang = 0.5 * np.sin(t * 2.0)
    poses[:, 1, 3], poses[:, 1, 5] = np.cos(ang / 2), np.sin(ang / 2)  # left yaws
    poses[:, 1, 1] = 1.1 + 0.1 * np.sin(3 * t)
    poses[:, 2, 1] = 1.0
    valid = np.ones((n, 3), bool)
    valid[40:50, 2] = False
    return t, poses, valid


def _write_recording(path: Path, t: np.ndarray, poses: np.ndarray, **extra) -> Path:
    """A device-pose .npz as `bpg run` and `bpg client` read it (``extra``: valid, ...)."""
    np.savez(path, timestamps=t, head=poses[:, 0], left=poses[:, 1], right=poses[:, 2], **extra)
    return path


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_server_end_to_end_and_signal_shutdown(tiny_model, sig):
    from bpg.runtime.estimator import PoseEstimator

    with cli_server(tiny_model, "--idle-timeout", "5") as (proc, port):
        t, poses, valid = _recording()
        with PoseClient("127.0.0.1", port) as c:
            replies, _ = stream(c, t, poses, valid)
        got = replies_to_arrays(replies)
        ref = PoseEstimator(tiny_model).estimate_sequence(t, poses[:, 0], poses[:, 1],
                                                          poses[:, 2], valid)
        np.testing.assert_allclose(got["joints"], ref.joints, atol=2e-5)
        np.testing.assert_allclose(got["local_rot"], ref.local_quat, atol=2e-5)
        np.testing.assert_allclose(got["root_trans"], ref.root_trans, atol=2e-5)
        np.testing.assert_array_equal(got["flags"], ref.flags)
        out, err = stop_server(proc, sig, timeout=10)
    assert proc.returncode == 0, err
    assert f"frames {len(t)}, rejects 0" in out and "p99" in out


def test_cli_refuses_bad_model_and_nonloopback_without_secret(tmp_path, tiny_model):
    cli = [sys.executable, "-m", "bpg.runtime.tools.cli", "serve"]
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    r = subprocess.run([*cli, "--model", str(bad), "--port", "0"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "cannot load model" in r.stderr
    r = subprocess.run([*cli, "--model", str(tiny_model), "--host", "0.0.0.0", "--port", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not loopback" in r.stderr and "--secret-file" in r.stderr
    short = tmp_path / "short"
    short.write_text("tooshort\n")
    r = subprocess.run([*cli, "--model", str(tiny_model), "--secret-file", str(short),
                        "--port", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "at least 16 bytes" in r.stderr
    key = tmp_path / "key"
    key.write_text("a-long-enough-shared-secret\n")
    with cli_server(tiny_model, "--host", "0.0.0.0", "--secret-file", str(key)) as (_, port):
        with pytest.raises(ConnectionError, match="requires a shared secret"):
            PoseClient("127.0.0.1", port)
        with PoseClient("127.0.0.1", port, secret=b"a-long-enough-shared-secret") as c:
            assert c.welcome.welcome_flags & wire.WELCOME_AUTHENTICATED


def test_client_output_equals_bpg_run(tmp_path, tiny_model):
    t, poses, valid = _recording(120)
    rec = _write_recording(tmp_path / "rec.npz", t, poses, valid=valid)
    cli = [sys.executable, "-m", "bpg.runtime.tools.cli"]
    r = subprocess.run([*cli, "run", "--input", str(rec), "--model", str(tiny_model), "--out",
                        str(tmp_path / "run.npz")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    with cli_server(tiny_model) as (_, port):
        r = subprocess.run([*cli, "client", "--input", str(rec), "--port", str(port),
                            "--rate", "0", "--stats", "--out", str(tmp_path / "client.npz")],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "round trip ms" in r.stdout and "frames 120" in r.stdout
        _write_recording(tmp_path / "xr.npz", t, poses, convention="openxr")
        r2 = subprocess.run([*cli, "client", "--input", str(tmp_path / "xr.npz"), "--port",
                             str(port), "--out", str(tmp_path / "xr_out.npz")],
                            capture_output=True, text=True, timeout=120)
        assert r2.returncode == 2 and "--convention openxr" in r2.stderr
    with np.load(tmp_path / "run.npz") as a, np.load(tmp_path / "client.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            assert (a[k].shape, a[k].dtype) == (b[k].shape, b[k].dtype), k
            if a[k].dtype.kind == "f":
                np.testing.assert_allclose(b[k], a[k], atol=2e-5, err_msg=k)
            else:
                np.testing.assert_array_equal(b[k], a[k], err_msg=k)
        assert a["flags"].any()  # the dropout in the recording shows in both


def test_load_short_no_drops_no_wrong_replies(tiny_model):
    from bpg.bench.env import describe_run
    from bpg.bench.server_load import markdown, run_load

    r = run_load(clients=2, rate=90.0, duration=2.0, model=tiny_model)
    assert r["errors"] == [] and r["server_exit_code"] == 0
    assert r["frames_expected"] == r["sent"] == r["replies"] == 360
    assert r["dropped"] == 0 and r["wrong"] == 0
    assert r["server_processing_us"]["frames"] == 360
    assert "dropped 0, wrong 0" in markdown({**describe_run("test"), **r})


@pytest.mark.slow
def test_load_8_clients(tiny_model):
    from bpg.bench.server_load import run_load

    r = run_load(clients=8, rate=90.0, duration=10.0, model=tiny_model)
    assert r["errors"] == [] and r["dropped"] == 0 and r["wrong"] == 0


def test_fatal_error_frees_the_session_for_an_immediate_reconnect():
    with running() as s:
        c = connect(s)
        c.estimate(1.0, poses_at(1))
        c.send_raw(b"JUNK" * 10)
        msg = c.receive()
        assert msg.code == ErrorCode.BAD_MAGIC
        with connect(s, token=c.token) as c2:  # resumes at once, the stream continues
            assert c2.resumed
            check_reply(c2.estimate(2.0, poses_at(2)), 2.0, poses_at(2), 2)
        c.close()


def test_junk_from_many_connections_leaves_a_streaming_client_correct():
    rng = np.random.default_rng(7)
    valid = wire.pack_pose_request(0, 1, 1.0, poses_at(1))
    junk = [bytes(rng.integers(0, 256, int(rng.integers(1, 3000)), dtype=np.uint8))
            for _ in range(6)]
    junk += [valid[:k] for k in (1, 23, 24, 123)]  # truncated frames, then EOF
    junk += [wire.pack_hello(1) + valid + valid[:60],
             wire.HEADER.pack(wire.MAGIC, 1, 1, 124, 0, 1, 0) + valid[24:]]

    def attack(data: bytes) -> None:
        with contextlib.suppress(OSError):
            sock = raw(s)
            for i in range(0, len(data), 97):
                sock.sendall(data[i: i + 97])
            sock.shutdown(socket.SHUT_WR)
            read_all(sock)
            sock.close()

    with running(max_sessions=4) as s, connect(s) as good:
        threads = [threading.Thread(target=attack, args=(d,)) for d in junk]
        for th in threads:
            th.start()
        for i in range(1, 61):
            check_reply(good.estimate(i / 90, poses_at(i)), i / 90, poses_at(i), i)
        for th in threads:
            th.join(10)
        # a junk client may see the server's close before the server's loop has counted the
        # reject (seen under load): wait for the count, then ask for exactly one each
        deadline = time.monotonic() + 5.0
        st = good.stats()
        while st.total_rejects < len(junk) and time.monotonic() < deadline:
            time.sleep(0.02)
            st = good.stats()
        assert st.session_frames == 60 and st.session_rejects == 0
        assert st.total_rejects == len(junk)  # each junk connection: exactly one reject


def test_sessions_share_one_model_and_keep_their_own_state(tiny_model):
    from bpg.runtime.estimator import PoseEstimator
    from bpg.runtime.serve.server_sessions import shared_model_factory

    make = shared_model_factory(tiny_model)
    a, b = make(), make()
    assert a._session is b._session is make.template._session  # one model per process
    t, poses, valid = _recording(60)
    ref = PoseEstimator(tiny_model).estimate_sequence(t, poses[:, 0], poses[:, 1], poses[:, 2],
                                                      valid)
    other = poses.copy()
    other[:, 0, 0] += 0.3
    for i in range(len(t)):  # interleaved: b's stream must not leak into a's
        ra = a.step(t[i], poses[i, 0], poses[i, 1], poses[i, 2], valid=tuple(valid[i]))
        b.step(t[i], other[i, 0], other[i, 1], other[i, 2])
        np.testing.assert_allclose(ra.joints, ref.joints[i], atol=1e-5)
    b.fit_body(1.9)  # a body fit is per estimator
    np.testing.assert_array_equal(a.rest_offsets, make.template.rest_offsets)
    assert not np.allclose(b.rest_offsets, a.rest_offsets)


def test_server_default_body_applies_to_every_new_session(tiny_model):
    from bpg.runtime.serve.server_sessions import shared_model_factory

    make = shared_model_factory(tiny_model, height_m=1.5)
    plain = shared_model_factory(tiny_model)()
    with running(factory=make) as s, connect(s) as c:
        c.estimate(1.0, poses_at(1))
        est = s.sessions[c.token].estimator
        assert not np.allclose(est.rest_offsets, plain.rest_offsets)
        fitted = c.body(1.9)  # the session's own fit replaces the default
        np.testing.assert_allclose(fitted.rest_offsets, est.rest_offsets, atol=1e-6)
        rep = c.estimate(2.0, poses_at(2))
        assert rep.flags & 1  # WARMING_UP: BODY started a new stream


# --- several workers (--workers N, SO_REUSEPORT) -----------------------------------------------

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="--workers needs Linux SO_REUSEPORT")


def _children(pid: int) -> list[int]:
    """Live (non-zombie) processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"


@linux_only
def test_cli_workers_serve_clients_and_stop_cleanly_on_sigterm(tiny_model):
    from bpg.runtime.estimator import PoseEstimator

    with cli_server(tiny_model, "--workers", "2", "--max-sessions", "2",
                    "--idle-timeout", "5") as (proc, port):
        workers = _children(proc.pid)
        assert len(workers) == 2
        t, poses, valid = _recording(12)
        ref = PoseEstimator(tiny_model).estimate_sequence(t, poses[:, 0], poses[:, 1],
                                                          poses[:, 2], valid)
        got: dict[int, dict] = {}

        def client(sid: int) -> None:
            with PoseClient("127.0.0.1", port) as c:
                got[sid] = replies_to_arrays(stream(c, t, poses, valid)[0])

        threads = [threading.Thread(target=client, args=(sid,)) for sid in (11, 12)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(30)
        assert sorted(got) == [11, 12]
        for arrays in got.values():  # each session's own stream, whichever worker served it
            np.testing.assert_allclose(arrays["joints"], ref.joints, atol=2e-5)
            np.testing.assert_allclose(arrays["root_trans"], ref.root_trans, atol=2e-5)
            np.testing.assert_array_equal(arrays["flags"], ref.flags)
        out, err = stop_server(proc)
    assert proc.returncode == 0, err
    assert "--- worker 0" in out and "--- worker 1" in out and "exit code 0" in out
    total = next(ln for ln in out.splitlines() if "total of 2 workers: uptime" in ln)
    assert total.endswith(f"frames {2 * len(t)}, rejects 0")
    assert "bpg-serve-worker-metrics" not in out
    assert all(_gone(pid) for pid in workers)


@linux_only
def test_workers_exit_when_the_parent_is_killed(tiny_model):
    with cli_server(tiny_model, "--workers", "2", "--max-sessions", "1") as (proc, _):
        workers = _children(proc.pid)
        assert len(workers) == 2
        proc.kill()  # no chance to forward anything: the workers see their stdin close
        proc.wait()
    deadline = time.monotonic() + 10
    while not all(_gone(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert all(_gone(pid) for pid in workers)


@linux_only
def test_workers_share_one_socket_that_no_stranger_can_bind(tiny_model, tmp_path):
    key = tmp_path / "key"
    key.write_bytes(b"workers-get-it-on-stdin-0123\n")
    with cli_server(tiny_model, "--workers", "2", "--max-sessions", "2",
                    "--secret-file", str(key)) as (proc, port):
        for opt in ("SO_REUSEPORT", "SO_REUSEADDR"):
            stranger = socket.socket()
            stranger.setsockopt(socket.SOL_SOCKET, getattr(socket, opt), 1)
            with pytest.raises(OSError):
                stranger.bind(("127.0.0.1", port))
            stranger.close()
        seen = set()
        with pytest.raises(ServerError):  # each worker checks the secret
            PoseClient("127.0.0.1", port, secret=b"not-the-secret-0123456789")
        for _ in range(6):  # every connection is served by one of the workers
            with PoseClient("127.0.0.1", port, secret=b"workers-get-it-on-stdin-0123") as c:
                c.estimate(1.0, poses_at(1))
                seen.add(c.session_number >> 24)
        assert seen <= {0, 1}
        out, err = stop_server(proc)
    assert proc.returncode == 0, err
    assert "frames 6, rejects 1" in out


def test_load_short_with_two_workers(tiny_model):
    if not sys.platform.startswith("linux"):
        pytest.skip("--workers needs Linux SO_REUSEPORT")
    from bpg.bench.env import describe_run
    from bpg.bench.server_load import markdown, run_load

    r = run_load(clients=2, rate=90.0, duration=1.0, model=tiny_model, workers=2)
    assert r["errors"] == [] and r["server_exit_code"] == 0
    assert r["frames_expected"] == r["sent"] == r["replies"] == 180
    assert r["dropped"] == 0 and r["wrong"] == 0
    assert r["server_processing_us"]["frames"] == 180  # all workers, from the report
    assert len(r["per_worker"]) == 2 and sum(w["frames"] for w in r["per_worker"]) == 180
    assert "bpg serve --workers 2" in markdown({**describe_run("test"), **r})


def test_doc_sample_error_text_is_what_the_server_sends():
    from bpg.runtime.serve import wire_samples

    sample = wire.decode(wire_samples.sample_frames()["error"])
    with running() as s, connect(s) as c:
        c.estimate(1.5, poses_at(1))
        with pytest.raises(ServerError) as ei:
            c.estimate(1.5, poses_at(2))
    assert ei.value.reply.reason == sample.reason and ei.value.code == sample.code


def test_cli_body_fit_default_and_per_client(tmp_path, tiny_model):
    from bpg.runtime.estimator import PoseEstimator

    t, poses, valid = _recording(60)
    rec = _write_recording(tmp_path / "rec.npz", t, poses, valid=valid)
    cli = [sys.executable, "-m", "bpg.runtime.tools.cli", "client", "--input", str(rec), "--rate",
           "0"]
    with cli_server(tiny_model, "--height", "1.8") as (_, port):
        for extra, height, span in (([], 1.8, None),
                                    (["--height", "1.6", "--arm-span", "1.62"], 1.6, 1.62)):
            out = tmp_path / f"out{height}.npz"
            r = subprocess.run([*cli, "--port", str(port), "--out", str(out), *extra],
                               capture_output=True, text=True, timeout=120)
            assert r.returncode == 0, r.stderr
            est = PoseEstimator(tiny_model)
            est.fit_body(height, span)
            ref = est.estimate_sequence(t, poses[:, 0], poses[:, 1], poses[:, 2], valid)
            with np.load(out) as got:
                np.testing.assert_allclose(got["joints"], ref.joints, atol=2e-5)


@linux_only
def test_workers_resume_a_session_whichever_worker_accepts(tiny_model, tmp_path):
    key = tmp_path / "key"
    key.write_bytes(b"handoff-test-secret-0123456789")
    secret = b"handoff-test-secret-0123456789"
    with cli_server(tiny_model, "--workers", "2", "--max-sessions", "2",
                    "--secret-file", str(key)) as (proc, port):
        with PoseClient("127.0.0.1", port, secret=secret) as c:
            token, number = c.token, c.session_number
            c.estimate(1.0, poses_at(1))
        assert token[0] == number >> 24  # the token names the worker holding the session
        for k in range(2, 14):  # new connections; either worker may accept each
            with PoseClient("127.0.0.1", port, token=token, secret=secret) as c:
                assert c.resumed and c.token == token and c.session_number == number
                c.estimate(float(k), poses_at(k))
                assert c.stats().session_frames == k  # one stream, never restarted
        with pytest.raises(ServerError):  # a handed-over connection still proves the secret
            PoseClient("127.0.0.1", port, token=token, secret=b"wrong-wrong-wrong-wrong")
        out, err = stop_server(proc)
    assert proc.returncode == 0, err
    assert "frames 13, rejects" in out
