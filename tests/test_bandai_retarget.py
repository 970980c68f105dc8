"""Bandai -> SMPL-22 retarget: exact joint positions on real files, T-pose rest, upright pelvis."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from bpg.runtime.io import bandai
from bpg.runtime.io.bvh import read_bvh, smpl_bvh_to_motion, write_bvh
from bpg.runtime.kinematics import rest_positions
from bpg.runtime.metadata import BANDAI_ATTRIBUTION
from bpg.runtime.rotations import geodesic_angle, heading_angle, quat_to_matrix, yaw_matrix
from bpg.runtime.skeleton import JOINT_NAMES

_DEFAULT_SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
SHARED = Path(os.environ.get("BPG_SHARED_DATA", _DEFAULT_SHARED))
BANDAI = SHARED / "bandai-namco-motion"


def _files(dataset: str, n: int = 3) -> list[Path]:
    files = sorted((BANDAI / dataset).rglob("*.bvh*"))
    if not files:
        pytest.skip(f"no Bandai files under {BANDAI / dataset} (set BPG_SHARED_DATA)")
    step = max(1, len(files) // n)
    return files[::step][:n]


def _sample() -> list[Path]:
    if not BANDAI.is_dir():
        pytest.skip(f"{BANDAI} absent (set BPG_SHARED_DATA to the shared data folder)")
    return _files("dataset-1") + _files("dataset-2")


def test_positions_exact_on_real_files() -> None:
    """Every frame, all 21 mapped joints: Motion FK == BVH FK within 1 mm."""
    for f in _sample():
        bvh = read_bvh(f)
        m = bandai.load_bandai(f)
        assert m.num_frames == bvh.num_frames and m.fps == 30.0
        assert m.licence == BANDAI_ATTRIBUTION and m.source.startswith("bandai-namco/dataset-")
        np.testing.assert_array_equal(m.offsets[0], 0)
        ref = bandai.bandai_positions(bvh)
        _, pos = m.global_pose()
        err = np.linalg.norm(pos - ref, axis=-1)[:, list(bandai.MAPPED_JOINTS)]
        assert np.isfinite(err).all()
        assert err.max() < 1e-3, f"{f.name}: {err.max() * 1e3:.3f} mm"
        np.testing.assert_allclose(m.root_trans, ref[:, 0], atol=1e-5)
        # spine3 sits halfway between spine2 (Chest) and neck
        np.testing.assert_allclose(pos[:, 9], 0.5 * (ref[:, 6] + ref[:, 12]), atol=1e-5)


def test_rest_pose_is_t_pose() -> None:
    f = _sample()[0]
    rest = rest_positions(bandai.load_bandai(f).offsets)
    p = dict(zip(JOINT_NAMES, rest, strict=True))

    def unit(a: str, b: str) -> np.ndarray:
        v = p[b] - p[a]
        return v / np.linalg.norm(v)

    for a, b, d in [
        ("pelvis", "spine1", (0, 1, 0)), ("spine1", "spine2", (0, 1, 0)),
        ("spine2", "neck", (0, 1, 0)), ("neck", "head", (0, 1, 0)),
        ("left_shoulder", "left_elbow", (1, 0, 0)), ("left_elbow", "left_wrist", (1, 0, 0)),
        ("right_shoulder", "right_elbow", (-1, 0, 0)),
        ("right_elbow", "right_wrist", (-1, 0, 0)),
        ("left_collar", "left_shoulder", (1, 0, 0)),
        ("right_collar", "right_shoulder", (-1, 0, 0)),
        ("left_hip", "left_knee", (0, -1, 0)), ("left_knee", "left_ankle", (0, -1, 0)),
        ("right_hip", "right_knee", (0, -1, 0)), ("right_knee", "right_ankle", (0, -1, 0)),
        ("left_ankle", "left_foot", (0, 0, 1)), ("right_ankle", "right_foot", (0, 0, 1)),
    ]:
        assert np.dot(unit(a, b), d) > np.cos(np.deg2rad(2.0)), (a, b, unit(a, b))
    assert p["left_hip"][0] > 0.03 and p["right_hip"][0] < -0.03  # left on +X
    assert p["head"][1] > 0.4 and p["left_ankle"][1] < -0.7  # Y up


def test_standing_frame_pelvis_upright_and_limbs_natural() -> None:
    f = BANDAI / bandai.REFERENCE_FRAME[0]
    if not f.is_file():
        pytest.skip(f"{f} absent")
    m = bandai.load_bandai(f)
    g, _ = m.global_pose()
    k = bandai.REFERENCE_FRAME[1]
    tilt = geodesic_angle(yaw_matrix(heading_angle(g[k, 0])), g[k, 0])
    assert np.degrees(tilt) < 10.0
    # a standing frame's local rotations are moderate (arms hang: ~90 deg at the shoulders)
    ang = np.degrees(geodesic_angle(np.eye(3), quat_to_matrix(m.local_quat[k].astype(float))))
    assert ang[1:].max() < 120.0


def test_hard_coded_corrections_match_derivation() -> None:
    rel, frame = bandai.REFERENCE_FRAME
    f = BANDAI / rel
    if not f.is_file():
        pytest.skip(f"{f} (the derivation's reference file) absent")
    c = bandai.derive_corrections(read_bvh(f), frame, head_twist_deg=bandai.HEAD_TWIST_DEG)
    np.testing.assert_allclose(c, bandai.corrections(), atol=1e-8)
    q = bandai.CORRECTION_QUAT
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-8)
    walks = sorted((BANDAI / "dataset-1" / "data").glob("dataset-1_walk_[a-z]*.bvh*"))[:6]
    if walks:  # with the correction, the head faces the walking direction on average
        assert abs(bandai.walk_head_offset(walks, bandai.corrections())) < 5.0


def test_write_bvh_of_retargeted_motion_reproduces_joints(tmp_path: Path) -> None:
    f = _sample()[-1]
    bvh = read_bvh(f)
    m = bandai.retarget(bvh)
    back = smpl_bvh_to_motion(read_bvh(write_bvh(tmp_path / "x.bvh", m)))
    _, pos = back.global_pose()
    ref = bandai.bandai_positions(bvh)
    err = np.linalg.norm(pos - ref, axis=-1)[:, list(bandai.MAPPED_JOINTS)]
    assert err.max() < 1e-3


def test_wrong_skeleton_is_a_typed_error() -> None:
    from bpg.runtime.io.bvh import parse_bvh

    text = "HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
    text += "}\nMOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0\n"
    with pytest.raises(bandai.RetargetError, match="not a Bandai Namco skeleton"):
        bandai.retarget(parse_bvh(text, "a.bvh"))


def test_source_name() -> None:
    assert bandai.source_name("/x/dataset-2/data/dataset-2_walk_a_001.bvh.gz") == (
        "dataset-2", "dataset-2_walk_a_001")
    assert bandai.source_name("y.bvh") == ("unknown", "y")
