"""AMASS (SMPL+H G) preparation on synthetic body-model and sequence files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
smplx = pytest.importorskip("smplx")

from bpg.models import amass  # noqa: E402
from bpg.runtime.io.motion import Motion  # noqa: E402
from bpg.runtime.rotations import axis_angle_to_matrix, quat_to_matrix  # noqa: E402
from bpg.runtime.skeleton import PARENTS  # noqa: E402

N_JOINTS_SMPLH = 52
VERTS_PER_JOINT = 5


def _smplh_parents() -> list[int]:
    """SMPL+H's 52 parents: SMPL's first 22, then 3-joint fingers on each wrist."""
    parents = list(PARENTS)
    for wrist, base in ((20, 22), (21, 37)):
        for f in range(5):
            j0 = base + 3 * f
            parents += [wrist, j0, j0 + 1]
    assert len(parents) == N_JOINTS_SMPLH
    return parents


def make_body_model(path: Path, n_shape: int = 16, seed: int = 0, drop: str | None = None,
                    pelvis_y: float = -0.22) -> dict[str, np.ndarray]:
    """A small SMPL+H-format npz (AMASS style: no hand PCA keys), joints ~ a human skeleton."""
    rng = np.random.default_rng(seed)
    parents = _smplh_parents()
    joints = np.zeros((N_JOINTS_SMPLH, 3))
    joints[0] = (0.003, pelvis_y, 0.028)
    for j in range(1, N_JOINTS_SMPLH):
        joints[j] = joints[parents[j]] + rng.normal(0.0, 0.12, 3)
    nv = N_JOINTS_SMPLH * VERTS_PER_JOINT
    owner = np.repeat(np.arange(N_JOINTS_SMPLH), VERTS_PER_JOINT)
    v_template = joints[owner] + rng.normal(0.0, 0.03, (nv, 3))
    j_reg = np.zeros((N_JOINTS_SMPLH, nv))
    j_reg[owner, np.arange(nv)] = 1.0 / VERTS_PER_JOINT
    weights = np.zeros((nv, N_JOINTS_SMPLH))
    weights[np.arange(nv), owner] = 0.7
    weights[np.arange(nv), [parents[o] if o else 0 for o in owner]] += 0.3
    kintree = np.array([parents, list(range(N_JOINTS_SMPLH))], dtype=np.int64)
    kintree[0, 0] = 4294967295  # as in the released files
    data = {
        "v_template": v_template,
        "shapedirs": rng.normal(0.0, 0.01, (nv, 3, n_shape)),
        "posedirs": rng.normal(0.0, 0.001, (nv, 3, 9 * (N_JOINTS_SMPLH - 1))),
        "J_regressor": j_reg,
        "weights": weights,
        "kintree_table": kintree,
        "f": rng.integers(0, nv, (100, 3)).astype(np.uint32),
    }
    if drop:
        data.pop(drop)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **data)
    return data


def make_sequence(path: Path, n: int, fps: float, gender, seed: int = 1,
                  smooth: bool = False, betas: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """A synthetic AMASS SMPL+H G npz. ``smooth``: known constant-axis rotations in time."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fps
    poses = np.zeros((n, 156))
    if smooth:
        poses[:, 2] = 0.8 * t  # root: about AMASS's z (up) axis, 0.8 rad/s
        poses[:, 3 * 18 + 1] = 1.5 * t  # left elbow: about y, 1.5 rad/s
        trans = np.stack([0.5 * t, 0.2 * t, 0.9 + 0.0 * t], -1)
    else:
        poses[:, :66] = rng.normal(0.0, 0.4, (n, 66))
        poses[:, 66:] = rng.normal(0.0, 0.2, (n, 90))
        trans = rng.normal(0.0, 1.0, (n, 3)) + (0.0, 0.0, 1.0)
    if betas is None:
        betas = rng.normal(0.0, 1.0, 16)
    data = {
        "poses": poses,
        "trans": trans,
        "betas": betas,
        "gender": gender,
        "mocap_framerate": np.array(fps),
        "dmpls": np.zeros((n, 8)),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **data)
    return data


