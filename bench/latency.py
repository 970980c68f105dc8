"""``bpg bench latency``: per-frame latency of every model in every execution mode, interleaved
(modes, floors, ratios, goals: docs/benchmarks.md)."""

from __future__ import annotations

import argparse
import cProfile
import gc
import json
import logging
import math
import os
import pstats
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from . import env
from .fixtures import DEFAULT_CACHE, benchmark_inputs, real_test_sequences, synthetic_sequence
from .model_under_test import (
    MODEL_NAMES,
    SHIPPED,
    BenchModel,
    build_models,
    default_model_names,
    file_models,
    graph_call,
    model_metadata,
    session,
)
from .report import add_options, comma_list, fmt, header, out_path, table, write_run
from .roofline import count_flops, measure_bandwidth, measure_peak
from .timing import Samples, Variant, run_interleaved, summarize, time_block

log = logging.getLogger("bpg.bench")


class StreamFeeder:
    """Feeds one estimator an endless device stream with increasing timestamps."""

    def __init__(self, est, devices: np.ndarray, fps: float) -> None:
        self.est = est
        self.frames = [tuple(np.ascontiguousarray(d[s]) for s in range(3)) for d in devices]
        self.dt = 1.0 / fps
        self.n = 0

    def __call__(self, _i: int) -> object:
        h, left, right = self.frames[self.n % len(self.frames)]
        t = self.n * self.dt
        self.n += 1
        return self.est.step(t, h, left, right)


#: torch modes -> the grad-free context each runs in
TORCH_MODES = {"torch-eager": "no_grad", "torch-inference": "inference_mode"}


def _timed(make: Callable[[], Any]) -> tuple[Any, float]:
    """``make()`` and the seconds it took (session set-up time)."""
    t0 = time.perf_counter()
    made = make()
    return made, time.perf_counter() - t0


def _torch_call(module, pool: np.ndarray, context: str) -> Callable[[int], object]:
    import torch

    tpool = [torch.from_numpy(x) for x in np.ascontiguousarray(pool)]
    grad_free = getattr(torch, context)

    def call(i: int) -> object:
        with grad_free():
            return module(tpool[i % len(tpool)])

    return call


