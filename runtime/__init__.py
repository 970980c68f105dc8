"""bpg.runtime: what an app embeds (numpy + onnxruntime). See docs/runtime.md."""

from __future__ import annotations

from pathlib import Path

__all__ = ["default_model_path"]


def default_model_path() -> Path:
    """The shipped model: ``bpg/runtime/assets/bpg_edge.onnx`` inside the installed package
    (``runtime/assets/bpg_edge.onnx`` of a source checkout installed with ``pip install -e``;
    ``site-packages/bpg/runtime/assets/bpg_edge.onnx`` of a regular install). It is the
    default of ``PoseEstimator()``, ``bpg run``, ``bpg serve`` and the benchmarks."""
    return Path(__file__).resolve().parent / "assets" / "bpg_edge.onnx"