def smplx_joints(model, data: dict[str, np.ndarray], n_betas: int = 0) -> np.ndarray:
    """smplx forward of a sequence: first 22 joints, AMASS Z-up world, (N, 22, 3)."""
    p = torch.tensor(data["poses"], dtype=torch.float64)
    n = len(p)
    nb = model.num_betas
    betas = torch.zeros(n, nb, dtype=torch.float64)
    if n_betas:
        betas[:, :n_betas] = torch.tensor(data["betas"][:n_betas])
    with torch.no_grad():
        out = model(
            betas=betas,
            global_orient=p[:, :3],
            body_pose=p[:, 3:66],
            left_hand_pose=torch.zeros(n, 45, dtype=torch.float64),
            right_hand_pose=torch.zeros(n, 45, dtype=torch.float64),
            transl=torch.tensor(data["trans"], dtype=torch.float64),
        )
    return out.joints[:, :22].numpy()


def to_yup(p: np.ndarray) -> np.ndarray:
    return p @ amass.R_ZUP_TO_YUP.T


@pytest.fixture
def setup(tmp_path: Path):
    bm = tmp_path / "body_models"
    male = make_body_model(bm / "smplh" / "male" / "model.npz", seed=0)
    female = make_body_model(bm / "smplh" / "female" / "model.npz", seed=5, pelvis_y=-0.20)
    root = tmp_path / "amass"
    seqs = {
        "CMU/01/01_01_poses.npz": make_sequence(
            root / "CMU/01/01_01_poses.npz", 41, 120.0, np.array("male"), seed=1),
        "CMU/02/02_01_poses.npz": make_sequence(
            root / "CMU/02/02_01_poses.npz", 30, 59.94, np.array(b"female"), seed=2),
        "BMLrub/s1/walk_poses.npz": make_sequence(
            root / "BMLrub/s1/walk_poses.npz", 241, 120.00004577636719, np.array("female"),
            seed=3),
    }
    (root / "CMU/01").mkdir(parents=True, exist_ok=True)
    np.savez(root / "CMU/01/shape.npz", betas=np.zeros(16), gender=np.array("male"))
    return {"root": root, "bm": bm, "out": tmp_path / "cache", "male": male, "female": female,
            "seqs": seqs}


# ---------------------------------------------------------------- sequences


def test_gender_encodings_and_keys(setup):
    root = setup["root"]
    s1 = amass.load_amass_sequence(root / "CMU/01/01_01_poses.npz")
    s2 = amass.load_amass_sequence(root / "CMU/02/02_01_poses.npz")
    assert (s1.gender, s2.gender) == ("male", "female")
    assert s1.fps == 120.0 and s2.fps == pytest.approx(59.94)
    assert s1.body_pose.shape == (41, 21, 3) and s1.root_orient.shape == (41, 3)
    np.testing.assert_array_equal(s1.body_pose.reshape(41, 63),
                                  setup["seqs"]["CMU/01/01_01_poses.npz"]["poses"][:, 3:66])
    with pytest.raises(amass.AmassSequenceError, match="missing keys.*mocap_framerate"):
        amass.load_amass_sequence(root / "CMU/01/shape.npz")


def test_smplx_g_file_is_explained(tmp_path):
    p = tmp_path / "x_stageii.npz"
    np.savez(p, poses=np.zeros((3, 165)), trans=np.zeros((3, 3)), betas=np.zeros(16),
             gender=np.array("male"), mocap_frame_rate=np.array(120.0))
    with pytest.raises(amass.AmassSequenceError, match="SMPL-X"):
        amass.load_amass_sequence(p)


def test_bad_gender_and_shapes(tmp_path):
    p = tmp_path / "a.npz"
    make_sequence(p, 5, 60.0, np.array("robot"))
    with pytest.raises(amass.AmassSequenceError, match="unknown gender"):
        amass.load_amass_sequence(p)
    np.savez(p, poses=np.zeros((5, 30)), trans=np.zeros((5, 3)), betas=np.zeros(16),
             gender=np.array("male"), mocap_framerate=np.array(60.0))
    with pytest.raises(amass.AmassSequenceError, match="poses"):
        amass.load_amass_sequence(p)


