"""BVH reader and writer: hand-written files, tabs, gzip, errors with line numbers, round trip."""

from __future__ import annotations

import gzip
import os
from pathlib import Path

import numpy as np
import pytest
from bpg.runtime.io.bvh import BVHError, parse_bvh, read_bvh, smpl_bvh_to_motion, write_bvh
from bpg.runtime.io.motion import Motion
from bpg.runtime.rotations import (
    axis_angle_to_matrix,
    euler_to_matrix,
    matrix_to_euler,
    matrix_to_quat,
)
from bpg.runtime.skeleton import NUM_JOINTS

# Two joints: a root with 6 channels, a child with 6 channels whose position channels replace
# its OFFSET, and an End Site. Line numbers matter for the error tests below.
TINY = """HIERARCHY
ROOT root
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT child
  {
    OFFSET 10 0 0
    CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
1 2 3 0 0 0 10 0 0 90 0 0
0 0 0 0 90 0 0 20 0 0 0 0
"""


def test_tiny_hierarchy_and_fk() -> None:
    b = parse_bvh(TINY, "tiny.bvh")
    assert b.names == ["root", "child"]
    assert b.parents.tolist() == [-1, 0]
    assert b.channels[1] == ("Xposition", "Yposition", "Zposition",
                             "Zrotation", "Xrotation", "Yrotation")
    assert b.channel_index.tolist() == [0, 6]
    assert b.frames.shape == (2, 12)
    assert b.fps == pytest.approx(30.0, rel=1e-5)
    np.testing.assert_allclose(b.end_sites[1], [0, 5, 0])
    g, p = b.world()
    # frame 0: root at (1,2,3), no rotation; child translation (10,0,0)
    np.testing.assert_allclose(p[0], [[1, 2, 3], [11, 2, 3]], atol=1e-12)
    # child rotated 90 deg about Z
    np.testing.assert_allclose(g[0, 1], euler_to_matrix(np.array([90.0, 0, 0]), "ZXY"))
    # frame 1: root rotated 90 about X, child's position channel says (0, 20, 0) -> world z
    np.testing.assert_allclose(p[1, 1], [0, 0, 20], atol=1e-12)


def test_tabs_trailing_spaces_crlf_and_gzip(tmp_path: Path) -> None:
    text = TINY.replace("  ", "\t").replace("\n", " \t\r\n")
    ref = parse_bvh(TINY)
    plain = tmp_path / "t.bvh"
    plain.write_text(text)
    gz = tmp_path / "t.bvh.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    for f in (plain, gz):
        b = read_bvh(f)
        assert b.names == ref.names
        np.testing.assert_array_equal(b.frames, ref.frames)


def test_multi_member_gzip(tmp_path: Path) -> None:
    half = len(TINY) // 2
    f = tmp_path / "multi.bvh.gz"
    f.write_bytes(gzip.compress(TINY[:half].encode()) + gzip.compress(TINY[half:].encode()))
    np.testing.assert_array_equal(read_bvh(f).frames, parse_bvh(TINY).frames)


def _err(text: str) -> BVHError:
    with pytest.raises(BVHError) as ei:
        parse_bvh(text, "bad.bvh")
    return ei.value


def test_truncated_motion_names_file_and_line() -> None:
    lines = TINY.splitlines()
    e = _err("\n".join(lines[:-1]) + "\n")  # one frame missing
    assert e.path == "bad.bvh" and "truncated" in str(e)
    assert e.line == len(lines) - 1
    assert str(e).startswith("bad.bvh:")


def test_short_frame_line_number() -> None:
    lines = TINY.splitlines()
    lines[19] = "1 2 3 0 0 0 10 0 0 90"
    e = _err("\n".join(lines))
    assert e.line == 20 and "10 values, expected 12" in str(e)


def test_bad_number_line_number() -> None:
    lines = TINY.splitlines()
    lines[19] = lines[19].replace("20", "2o")
    e = _err("\n".join(lines))
    assert e.line == 20 and "not a number" in str(e)