#: the parts of a one-graph file (``export/onegraph.assemble``'s node-name prefixes), each
#: timed alone in the ``parts`` mode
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
    values it makes that the rest of the file or the file's outputs read; a part that holds
    an If is cut whole, where ``onnx.utils.Extractor`` fails."""
    import onnx
    from onnx import helper

    inferred = onnx.shape_inference.infer_shapes(model)
    known = {v.name: v for v in [*inferred.graph.value_info, *inferred.graph.input,
                                 *inferred.graph.output]}
    nodes = [n for n in model.graph.node if n.name.startswith(part + "/")]
    made = {o for n in nodes for o in n.output}
    reads = _read_names(helper.make_graph(nodes, part, [], []))
    inits = [t for t in model.graph.initializer if t.name in reads]
    rest = helper.make_graph([n for n in model.graph.node
                              if not n.name.startswith(part + "/")], "rest", [], [])
    wanted = (_read_names(rest) | {o.name for o in model.graph.output}) & made
    graph = helper.make_graph(
        nodes, part, [known[n] for n in sorted(reads - made - {t.name for t in inits})],
        [known[n] for n in sorted(wanted)], inits)
    out = helper.make_model(graph, opset_imports=model.opset_import)
    out.ir_version = model.ir_version
    return out.SerializeToString()


def part_calls(path: Path, threads: int, pool: np.ndarray,
               windows: int = 64) -> dict[str, tuple[Callable[[int], object], float]]:
    """part -> (``call(i)``, session setup s) of the file's :data:`PARTS`, each cut as a graph
    of its own and fed what the parts before it make of the first ``windows`` windows of
    ``pool`` (cycled)."""
    import onnx
    from bpg.runtime.posegraph import session_feeds

    model = onnx.load(str(path))
    values = session_feeds(session(path, threads), pool[:windows])
    out = {}
    for part in PARTS:
        s, setup = _timed(lambda part=part: session(cut(model, part), threads))
        feeds = [{i.name: v[i.name] for i in s.get_inputs()} for v in values]
        for v, f in zip(values, feeds, strict=True):
            v.update(zip([o.name for o in s.get_outputs()], s.run(None, f), strict=True))
        out[part] = (lambda i, s=s, feeds=feeds: s.run(None, feeds[i % len(feeds)]), setup)
    return out


def revision_estimator(rev: str, tmp: Path):
    """``PoseEstimator`` of ``runtime/`` at git revision ``rev``, imported as a package of its
    own (``bpg_runtime_REV``) from an archive of that revision unpacked into ``tmp``."""
    import importlib
    import subprocess
    import sys

    tar = subprocess.run(["git", "-C", str(env.REPO_ROOT), "archive", rev, "runtime"],
                         check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp)], input=tar, check=True)
    package = f"bpg_runtime_{rev}".replace("-", "_").replace(".", "_")
    (tmp / "runtime").rename(tmp / package)
    sys.path.insert(0, str(tmp))
    return importlib.import_module(f"{package}.estimator").PoseEstimator


def graph_window(path: Path) -> int:
    """The input window of a one-graph file, as its metadata says (what the runtime reads)."""
    return int(model_metadata(path).window)


def window_pools(models: dict[str, BenchModel], cache: Path,
                 pool: np.ndarray) -> dict[str, np.ndarray]:
    """Each model's window pool: ``pool`` (the default window's) or, for a file with another
    window, the same test windows at its length."""
    by_window = {int(pool.shape[2]): pool}
    out = {}
    for name, bm in models.items():
        w = graph_window(bm.onnx_path)
        if w not in by_window:
            by_window[w] = benchmark_inputs(cache, window=w)[1]
        out[name] = by_window[w]
    return out


def build_variants(models: dict[str, BenchModel], threads: int, pools: dict[str, np.ndarray],
                   stream, frames: int, paper_frames: int, rounds: int, modes: list[str],
                   revisions: dict[str, type] | None = None) -> list[Variant]:
    """Create sessions/estimators (timed: setup_s) and the per-frame callables on each
    model's window pool; ``revisions``: rev -> the ``PoseEstimator`` of another revision,
    each a ``step@REV``."""
    from bpg.runtime.estimator import PoseEstimator

    steppers = {"step": PoseEstimator, **{f"step@{r}": c for r, c in (revisions or {}).items()}}
    variants: list[Variant] = []
    for name, bm in models.items():
        pool = pools[name]
        n = paper_frames if name == "paper" else frames
        block = max(1, math.ceil(n / rounds))
        if "ort" in modes:
            sess, setup = _timed(lambda bm=bm: session(bm.onnx_path, threads))
            variants.append(Variant(name, "ort", threads, n, block, graph_call(sess, pool),
                                    setup_s=setup))
        for part, (call, setup) in (part_calls(bm.onnx_path, threads, pool).items()
                                    if "parts" in modes else ()):
            variants.append(Variant(name, part, threads, n, block, call, setup_s=setup))
        for mode, cls in steppers.items() if "step" in modes else ():
            est, setup = _timed(lambda bm=bm, c=cls: c(str(bm.onnx_path), threads=threads))
            feed = StreamFeeder(est, stream.devices, stream.fps)
            variants.append(Variant(name, mode, threads, n, block, feed, setup_s=setup))
        for mode in [m for m in TORCH_MODES if m in modes and bm.torch_module is not None]:
            import torch

            call = _torch_call(bm.torch_module, pool, TORCH_MODES[mode])
            variants.append(Variant(name, mode, threads, n, block, call,
                                    lambda k=threads: torch.set_num_threads(k)))
    return variants


def profile_ort(path: Path, threads: int, pool: np.ndarray, frames: int) -> dict[str, Any]:
    """onnxruntime profiler: share of kernel time per op type over ``frames`` runs."""
    with tempfile.TemporaryDirectory(prefix="bpg-prof-") as tmp:
        sess = session(path, threads, profile_prefix=os.path.join(tmp, "ort"))
        call = graph_call(sess, pool)
        for i in range(frames):
            call(i)
        prof = sess.end_profiling()
        events = json.loads(Path(prof).read_text())
    per_op: dict[str, float] = {}
    model_run = 0.0
    for e in events:
        if e.get("cat") == "Node" and str(e.get("name", "")).endswith("_kernel_time"):
            op = e.get("args", {}).get("op_name", "?")
            per_op[op] = per_op.get(op, 0.0) + float(e.get("dur", 0))
        elif e.get("cat") == "Session" and e.get("name") == "model_run":
            model_run += float(e.get("dur", 0))
    kernels = sum(per_op.values())
    rows = sorted(per_op.items(), key=lambda kv: -kv[1])
    return {
        "frames": frames,
        "model_run_us_per_frame": model_run / frames,
        "kernel_us_per_frame": kernels / frames,
        "outside_kernels_us_per_frame": (model_run - kernels) / frames,
        "ops": [{"op": op, "us_per_frame": d / frames, "share": d / kernels if kernels else 0}
                for op, d in rows],
    }


def profile_step(path: Path, threads: int, stream, frames: int) -> dict[str, Any]:
    """cProfile of ``step()``: where the full runtime's time goes, by function (self time)."""
    from bpg.runtime.estimator import PoseEstimator

    feed = StreamFeeder(PoseEstimator(str(path), threads=threads), stream.devices, stream.fps)
    for i in range(50):
        feed(i)
    prof = cProfile.Profile()
    prof.enable()
    for i in range(frames):
        feed(i)
    prof.disable()
    st = pstats.Stats(prof)
    total = sum(v[2] for v in st.stats.values())
    rows = []
    for (file, line, func), (_cc, nc, tt, ct, _callers) in st.stats.items():
        rows.append({"function": f"{Path(file).name}:{line}:{func}", "calls_per_frame":
                     nc / frames, "self_us_per_frame": tt / frames * 1e6,
                     "cum_us_per_frame": ct / frames * 1e6, "self_share": tt / total})
    rows.sort(key=lambda r: -r["self_us_per_frame"])
    return {"frames": frames, "note": "cProfile adds overhead per Python call; shares, not "
            "absolute times, are meaningful", "top": rows[:15]}