# ---------------------------------------------------------------- body model


def test_missing_body_model_message(tmp_path, setup):
    with pytest.raises(amass.BodyModelError) as e:
        amass.prepare_amass(setup["root"], tmp_path / "nothing", ["CMU"], setup["out"],
                            progress=False)
    msg = str(e.value)
    assert "mano.is.tue.mpg.de" in msg and "Extended SMPL+H" in msg
    assert str(Path("smplh") / "male" / "model.npz") in msg


def test_missing_body_model_key_message(tmp_path, setup):
    bm = tmp_path / "bm"
    make_body_model(bm / "smplh" / "male" / "model.npz", drop="J_regressor")
    with pytest.raises(amass.BodyModelError, match="J_regressor.*mano.is.tue.mpg.de"):
        amass.prepare_amass(setup["root"], bm, ["CMU"], setup["out"], progress=False)


def test_find_body_model_accepts_smplh_names(tmp_path):
    bm = tmp_path / "bm"
    make_body_model(bm / "smplh" / "SMPLH_FEMALE.npz")
    assert amass.find_body_model(bm, "female") == bm / "smplh" / "SMPLH_FEMALE.npz"
    make_body_model(bm / "smplh" / "female" / "model.npz")
    assert amass.find_body_model(bm, "female") == bm / "smplh" / "female" / "model.npz"
    # --body-models pointing at the smplh folder itself
    assert amass.find_body_model(bm / "smplh", "female") == bm / "smplh" / "female" / "model.npz"


def test_rest_joints_match_smplx_opened_by_path(tmp_path):
    """Our rest joints (betas baked into the template) == smplx's own betas path, by file."""
    data = make_body_model(tmp_path / "m.npz", n_shape=10)
    full = dict(data)
    full.update(hands_componentsl=np.eye(45), hands_componentsr=np.eye(45),
                hands_meanl=np.zeros(45), hands_meanr=np.zeros(45))
    fpath = tmp_path / "SMPLH_MALE.npz"
    np.savez(fpath, **full)
    ref = smplx.SMPLH(model_path=str(fpath), ext="npz", use_pca=False, num_betas=10,
                      vertex_ids={k: 0 for k in amass._EXTRA_VERTEX_NAMES},
                      dtype=torch.float64)
    betas = np.random.default_rng(3).normal(0, 1, 10)
    with torch.no_grad():
        ref_j = ref(betas=torch.tensor(betas[None])).joints[0, :22].numpy()
    arrays = amass.load_body_model_arrays(tmp_path / "m.npz")
    ours = amass.rest_joints(amass.make_smplh(arrays, betas))
    np.testing.assert_allclose(ours, ref_j, atol=1e-9)
    # and with 16 components all betas count (smplx alone would keep 10)
    data16 = make_body_model(tmp_path / "m16.npz", n_shape=16)
    b16 = np.random.default_rng(4).normal(0, 1, 16)
    ours16 = amass.rest_joints(amass.make_smplh(amass.load_body_model_arrays(
        tmp_path / "m16.npz"), b16))
    expect = data16["J_regressor"] @ (data16["v_template"] + data16["shapedirs"] @ b16)
    np.testing.assert_allclose(ours16, expect[:22], atol=1e-7)  # smplx stores float32


# ---------------------------------------------------------------- FK equivalence


