"""Short fuzz of PoseEstimator.step and the file loaders (the long one: `bpg bench fuzz`)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")
est_mod = pytest.importorskip("bpg.runtime.estimator")

from bpg.bench import fuzz  # noqa: E402
from bpg.bench.fixtures import write_tiny_model  # noqa: E402


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return write_tiny_model(tmp_path_factory.mktemp("fuzz") / "tiny.onnx")


def test_step_fuzz_200_cases(model_path):
    r = fuzz.fuzz_step(model_path, 200, seed=1)
    assert r["num_failures"] == 0, r["failures"]
    assert sum(r["outcomes"].values()) == 200
    assert r["outcomes"].get("ok", 0) > 50  # valid frames still run after broken ones
    assert set(r["outcomes"]) <= {"ok", "InputError", "TimestampError"}


@pytest.mark.parametrize("target,cases", [("onnx", 8), ("bvh", 25)])
def test_loader_fuzz(model_path, target, cases):
    r = fuzz.fuzz_loader(target, cases, seed=2, model_path=str(model_path), in_process=True)
    assert sum(r["outcomes"].values()) == cases
    assert r["num_failures"] == 0, r["failures"]


def test_npz_fuzz_runs_and_counts(model_path):
    # Motion.load's typed-error coverage is owned by runtime/io/motion.py; here we check the
    # harness classifies every case (crashes, if any, are counted, not raised).
    r = fuzz.fuzz_loader("npz", 20, seed=3, in_process=True)
    assert sum(r["outcomes"].values()) == 20
    assert r["num_failures"] == sum(n for k, n in r["outcomes"].items()
                                    if k.startswith(("CRASH", "non-finite")))


def test_loader_child_process_catches_crash():
    """A case that kills its process is recorded as a crash, and the fuzz goes on."""
    r = fuzz.fuzz_loader("_selftest", 4, seed=0)
    assert r["outcomes"]["ok"] == 3
    assert [f["case"] for f in r["failures"]] == [1]
    assert any(k.startswith("CRASH process died") for k in r["outcomes"])


def test_finite_result_flags_nan():
    class R:
        local_quat = np.tile([1.0, 0, 0, 0], (22, 1))
        joints = np.zeros((22, 3))
        root_trans = np.array([0.0, np.nan, 0.0])

    assert fuzz._finite_result(R()) == "root_trans not finite"
    R.root_trans = np.zeros(3)
    assert fuzz._finite_result(R()) is None
