"""``bpg bench graph-parts``: a one-graph file's three parts (pre-processing, network,
post-processing) and the whole file, each timed as a graph of its own, several files
interleaved in one process; printed (docs/export.md, docs/benchmarks.md).

The parts are cut by their node names (``pre/``, ``net/``, ``post/``, as
``export/onegraph.assemble`` writes them), with every value a part reads from the others as
an input of its own, so a part that holds an If (the decode's fallback branch, which reads
the main graph's values by name) is cut whole, where ``onnx.utils.Extractor`` fails."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from bpg.runtime import default_model_path

from .fixtures import device_poses
from .model_under_test import session
from .timing import Samples, time_block

PARTS = ("pre", "net", "post")


def _read_names(graph) -> set[str]:
    """Every value name a graph's nodes read, with what their subgraphs read from outside
    themselves (an If branch reads the main graph's values by name)."""
    import onnx

    names: set[str] = set()
    for n in graph.node:
        names.update(i for i in n.input if i)
        for a in n.attribute:
            if a.type == onnx.AttributeProto.GRAPH:
                own = ({o for m in a.g.node for o in m.output} | {t.name for t in a.g.initializer}
                       | {i.name for i in a.g.input})
                names |= _read_names(a.g) - own
    return names


def cut(model, part: str) -> bytes:
    """The nodes of ``part`` (a name prefix) as a model: its inputs are the values it reads
    that it does not make itself (graph inputs or other parts' values), its outputs the
    values it makes that the rest of the file or the file's outputs read."""
    import onnx
    from onnx import helper

    inferred = onnx.shape_inference.infer_shapes(model)
    known = {v.name: v for v in [*inferred.graph.value_info, *inferred.graph.input,
                                 *inferred.graph.output]}
    nodes = [n for n in model.graph.node if n.name.startswith(part + "/")]
    made = {o for n in nodes for o in n.output}
    sub = helper.make_graph(nodes, part, [], [])
    reads = _read_names(sub)
    inits = [t for t in model.graph.initializer if t.name in reads]
    init_names = {t.name for t in inits}
    rest = helper.make_graph([n for n in model.graph.node
                              if not n.name.startswith(part + "/")], "rest", [], [])
    wanted = (_read_names(rest) | {o.name for o in model.graph.output}) & made
    graph = helper.make_graph(
        nodes, part, [known[n] for n in sorted(reads - made - init_names)],
        [known[n] for n in sorted(wanted)], inits)
    out = helper.make_model(graph, opset_imports=model.opset_import)
    out.ir_version = model.ir_version
    return out.SerializeToString()


def part_sessions(path: str | Path) -> dict[str, tuple[object, dict[str, np.ndarray], int]]:
    """name -> (session, feeds, main-graph nodes) of the file's parts and of the whole file,
    the feeds made by running the parts in order on one device window of the synthetic walk
    (``fixtures.device_poses``)."""
    import onnx
    from bpg.runtime import posegraph as pg
    from bpg.runtime.metadata import ModelMetadata

    model = onnx.load(str(path))
    meta = ModelMetadata.from_props({p.key: p.value for p in model.metadata_props})
    t = np.arange(int(meta.window) + 2) / float(meta.fps)
    values = {pg.INPUT_POSES: np.stack(device_poses(t), 1)[None].astype(np.float32),
              pg.INPUT_REST: np.asarray(meta.rest_offsets, np.float32)}
    out = {"whole file": (session(model.SerializeToString()), dict(values),
                          len(model.graph.node))}
    for part in PARTS:
        s = session(cut(model, part))
        feeds = {i.name: values[i.name] for i in s.get_inputs()}
        nodes = sum(1 for n in model.graph.node if n.name.startswith(part + "/"))
        out[part] = (s, feeds, nodes)
        values.update(zip([o.name for o in s.get_outputs()], s.run(None, feeds), strict=True))
    return out


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("files", nargs="*", help="one-graph files (default: the shipped one)")
    ap.add_argument("--rounds", type=int, default=20, help="interleaved rounds")
    ap.add_argument("--calls", type=int, default=300, help="runs per part and round")


def run(args: argparse.Namespace) -> int:
    files = args.files or [str(default_model_path())]
    calls = {(i, f, name): s_f for i, f in enumerate(files)
             for name, s_f in part_sessions(f).items()}
    res = {k: Samples() for k in calls}
    keys = list(calls)
    for r in range(args.rounds):
        order = keys[r % len(keys):] + keys[:r % len(keys)]  # rotated, as run_interleaved
        for k in order:
            s, feeds, _ = calls[k]
            time_block(lambda _i, s=s, feeds=feeds: s.run(None, feeds), 0, args.calls, res[k])
    print(f"{'file':40s} {'part':10s} {'nodes':>5s} {'p50 µs':>8s} {'thread CPU p50 µs':>18s}")
    for (i, f, name), samples in res.items():
        nodes = calls[(i, f, name)][2]
        print(f"{Path(f).name:40s} {name:10s} {nodes:>5} {np.median(samples.wall) / 1e3:8.1f} "
              f"{np.median(samples.thread_cpu) / 1e3:18.1f}")
    return 0