def sequence_throughput(path: Path, seqs: list, threads: int) -> dict[str, Any]:
    """Offline ``estimate_sequence`` frames/s over whole sequences."""
    from bpg.runtime.estimator import PoseEstimator

    est = PoseEstimator(str(path), threads=threads)
    timed = Samples(len(seqs))
    time_block(lambda k: est.estimate_sequence(
        np.arange(seqs[k].num_frames) / seqs[k].fps, *seqs[k].devices.swapaxes(0, 1)),
        0, len(seqs), timed)
    frames, wall = sum(s.num_frames for s in seqs), timed.wall.sum() / 1e9
    return {"frames": frames, "sequences": len(seqs), "seconds": wall,
            "frames_per_s": frames / wall, "thread_cpu_s": timed.thread_cpu.sum() / 1e9,
            "threads": threads}


def _ratio(res: dict[str, dict], a: str, b: str, stat: str = "p50_us") -> float | None:
    if a in res and b in res and res[b].get(stat):
        return res[a][stat] / res[b][stat]
    return None


def ratios(res: dict[str, dict], threads: int) -> list[dict[str, Any]]:
    """Every comparison the variants of this run allow (p50 / p50; >1: the first is slower):
    each mode against the graph alone, step() against other revisions' (``step@REV``), fp32
    against int8, and each model against the random-weight edge (the reference network) in the
    same mode."""
    t = f"{threads}t"
    keys = [k for k in res if k.endswith(f"/{t}")]
    models = list(dict.fromkeys(k.split("/")[0] for k in keys))
    modes = [m for m in dict.fromkeys(k.split("/")[1] for k in keys) if m != "ort"]
    pairs = []
    for m in models:
        pairs += [(f"{m}: {mode} vs ort", f"{m}/{mode}/{t}", f"{m}/ort/{t}") for mode in modes]
        pairs += [(f"{m}: step vs {mode}", f"{m}/step/{t}", f"{m}/{mode}/{t}")
                  for mode in modes if mode.startswith("step@")]
        if f"{m}-int8" in models:
            pairs += [(f"{m}: fp32 vs int8 ({mode})", f"{m}/{mode}/{t}", f"{m}-int8/{mode}/{t}")
                      for mode in ("ort", "step")]
        if m != "edge" and not m.endswith("-int8"):
            pairs += [(f"{m} vs edge ({mode})", f"{m}/{mode}/{t}", f"edge/{mode}/{t}")
                      for mode in ("ort", "step")]
        if m not in MODEL_NAMES:  # a --file model: how it compares with AvatarPoser
            pairs += [(f"avatarposer vs {m} ({mode})", f"avatarposer/{mode}/{t}",
                       f"{m}/{mode}/{t}") for mode in ("ort", "step")]
    out = []
    for label, a, b in pairs:
        r = _ratio(res, a, b)
        if r is not None:
            out.append({"threads": threads, "comparison": label, "a": a, "b": b, "ratio": r})
    return out


