"""The model named by tests/golden/manifest.json reproduces the golden outputs (no torch)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")

GOLDEN = Path(__file__).resolve().parent / "golden"
REPO = GOLDEN.parent.parent


def test_golden_outputs_reproduced():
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
    x = np.load(GOLDEN / "inputs.npy")
    expected = np.load(GOLDEN / "expected_rot6d.npy")
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
    name_in, name_out = sess.get_inputs()[0].name, sess.get_outputs()[0].name
    got = np.stack([sess.run([name_out], {name_in: x[i : i + 1]})[0][0] for i in range(len(x))])
    assert got.shape == expected.shape == (man["num_windows"], 22, 6)
    assert np.abs(got - expected).max() <= man["tolerance"]
