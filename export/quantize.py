"""int8 copies of an exported fp32 model, checked and carrying the fp32 file's metadata.

- :func:`quantize_dynamic_int8`: onnxruntime dynamic quantisation of MatMul/Gemm weights only
  (activations quantised at run time). Conv is left in fp32 on purpose: ConvInteger is slower
  than the fp32 Conv kernel on x86 in onnxruntime.
- :func:`quantize_static_qdq`: static QDQ quantisation calibrated on training windows (a
  :class:`WindowCalibrationReader` over windows from the cache), for comparison.

Both re-run :func:`bpg.export.checks.check_model` with precision "int8" (which additionally
allows the ``com.microsoft`` domain, in case the quantiser emits onnxruntime contrib ops) and
write atomically. onnxruntime's optional pre-processing pass (``quant_pre_process``) is not
used: it adds an unused ``ai.onnx.ml`` opset import and gave no measurable gain here.
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np
import onnx
from bpg.runtime import posegraph as pg
from bpg.runtime.io.atomic import atomic_write_bytes
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_dynamic,
    quantize_static,
)

from .checks import check_model, check_model_file, read_metadata

log = logging.getLogger("bpg.export")

#: Op types the dynamic quantiser may touch.
DYNAMIC_OPS = ["MatMul", "Gemm"]


def shell_nodes(path: str | os.PathLike) -> list[str]:
    """Names of the one-graph file's pre- and post-processing nodes (features, decode, FK):
    never quantised, only the network is."""
    model = onnx.load(str(path), load_external_data=False)
    return [n.name for n in _all_nodes(model.graph) if n.name.split("/")[0] in ("pre", "post")
            or n.name in pg.OUTPUTS]


def _all_nodes(graph: onnx.GraphProto):
    """The graph's nodes and those of its subgraphs (the decode's If branches)."""
    for n in graph.node:
        yield n
        for a in n.attribute:
            if a.type == onnx.AttributeProto.GRAPH:
                yield from _all_nodes(a.g)


class WindowCalibrationReader(CalibrationDataReader):
    """Feeds windows one at a time as the model's batch-1 inputs: device windows (N, W + 2,
    3, 7), or feature windows (N, W, 54) (turned into device windows with the same
    features), with the model's rest skeleton."""

    def __init__(self, windows: np.ndarray, rest_offsets) -> None:
        w = np.asarray(windows)
        if w.ndim == 3:
            w = pg.poses_from_feature_windows(w)
        self.windows = np.ascontiguousarray(w, dtype=np.float32)
        self.rest = np.asarray(rest_offsets, dtype=np.float32)
        self._next = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._next >= len(self.windows):
            return None
        x = self.windows[self._next : self._next + 1]
        self._next += 1
        return {pg.INPUT_POSES: x, pg.INPUT_REST: self.rest}

    def rewind(self) -> None:
        self._next = 0


def _finish(fp32_path: Path, tmp_out: Path, out_path: Path) -> Path:
    """Copy the fp32 metadata (precision "int8") into the quantised model, check, write."""
    meta = read_metadata(onnx.load(str(fp32_path), load_external_data=False))
    meta.precision = "int8"
    q = onnx.load(str(tmp_out), load_external_data=True)
    del q.metadata_props[:]
    onnx.helper.set_model_props(q, meta.to_props())
    check_model(q, precision="int8")
    atomic_write_bytes(out_path, q.SerializeToString())
    return out_path


def quantize_dynamic_int8(
    fp32_path: str | os.PathLike, out_path: str | os.PathLike, per_channel: bool = False
) -> Path:
    """Dynamic int8 (weights QInt8, activations at run time) of MatMul/Gemm only."""
    fp32_path, out_path = Path(fp32_path), Path(out_path)
    check_model_file(fp32_path, precision="fp32")
    with tempfile.TemporaryDirectory(prefix="bpg-quant-") as tmp:
        raw = Path(tmp) / "q.onnx"
        quantize_dynamic(
            str(fp32_path), str(raw), op_types_to_quantize=list(DYNAMIC_OPS),
            per_channel=per_channel, weight_type=QuantType.QInt8,
            nodes_to_exclude=shell_nodes(fp32_path), extra_options={"MatMulConstBOnly": True},
        )
        path = _finish(fp32_path, raw, out_path)
    log.info("wrote dynamic int8 %s", path)
    return path


def quantize_static_qdq(
    fp32_path: str | os.PathLike,
    out_path: str | os.PathLike,
    calib_windows: np.ndarray,
    op_types: list[str] | None = None,
    per_channel: bool = True,
) -> Path:
    """Static QDQ int8 calibrated (min-max) on ``calib_windows`` (device or feature windows).

    ``op_types`` defaults to MatMul/Gemm (Conv stays fp32, as for the dynamic variant).
    """
    fp32_path, out_path = Path(fp32_path), Path(out_path)
    meta = check_model_file(fp32_path, precision="fp32")
    if len(calib_windows) == 0:
        raise ValueError("static quantisation needs at least one calibration window")
    reader = WindowCalibrationReader(calib_windows, meta.rest_offsets)
    with tempfile.TemporaryDirectory(prefix="bpg-quant-") as tmp:
        raw = Path(tmp) / "q.onnx"
        quantize_static(
            str(fp32_path), str(raw), reader, quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(op_types or DYNAMIC_OPS), per_channel=per_channel,
            activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=shell_nodes(fp32_path),
            extra_options={"ActivationSymmetric": True, "MatMulConstBOnly": True},
        )
        path = _finish(fp32_path, raw, out_path)
    log.info("wrote static QDQ int8 %s (%d calibration windows)", path, len(calib_windows))
    return path
