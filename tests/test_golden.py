"""The model named by tests/golden/manifest.json reproduces the golden outputs (no torch), in
onnxruntime for Python and, through tests/node/golden.mjs, in onnxruntime-node."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
from bpg.export.parity import ort_session  # noqa: E402

GOLDEN = Path(__file__).resolve().parent / "golden"
REPO = GOLDEN.parent.parent
NODE_DIR = Path(__file__).resolve().parent / "node"


def _manifest() -> tuple[dict, Path]:
    manifest_path = GOLDEN / "manifest.json"
    if not manifest_path.is_file():
        pytest.skip("no golden files (python -m bpg.export.make_golden)")
    man = json.loads(manifest_path.read_text())
    model = REPO / man["onnx_file"]
    if not model.is_file():
        pytest.skip(f"golden model {model} not present")
    sha = hashlib.sha256(model.read_bytes()).hexdigest()
    assert sha == man["onnx_sha256"], (
        f"{model} changed since the golden files were made: "
        "regenerate with `python -m bpg.export.make_golden`")
    return man, model


def test_golden_outputs_reproduced():
    man, model = _manifest()
    inputs = {k: np.load(GOLDEN / f) for k, f in man["inputs"].items()}
    sess = ort_session(model)
    names = list(man["outputs"])
    for i in range(man["num_windows"]):
        feeds = {k: (v[i:i + 1] if k == "poses" else v) for k, v in inputs.items()}
        got = sess.run(names, feeds)
        for name, arr in zip(names, got, strict=True):
            want = np.load(GOLDEN / man["outputs"][name])[i:i + 1]
            assert arr.shape == want.shape
            assert np.abs(arr - want).max() <= man["tolerance"], name


def _node_ready() -> str | None:
    """Why the onnxruntime-node check cannot run here, or None if it can."""
    if shutil.which("node") is None:
        return "node is not installed"
    if not (NODE_DIR / "node_modules" / "onnxruntime-node").is_dir():
        return ("onnxruntime-node is not installed: `npm install --ignore-scripts` in "
                "tests/node (.ci/run does it)")
    return None


def test_golden_outputs_reproduced_in_onnxruntime_node():
    """The same file in a second onnxruntime binding (no Python): tests/node/golden.mjs."""
    _manifest()
    why = _node_ready()
    if why is not None:
        if os.environ.get("BPG_REQUIRE_NODE"):
            pytest.fail(f"BPG_REQUIRE_NODE is set but {why}")
        pytest.skip(why)
    res = subprocess.run(["node", str(NODE_DIR / "golden.mjs"), str(GOLDEN / "manifest.json")],
                         capture_output=True, text=True, timeout=120, cwd=NODE_DIR)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "golden: ok" in res.stdout
