"""The one model file a reliability benchmark (soak, fuzz, tracking loss) runs, and what that
file says about itself, so every results row names the weights it measured."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from bpg.runtime import default_model_path

#: What a results row quotes of the model's ``bpg.*`` metadata (each value cut at 200 chars).
DESCRIBED_KEYS = ("config", "precision", "training_data", "weights_sha256", "export_date")


def resolve_model(model: str | None, workdir: Path) -> tuple[Path, str]:
    """(model file, where it came from): the one given, the shipped one, or a random-weight
    edge exported into ``workdir`` by a child process (so torch never enters this one)."""
    if model:
        return Path(model), "given"
    shipped = default_model_path()
    if shipped.is_file():
        return shipped, "shipped"
    out = workdir / "edge.onnx"
    if not out.is_file():
        code = ("from pathlib import Path; from bpg.bench.models import prepare_models; "
                f"prepare_models(['edge'], Path({str(workdir)!r}))")
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
    return out, "random-weight edge (no shipped model)"


def describe_model(path: str | Path) -> dict[str, str]:
    """What the model file says about itself (config, precision, training data, sha, date);
    ``{"error": ...}`` for a file onnxruntime cannot open."""
    import onnxruntime as ort

    try:
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        props = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]
                                     ).get_modelmeta().custom_metadata_map
    except Exception as e:  # noqa: BLE001 - description only
        return {"error": repr(e)[:200]}
    return {k: props.get(f"bpg.{k}", "")[:200] for k in DESCRIBED_KEYS}
