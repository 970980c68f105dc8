"""The runtime works where torch (and the other training-side packages) cannot be imported."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
from bpg.bench.fixtures import REST_OFFSETS, device_poses, save_tiny_model, synthetic_body
from bpg.runtime.io.motion import Motion
from bpg.runtime.rotations import matrix_to_quat
from bpg.runtime.skeleton import PARENTS

#: Importing any of these raises in the child interpreter.
BLOCKED = ("torch", "smplx", "onnx", "onnxscript", "matplotlib", "PIL", "scipy")

PREAMBLE = textwrap.dedent(f"""
    import importlib.abc, sys
    BLOCKED = {BLOCKED!r}
    class _Blocker(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"blocked in this test: {{name}}")
            return None
    sys.meta_path.insert(0, _Blocker())
""")


def _run(code: str, tmp_path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", PREAMBLE + textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)


def test_estimator_without_torch(tmp_path):
    model = save_tiny_model(tmp_path / "tiny.onnx", window=8, fps=30.0)
    ts = np.arange(12) / 30.0
    h, l, r = device_poses(ts)
    np.savez(tmp_path / "dev.npz", timestamps=ts, head=h, left=l, right=r)
    code = f"""
        import json, sys
        import numpy as np
        try:
            import torch  # noqa: F401
            print("torch importable"); sys.exit(3)
        except ImportError:
            pass
        from bpg.runtime.estimator import PoseEstimator
        est = PoseEstimator({str(model)!r})
        z = np.load({str(tmp_path / "dev.npz")!r})
        res = [est.step(t, z["head"][i], z["left"][i], z["right"][i])
               for i, t in enumerate(z["timestamps"])]
        seq = est.estimate_sequence(z["timestamps"], z["head"], z["left"], z["right"])
        diff = float(np.abs(np.stack([x.joints for x in res]) - seq.joints).max())
        bad = sorted(m for m in sys.modules if m.split(".")[0] in {BLOCKED!r})
        print(json.dumps({{"diff": diff, "finite": bool(np.isfinite(seq.joints).all()),
                          "blocked_loaded": bad}}))
    """
    p = _run(code, tmp_path)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["diff"] < 1e-5 and out["finite"] and out["blocked_loaded"] == []


def test_bpg_run_without_torch(tmp_path):
    model = save_tiny_model(tmp_path / "tiny.onnx", window=8, fps=30.0)
    ts = np.arange(20) / 30.0
    g, p = synthetic_body(ts)
    loc = g.copy()
    for j in range(1, 22):
        loc[:, j] = np.swapaxes(g[:, PARENTS[j]], -1, -2) @ g[:, j]
    Motion(matrix_to_quat(loc), p[:, 0], REST_OFFSETS, 30.0).save(tmp_path / "m.npz")
    code = f"""
        import sys
        from bpg.runtime.tools.cli import main
        rc = main(["run", "--input", "m.npz", "--model", {str(model)!r}, "--out", "pred.npz",
                   "--bvh-out", "pred.bvh"])
        sys.exit(rc)
    """
    proc = _run(code, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "mpjpe" in proc.stdout.lower()
    with np.load(tmp_path / "pred.npz") as z:
        assert z["joints"].shape == (20, 22, 3)
    assert (tmp_path / "pred.bvh").stat().st_size > 0


def test_missing_extras_are_one_line_exit_2(tmp_path):
    """`bpg run --render` without matplotlib/pillow and `bpg train` without torch: one line
    naming the pip install, exit 2, and no output file written."""
    model = save_tiny_model(tmp_path / "tiny.onnx", window=8, fps=30.0)
    ts = np.arange(12) / 30.0
    h, l, r = device_poses(ts)
    np.savez(tmp_path / "dev.npz", timestamps=ts, head=h, left=l, right=r)
    for argv, extra in (
            (["run", "--input", "dev.npz", "--model", str(model), "--out", "pred.npz",
              "--render", "pred.gif"], "render"),
            (["train", "--config", "edge"], "train")):
        proc = _run(f"""
            import sys
            from bpg.runtime.tools.cli import main
            sys.exit(main({argv!r}))
        """, tmp_path)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and f"pip install 'bpg-edge[{extra}]'" in lines[0], lines
        assert "Traceback" not in proc.stderr
    assert not (tmp_path / "pred.npz").exists() and not (tmp_path / "pred.gif").exists()