def test_nan_value_rejected() -> None:
    lines = TINY.splitlines()
    lines[19] = lines[19].replace("20", "nan")
    assert _err("\n".join(lines)).line == 20


def test_hierarchy_errors() -> None:
    lines = TINY.splitlines()
    assert _err("\n".join(lines[:9])).line == 9  # ends inside the hierarchy
    bad = list(lines)
    bad[7] = "    OFFSET 10 0"
    e = _err("\n".join(bad))
    assert e.line == 8 and "OFFSET" in str(e)
    bad = list(lines)
    bad[8] = "    CHANNELS 6 Xposition Yposition"
    assert _err("\n".join(bad)).line == 9
    assert _err("hello\n").line == 1
    bad = list(lines)
    bad[16] = "Frames: many"
    assert _err("\n".join(bad)).line == 17
    bad = list(lines)
    del bad[14]  # the root's closing brace
    assert "MOTION before the hierarchy is closed" in str(_err("\n".join(bad)))


def test_extra_frame_rejected() -> None:
    e = _err(TINY + "0 0 0 0 0 0 0 0 0 0 0 0\n")
    assert e.line == 21 and "more frame lines" in str(e)


def test_truncated_gzip(tmp_path: Path) -> None:
    data = gzip.compress((TINY * 1).encode())
    f = tmp_path / "cut.bvh.gz"
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(BVHError) as ei:
        read_bvh(f)
    assert str(f) in str(ei.value) and ei.value.line is not None
    with pytest.raises(BVHError, match="no such file"):
        read_bvh(tmp_path / "missing.bvh")


def test_matrix_to_euler_round_trip() -> None:
    rng = np.random.default_rng(1)
    for order in ("ZXY", "XYZ", "ZYX", "YXZ", "XZY", "YZX"):
        e = rng.uniform(-180, 180, (500, 3))
        e[:, 1] = rng.uniform(-90, 90, 500)
        e[:3, 1], e[3:6, 1] = 90.0, -90.0  # gimbal lock
        m = euler_to_matrix(e, order)
        back = matrix_to_euler(m, order)
        np.testing.assert_allclose(euler_to_matrix(back, order), m, atol=1e-9)
        ok = np.abs(np.abs(e[:, 1]) - 90) > 1e-3
        np.testing.assert_allclose(back[ok], e[ok], atol=1e-7)
    m32 = euler_to_matrix(rng.uniform(-80, 80, (100, 3)), "ZXY").astype(np.float32)
    back = matrix_to_euler(m32, "ZXY")
    assert back.dtype == np.float32
    np.testing.assert_allclose(euler_to_matrix(back, "ZXY"), m32, atol=1e-5)
    with pytest.raises(ValueError):
        matrix_to_euler(np.eye(3), "XYX")


def _random_motion(t: int = 7) -> Motion:
    rng = np.random.default_rng(3)
    aa = rng.normal(scale=0.8, size=(t, NUM_JOINTS, 3))
    off = rng.normal(scale=0.1, size=(NUM_JOINTS, 3))
    off[0] = 0
    return Motion(
        local_quat=matrix_to_quat(axis_angle_to_matrix(aa)),
        root_trans=rng.normal(size=(t, 3)),
        offsets=off,
        fps=30.0,
        name="rand",
    )


def test_write_bvh_round_trip(tmp_path: Path) -> None:
    m = _random_motion()
    path = write_bvh(tmp_path / "out.bvh", m)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
    b = read_bvh(path)
    assert len(b.names) == NUM_JOINTS and b.num_frames == m.num_frames
    back = smpl_bvh_to_motion(b)
    _, p0 = m.global_pose()
    _, p1 = back.global_pose()
    np.testing.assert_allclose(p1, p0, atol=1e-5)  # 6 decimals in cm
    # the BVH's own FK (centimetres) gives the same joint positions too
    _, pb = b.world()
    idx = [b.index(n) for n in ("pelvis", "left_wrist", "head", "right_foot")]
    np.testing.assert_allclose(pb[:, idx] / 100.0, p0[:, [0, 20, 15, 11]], atol=1e-5)
    assert back.fps == pytest.approx(30.0, rel=1e-6)
