"""``bpg bench conv-forms``: are the one-graph writer's temporal convolutions in their fastest
ONNX form, and what do weights beyond the L2 cache cost (forms, probes: docs/benchmarks.md;
the 2026-12-16 figures and the decision: docs/decisions.md)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from .env import REPO_ROOT, describe_run, load_average, parse_cores, pin
from .fixtures import device_poses
from .model_under_test import resolve_model, session
from .report import add_options, fmt, header, out_path, table, write_run
from .timing import Variant, run_interleaved

#: largest accepted |difference| of a form's output from the training branch's forward
FORM_TOL = 1e-5


def branches(model) -> dict[str, Any]:
    """The ``PairBranch`` modules of an edge BPG network and their time steps, by name."""
    pyr, cfg = model.pyramid, model.config
    return {
        "feature integration (2 x 24 ch, 40 steps)": (model.integrate.phi_psi, cfg.window),
        "frame level (4 x 32 ch, 20 steps)": (pyr.frame.tree.block.phi_psi, cfg.window // 2),
        "clip level (4 x 32 ch, 8 steps)": (pyr.clip.tree.block.phi_psi, cfg.frame_steps // 2),
        "current frame (4 x 64 ch, 8 steps)": (pyr.current.tree.block.phi_psi,
                                               cfg.frame_steps // 2),
        "trunk guidance (2 x 64 ch, 11 nodes, 1x3)": (model.guide.phi_psi, pyr.num_nodes),
    }


def _proto(b, x, y) -> bytes:
    from .fixtures import onnx_model

    b.nodes[-1].output[0] = "y"
    return onnx_model("branch", b.nodes, {x.name: x.shape}, {"y": y.shape},
                      b.inits).SerializeToString()


def conv_form(branch, steps: int, dense: bool = False) -> bytes:
    """The writer's form (``bpg_graph._Branch``) on (1, G*C, 1, T); ``dense``: one Conv of
    the block-diagonal weights instead of the grouped one."""
    from bpg.export.bpg_graph import _Branch, _conv, _pad_matrix
    from bpg.export.onnx_ops import Builder

    br = _Branch(branch)
    b = Builder("f")
    x = b.input("x", (1, br.w1.shape[1] * br.groups, 1, steps))
    if not dense:
        return _proto(b, x, br(b, x))
    g = br.groups

    def block_diag(w: np.ndarray) -> np.ndarray:
        o, i = w.shape[0] // g, w.shape[1]
        full = np.zeros((w.shape[0], i * g, w.shape[2]))
        for k in range(g):
            full[k * o:(k + 1) * o, k * i:(k + 1) * i] = w[k * o:(k + 1) * o]
        return full

    h = _conv(b, x @ b.const(_pad_matrix(steps, br.pad)), block_diag(br.w1), br.b1, 1)
    h = b.node("LeakyRelu", [h.name], h.shape, alpha=br.slope)
    y = _conv(b, h, block_diag(br.w2), br.b2, 1)
    return _proto(b, x, b.node("Tanh", [y.name], y.shape))


def time_major_form(branch, steps: int) -> bytes:
    """Input (G, T, C): im2col by one row Gather, one batched MatMul per convolution."""
    from bpg.export.bpg_graph import _Branch
    from bpg.export.onnx_ops import Builder

    br = _Branch(branch)
    g, c = br.groups, br.w1.shape[1]
    b = Builder("t")
    x = b.input("x", (g, steps, c))

    def conv(v, w, bias, pad):
        k, hid = w.shape[-1], w.shape[0] // g
        t_out = v.shape[1] + 2 * pad - k + 1
        idx = np.clip(np.arange(t_out)[:, None] + np.arange(k)[None] - pad, 0, v.shape[1] - 1)
        cols = b.node("Gather", [v.name, b.ints(idx.reshape(-1))], (g, t_out * k, v.shape[2]),
                      axis=1)
        cols = b.ops.reshape(cols, (g, t_out, k * v.shape[2]))
        # (G, k * C_in, C_out): row j * C_in + c of group q is w[q * hid + o, c, j]
        wt = w.reshape(g, hid, w.shape[1], k).transpose(0, 3, 2, 1).reshape(g, -1, hid)
        return cols @ b.const(wt) + b.const(bias.reshape(g, 1, hid))

    h = conv(x, br.w1, br.b1, br.pad)
    h = b.node("LeakyRelu", [h.name], h.shape, alpha=br.slope)
    y = conv(h, br.w2, br.b2, 0)
    return _proto(b, x, b.node("Tanh", [y.name], y.shape))


def l2_chain(n: int, distinct: bool, seed: int = 0) -> bytes:
    """n chained 1x5 Convs (256 channels, 4 groups, zero pads keep 14 steps), one shared or
    n distinct weights."""
    from onnx import helper, numpy_helper

    from .fixtures import onnx_model

    rng = np.random.default_rng(seed)
    nodes, inits, x = [], [], "x"
    for i in range(n):
        name = f"w{i if distinct else 0}"
        if distinct or i == 0:
            w = (rng.standard_normal((256, 64, 1, 5)) * 0.05).astype(np.float32)
            inits.append(numpy_helper.from_array(w, name))
        nodes.append(helper.make_node("Conv", [x, name], [f"y{i}"], group=4,
                                      kernel_shape=[1, 5], pads=[0, 2, 0, 2]))
        x = f"y{i}"
    shape = [1, 256, 1, 14]
    return onnx_model("chain", nodes, {"x": shape}, {x: shape}, inits).SerializeToString()


def shared_weights(model, min_bytes: int = 16384):
    """``model`` (an ONNX ModelProto, changed in place) with every initialiser of at least
    ``min_bytes`` that has the shape of an earlier one replaced by that earlier one: the same
    nodes, shapes and FLOPs, fewer distinct weight bytes (wrong outputs: timing only).
    Returns (weight bytes before, after)."""
    from onnx import numpy_helper

    first: dict[tuple, str] = {}
    rename: dict[str, str] = {}
    before = after = 0
    for t in model.graph.initializer:
        arr = numpy_helper.to_array(t)
        before += arr.nbytes
        key = (arr.dtype.str, arr.shape)
        if arr.nbytes >= min_bytes and key in first:
            rename[t.name] = first[key]
        else:
            first.setdefault(key, t.name)
            after += arr.nbytes
    for n in model.graph.node:
        n.input[:] = [rename.get(i, i) for i in n.input]
    kept = [t for t in model.graph.initializer if t.name not in rename]
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)
    return before, after


def prefix(model, tensor: str) -> tuple[bytes, int]:
    """The part of the ONNX ``model`` that computes ``tensor``, as its only output, and its
    node count: the cost of the graph up to that point."""
    from onnx import TensorProto, helper

    producer = {o: n for n in model.graph.node for o in n.output}
    keep, todo = set(), [tensor]
    while todo:
        n = producer.get(todo.pop())
        if n is not None and id(n) not in keep:
            keep.add(id(n))
            todo.extend(n.input)
    nodes = [n for n in model.graph.node if id(n) in keep]
    used = {i for n in nodes for i in n.input}
    graph = helper.make_graph(nodes, "prefix", [i for i in model.graph.input if i.name in used],
                              [helper.make_tensor_value_info(tensor, TensorProto.FLOAT, None)],
                              [t for t in model.graph.initializer if t.name in used])
    out = helper.make_model(graph, opset_imports=model.opset_import)
    out.ir_version = model.ir_version
    return out.SerializeToString(), len(nodes)


def default_cuts(model) -> list[tuple[str, str]]:
    """(name, tensor) of a one-graph file's parts: the end of the pre-processing (the
    network's input) and of the network (``rot6d``); the rest is decode, FK, quaternions."""
    from bpg.runtime import posegraph as pg

    pre_out = {o for n in model.graph.node if n.name.startswith("pre/") for o in n.output}
    feats = next(i for n in model.graph.node if n.name.startswith("net/") for i in n.input
                 if i in pre_out)
    return [("pre-processing", feats), ("network", pg.OUTPUT_ROT6D)]