#: Issue #12's goals (one-graph file): step() p50 <= 0.5 ms, p99 <= 0.9 ms, the graph alone
#: (``ort``: features, network, decode, FK) <= 0.30 ms; and the older int8 goal.
GOALS = (
    ("edge full step() p50 <= 500 us (fp32, 1 core)", "edge/step/1t", "p50_us", 500.0),
    ("edge full step() p99 <= 900 us (fp32, 1 core)", "edge/step/1t", "p99_us", 900.0),
    ("edge one-graph run p50 <= 300 us (fp32, 1 core)", "edge/ort/1t", "p50_us", 300.0),
    ("edge-int8 full step() p50 <= 400 us (1 core)", "edge-int8/step/1t", "p50_us", 400.0),
)


def goals(res: dict[str, dict], roof: dict[str, dict]) -> list[dict[str, Any]]:
    """The goals, judged on the shipped files when they were timed, else on edge."""
    out = []
    for label, key, stat, limit in GOALS:
        for prefix, tag in (("shipped", " [shipped file]"), ("edge", "")):
            k = key.replace("edge", prefix, 1)
            if k in res:
                v = res[k][stat]
                out.append({"goal": label + tag, "value": v, "limit": limit,
                            "met": v <= limit})
    for label, a, b, need in (
        ("edge >= 5x faster than AvatarPoser (step, 1 core)", "avatarposer/step/1t",
         "edge/step/1t", 5.0),
        ("shipped >= 5x faster than AvatarPoser (step, 1 core)", "avatarposer/step/1t",
         "shipped/step/1t", 5.0),
        ("edge onnxruntime >= 2x faster than torch eager (1 core)", "edge/torch-eager/1t",
         "edge/ort/1t", 2.0),
    ):
        r = _ratio(res, a, b)
        if r is not None:
            out.append({"goal": label, "value": r, "limit": need, "met": r >= need})
    for name in ("shipped", "edge"):
        if name in roof and "achieved_fraction_1t" in roof[name]:
            f = roof[name]["achieved_fraction_1t"]
            out.append({"goal": f"{name} achieves >= 33 % of its compute floor (one graph, "
                                "1 core)", "value": f, "limit": 0.33, "met": f >= 0.33})
    return out


def roofline(models: dict[str, BenchModel], res: dict[str, dict], peaks: dict[int, dict],
             bw: dict[str, float]) -> dict[str, dict]:
    """Compute and memory floors per model and the fraction of them achieved (model only); the
    memory floor binds only weights larger than the last-level cache (docs/benchmarks.md)."""
    cache_bytes = env.cache_bytes()
    out = {}
    for name, bm in models.items():
        c = count_flops(bm.onnx_path)
        resident = cache_bytes is not None and c["weight_bytes"] < cache_bytes
        row: dict[str, Any] = {**c, "file_bytes": bm.file_bytes, "params": bm.params,
                               "llc_bytes": cache_bytes, "weights_fit_in_llc": resident}
        for t, pk in peaks.items():
            key = f"{name}/ort/{t}t"
            compute_floor = c["flops"] / pk["peak"] * 1e6
            mem_floor = c["weight_bytes"] / bw["copy"] * 1e6
            row[f"compute_floor_us_{t}t"] = compute_floor
            row[f"memory_floor_us_{t}t"] = mem_floor
            memory_bound = not resident and mem_floor > compute_floor
            row[f"bound_{t}t"] = "memory" if memory_bound else (
                "compute (weights cache-resident)" if resident else "compute")
            if key in res:
                p50 = res[key]["p50_us"]
                row[f"achieved_fraction_{t}t"] = compute_floor / p50
                floor = max(compute_floor, mem_floor) if memory_bound else compute_floor
                row[f"achieved_of_roofline_{t}t"] = floor / p50
                row[f"achieved_gflops_{t}t"] = c["flops"] / p50 / 1e3
        out[name] = row
    return out


