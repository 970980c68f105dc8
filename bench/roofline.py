"""Distance to the machine's limits: FLOPs and weight bytes per frame from the ONNX graph, and
the measured GEMM peak and memory bandwidth (definitions: docs/benchmarks.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .timing import Samples, time_block

MATMUL_OPS = {"MatMul", "MatMulInteger", "DynamicQuantizeMatMul", "MatMulIntegerToFloat",
              "QLinearMatMul", "FusedMatMul"}
CONV_OPS = {"Conv", "ConvInteger", "QLinearConv"}


def _shapes(model) -> dict[str, tuple[int, ...]]:
    from onnx import numpy_helper, shape_inference

    inferred = shape_inference.infer_shapes(model)
    g = inferred.graph
    out: dict[str, tuple[int, ...]] = {}
    for vi in list(g.input) + list(g.output) + list(g.value_info):
        dims = vi.type.tensor_type.shape.dim
        if all(d.HasField("dim_value") for d in dims):
            out[vi.name] = tuple(int(d.dim_value) for d in dims)
    for init in g.initializer:
        out[init.name] = tuple(numpy_helper.to_array(init).shape)
    return out


def count_flops(path: str | Path) -> dict[str, Any]:
    """FLOPs per frame (batch 1) by op type, weight bytes, and any nodes left uncounted."""
    import onnx

    model = onnx.load(str(path))
    shp = _shapes(model)
    by_op: dict[str, int] = {}
    unknown: list[str] = []
    for node in model.graph.node:
        op = node.op_type
        flops = None
        if op in MATMUL_OPS:
            a_name, b_name = node.input[0], node.input[3 if op == "QLinearMatMul" else 1]
            a, b = shp.get(a_name), shp.get(b_name)
            if a is not None and b is not None:
                m_k = a if len(a) >= 2 else (1,) + a
                k, n = (b[-2], b[-1]) if len(b) >= 2 else (b[0], 1)
                batch = int(np.prod(np.broadcast_shapes(m_k[:-2], b[:-2])))  # () -> 1
                flops = 2 * batch * m_k[-2] * k * n
        elif op == "Gemm":
            a, b = shp.get(node.input[0]), shp.get(node.input[1])
            if a is not None and b is not None:
                trans_a = any(at.name == "transA" and at.i for at in node.attribute)
                m, k = (a[1], a[0]) if trans_a else (a[0], a[1])
                trans_b = any(at.name == "transB" and at.i for at in node.attribute)
                n = b[0] if trans_b else b[1]
                flops = int(2 * m * k * n)
        elif op in CONV_OPS:
            w_name = node.input[3 if op == "QLinearConv" else 1]
            w, y = shp.get(w_name), shp.get(node.output[0])
            if w is not None and y is not None:
                # w: (Cout, Cin/group, *kernel); y: (N, Cout, *spatial)
                flops = int(2 * y[0] * int(np.prod(y[1:])) * int(np.prod(w[1:])))
        else:
            continue
        if flops is None:
            unknown.append(f"{op}:{node.name}")
            continue
        by_op[op] = by_op.get(op, 0) + flops
    weight_bytes = sum(
        int(np.prod(init.dims)) * _itemsize(init.data_type) for init in model.graph.initializer)
    return {"flops": int(sum(by_op.values())), "flops_by_op": by_op,
            "weight_bytes": int(weight_bytes), "uncounted_nodes": unknown}


def _itemsize(onnx_type: int) -> int:
    import onnx

    try:
        return int(np.dtype(onnx.helper.tensor_dtype_to_np_dtype(onnx_type)).itemsize)
    except (KeyError, TypeError):
        return 4


def _gemm_model(n: int) -> bytes:
    from onnx import helper

    from .fixtures import onnx_model

    return onnx_model("gemm", [helper.make_node("MatMul", ["a", "b"], ["c"])],
                      {"a": [n, n], "b": [n, n]}, {"c": [n, n]}, []).SerializeToString()


def _best_rate(fn, work: float, calls: int, threads: int) -> dict[str, float]:
    """Best single-call rate of ``work`` (FLOPs, bytes) per second by wall time (used) and by
    process CPU time x threads (robust to preemption, not to SMT contention): on a shared
    machine the best call nears the peak. One warm-up call first."""
    fn()  # warm-up
    timed = Samples()
    time_block(lambda _: fn(), 0, calls, timed)
    cpu_ns = timed.process_cpu[timed.process_cpu > 0]
    best_wall = work / (timed.wall.min() / 1e9) if len(timed) else 0.0
    best_cpu = work / (cpu_ns.min() / 1e9 / threads) if len(cpu_ns) else 0.0
    return {"wall": best_wall, "cpu": best_cpu}


def measure_peak(threads: int, n: int = 1024, calls: int = 40) -> dict[str, float]:
    """Best fp32 GEMM rate (FLOP/s) of onnxruntime and torch with ``threads`` threads."""
    from .model_under_test import session

    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    flops = 2.0 * n**3
    sess = session(_gemm_model(n), threads, spinning=True)
    r = _best_rate(lambda: sess.run(None, {"a": a, "b": b}), flops, calls, threads)
    out = {"onnxruntime": r["wall"], "onnxruntime_cpu_time_rate": r["cpu"]}
    try:
        import torch

        prev = torch.get_num_threads()
        torch.set_num_threads(threads)
        ta, tb = torch.from_numpy(a), torch.from_numpy(b)
        r = _best_rate(lambda: torch.mm(ta, tb), flops, calls, threads)
        out["torch"], out["torch_cpu_time_rate"] = r["wall"], r["cpu"]
        torch.set_num_threads(prev)
    except ImportError:
        pass
    out["peak"] = max(out.get("onnxruntime", 0.0), out.get("torch", 0.0))
    return out


def measure_bandwidth(mbytes: int = 256, repeats: int = 5) -> dict[str, float]:
    """Large-array copy bandwidth (B/s, read + write counted) from one thread (numpy), and a
    one-thread reduction rate (which may be compute-limited; for reference only)."""
    src = np.ones(mbytes * 2**20 // 8, dtype=np.float64)
    dst = np.empty_like(src)
    copy = _best_rate(lambda: np.copyto(dst, src), 2 * src.nbytes, repeats, 1)["wall"]
    read = _best_rate(lambda: float(np.add.reduce(src)), src.nbytes, repeats, 1)["wall"]
    return {"copy": copy, "read": read, "array_bytes": float(src.nbytes)}
