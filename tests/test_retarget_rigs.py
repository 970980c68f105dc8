"""Generic BVH retarget (bpg.runtime.io.retarget): every built-in rig family onto SMPL-22.

Generated files (tests/_rig_synth.py) of each family carry a non-T zero pose, random known
rotations, known bone lengths, their own axes, unit and a non-30 frame rate; the truth comes
from the generator's own FK. Real CMU clips from ../shared/data/cmu-acrnn when present.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
from _rig_synth import FAMILIES, generate
from bpg.bench.fixtures import save_tiny_model
from bpg.runtime.io import bandai, retarget
from bpg.runtime.io.bvh import parse_bvh, read_bvh
from bpg.runtime.io.motion import MotionFormatError
from bpg.runtime.rotations import geodesic_angle
from bpg.runtime.skeleton import JOINT_NAMES, SENSOR_JOINTS
from bpg.runtime.tools.cli import main

_DEFAULT_SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
CMU = Path(os.environ.get("BPG_SHARED_DATA", _DEFAULT_SHARED)) / "cmu-acrnn"
SAMPLE = (Path(__file__).resolve().parents[1] / "runtime" / "assets"
          / "sample_dataset-1_walk_happy_001.bvh.gz")
MM = 1e-3


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return save_tiny_model(tmp_path_factory.mktemp("m") / "tiny.onnx", window=8, fps=30.0)


def _fk_errors(motion, truth: dict) -> dict[str, float]:
    _, pos = motion.global_pose(np.float64)
    return {k: float(np.linalg.norm(pos[:, JOINT_NAMES.index(k)] - v, axis=-1).max())
            for k, v in truth.items()}


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_generated_rig_fk_units_fps(family: str) -> None:
    """Detected rig, unit and fps; FK of the retarget == the file's joints within 1 mm."""
    fam = FAMILIES[family]()
    g = generate(fam, seed=3)
    bvh = parse_bvh(g.text, f"{family}.bvh")
    motion, info = retarget.retarget_bvh(bvh)
    assert info.rig == family
    assert info.units == fam.unit and info.scale == pytest.approx(fam.scale)
    assert motion.fps == fam.fps and fam.fps != 30.0
    assert np.allclose(info.r0, fam.axes.T)
    assert len(g.truth) == 22  # every SMPL joint, synthesized ones included
    err = _fk_errors(motion, g.truth)
    assert max(err.values()) < 1 * MM, err
    worst, _, _ = retarget.retarget_error(bvh, motion, info)
    assert worst < 1 * MM
    assert info.moving_unmapped == {} and info.dropped == []


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_generated_rig_tpose_devices_identity(family: str) -> None:
    """Frame 0 is the rig's T-pose (its zero-pose swings undone): the head, both wrists
    and the pelvis come out as identity rotations; the check command agrees."""
    g = generate(FAMILIES[family](), seed=4)
    bvh = parse_bvh(g.text, f"{family}.bvh")
    motion, info = retarget.retarget_bvh(bvh)
    rot, _ = motion.global_pose(np.float64)
    for j in (0, *SENSOR_JOINTS):
        assert np.degrees(geodesic_angle(rot[0, j], np.eye(3))) < 1e-4, JOINT_NAMES[j]
    # the zero pose is not a T-pose: some device is far from identity there
    zero = dataclasses.replace(bvh, frames=np.zeros_like(bvh.frames[:1]))
    zero.frames[0, :3] = bvh.offsets[0]
    zm, _ = retarget.retarget_bvh(zero, info.rig, units=info.units)
    zr, _ = zm.global_pose(np.float64)
    far = max(np.degrees(geodesic_angle(zr[0, j], np.eye(3))) for j in SENSOR_JOINTS)
    assert (far > 5.0) == (family != "mixamo")  # mixamo's zero pose is a T-pose
    check = retarget.tpose_check(bvh, info)
    assert max(check.device_deg.values()) < 1e-6 and check.worst_bone_deg < 1e-4