def form_outputs(branch, steps: int, x: np.ndarray) -> dict[str, np.ndarray]:
    """Every form's output on ``x`` (1, G*C, T), in the training layout (1, G*C, T)."""
    g = int(branch.net[1].groups)
    c = x.shape[1] // g
    tm = np.ascontiguousarray(x.reshape(g, c, steps).transpose(0, 2, 1))
    out = {
        "conv": session(conv_form(branch, steps)).run(None, {"x": x[:, :, None]})[0][:, :, 0],
        "dense": session(conv_form(branch, steps, dense=True)).run(
            None, {"x": x[:, :, None]})[0][:, :, 0],
    }
    y = session(time_major_form(branch, steps)).run(None, {"x": tm})[0]
    out["time-major"] = y.transpose(0, 2, 1).reshape(1, g * c, steps)
    return out


def check_forms(branch, steps: int, seed: int = 0) -> dict[str, float]:
    """max |form - training forward| per form on one random input; raises above FORM_TOL."""
    import torch

    rng = np.random.default_rng(seed)
    c = int(branch.net[1].in_channels)
    x = rng.standard_normal((1, c, steps)).astype(np.float32)
    with torch.no_grad():
        want = branch.eval()(torch.from_numpy(x)).numpy()
    errs = {k: float(np.abs(v - want).max()) for k, v in form_outputs(branch, steps, x).items()}
    bad = {k: e for k, e in errs.items() if not e <= FORM_TOL}
    if bad:
        raise RuntimeError(f"branch forms differ from the training forward: {bad}")
    return errs


