"""Stage 4 of the estimator: the model file, checked at load, run once per frame.

The model file is one graph from the device window to the body (docs/export.md): this stage
loads it with onnxruntime (one thread by default, no spinning), refuses files this runtime
cannot run before the first frame, and runs the graph on preallocated buffers, through an
IOBinding unless asked not to, so a frame costs one ``run_with_iobinding`` and no allocation.
"""

from __future__ import annotations

import mmap
import threading
from pathlib import Path

import numpy as np

from . import posegraph as pg
from .metadata import MetadataError, ModelMetadata
from .skeleton import NUM_JOINTS

#: Largest model file loaded, bytes.
MAX_MODEL_BYTES = 1 << 30


class ModelLoadError(ValueError):
    """The model file is missing, unreadable, or not a bpg model this runtime can run."""


#: Graph ops whose run time the input or the file can make unbounded; a model using one is
#: refused at load (the BPG export is a static, loop-free graph).
UNBOUNDED_OPS = ("Loop", "Scan")
#: The load-time test inference is stopped (and the model refused) after this many seconds.
LOAD_RUN_TIMEOUT_S = 10.0


def check_no_loops(path: Path) -> None:
    """Refuse a model with a Loop or Scan node (or function) without parsing it: a NodeProto's
    ``op_type`` is protobuf field 4, so the op name appears as the bytes 0x22, length, name."""
    try:
        size = path.stat().st_size
        if size > MAX_MODEL_BYTES:
            raise ModelLoadError(f"{path}: {size} bytes, more than MAX_MODEL_BYTES = "
                                 f"{MAX_MODEL_BYTES}")
        if size == 0:
            return  # onnxruntime reports the empty file
        with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            found = [op for op in UNBOUNDED_OPS
                     if data.find(b"\x22" + bytes([len(op)]) + op.encode()) >= 0]
    except (OSError, ValueError) as e:
        raise ModelLoadError(f"{path}: cannot read ({e})") from None
    if found:
        raise ModelLoadError(f"{path}: the graph uses {found[0]!r}, whose run time is "
                             "unbounded; this runtime runs static loop-free graphs only")