def test_units_follow_the_file() -> None:
    """Same rig in metres and in centimetres: detected; an override wins; nonsense refused."""
    for unit, scale in (("m", 1.0), ("mm", 0.001)):
        fam = dataclasses.replace(FAMILIES["cmu-daz"](), unit=unit, scale=scale)
        g = generate(fam, seed=5)
        m, info = retarget.retarget_bvh(parse_bvh(g.text, "x.bvh"))
        assert info.units == unit
        assert max(_fk_errors(m, g.truth).values()) < 1 * MM
    fam = dataclasses.replace(FAMILIES["mixamo"](), unit="m", scale=1e-5)  # 10 um units
    bvh = parse_bvh(generate(fam).text, "tiny.bvh")
    with pytest.raises(retarget.UnitError, match="--units"):
        retarget.retarget_bvh(bvh)
    with pytest.raises(MotionFormatError, match="units must be metres"):  # a 142 m body
        retarget.retarget_bvh(bvh, units="mm")
    inch = parse_bvh(generate(dataclasses.replace(fam, unit="in", scale=0.0254)).text, "i.bvh")
    assert retarget.retarget_bvh(inch)[1].units == "in"
    _, info = retarget.retarget_bvh(inch, units="cmu")  # the override wins
    assert info.units == "cmu" and info.size_m == pytest.approx(1.42 / 0.45, rel=0.01)


def test_resampled_to_the_model_rate(tmp_path: Path) -> None:
    """120 fps -> 30 fps by resample.py: every 4th source frame, same duration."""
    fam = FAMILIES["cmu-daz"]()
    g = generate(fam, frames=40, seed=6)
    path = tmp_path / "daz.bvh"
    path.write_text(g.text)
    full, info = retarget.retarget_bvh(read_bvh(path))
    at_30 = retarget.resample_motion(full, 30.0)
    assert info.fps == 120.0 and full.num_frames == 41 and at_30.fps == 30.0
    assert at_30.num_frames == 11
    assert np.allclose(at_30.root_trans, full.root_trans[::4], atol=1e-6)
    q, q_every_4th = at_30.local_quat, full.local_quat[::4]
    assert np.allclose(np.abs((q * q_every_4th).sum(-1)), 1.0, atol=1e-5)


def test_rotating_unmapped_joint_is_reported() -> None:
    """A rotating joint between two mapped ones breaks exactness: reported, and measured."""
    g = generate(FAMILIES["cmu-motionbuilder"](), seed=7, moving=("LHipJoint",))
    bvh = parse_bvh(g.text, "mb.bvh")
    m, info = retarget.retarget_bvh(bvh)
    assert "LHipJoint" in info.moving_unmapped
    assert "LHipJoint" in retarget.describe(info)
    err, joint, _ = retarget.retarget_error(bvh, m, info)
    assert err > 1 * MM and joint.startswith("left_")


def _renamed(text: str, pairs: dict[str, str]) -> str:
    lines = []
    for ln in text.splitlines():
        toks = ln.split()
        if toks and toks[0] in ("ROOT", "JOINT") and toks[1] in pairs:
            ln = ln.replace(toks[1], pairs[toks[1]])
        lines.append(ln)
    return "\n".join(lines) + "\n"


def test_unknown_rig_error_lists_rigs_and_docs() -> None:
    g = generate(FAMILIES["mixamo"]())
    text = g.text.replace("mixamorig:Hips", "Pelvis_Bone")
    bvh = parse_bvh(text, "odd.bvh")
    with pytest.raises(retarget.UnknownRigError) as e:
        retarget.retarget_bvh(bvh)
    msg = str(e.value)
    for name in ("bandai", "cmu-daz", "cmu-motionbuilder", "cmu-3dsmax", "mixamo",
                 "docs/own-mocap.md", "--rig"):
        assert name in msg
    with pytest.raises(retarget.RigError, match="not a mixamo rig"):
        retarget.retarget_bvh(bvh, "mixamo")
    with pytest.raises(retarget.RigError, match="unknown rig"):
        retarget.get_rig("no-such-rig")


