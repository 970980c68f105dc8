"""``bpg bench model-speed [NAME[@key=value,...] ...]``: batch-1, one-thread forward time of
registry models in torch and onnxruntime (TorchScript export, no one-graph shell), the models
taking turns; printed only (how docs/model.md compares architectures)."""

from __future__ import annotations

import argparse
import json
import tempfile
import warnings
from pathlib import Path

from .model_under_test import session
from .timing import Variant, run_interleaved


def best_block_ms(variants: list[Variant], rounds: int, reps: int) -> list[float]:
    """Interleaved rounds of ``reps`` calls per variant; each one's best block mean, ms."""
    run_interleaved(variants, rounds, warmup=reps)
    return [float(v.samples.wall.reshape(rounds, reps).mean(1).min()) / 1e6 for v in variants]


def measure(specs: list[str]) -> list[dict[str, object]]:
    """Parameters, ONNX node count, torch and onnxruntime ms per batch-1 forward, one thread."""
    import onnx
    import torch
    from bpg.models.registry import TupleOutputs, build_model, count_parameters, parse_variant

    torch.set_num_threads(1)
    x = torch.randn(1, 40, 54)
    rows, torch_v, ort_v = [], [], []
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
            sess = session(path, 1)
            rows.append({"name": name, "overrides": overrides,
                         "params": count_parameters(model),
                         "onnx_nodes": len(onnx.load(path).graph.node)})
            torch_v.append(Variant(spec, "torch", 1, 5 * 20, 20, lambda _, m=model: m(x)))
            ort_v.append(Variant(spec, "ort", 1, 20 * 50, 50,
                                 lambda _, s=sess: s.run(None, {"x": x.numpy()})))
        with torch.no_grad():
            torch_ms = best_block_ms(torch_v, rounds=5, reps=20)
        ort_ms = best_block_ms(ort_v, rounds=20, reps=50)
    for row, t, o in zip(rows, torch_ms, ort_ms, strict=True):
        row.update(torch_ms=round(t, 3), ort_ms=round(o, 3))
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("specs", nargs="*", default=["edge"], help="name[@key=value,...]")


def run(args: argparse.Namespace) -> int:
    for row in measure(args.specs):
        print(json.dumps(row))
    return 0
