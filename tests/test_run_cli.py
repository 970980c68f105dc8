"""``bpg run``: every input kind writes the prediction npz; errors are reported, not raised."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bpg.bench.fixtures import REST_OFFSETS, device_poses, save_tiny_model, synthetic_body
from bpg.runtime.io.motion import Motion
from bpg.runtime.rotations import matrix_to_quat, quat_to_matrix
from bpg.runtime.skeleton import JOINT_NAMES, PARENTS
from bpg.runtime.tools.cli import main

SAMPLE = (Path(__file__).resolve().parents[1] / "runtime" / "assets"
          / "sample_dataset-1_walk_happy_001.bvh.gz")
KEYS = {"joints", "local_rot", "root_trans", "joint_names", "fps", "flags", "timestamps"}


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return save_tiny_model(tmp_path_factory.mktemp("m") / "tiny.onnx", window=8, fps=30.0)


def _motion(n: int = 24) -> Motion:
    ts = np.arange(n) / 30.0
    g, p = synthetic_body(ts)
    loc = g.copy()
    for j in range(1, 22):
        loc[:, j] = np.swapaxes(g[:, PARENTS[j]], -1, -2) @ g[:, j]
    return Motion(matrix_to_quat(loc), p[:, 0], REST_OFFSETS, 30.0, name="synthetic")


def _check_pred(path: Path, n: int) -> dict:
    with np.load(path, allow_pickle=False) as z:
        assert KEYS <= set(z.files)
        d = {k: z[k] for k in z.files}
    assert d["joints"].shape == (n, 22, 3) and d["local_rot"].shape == (n, 22, 4)
    assert d["root_trans"].shape == (n, 3) and d["flags"].shape == (n,)
    assert tuple(d["joint_names"].tolist()) == JOINT_NAMES
    assert np.isfinite(d["joints"]).all()
    return d


def test_run_motion_npz_with_bvh_out(tmp_path, model, capsys):
    m = _motion()
    m.save(tmp_path / "m.npz")
    rc = main(["run", "--input", str(tmp_path / "m.npz"), "--model", str(model),
               "--out", str(tmp_path / "pred.npz"), "--bvh-out", str(tmp_path / "pred.bvh")])
    assert rc == 0
    assert "mpjpe" in capsys.readouterr().out
    d = _check_pred(tmp_path / "pred.npz", m.num_frames)
    assert float(d["fps"]) == 30.0
    # the written BVH is itself a valid input, and reads back as the prediction
    rc = main(["run", "--input", str(tmp_path / "pred.bvh"), "--model", str(model),
               "--out", str(tmp_path / "pred2.npz")])
    assert rc == 0
    from bpg.runtime.io.bvh import read_bvh, smpl_bvh_to_motion

    back = smpl_bvh_to_motion(read_bvh(tmp_path / "pred.bvh"))
    _, pos = back.global_pose()
    assert np.abs(pos - d["joints"]).max() < 1e-3


def test_run_bandai_sample(tmp_path, model, capsys):
    assert SAMPLE.stat().st_size < 300_000
    rc = main(["run", "--input", str(SAMPLE), "--model", str(model),
               "--out", str(tmp_path / "pred.npz")])
    assert rc == 0, capsys.readouterr().err
    assert "mpjpe" in capsys.readouterr().out
    _check_pred(tmp_path / "pred.npz", 213)


@pytest.mark.parametrize("form", ["7", "4x4"])
def test_run_device_npz(tmp_path, model, form):
    rng = np.random.default_rng(0)
    ts = np.cumsum(np.full(40, 1 / 90) + rng.uniform(-1e-3, 1e-3, 40))
    h, l, r = device_poses(ts)
    if form == "4x4":
        def mat(p):
            m = np.tile(np.eye(4), (len(p), 1, 1))
            m[:, :3, :3] = quat_to_matrix(p[:, 3:])
            m[:, :3, 3] = p[:, :3]
            return m
        h, l, r = mat(h), mat(l), mat(r)
    valid = np.ones((40, 3), bool)
    valid[10:20, 1] = False
    np.savez(tmp_path / "dev.npz", timestamps=ts, head=h, left=l, right=r, valid=valid)
    rc = main(["run", "--input", str(tmp_path / "dev.npz"), "--model", str(model),
               "--out", str(tmp_path / "pred.npz")])
    assert rc == 0
    d = _check_pred(tmp_path / "pred.npz", 40)
    assert abs(float(d["fps"]) - 90) < 3
    assert (d["flags"][10:20] & 4).all()  # LEFT_LOST


def test_run_errors(tmp_path, model, capsys):
    out = str(tmp_path / "pred.npz")
    assert main(["run", "--input", str(tmp_path / "none.npz"), "--model", str(model),
                 "--out", out]) == 2
    assert "no such input file" in capsys.readouterr().err
    np.savez(tmp_path / "bad.npz", timestamps=np.arange(3.0))
    assert main(["run", "--input", str(tmp_path / "bad.npz"), "--model", str(model),
                 "--out", out]) == 2
    assert "needs keys" in capsys.readouterr().err
    _motion(5).save(tmp_path / "m.npz")
    assert main(["run", "--input", str(tmp_path / "m.npz"), "--model",
                 str(tmp_path / "nomodel.onnx"), "--out", out]) == 2
    assert "no such model file" in capsys.readouterr().err
    assert not Path(out).exists()


def test_run_render(tmp_path, model):
    pytest.importorskip("matplotlib")
    _motion(12).save(tmp_path / "m.npz")
    for name in ("r.gif", "r.png"):
        rc = main(["run", "--input", str(tmp_path / "m.npz"), "--model", str(model),
                   "--out", str(tmp_path / "pred.npz"), "--render", str(tmp_path / name)])
        assert rc == 0
    assert (tmp_path / "r.gif").read_bytes()[:3] == b"GIF"
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"


def test_run_height_fits_the_skeleton(tmp_path, model, capsys):
    ts = np.arange(12) / 30.0
    h, l, r = device_poses(ts)
    np.savez(tmp_path / "d.npz", timestamps=ts, head=h, left=l, right=r)
    base = ["run", "--input", str(tmp_path / "d.npz"), "--model", str(model)]
    assert main(base + ["--out", str(tmp_path / "a.npz")]) == 0
    assert main(base + ["--out", str(tmp_path / "b.npz"), "--height", "2.2",
                        "--arm-span", "2.25"]) == 0
    a, b = _check_pred(tmp_path / "a.npz", 12), _check_pred(tmp_path / "b.npz", 12)
    # same head (pinned), a longer body: the feet end up lower
    np.testing.assert_allclose(a["joints"][:, 15], b["joints"][:, 15], atol=1e-5)
    assert (b["joints"][:, [10, 11], 1] < a["joints"][:, [10, 11], 1] - 0.05).all()
    capsys.readouterr()
    for extra in (["--height", "7"], ["--arm-span", "1.8"], ["--height", "1.7",
                                                           "--arm-span", "4"]):
        assert main(base + ["--out", str(tmp_path / "c.npz"), *extra]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "c.npz").exists()