@pytest.mark.parametrize("use_subject_betas", [False, True])
def test_fk_on_rest_skeleton_reproduces_smplx(setup, use_subject_betas):
    """numpy FK on the derived skeleton == smplx joints (Z-up -> Y-up) within 1e-5 m."""
    bm, out = setup["bm"], setup["out"]
    summary = amass.prepare_amass(setup["root"], bm, ["CMU"], out, fps=60.0,
                                  use_subject_betas=use_subject_betas, progress=False)
    assert summary["written"] == 2
    rel = "CMU/01/01_01_poses.npz"  # 120 fps male: output frame k == input frame 2k
    data = setup["seqs"][rel]
    m = Motion.load(out / "amass" / "CMU" / "01__01_01_poses.npz")
    assert m.num_frames == 21 and m.fps == 60.0
    assert m.source == "amass/" + rel and m.licence == amass.LICENCE
    np.testing.assert_array_equal(m.offsets[0], 0.0)
    arrays = amass.load_body_model_arrays(bm / "smplh" / "male" / "model.npz")
    model = amass.make_smplh(arrays, data["betas"] if use_subject_betas else None)
    ref = to_yup(smplx_joints(model, data))[::2]
    _, pos = m.global_pose()
    err = np.abs(pos - ref).max()
    assert err < 1e-5, err
    # sanity: the test can fail (wrong up-axis conversion is far off)
    assert np.abs(pos - smplx_joints(model, data)[::2]).max() > 0.1

    # the female / bytes-gender file: subject mode uses the female model and its betas
    data2 = setup["seqs"]["CMU/02/02_01_poses.npz"]
    m2 = Motion.load(out / "amass" / "CMU" / "02__02_01_poses.npz")
    gender = "female" if use_subject_betas else "male"
    arrays2 = amass.load_body_model_arrays(bm / "smplh" / gender / "model.npz")
    model2 = amass.make_smplh(arrays2, data2["betas"] if use_subject_betas else None)
    # its rest skeleton: offsets are differences of smplx's rest joints (the rest pose is
    # defined in SMPL's body frame, already Y up, so no axis change applies to offsets)
    expect_off = amass.rest_offsets(amass.rest_joints(model2))
    np.testing.assert_allclose(m2.offsets, expect_off, atol=1e-6)


def test_zero_betas_default_uses_male_for_everyone(setup):
    summary = amass.prepare_amass(setup["root"], setup["bm"], ["CMU"], setup["out"],
                                  progress=False)
    m1 = Motion.load(setup["out"] / "amass/CMU/01__01_01_poses.npz")
    m2 = Motion.load(setup["out"] / "amass/CMU/02__02_01_poses.npz")
    np.testing.assert_array_equal(m1.offsets, m2.offsets)
    male = amass.load_body_model_arrays(setup["bm"] / "smplh/male/model.npz")
    np.testing.assert_allclose(m1.offsets, amass.rest_offsets(
        amass.rest_joints(amass.make_smplh(male))), atol=1e-6)
    assert set(summary["body_models"]) == {"male"}


# ---------------------------------------------------------------- resampling