def test_user_rig_map_file(tmp_path: Path, capsys, model: Path) -> None:
    """A rig the built-ins do not know, read through a small map file (--rig FILE)."""
    base = json.loads((retarget.RIG_DIR / "mixamo.json").read_text())
    g = generate(FAMILIES["mixamo"](), seed=8)
    names = [ln.split()[1] for ln in g.text.splitlines() if ln.split()[:1] in (["ROOT"],
                                                                             ["JOINT"])]
    pairs = {n: "Bip_" + n.split(":")[-1].replace("Left", "L").replace("Right", "R")
             for n in names}
    bvh_path = tmp_path / "custom.bvh"
    bvh_path.write_text(_renamed(g.text, pairs))
    user = {"name": "my-rig", "title": "renamed Mixamo",
            "joints": {k: "Bip_" + v.replace("Left", "L").replace("Right", "R")
                       for k, v in base["joints"].items()},
            "aim": {"left_wrist": ["Bip_LHandMiddle1"], "right_wrist": ["Bip_RHandMiddle1"]},
            "ignore": ["Bip_*Thumb*", "Bip_HeadTop_End", "Bip_*Toe_End"]}
    map_path = tmp_path / "my-rig.json"
    map_path.write_text(json.dumps(user))
    bvh = read_bvh(bvh_path)
    with pytest.raises(retarget.UnknownRigError):
        retarget.retarget_bvh(bvh)
    m, info = retarget.retarget_bvh(bvh, str(map_path))
    assert info.rig == "my-rig" and info.dropped == []
    assert max(_fk_errors(m, g.truth).values()) < 1 * MM
    rc = main(["run", "--input", str(bvh_path), "--model", str(model), "--rig",
               str(map_path), "--out", str(tmp_path / "p.npz")])
    assert rc == 0 and "rig my-rig" in capsys.readouterr().out
    # a broken map is a typed error naming the file
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "x", "joints": {"pelvis": "Hips"}}))
    with pytest.raises(retarget.RigError, match="bad.json.*neither mapped nor synthesized"):
        retarget.get_rig(str(bad))
    bad.write_text("{not json")
    with pytest.raises(retarget.RigError, match="not a readable JSON"):
        retarget.get_rig(str(bad))


def test_builtin_maps_load_and_bandai_stays_exact() -> None:
    """All built-in maps parse; the Bandai rig goes through bandai.retarget bit for bit."""
    assert set(retarget.builtin_rigs()) == {"bandai", "cmu-daz", "cmu-motionbuilder",
                                             "cmu-3dsmax", "mixamo"}
    bvh = read_bvh(SAMPLE)
    m, info = retarget.retarget_bvh(bvh)
    ref = bandai.load_bandai(SAMPLE)
    assert info.rig == "bandai" and info.units == "cm"
    m2, _ = retarget.retarget_bvh(bvh, name=ref.name, source=ref.source)
    for k in ("local_quat", "root_trans", "offsets"):
        assert np.array_equal(getattr(m2, k), getattr(ref, k))
    assert m2.licence == ref.licence and m2.fps == ref.fps
    err, _, _ = retarget.retarget_error(bvh, m, info)
    assert err < 1 * MM
    with pytest.raises(retarget.RigError, match="centimetres"):
        retarget.retarget_bvh(bvh, units="m")


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_bpg_run_on_generated_rig(family: str, tmp_path: Path, capsys, model: Path) -> None:
    g = generate(FAMILIES[family](), frames=20, seed=9)
    path = tmp_path / f"{family}.bvh"
    path.write_text(g.text)
    rc = main(["run", "--input", str(path), "--model", str(model),
               "--out", str(tmp_path / "pred.npz")])
    out = capsys.readouterr().out
    assert rc == 0 and f"rig {family}" in out
    # mixamo's zero pose is a T-pose, so its T-pose frame 0 is a bind pose: dropped, said so
    n = 20 if family == "mixamo" else 21
    assert ("dropped 1 leading frames" in out) == (family == "mixamo")
    with np.load(tmp_path / "pred.npz") as z:
        assert z["joints"].shape == (n, 22, 3) and np.isfinite(z["joints"]).all()


# ------------------------------------------------------------------------- real CMU clips