#: the models profiled and run offline (when in the run)
PROFILED = ("edge", "edge-int8", "avatarposer", "shipped", "shipped-int8")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", default=None, type=comma_list(),
                        help=f"comma list from {', '.join(MODEL_NAMES)} (default: the first "
                             "four, plus shipped / shipped-int8 if runtime/assets has them)")
    parser.add_argument("--frames", type=int, default=10000, help="timed frames per variant")
    parser.add_argument("--paper-frames", type=int, default=200,
                        help="timed frames per BPG-paper variant (it is ~1000x slower)")
    parser.add_argument("--warmup", type=int, default=300, help="warm-up calls per variant")
    parser.add_argument("--rounds", type=int, default=50, help="interleaving rounds per phase")
    parser.add_argument("--threads", default="1,2", type=comma_list(int),
                        help="phases to run: 1 (first core, 1 thread), 2 (all --cores, 2 "
                             "threads) or both")
    parser.add_argument("--modes", default="ort,step,torch-eager,torch-inference",
                        type=comma_list(),
                        help="comma list of ort, parts (the file's pre-processing, network "
                             "and post-processing, each alone), step, torch-eager, "
                             "torch-inference")
    parser.add_argument("--file", action="append", default=[], metavar="NAME=PATH",
                        help="also time this ONNX file as NAME (repeatable); ratios: "
                             "NAME vs edge, avatarposer vs NAME")
    parser.add_argument("--workdir", default=None, help="where exported models go (temp)")
    parser.add_argument("--reuse", action="store_true",
                        help="reuse ONNX files already exported into --workdir")
    parser.add_argument("--runtime-rev", action="append", default=[], metavar="REV",
                        help="also time step() of runtime/ at git revision REV (mode "
                             "step@REV, repeatable; ratios: step@REV vs ort)")
    add_options(parser, "cache", cores={"default": "0,1", "help": "cores to pin to: '0' "
                                        "(1-thread phase only) or '0,1' (both)"})
    parser.add_argument("--no-profile", action="store_true", help="skip the profiles")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    names = args.models or default_model_names()
    bad = [m for m in names if m not in MODEL_NAMES]
    if bad:
        raise SystemExit(f"unknown models {bad}; choose from {MODEL_NAMES}")
    cores, modes = args.cores or sorted(os.sched_getaffinity(0))[:1], args.modes
    desc = env.describe_run(args.command_line)
    env.pin(cores[:1])
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bpg-bench-"))
    revisions = {r: revision_estimator(r, Path(tempfile.mkdtemp(prefix="bpg-rev-")))
                 for r in args.runtime_rev}
    log.info("exporting %s into %s", names, work)
    models = {**build_models(names, work, reuse=args.reuse), **file_models(args.file)}
    cache = Path(args.cache or DEFAULT_CACHE)
    inputs_desc, pool, stream = benchmark_inputs(cache)
    pools = window_pools(models, cache, pool)
    phases = ([(cores[:1], 1)] if 1 in args.threads else []) + (
        [(cores, 2)] if len(cores) >= 2 and 2 in args.threads else [])
    results: dict[str, dict] = {}
    setup: dict[str, float] = {}
    peaks: dict[int, dict] = {}
    t_start = time.perf_counter()
    for phase_cores, threads in phases:
        env.pin(phase_cores)
        log.info("phase: cores %s, %d thread(s): measuring GEMM peak", phase_cores, threads)
        peaks[threads] = measure_peak(threads)
        variants = build_variants(models, threads, pools, stream, args.frames,
                                  args.paper_frames, args.rounds, modes, revisions)
        for v in variants:
            if v.setup_s is not None:
                setup[v.key] = v.setup_s
        log.info("phase: %d variants, %d rounds", len(variants), args.rounds)
        gc.collect()
        run_interleaved(variants, args.rounds, args.warmup)
        for v in variants:
            results[v.key] = summarize(v.samples)
        del variants
        gc.collect()
    env.pin(cores[:1])
    bw = measure_bandwidth()
    roof = roofline(models, results, peaks, bw)
    profiled = [n for n in PROFILED if n in models]
    profiles: dict[str, Any] = {} if args.no_profile else {
        f"{n}/ort/1t": profile_ort(models[n].onnx_path, 1, pools[n], 2000) for n in profiled}
    step_model = "shipped" if "shipped" in models else "edge"
    if not args.no_profile and step_model in models and "step" in modes:
        profiles[f"{step_model}/step/1t"] = profile_step(models[step_model].onnx_path, 1,
                                                         stream, 2000)
    seqs = real_test_sequences(cache, limit=8) or [synthetic_sequence()]
    throughput = {n: sequence_throughput(models[n].onnx_path, seqs, 1) for n in profiled}
    shipped = {p.name: os.path.getsize(p) for p in SHIPPED.values() if p.is_file()}
    record = {
        **desc,
        "duration_s": time.perf_counter() - t_start,
        "inputs": inputs_desc,
        "estimator": "bpg.runtime.estimator.PoseEstimator",
        "models": {n: {"source": m.source, "precision": m.precision, "params": m.params,
                       "file_bytes": m.file_bytes, "export_s": m.export_s,
                       "path": str(m.onnx_path)}
                   for n, m in models.items()},
        "shipped_files": shipped,
        "frames": args.frames, "paper_frames": args.paper_frames, "rounds": args.rounds,
        "warmup": args.warmup, "phases": [{"cores": c, "threads": t} for c, t in phases],
        "results": results,
        "session_setup_s": setup,
        "ratios": [r for _, t in phases for r in ratios(results, t)],
        "peak_flops": {str(t): v for t, v in peaks.items()},
        "bandwidth": bw,
        "roofline": roof,
        "goals": goals(results, roof),
        "profiles": profiles,
        "sequence_throughput": throughput,
    }
    md, js = write_run(out_path(args.out), "latency", record, lambda d: markdown(d["runs"]))
    print(f"wrote {md} and {js}")
    for g in record["goals"]:
        print(f"{'MET ' if g['met'] else 'MISS'} {g['goal']}: {g['value']:.3g}")
    return 0