def _time(sessions: dict[Any, tuple[Any, dict]], rounds: int, calls: int) -> dict[Any, float]:
    """Median over interleaved rounds (the benchmarks' one timer, bench/timing.py) of the mean
    µs per run in each round's block of ``calls`` runs."""
    variants = {k: Variant(str(k), "run", 1, rounds * calls, calls,
                           lambda i, s=s, feed=feed: s.run(None, feed))
                for k, (s, feed) in sessions.items()}
    run_interleaved(list(variants.values()), rounds, warmup=calls)
    return {k: float(np.median(v.samples.wall.reshape(rounds, calls).mean(1)) / 1e3)
            for k, v in variants.items()}


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--rounds", type=int, default=15, help="interleaved rounds")
    ap.add_argument("--calls", type=int, default=300, help="runs per variant and round")
    ap.add_argument("--chain", type=int, default=12, help="convolutions in the L2 probe")
    ap.add_argument("--file", default=None,
                    help="one-graph file for the weight-traffic probe and the segment timings "
                         "(default: the shipped one)")
    ap.add_argument("--cut", action="append", default=[], metavar="NAME=TENSOR",
                    help="also time the file up to TENSOR (repeatable, in graph order; "
                         "default cuts: the end of the pre-processing and of the network)")
    add_options(ap, "cores", "note")