def _cmu_files(n: int | None) -> list[Path]:
    files = sorted(CMU.rglob("*.bvh.gz"))
    if not files:
        pytest.skip(f"no CMU clips under {CMU} (set BPG_SHARED_DATA to the shared data)")
    return files if n is None else files[:: max(1, len(files) // n)][:n]


def _check_cmu(path: Path) -> None:
    bvh = read_bvh(path)
    m, info = retarget.retarget_bvh(bvh)
    assert info.rig == "cmu-daz" and info.units == "cm" and m.fps == 120.0
    assert 1.2 < info.size_m < 1.8 and info.moving_unmapped == {}
    assert info.synthesized == ["spine3", "left_foot", "right_foot"]
    err, joint, frame = retarget.retarget_error(bvh, m, info)
    assert err < 1 * MM, (path, joint, frame)
    check = retarget.tpose_check(bvh, info)
    assert max(check.device_deg.values()) < 1e-6 and check.worst_bone_deg < 1e-4
    assert info.bind_frames == 1  # every clip starts with a rest frame
    trimmed, n = retarget.trim_bind_pose(m, info)
    assert 1 <= n <= 10 and trimmed.num_frames == m.num_frames - n
    # the rest skeleton is upright: head above pelvis, feet below, arms level
    from bpg.runtime.kinematics import rest_positions

    rest = rest_positions(m.offsets)
    assert rest[15, 1] > 0.5 and rest[10, 1] < -0.7
    assert abs(rest[20, 1] - rest[16, 1]) < 1e-6 and rest[20, 0] > 0.4


def test_real_cmu_clips() -> None:
    for f in _cmu_files(2):
        _check_cmu(f)


@pytest.mark.slow
def test_real_cmu_all_clips() -> None:
    for f in _cmu_files(None):
        _check_cmu(f)


def test_bpg_run_real_cmu(tmp_path: Path, capsys, model: Path) -> None:
    f = _cmu_files(1)[0]
    assert main(["run", "--input", str(f), "--model", str(model),
                 "--out", str(tmp_path / "p.npz")]) == 0
    out = capsys.readouterr().out
    assert "rig cmu-daz, units cm" in out and "dropped" in out


def test_odd_rigs_give_typed_errors_or_finite_motion() -> None:
    """Zeroed / rescaled / mirrored offsets, renamed joints, huge angles, other channel
    orders: a typed error or a finite Motion, never another exception or a warning."""
    import random
    import warnings

    from bpg.runtime.io.bvh import BVHError

    rng = random.Random(15)
    texts = [generate(f(), 4, seed=i).text for i, f in enumerate(FAMILIES.values())]
    outcomes = {"ok": 0, "typed": 0}
    for _ in range(60):
        lines = rng.choice(texts).split("\n")
        op, k = rng.randrange(4), rng.choice([0.0, 1e-6, 1e6, -1.0])
        for i, ln in enumerate(lines):
            toks = ln.split()
            if op == 0 and toks[:1] == ["OFFSET"] and rng.random() < 0.4:
                lines[i] = " ".join(["OFFSET"] + [repr(float(x) * k) for x in toks[1:]])
            elif op == 1 and toks[:1] == ["JOINT"] and rng.random() < 0.2:
                lines[i] = ln + "X"
            elif op == 2 and toks and toks[0][0] in "-0123456789" and rng.random() < 0.3:
                lines[i] = " ".join(repr(float(x) * 1e4) for x in toks)
            elif op == 3 and "Zrotation Xrotation Yrotation" in ln:
                lines[i] = ln.replace("Zrotation Xrotation Yrotation",
                                      "Xrotation Zrotation Yrotation")
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                bvh = parse_bvh("\n".join(lines), "odd.bvh")
                m, info = retarget.retarget_bvh(bvh)
                retarget.retarget_error(bvh, m, info)
                retarget.tpose_check(bvh, info)
                assert np.isfinite(m.local_quat).all() and np.isfinite(m.offsets).all()
                outcomes["ok"] += 1
            except (BVHError, retarget.RigError, MotionFormatError):
                outcomes["typed"] += 1
    assert outcomes["ok"] > 0 and outcomes["typed"] > 0
