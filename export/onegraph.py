"""The one-graph model file: device window + rest skeleton in, full body out.

A network graph ``features (1, W, 54) -> rot6d (1, 22, 6)`` (from torch, or built with
onnx.helper in tests) is wrapped into one ONNX graph

    poses (1, W + 2, 3, 7), rest_offsets (22, 3)
        -> local_quat (1, 22, 4), joints (1, 22, 3), root_trans (1, 3), rot6d (1, 22, 6)

whose pre-processing (features, canonicalisation) is ``bpg.runtime.posegraph.window_features``
run on graph values (``bpg.export.onnx_ops``), the same function the numpy reference runs
(its rotation part in the graph's form, ``graph_maths.rotation_pair_features``), and whose
post-processing (6D decode, FK on the given rest skeleton, head-pinned root, output
quaternions, and where the metadata's ``hand_reach`` asks, the arms reaching the current hand
positions, ``bpg.runtime.reach``) is ``bpg.export.graph_maths.body_outputs``, tested against
the numpy reference ``posegraph.body_outputs`` (rotations.py, kinematics.py, reach.py).
Standardisation and the heading frame are part of the network (``models/input_frame.py``),
so they are inside the wrapped graph too.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import onnx
from bpg.runtime import posegraph as pg
from bpg.runtime.metadata import ModelMetadata
from onnx import helper

from .graph_maths import body_outputs
from .onnx_ops import Builder, value_info

OPSET = 18


def _rename_core(core: onnx.ModelProto, inp: str, out: str, prefix: str = "net/") -> tuple[
        list[onnx.NodeProto], list[onnx.TensorProto]]:
    """The core graph's nodes and initialisers with every value renamed under ``prefix``,
    its single input read from ``inp`` and its single output written to ``out``."""
    g = core.graph
    inits = {i.name for i in g.initializer}
    real_in = [i.name for i in g.input if i.name not in inits]
    if len(real_in) != 1 or len(g.output) != 1:
        raise ValueError(f"network graph must have one input and one output, has {real_in} "
                         f"and {[o.name for o in g.output]}")
    mapping = {real_in[0]: inp, g.output[0].name: out}

    def rn(name: str) -> str:
        if not name:
            return name
        return mapping.setdefault(name, prefix + name)

    nodes = []
    for n in g.node:
        m = onnx.NodeProto()
        m.CopyFrom(n)
        m.input[:] = [rn(x) for x in n.input]
        m.output[:] = [rn(x) for x in n.output]
        m.name = prefix + (n.name or n.output[0])
        nodes.append(m)
    new_inits = []
    for t in g.initializer:
        c = onnx.TensorProto()
        c.CopyFrom(t)
        c.name = rn(t.name)
        new_inits.append(c)
    return nodes, new_inits


def _rename_value(nodes: list[onnx.NodeProto], old: str, new: str) -> None:
    for n in nodes:
        n.input[:] = [new if x == old else x for x in n.input]
        n.output[:] = [new if x == old else x for x in n.output]


def assemble(core: onnx.ModelProto, meta: ModelMetadata) -> onnx.ModelProto:
    """Wrap a ``features -> rot6d`` network graph into the one-graph model of ``meta``."""
    if core.functions:
        raise ValueError("network graph has local functions; inline them first")
    opsets = {o.domain: o.version for o in core.opset_import}
    if opsets.get("", OPSET) != OPSET:
        raise ValueError(f"network graph is opset {opsets.get('')}, the file uses {OPSET}")
    w = int(meta.window)
    ins = pg.graph_inputs(w)
    b = Builder("pre")
    poses = b.input(pg.INPUT_POSES, ins[pg.INPUT_POSES])
    rest = b.input(pg.INPUT_REST, ins[pg.INPUT_REST])
    feats = pg.window_features(b.ops, poses, w)
    # the current head position as window_features slices it (the same node and constants:
    # onnxruntime's common-subexpression elimination keeps one), shaped (1, 1, 3) for the pin
    head = b.ops.reshape(poses[:, w + 1:w + 2, 0:1, 0:3], (1, 1, 3))
    reaching = meta.hand_reach != "none"
    hands = b.ops.reshape(poses[:, w + 1:w + 2, 1:3, 0:3], (1, 2, 3)) if reaching else None
    pre_nodes, pre_inits = b.nodes, b.inits
    net_nodes, net_inits = _rename_core(core, feats.name, pg.OUTPUT_ROT6D)
    post = Builder("post")
    rot6d = post.input(pg.OUTPUT_ROT6D, (1, 22, 6))
    head = post.input(head.name, head.shape)
    rest_p = post.input(pg.INPUT_REST, ins[pg.INPUT_REST])
    hands = post.input(hands.name, hands.shape) if reaching else None
    quat, joints, root = body_outputs(post.ops, rot6d, rest_p, head, hands, meta.hand_reach)
    for sym, name in ((quat, pg.OUTPUT_QUAT), (joints, pg.OUTPUT_JOINTS),
                      (root, pg.OUTPUT_ROOT)):
        _rename_value(post.nodes, sym.name, name)  # the producing node writes the output
    del rest
    outs = pg.graph_outputs()
    graph = helper.make_graph(
        pre_nodes + net_nodes + post.nodes, f"bpg_{meta.config}",
        [value_info(n, s) for n, s in ins.items()],
        [value_info(n, s) for n, s in outs.items()],
        pre_inits + net_inits + post.inits,
    )
    imports = [helper.make_opsetid(d, v) for d, v in opsets.items() if d != ""]
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)] + imports,
                              producer_name="bpg-edge")
    model.ir_version = max(int(core.ir_version), 8)
    helper.set_model_props(model, meta.to_props())
    return model


def restage(model: onnx.ModelProto, hand_reach: str) -> onnx.ModelProto:
    """The one-graph file ``model`` with another last stage: its network part (the ``net/``
    nodes and initialisers, as :func:`assemble` names them) wrapped anew with the file's own
    metadata, ``bpg.hand_reach`` set to ``hand_reach``. For a shipped file whose checkpoint is
    not at hand (the hand reach on the shipped model: docs/export.md)."""
    meta = ModelMetadata.from_props({p.key: p.value for p in model.metadata_props})
    if meta.precision != "fp32":
        raise ValueError(f"only fp32 files can be restaged, this one is {meta.precision}")
    g = model.graph
    nodes = [n for n in g.node if n.name.startswith("net/")]
    inits = [t for t in g.initializer if t.name.startswith("net/")]
    produced = {o for n in nodes for o in n.output}
    known = produced | {t.name for t in inits}
    feeds = sorted({x for n in nodes for x in n.input if x and x not in known})
    if len(feeds) != 1 or pg.OUTPUT_ROT6D not in produced:
        raise ValueError("not a one-graph file written by `bpg export` (no network part "
                         "from one feature input to rot6d)")
    core = helper.make_graph(nodes, "network", [value_info(feeds[0], meta.feature_shape)],
                             [value_info(pg.OUTPUT_ROT6D, (1, 22, 6))], inits)
    core_model = helper.make_model(core, opset_imports=list(model.opset_import))
    core_model.ir_version = model.ir_version
    meta.hand_reach = hand_reach
    meta.validate()
    return assemble(core_model, meta)


def node_counts(model: onnx.ModelProto) -> dict[str, int]:
    """Nodes per op type of the file's main graph, largest first."""
    return dict(Counter(n.op_type for n in model.graph.node).most_common())


def ort_node_counts(path, threads: int = 1) -> dict[str, int]:
    """Nodes per op type of the graph onnxruntime actually runs (after its fusions)."""
    import tempfile
    from pathlib import Path

    import onnxruntime as ort

    with tempfile.TemporaryDirectory(prefix="bpg-opt-") as tmp:
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.optimized_model_filepath = str(Path(tmp) / "opt.onnx")
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        return node_counts(onnx.load(so.optimized_model_filepath))


def run_onegraph(session, poses: np.ndarray, rest_offsets: np.ndarray) -> dict[str, np.ndarray]:
    """Every output of a one-graph session on device windows (N, W + 2, 3, 7), one at a time:
    name -> (N, ...) float32."""
    rest = np.ascontiguousarray(rest_offsets, dtype=np.float32)
    poses = np.ascontiguousarray(poses, dtype=np.float32)
    res = [session.run(list(pg.OUTPUTS), {pg.INPUT_POSES: poses[i:i + 1], pg.INPUT_REST: rest})
           for i in range(len(poses))]
    return {name: np.concatenate([r[k] for r in res]) for k, name in enumerate(pg.OUTPUTS)}
