"""Wire format v1: sizes, round trips, rejects, stream splitting, and the doc's hex samples."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest
from bpg.runtime import wire
from bpg.runtime.wire import ErrorCode, MsgType, WireError

DOC = Path(__file__).resolve().parents[1] / "docs" / "wire-format.md"
rng = np.random.default_rng(0)


def _poses() -> np.ndarray:
    p = rng.normal(size=(3, 7)).astype(np.float32)
    p[:, 3:] /= np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
    return p


def test_frame_sizes_are_the_documented_ones():
    assert wire.HEADER_SIZE == 24
    assert wire.FRAME_SIZE == {1: 124, 2: 668, 3: 128, 4: 24, 5: 112}
    assert max(wire.FRAME_SIZE.values()) <= wire.MAX_FRAME_SIZE


def test_pose_request_round_trip_and_layout():
    p = _poses()
    frame = wire.pack_pose_request(0xDEADBEEF, 0xFFFFFFFF, 12.25, p, valid_mask=5,
                                   request_flags=wire.REQ_RESET)
    assert len(frame) == 124 and frame[:4] == b"BPGW"
    # fixed offsets of the spec
    assert struct.unpack_from("<HHIII", frame, 4) == (1, 1, 124, 0xDEADBEEF, 0xFFFFFFFF)
    assert struct.unpack_from("<d", frame, 24)[0] == 12.25
    assert struct.unpack_from("<II", frame, 32) == (5, 1)
    np.testing.assert_array_equal(np.frombuffer(frame, "<f4", 21, 40).reshape(3, 7), p)
    m = wire.decode(frame)
    assert isinstance(m, wire.PoseRequest)
    assert (m.session_id, m.seq, m.timestamp, m.valid_mask, m.request_flags) == (
        0xDEADBEEF, 0xFFFFFFFF, 12.25, 5, 1)
    assert m.valid == (True, False, True)
    np.testing.assert_array_equal(m.poses, p)
    assert wire.pack(m) == frame


def test_pose_reply_round_trip():
    q = rng.normal(size=(22, 4)).astype(np.float32)
    j = rng.normal(size=(22, 3)).astype(np.float32)
    r = rng.normal(size=3).astype(np.float32)
    frame = wire.pack_pose_reply(3, 4, 1e9 + 0.123456789, 0b101, q, j, r, server_us=512)
    assert len(frame) == 668
    m = wire.decode(frame)
    assert isinstance(m, wire.PoseReply)
    assert (m.session_id, m.seq, m.timestamp, m.flags, m.server_us) == (
        3, 4, 1e9 + 0.123456789, 5, 512)
    np.testing.assert_array_equal(m.local_quat, q)
    np.testing.assert_array_equal(m.joints, j)
    np.testing.assert_array_equal(m.root_trans, r)
    np.testing.assert_array_equal(np.frombuffer(frame, "<f4", 88, 40).reshape(22, 4), q)
    np.testing.assert_array_equal(np.frombuffer(frame, "<f4", 66, 392).reshape(22, 3), j)
    np.testing.assert_array_equal(np.frombuffer(frame, "<f4", 3, 656), r)
    assert wire.pack(m) == frame


def test_error_stats_round_trip():
    e = wire.decode(wire.pack_error(9, 10, ErrorCode.BAD_TIMESTAMP, "x" * 500, 1))
    assert isinstance(e, wire.ErrorReply)
    assert (e.session_id, e.seq, e.code, e.msg_type) == (9, 10, 7, 1)
    assert e.reason == "x" * (wire.REASON_SIZE - 1) and not e.fatal
    s = wire.StatsReply(1, 2, 3.5, 4, 8, 1000, 7, 900, 3,
                        wire.LatencyStats(400.0, 500.0, 900.0, 1500.0),
                        wire.LatencyStats(), connections=5)
    got = wire.decode(wire.pack(s))
    assert got.total_latency == s.total_latency and np.isnan(got.session_latency.p50)
    assert (got.total_frames, got.session_frames, got.connections) == (1000, 900, 5)
    assert isinstance(wire.decode(wire.pack_stats_request(5, 6)), wire.StatsRequest)


def _hdr(**kw) -> bytes:
    f = dict(magic=b"BPGW", version=1, type=1, length=124, sid=1, seq=1)
    f.update(kw)
    return wire.HEADER.pack(f["magic"], f["version"], f["type"], f["length"], f["sid"],
                            f["seq"], 0)


@pytest.mark.parametrize("kw, code, fatal", [
    ({"magic": b"XXXX"}, ErrorCode.BAD_MAGIC, True),
    ({"version": 2}, ErrorCode.BAD_VERSION, True),
    ({"length": 5000}, ErrorCode.OVERSIZED, True),
    ({"length": 10}, ErrorCode.BAD_LENGTH, True),
    ({"length": 200}, ErrorCode.BAD_LENGTH, False),
    ({"type": 99, "length": 40}, ErrorCode.UNKNOWN_TYPE, False),
])
def test_header_rejects(kw, code, fatal):
    with pytest.raises(WireError) as ei:
        wire.parse_header(_hdr(**kw))
    assert ei.value.code == code and ei.value.fatal == fatal


def test_frame_reader_splits_any_chunking():
    frames = [wire.pack_pose_request(1, i, i * 0.01, _poses()) for i in range(1, 6)]
    frames.insert(2, wire.pack_stats_request(1, 99))
    data = b"".join(frames)
    for chunk in (1, 7, 24, 123, 1000):
        r = wire.FrameReader()
        out = []
        for i in range(0, len(data), chunk):
            out.extend(r.feed(data[i: i + chunk]))
        assert [m.seq for m in out] == [1, 2, 99, 3, 4, 5]
        assert r.pending == 0 and r.eof() is None


def test_frame_reader_skips_bad_length_and_unknown_type_then_resyncs():
    good = wire.pack_pose_request(1, 7, 0.5, _poses())
    bad_len = _hdr(length=60) + b"\0" * 36
    unknown = _hdr(type=42, length=30) + b"\1" * 6
    r = wire.FrameReader()
    out = []
    data = bad_len + unknown + good
    for i in range(0, len(data), 5):
        out.extend(r.feed(data[i: i + 5]))
    assert [type(o).__name__ for o in out] == ["WireError", "WireError", "PoseRequest"]
    assert [o.code for o in out[:2]] == [ErrorCode.BAD_LENGTH, ErrorCode.UNKNOWN_TYPE]
    assert out[2].seq == 7


def test_frame_reader_breaks_on_garbage_and_bounds_its_buffer():
    r = wire.FrameReader()
    out = list(r.feed(bytes(rng.integers(0, 256, 4096, dtype=np.uint8))))
    assert len(out) == 1 and out[0].fatal and r.broken and r.pending == 0
    assert list(r.feed(wire.pack_stats_request())) == []  # ignored once broken
    r2 = wire.FrameReader()
    assert list(r2.feed(wire.pack_pose_request(1, 1, 0.0, _poses())[:100])) == []
    assert r2.pending == 100
    err = r2.eof()
    assert err is not None and err.code == ErrorCode.TRUNCATED


def test_check_pose_request():
    ok = wire.PoseRequest(1, 1, 0.0, _poses())
    wire.check_pose_request(ok)
    cases = [
        (wire.PoseRequest(0, 1, 0.0, _poses()), ErrorCode.BAD_SESSION),
        (wire.PoseRequest(1, 1, 0.0, _poses(), valid_mask=8), ErrorCode.INVALID_INPUT),
        (wire.PoseRequest(1, 1, 0.0, _poses(), request_flags=2), ErrorCode.INVALID_INPUT),
        (wire.PoseRequest(1, 1, float("nan"), _poses()), ErrorCode.BAD_TIMESTAMP),
    ]
    for req, code in cases:
        with pytest.raises(WireError) as ei:
            wire.check_pose_request(req)
        assert ei.value.code == code
    p = _poses()
    p[1, 0] = np.nan  # a lost device: passed on to the estimator, not rejected here
    wire.check_pose_request(wire.PoseRequest(1, 1, 0.0, p))


def _doc_samples() -> dict[str, str]:
    text = DOC.read_text()
    blocks = re.findall(r"<!-- sample:(\w+) -->\s*```text\n(.*?)```", text, re.S)
    return {name: body.strip() for name, body in blocks}


def test_doc_hex_samples_match_the_code():
    samples = _doc_samples()
    frames = wire.sample_frames()
    assert set(samples) == set(frames)
    for name, frame in frames.items():
        assert samples[name] == wire.hexdump(frame), f"docs sample {name} is stale"


def test_doc_frame_sizes_match_the_code():
    text = DOC.read_text()
    for t, size in wire.FRAME_SIZE.items():
        assert re.search(rf"\|\s*{int(t)}\s*\|\s*`?{MsgType(t).name}`?\s*\|[^|]*\|\s*{size}\s*\|",
                         text), f"doc table row for {MsgType(t).name} ({size} bytes)"
    for c in ErrorCode:
        assert re.search(rf"\|\s*{int(c)}\s*\|\s*`?{c.name}`?\s*\|", text), c.name


def test_doc_flag_table_matches_the_estimator():
    from bpg.runtime.estimator import PoseFlags

    text = DOC.read_text()
    for f in PoseFlags:
        if f.value:
            bit = f.value.bit_length() - 1
            assert re.search(rf"\|\s*{bit}\s*\|\s*{f.value}\s*\|\s*{f.name}\s*\|", text), f.name


def test_wire_conventions_are_the_runtime_ones():
    from bpg.runtime.conventions import CONVENTIONS

    assert wire.CONVENTIONS == CONVENTIONS


def _describe(items) -> list:
    return [("E", i.code, i.skip) if isinstance(i, WireError) else ("M", wire.pack(i))
            for i in items]


def test_frame_reader_fuzz_chunking_invariant_and_bounded():
    hyp = pytest.importorskip("hypothesis")
    st = pytest.importorskip("hypothesis.strategies")

    parts = st.one_of(
        st.builds(lambda s, q: wire.pack_pose_request(s, q, q * 0.01, np.ones((3, 7))),
                  st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)),
        st.builds(wire.pack_stats_request, st.integers(0, 2**32 - 1)),
        st.binary(max_size=64),
        st.builds(lambda t, n: wire.HEADER.pack(wire.MAGIC, 1, t, n, 1, 1, 0),
                  st.integers(0, 9), st.integers(0, 3000)),
    )

    @hyp.settings(max_examples=150, deadline=None)
    @hyp.given(st.lists(parts, max_size=12), st.lists(st.integers(1, 300), min_size=1))
    def check(pieces, cuts):
        data = b"".join(pieces)
        whole = _describe(wire.FrameReader().feed(data))
        r = wire.FrameReader()
        got, i, k = [], 0, 0
        while i < len(data):
            n = cuts[k % len(cuts)]
            got.extend(_describe(r.feed(data[i: i + n])))
            assert r.pending < wire.MAX_FRAME_SIZE
            i, k = i + n, k + 1
        assert got == whole

    check()
