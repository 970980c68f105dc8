"""Batch-1, one-thread forward time of registry models, in torch and in onnxruntime.

``python -m bpg.models.speed [name ...] [--override key=value ...]`` prints parameters, ONNX
operator count and ms per forward (best of several rounds, so other processes on a shared CPU
inflate it less). This is how the numbers in docs/model.md are measured; the shipping latency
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
from bpg.models.registry import build_model, count_parameters


def best_ms(fn: Callable[[], object], rounds: int = 15, reps: int = 100) -> float:
    """Best mean over ``rounds`` rounds of ``reps`` calls, in ms."""
    for _ in range(reps):
        fn()
    best = float("inf")
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t) / reps * 1e3)
    return best


class _Outputs(torch.nn.Module):
    """The dict output as a tuple, for the exporter."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.model(x).values())


def measure(name: str, **overrides: object) -> dict[str, float | int | str]:
    import onnx
    import onnxruntime as ort

    torch.set_num_threads(1)
    model = _Outputs(build_model(name, **overrides)).eval()
    x = torch.randn(1, 40, 54)
    with torch.no_grad():
        torch_ms = best_ms(lambda: model(x), rounds=5, reps=20 if name == "paper" else 100)
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "m.onnx")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(model, (x,), path, input_names=["x"], dynamo=False,
                              opset_version=17)
        ops = len(onnx.load(path).graph.node)
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        feed = {"x": x.numpy()}
        ort_ms = best_ms(lambda: sess.run(None, feed), reps=20 if name == "paper" else 200)
    return {"name": name, "overrides": json.dumps(overrides), "params": count_parameters(model),
            "onnx_nodes": ops, "torch_ms": round(torch_ms, 3), "ort_ms": round(ort_ms, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", default=["edge"])
    ap.add_argument("--override", action="append", default=[], help="config key=json value")
    opt = ap.parse_args()
    overrides = {k: json.loads(v) for k, v in (o.split("=", 1) for o in opt.override)}
    for name in opt.names:
        print(json.dumps(measure(name, **overrides)), flush=True)


if __name__ == "__main__":
    main()