def run(args: argparse.Namespace) -> int:
    import onnx
    import torch
    from bpg.models.bpg import BPG, EDGE
    from bpg.runtime import posegraph as pg
    from bpg.runtime.metadata import ModelMetadata

    torch.manual_seed(0)
    model = BPG(EDGE).eval()
    rec = describe_run(args.command_line)
    rec["pinned_to"] = pin(parse_cores(args.cores))
    rng = np.random.default_rng(1)
    sessions, rows = {}, []
    for name, (branch, steps) in branches(model).items():
        errs = check_forms(branch, steps)
        g = int(branch.net[1].groups)
        c = int(branch.net[1].in_channels)
        x = rng.standard_normal((1, c, 1, steps)).astype(np.float32)
        tm = rng.standard_normal((g, steps, c // g)).astype(np.float32)
        sessions[(name, "conv")] = (session(conv_form(branch, steps)), {"x": x})
        sessions[(name, "dense")] = (session(conv_form(branch, steps, dense=True)), {"x": x})
        sessions[(name, "time-major")] = (session(time_major_form(branch, steps)), {"x": tm})
        rows.append((name, errs))
    path, _ = resolve_model(args.file)
    proto = onnx.load(path)
    meta = ModelMetadata.from_props({p.key: p.value for p in proto.metadata_props})
    t = np.arange(int(meta.window) + 2) / float(meta.fps)  # a device window of a walk
    feed = {pg.INPUT_POSES: np.stack(device_poses(t), 1)[None].astype(np.float32),
            pg.INPUT_REST: np.asarray(meta.rest_offsets, np.float32)}
    sessions[("file", "as written")] = (session(proto.SerializeToString()), feed)
    cuts = default_cuts(proto)
    for text in args.cut:
        name, _, tensor = text.partition("=")
        cuts.insert(len(cuts) - 1, (name, tensor))
    nodes = {}
    for name, tensor in cuts:
        data, nodes[name] = prefix(proto, tensor)
        s = session(data)
        names = {i.name for i in s.get_inputs()}
        sessions[("cut", name)] = (s, {k: v for k, v in feed.items() if k in names})
    before, after = shared_weights(proto)
    sessions[("file", "shared weights")] = (session(proto.SerializeToString()), feed)
    n = int(args.chain)
    xc = rng.standard_normal((1, 256, 1, 14)).astype(np.float32)
    for k in (1, n):
        for distinct in (False, True):
            sessions[("chain", k, distinct)] = (session(l2_chain(k, distinct)), {"x": xc})
    us = _time(sessions, args.rounds, args.calls)
    rec["loadavg_after"] = load_average()
    rec["branches"] = [{"branch": name, "max_abs_error": errs,
                        "us": {f: us[(name, f)] for f in ("conv", "time-major", "dense")}}
                       for name, errs in rows]
    shared, distinct = us[("chain", n, False)] / n, us[("chain", n, True)] / n
    rec["l2_probe"] = {"convs": n, "weights_kb_each": 320, "us_per_conv_shared": shared,
                       "us_per_conv_distinct": distinct, "single_conv_us": us[("chain", 1, False)],
                       "us_per_mb_beyond_l2": (distinct - shared) / 0.32768}
    rec["weight_probe"] = {"file": _shown(path), "weight_mb": before / 1e6,
                           "distinct_weight_mb_shared": after / 1e6,
                           "us_as_written": us[("file", "as written")],
                           "us_shared_weights": us[("file", "shared weights")]}
    whole = us[("file", "as written")]
    rec["segments"] = [{"cut": name, "tensor": tensor, "nodes": nodes[name],
                        "us": us[("cut", name)]} for name, tensor in cuts]
    rec["segments"].append({"cut": "whole file", "tensor": None, "nodes": len(proto.graph.node),
                            "us": whole})
    rec["settings"] = {"rounds": args.rounds, "calls": args.calls}
    rec["note"] = args.note
    md, js = write_run(out_path(args.out), "conv_forms", rec, render)
    print(render({"runs": [rec]}))
    print(f"wrote {md} and {js}")
    return 0


def _shown(path) -> str:
    """``path`` relative to the checkout when it is inside it (results name repo files so)."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO_ROOT)) if p.is_relative_to(REPO_ROOT) else str(p)


def render(data: dict[str, Any]) -> str:
    lines = ["# Temporal convolution branches: forms and cache cost", "",
             "Generated by `bpg bench conv-forms` (bench/conv_forms.py); newest run first.", ""]
    for rec in reversed(data["runs"]):
        lines += header(rec, f"Run {rec['date']}")
        if rec.get("note"):
            lines += [rec["note"], ""]
        s = rec["settings"]
        lines += [f"Each branch of a random-weight `edge` network (pad, conv(k), LeakyReLU, "
                  f"conv(3), tanh) in three forms from the same weights, each checked against "
                  f"the training module's forward (max |error| <= {FORM_TOL:g}); onnxruntime, "
                  f"1 thread, pinned to {rec.get('pinned_to')}; median over {s['rounds']} "
                  f"interleaved rounds of the mean over {s['calls']} runs (µs per run, the "
                  "run call's own cost included).", ""]
        body = []
        for b in rec["branches"]:
            u, e = b["us"], b["max_abs_error"]
            body.append([b["branch"], fmt(u["conv"]), fmt(u["time-major"]), fmt(u["dense"]),
                         f"{max(e.values()):.1e}"])
        lines += table(["branch", "conv (written now)", "time-major Gather + MatMul",
                        "dense Conv", "max error"], body, "lrrrr")
        p = rec["l2_probe"]
        lines += ["", f"L2 probe: {p['convs']} chained 1x5 Convs of the current-frame level's "
                  f"shape ({p['weights_kb_each']} kB of weights each): "
                  f"{fmt(p['us_per_conv_shared'])} µs per convolution with one shared weight, "
                  f"{fmt(p['us_per_conv_distinct'])} µs with distinct weights "
                  f"({fmt(p['us_per_mb_beyond_l2'])} µs per MB of weights beyond the cache); "
                  f"one convolution alone (with its layout changes) {fmt(p['single_conv_us'])} "
                  "µs.", ""]
        q = rec.get("weight_probe")
        if q:
            lines += [f"Weight-traffic probe on `{q['file']}`: the one-graph file as written "
                      f"({fmt(q['weight_mb'], 2)} MB of weights) "
                      f"{fmt(q['us_as_written'])} µs per run; the same graph with every weight "
                      f"of >= 16 kB that has an earlier weight's shape replaced by that one "
                      f"(same nodes, shapes and FLOPs, {fmt(q['distinct_weight_mb_shared'], 2)} "
                      f"MB of distinct weights; its outputs are wrong, timing only) "
                      f"{fmt(q['us_shared_weights'])} µs.", ""]
        seg = rec.get("segments")
        if seg:
            lines += ["The same file timed up to each cut (the graph part that computes that "
                      "tensor, run alone; the run call's cost is in every row):", ""]
            body, prev = [], 0.0
            for x in seg:
                body.append([x["cut"], f"`{x['tensor']}`" if x["tensor"] else "–", x["nodes"],
                             fmt(x["us"]), fmt(x["us"] - prev)])
                prev = x["us"]
            lines += table(["up to", "tensor", "nodes", "µs", "+ µs"], body, "llrrr") + [""]
    return "\n".join(lines) + "\n"