def markdown(runs: list[dict[str, Any]]) -> str:
    lines = ["# Latency results", "",
             "Generated by `bpg bench latency`; methodology in `docs/benchmarks.md`. "
             "Newest run first. Every row names its run (UTC start time), described directly "
             "above its tables (command, machine, versions, load); `bench/results/latency.json` "
             "holds the raw figures of every run.", ""]
    for rec in reversed(runs):
        lines += _latency_run(rec)
    return "\n".join(lines) + "\n"


def _pct(x: float | None) -> str:
    return f"{fmt(100 * x if x is not None else None)} %"


def _latency_run(rec: dict[str, Any]) -> list[str]:
    run = f"{rec['date']}"
    lines = header(rec, f"Run {run}")
    lines += [f"- inputs: {rec['inputs']}", f"- full runtime: {rec['estimator']}",
              "- models: " + "; ".join(
                  f"{n} ({m['source']}, {m['precision']}, {m['params']:,} params, "
                  f"{m['file_bytes'] / 1e6:.2f} MB)" for n, m in rec["models"].items()),
              f"- frames per variant: {rec['frames']} (BPG-paper: {rec['paper_frames']}), "
              f"interleaved in {rec['rounds']} rounds, warm-up {rec['warmup']} calls",
              "- phases: " + "; ".join(f"cores {p['cores']} with {p['threads']} thread(s)"
                                        for p in rec["phases"]),
              f"- wall time of the run: {rec['duration_s']:.0f} s", ""]
    if rec.get("shipped_files"):
        lines += ["- shipped files: " + ", ".join(f"{k} {v / 1e6:.2f} MB"
                                                 for k, v in rec["shipped_files"].items()), ""]
    setup = rec["session_setup_s"]
    lines += ["#### Per-frame latency (µs)", "", *table(
        ["run", "variant", "frames", "p50", "p95", "p99", "max", "thread CPU p50",
         "process CPU mean", "frames >100 µs off-CPU", "block p50 range", "session setup (ms)"],
        [[run, key, r["frames"], *(fmt(r[f"{c}_us"]) for c in ("p50", "p95", "p99", "max")),
          fmt(r["thread_cpu_p50_us"]), fmt(r["process_cpu_mean_us"]),
          r["frames_off_cpu_over_100us"],
          f"{fmt(r.get('block_p50_min_us'))}–{fmt(r.get('block_p50_max_us'))}",
          fmt(setup[key] * 1e3 if setup.get(key) is not None else None)]
         for key, r in rec["results"].items()])]
    lines += ["", "#### Ratios (p50 of a / p50 of b, same run)", "", *table(
        ["run", "threads", "comparison", "ratio"],
        [[run, r["threads"], r["comparison"], f"{r['ratio']:.2f}"] for r in rec["ratios"]])]
    bw = rec["bandwidth"]
    lines += ["", "#### Distance to the limits", "",
              "Measured in the same run: fp32 GEMM 1024³ peak "
              + "; ".join(f"{t} thread(s): {v['peak'] / 1e9:.1f} GFLOP/s (onnxruntime "
                          f"{v['onnxruntime'] / 1e9:.1f}, torch {v.get('torch', 0) / 1e9:.1f})"
                          for t, v in rec["peak_flops"].items())
              + f"; memory: copy {bw['copy'] / 1e9:.1f} GB/s (read+write counted; the memory "
                f"floor uses this), reduction {bw['read'] / 1e9:.1f} GB/s (one thread, "
                f"{bw['array_bytes'] / 2**20:.0f} MiB arrays).", "", *table(
                    ["run", "model", "MFLOP/frame", "weight MB", "compute floor 1t (µs)",
                     "memory floor (µs)", "bound", "achieved GFLOP/s 1t",
                     "achieved / compute floor 1t", "achieved / roofline 1t"],
                    [[run, name, f"{r['flops'] / 1e6:.2f}", f"{r['weight_bytes'] / 1e6:.2f}",
                      fmt(r.get("compute_floor_us_1t"), 2), fmt(r.get("memory_floor_us_1t"), 2),
                      r.get("bound_1t", ""), fmt(r.get("achieved_gflops_1t"), 2),
                      _pct(r.get("achieved_fraction_1t")), _pct(r.get("achieved_of_roofline_1t"))]
                     for name, r in rec["roofline"].items()])]
    if any((r.get("achieved_fraction_1t") or 0) > 1 for r in rec["roofline"].values()):
        lines += ["", "**A fraction above 100 % means the measured peak of this run is an "
                  "underestimate** (the GEMM peak was measured while other processes loaded the "
                  "machine; runs before this code change timed one 0.5 s average instead of the "
                  "best single call)."]
    lines += ["", "int8 rows count integer multiply-adds against the fp32 peak. The memory floor "
              "(weights / copy bandwidth) binds only models whose weights exceed the "
              "last-level cache that /proc/cpuinfo reports; smaller models are judged on the "
              "compute floor.", "", "#### Goals", "", *table(
                  ["run", "goal", "measured", "limit", "met"],
                  [[run, g["goal"], f"{g['value']:.3g}", f"{g['limit']:.3g}",
                    "yes" if g["met"] else "**no**"] for g in rec["goals"]])]
    for key, p in rec.get("profiles", {}).items():
        lines += ["", f"#### Profile {key} ({p['frames']} frames)", ""]
        if "ops" in p:
            lines += [f"onnxruntime profiler: model_run {p['model_run_us_per_frame']:.1f} "
                      f"µs/frame, of which kernels {p['kernel_us_per_frame']:.1f} µs and "
                      f"{p['outside_kernels_us_per_frame']:.1f} µs outside kernels (session "
                      "overhead, allocation, profiling itself).", "", *table(
                          ["op type", "µs/frame", "share of kernel time"],
                          [[o["op"], f"{o['us_per_frame']:.2f}", f"{100 * o['share']:.1f} %"]
                           for o in p["ops"][:12]])]
        else:
            lines += [p["note"], "", *table(
                ["function", "calls/frame", "self µs/frame", "cum µs/frame", "self share"],
                [[f"`{o['function']}`", f"{o['calls_per_frame']:.1f}",
                  f"{o['self_us_per_frame']:.1f}", f"{o['cum_us_per_frame']:.1f}",
                  f"{100 * o['self_share']:.1f} %"] for o in p["top"]])]
    if rec.get("sequence_throughput"):
        lines += ["", "#### Offline throughput (`estimate_sequence`)", "", *table(
            ["run", "model", "frames", "frames/s", "thread CPU s"],
            [[run, name, t["frames"], f"{t['frames_per_s']:.0f}", f"{t['thread_cpu_s']:.2f}"]
             for name, t in rec["sequence_throughput"].items()])]
    return lines + [""]
