"""Batch-1, one-thread forward time of registry models, in torch and in onnxruntime.

``python -m bpg.models.speed [name[@key=value,...] ...]`` prints parameters, ONNX operator
count and ms per forward (models take turns, best of several rounds, so other processes on a
shared CPU inflate it less); ``edge@channels=24`` overrides config fields of one model.
This is how the numbers in docs/model.md are measured; the shipping latency
benchmark of the runtime lives in bench/.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from bpg.models.registry import build_model, count_parameters, parse_variant


def interleaved_best_ms(fns: list[Callable[[], object]], rounds: int = 20,
                        reps: int = 50) -> list[float]:
    """Best mean time (ms) of each function over ``rounds`` rounds of ``reps`` calls, the
    functions taking turns round by round so that load from other processes hits all alike."""
    for fn in fns:
        for _ in range(reps):
            fn()
    best = [float("inf")] * len(fns)
    for _ in range(rounds):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            for _ in range(reps):
                fn()
            best[i] = min(best[i], (time.perf_counter() - t) / reps * 1e3)
    return best


class TupleOutputs(torch.nn.Module):
    """A model whose dict output is returned as a tuple of its values (what torch.onnx.export
    takes)."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.model(x).values())


def measure(specs: list[str]) -> list[dict[str, object]]:
    """Parameters, ONNX node count, torch and onnxruntime ms per batch-1 forward, one thread."""
    import onnx
    import onnxruntime as ort

    torch.set_num_threads(1)
    x = torch.randn(1, 40, 54)
    rows, torch_fns, ort_fns = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i, spec in enumerate(specs):
            name, overrides = parse_variant(spec)
            model = TupleOutputs(build_model(name, **overrides)).eval()
            path = str(Path(tmp) / f"{i}.onnx")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(model, (x,), path, input_names=["x"], dynamo=False,
                                  opset_version=17)
            model.eval()  # the exporter restores the wrapper's mode
            so = ort.SessionOptions()
            so.intra_op_num_threads = so.inter_op_num_threads = 1
            sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
            rows.append({"name": name, "overrides": overrides,
                         "params": count_parameters(model),
                         "onnx_nodes": len(onnx.load(path).graph.node)})
            torch_fns.append(lambda m=model: m(x))
            ort_fns.append(lambda s=sess: s.run(None, {"x": x.numpy()}))
        with torch.no_grad():
            torch_ms = interleaved_best_ms(torch_fns, rounds=5, reps=20)
        ort_ms = interleaved_best_ms(ort_fns)
    for row, t, o in zip(rows, torch_ms, ort_ms, strict=True):
        row.update(torch_ms=round(t, 3), ort_ms=round(o, 3))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("specs", nargs="*", default=["edge"], help="name[@key=value,...]")
    opt = ap.parse_args()
    for row in measure(opt.specs):
        print(json.dumps(row))


if __name__ == "__main__":
    main()