def _expected_smooth(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    root = amass.R_ZUP_TO_YUP @ axis_angle_to_matrix(np.stack([0 * t, 0 * t, 0.8 * t], -1))
    elbow = axis_angle_to_matrix(np.stack([0 * t, 1.5 * t, 0 * t], -1))
    return root, elbow


@pytest.mark.parametrize("src_fps,n,n_out", [(120.0, 241, 121), (59.94, 120, 120),
                                             (120.00004577636719, 241, 121), (30.0, 31, 61)])
def test_resampling_smooth_rotation(tmp_path, src_fps, n, n_out):
    p = tmp_path / "s.npz"
    make_sequence(p, n, src_fps, np.array("male"), smooth=True)
    seq = amass.load_amass_sequence(p)
    rest = np.zeros((22, 3))
    rest[0] = (0.0, -0.2, 0.03)
    m = amass.amass_to_motion(seq, rest, fps=60.0)
    assert m.num_frames == n_out
    t = np.arange(n_out) / 60.0
    t = np.minimum(t, (n - 1) / src_fps)  # the last tick may be a hair past the end: held
    root, elbow = _expected_smooth(t)
    rot = m.local_matrices()
    np.testing.assert_allclose(rot[:, 0], root, atol=1e-5)
    np.testing.assert_allclose(rot[:, 18], elbow, atol=1e-5)
    np.testing.assert_allclose(rot[:, 5], np.broadcast_to(np.eye(3), (n_out, 3, 3)), atol=1e-6)
    pelvis_zup = np.stack([0.5 * t, 0.2 * t, 0.9 + 0 * t], -1) + rest[0]
    np.testing.assert_allclose(m.root_trans, to_yup(pelvis_zup), atol=1e-5)
    # Y is up: the pelvis height comes from AMASS's z
    np.testing.assert_allclose(m.root_trans[:, 1], 0.9 + rest[0, 2], atol=1e-6)


def test_slerp_not_stride_at_non_multiple_rate(tmp_path):
    """At 59.94 fps the 60 fps ticks fall between samples: values are interpolated."""
    p = tmp_path / "s.npz"
    make_sequence(p, 100, 59.94, np.array("male"), smooth=True)
    m = amass.amass_to_motion(amass.load_amass_sequence(p), np.zeros((22, 3)), fps=60.0)
    k = 90
    q = quat_to_matrix(m.local_quat[k, 18].astype(np.float64))
    ang = np.arctan2(q[0, 2], q[0, 0])
    assert ang == pytest.approx(1.5 * k / 60.0, abs=1e-5)
    assert abs(ang - 1.5 * k / 59.94) > 1e-3  # a plain stride would give this one


# ---------------------------------------------------------------- the whole run


def test_prepare_summary_idempotent_and_settings(setup):
    root, bm, out = setup["root"], setup["bm"], setup["out"]
    s = amass.prepare_amass(root, bm, "CMU,BMLrub", out, progress=False)
    assert s["sequences"] == 3 and s["written"] == 3 and s["existing"] == 0
    assert s["frames"] == 21 + 30 + 121  # 41@120, 30@59.94 (0.484 s -> 30), 241@~120
    assert s["hours"] == pytest.approx(s["frames"] / 60 / 3600)
    assert s["skipped"] == [{"file": "CMU/01/shape.npz", "reason": s["skipped"][0]["reason"]}]
    assert "mocap_framerate" in s["skipped"][0]["reason"]
    on_disk = json.loads((out / "amass" / "summary.json").read_text())
    assert on_disk["frames"] == s["frames"] and on_disk["settings"]["betas"] == "zero"
    assert on_disk["complete"] is True
    files = sorted((out / "amass").rglob("*.npz"))
    assert [f.relative_to(out / "amass").as_posix() for f in files] == [
        "BMLrub/s1__walk_poses.npz", "CMU/01__01_01_poses.npz", "CMU/02__02_01_poses.npz"]
    mtimes = [f.stat().st_mtime_ns for f in files]
    s2 = amass.prepare_amass(root, bm, ["CMU", "BMLrub"], out, progress=False)
    assert s2["written"] == 0 and s2["existing"] == 3 and s2["frames"] == s["frames"]
    assert [f.stat().st_mtime_ns for f in files] == mtimes
    with pytest.raises(ValueError, match="use_subject_betas"):
        amass.prepare_amass(root, bm, ["CMU"], out, use_subject_betas=True, progress=False)


def test_missing_dataset_folder(setup):
    with pytest.raises(FileNotFoundError, match="HDM05.*amass.is.tue.mpg.de"):
        amass.prepare_amass(setup["root"], setup["bm"], ["CMU", "HDM05"], setup["out"],
                            progress=False)
    with pytest.raises(FileNotFoundError, match="not a folder"):
        amass.prepare_amass(setup["root"] / "nope", setup["bm"], ["CMU"], setup["out"],
                            progress=False)


def test_subject_betas_needs_gender_model(setup, tmp_path):
    bm = tmp_path / "bm_male_only"
    make_body_model(bm / "smplh" / "male" / "model.npz")
    with pytest.raises(amass.BodyModelError, match="female"):
        amass.prepare_amass(setup["root"], bm, ["CMU"], tmp_path / "c", use_subject_betas=True,
                            progress=False)