def session_options(threads: int = 1, spinning: bool = False):
    """The runtime's onnxruntime options: ``threads`` intra-op threads, one inter-op thread,
    sequential execution, every graph optimisation, no spinning between frames unless asked
    (spinning lowers latency a little and burns a core)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning",
                                     "1" if spinning else "0")
    options.log_severity_level = 3
    return options


def load_session(path: Path, threads: int, spinning: bool):
    """An onnxruntime session of the one-graph file ``path`` and its checked metadata.

    Every way a file can be wrong raises :class:`ModelLoadError` here, at load, with what is
    wrong: missing, too large, a Loop/Scan op, not loadable, no or bad bpg metadata, graph
    inputs and outputs that are not a one-graph file's, or a test inference that fails or
    does not finish within LOAD_RUN_TIMEOUT_S (docs/runtime.md, "Constructor", "Limits")."""
    import onnxruntime as ort

    if not path.is_file():
        raise ModelLoadError(f"{path}: no such model file")
    check_no_loops(path)
    try:
        session = ort.InferenceSession(str(path), sess_options=session_options(threads, spinning),
                                       providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for bad files
        raise ModelLoadError(f"{path}: not a loadable ONNX model "
                             f"({type(e).__name__}: {str(e).strip()[:300]})") from e
    try:
        props = dict(session.get_modelmeta().custom_metadata_map)
    except UnicodeDecodeError as e:  # a corrupted file can hold metadata that is not UTF-8
        raise ModelLoadError(f"{path}: model metadata is not valid UTF-8 (corrupt file?)") from e
    try:
        meta = ModelMetadata.from_props(props)
    except MetadataError as e:
        raise ModelLoadError(f"{path}: {e}") from e
    _check_graph_io(path, session, int(meta.window))
    _test_inference(path, session, meta)
    return session, meta


def _check_graph_io(path: Path, session, window: int) -> None:
    """The graph's input and output names and static shapes are a one-graph file's."""
    inputs = {i.name: i for i in session.get_inputs()}
    outputs = {o.name: o for o in session.get_outputs()}
    want_in = pg.graph_inputs(window)
    if set(inputs) != set(want_in):
        raise ModelLoadError(f"{path}: graph inputs {sorted(inputs)} != {sorted(want_in)}")
    want_out = pg.graph_outputs()
    missing = sorted(set(want_out) - set(outputs))
    if missing:
        raise ModelLoadError(f"{path}: graph lacks the outputs {missing} ({sorted(outputs)})")
    for name, got, want in ([(n, inputs[n].shape, s) for n, s in want_in.items()]
                            + [(n, outputs[n].shape, s) for n, s in want_out.items()]):
        mismatch = len(got) != len(want) or any(
            not isinstance(g, int) or g != w for g, w in zip(got, want, strict=False))
        if mismatch:
            raise ModelLoadError(f"{path}: {name!r} has shape {got}, expected {list(want)}")


def _test_inference(path: Path, session, meta: ModelMetadata) -> None:
    """One inference at load, stopped after LOAD_RUN_TIMEOUT_S: a file whose weights are
    corrupt but still parse fails here, with a typed error, instead of inside the first
    step(); it also warms the session up."""
    import onnxruntime as ort

    want_out = pg.graph_outputs()
    feeds = {pg.INPUT_POSES: np.zeros(pg.graph_inputs(int(meta.window))[pg.INPUT_POSES],
                                      np.float32),
             pg.INPUT_REST: np.asarray(meta.rest_offsets, np.float32)}
    feeds[pg.INPUT_POSES][..., 3] = 1.0
    run_options = ort.RunOptions()
    timer = threading.Timer(LOAD_RUN_TIMEOUT_S, lambda: setattr(run_options, "terminate", True))
    timer.daemon = True
    timer.start()
    try:
        out = session.run(list(want_out), feeds, run_options)
    except Exception as e:  # onnxruntime's own exception types
        if run_options.terminate:
            raise ModelLoadError(f"{path}: one inference did not finish within "
                                 f"{LOAD_RUN_TIMEOUT_S:g} s (LOAD_RUN_TIMEOUT_S); not a "
                                 "real-time model") from None
        raise ModelLoadError(f"{path}: the model does not run "
                             f"({type(e).__name__}: {str(e).strip()[:300]})") from e
    finally:
        timer.cancel()
    for name, arr in zip(want_out, out, strict=True):
        if np.shape(arr) != want_out[name]:
            raise ModelLoadError(f"{path}: output {name!r} has shape {np.shape(arr)}, "
                                 f"expected {want_out[name]}")


class GraphOutputs(dict):
    """The graph's output arrays by name, all views of one contiguous float32 ``buffer``
    (so a check of every output value is one call: ``memory``, a memoryview of it, whose
    ``sum`` needs no numpy machinery, which a graph run leaves cold). ``pose`` views the
    values of the
    outputs before ``rot6d`` (local_quat, joints, root_trans, in that order) as one flat array,
    ``frame`` the three without their batch axis."""

    def __init__(self, shapes: dict[str, tuple[int, ...]]) -> None:
        sizes = [int(np.prod(s)) for s in shapes.values()]
        self.buffer = np.zeros(sum(sizes), dtype=np.float32)
        ends = np.cumsum(sizes)
        super().__init__((name, self.buffer[end - size:end].reshape(shape))
                         for (name, shape), size, end in zip(shapes.items(), sizes, ends,
                                                             strict=True))
        frame = (pg.OUTPUT_QUAT, pg.OUTPUT_JOINTS, pg.OUTPUT_ROOT)
        assert list(self)[:3] == list(frame), "the pose outputs lead the buffer"
        self.frame = tuple(self[name][0] for name in frame)
        self.pose = self.buffer[:sum(sizes[:3])]
        self.memory = memoryview(self.buffer)


class GraphRunner:
    """One loaded graph and its preallocated buffers: ``poses`` (1, W + 2, 3, 7) and
    ``rest_offsets`` (22, 3) in, the outputs ``local_quat``, ``joints``, ``root_trans`` and
    ``rot6d`` out (``posegraph.graph_inputs``/``graph_outputs``; a :class:`GraphOutputs`), all
    float32. The other stages write the inputs in place; :meth:`run` returns the output
    arrays, which the next run overwrites (with or without the IOBinding)."""

    def __init__(self, session, window: int, io_binding: bool = True) -> None:
        self.session = session
        self.poses = np.zeros(pg.graph_inputs(window)[pg.INPUT_POSES], dtype=np.float32)
        self.rest_offsets = np.zeros((NUM_JOINTS, 3), dtype=np.float32)
        # rot6d too: the graph's decode turns a non-finite network output into some valid
        # rotation, so the decoder's guard checks the network's own output
        self.outputs = GraphOutputs(pg.graph_outputs())
        self._output_names = list(self.outputs)
        self._binding = self._bind() if io_binding else None

    def _bind(self):
        """IOBinding: the graph reads the input buffers and writes the outputs in place."""
        import onnxruntime as ort

        binding = self.session.io_binding()
        for name, arr in ((pg.INPUT_POSES, self.poses), (pg.INPUT_REST, self.rest_offsets)):
            binding.bind_ortvalue_input(name, ort.OrtValue.ortvalue_from_numpy(arr))
        for name, arr in self.outputs.items():
            binding.bind_ortvalue_output(name, ort.OrtValue.ortvalue_from_numpy(arr))
        return binding

    def run(self) -> GraphOutputs:
        """One run of the graph on the current input buffers."""
        if self._binding is not None:
            self.session.run_with_iobinding(self._binding)
            return self.outputs
        res = self.session.run(self._output_names, {pg.INPUT_POSES: self.poses,
                                                    pg.INPUT_REST: self.rest_offsets})
        for arr, out in zip(res, self.outputs.values(), strict=True):
            out[...] = arr
        return self.outputs
