"""``bpg bench fuzz``: malformed inputs to ``PoseEstimator.step`` and the file loaders (loader
cases in child processes, so a native crash is attributed to its case); docs/benchmarks.md."""

from __future__ import annotations

import argparse
import gzip
import io
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from bpg.runtime.device_input import DEVICE_NAMES
from bpg.runtime.rotations import quat_to_matrix

from . import env
from .fixtures import REST_OFFSETS, synthetic_sequence
from .model_under_test import resolve_model
from .reliability_report import reliability_markdown
from .report import add_options, out_path, write_run

SAMPLE_BVH = Path(__file__).resolve().parent.parent / "runtime" / "assets" / (
    "sample_dataset-1_walk_happy_001.bvh.gz")


# ------------------------------------------------------------------ step() case generation


#: the accepted forms of a device pose, from its position and unit quaternion
POSE_FORMS = (
    lambda p, q: np.concatenate([p, q]),  # 7-vector
    lambda p, q: _matrix(quat_to_matrix(q), position=p),  # 4x4 matrix
    lambda p, q: (p, q),  # (position, quaternion)
    lambda p, q: np.concatenate([p, q]).astype(np.float32).tolist(),  # list of floats
)


def _good_pose(rng: np.random.Generator, base: np.ndarray) -> Any:
    """A valid pose near ``base`` (7-vector), in a random one of the accepted forms."""
    p = base[:3] + rng.normal(0, 0.01, 3)
    q = base[3:] + rng.normal(0, 0.01, 4)
    return _pick(rng, POSE_FORMS)(p, q / np.linalg.norm(q))


BAD_VALUES = (np.nan, np.inf, -np.inf, 1e30, -1e30, 1e308, 1e4, 5e-324)


def _pick(rng: np.random.Generator, options):
    return options[rng.integers(len(options))]


def _with(v: np.ndarray, index, values) -> np.ndarray:
    """A copy of ``v`` with ``v[index] = values``."""
    out = v.copy()
    out[index] = values
    return out


def _matrix(rot: np.ndarray | None = None, last_row=(0.0, 0.0, 0.0, 1.0),
            position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A 4x4 pose matrix (identity rotation by default)."""
    m = np.eye(4)
    m[:3, :3] = np.eye(3) if rot is None else rot
    m[:3, 3] = position
    m[3] = last_row
    return m


#: (name, broken pose from (rng, a valid 7-vector)): the ways a device pose is broken
BAD_POSES = (
    ("bad value", lambda rng, v: _with(v, rng.integers(7), _pick(rng, BAD_VALUES))),
    ("all nan", lambda rng, v: np.full_like(v, np.nan)),
    ("wrong shape",
     lambda rng, v: rng.standard_normal(tuple(rng.integers(0, 9, rng.integers(0, 4))))),
    ("non-unit quaternion",
     lambda rng, v: _with(v, slice(3, None), v[3:] * _pick(rng, (0.0, 1e-9, 0.5, 1.5, 1e6)))),
    ("wrong dtype", lambda rng, v: v.astype(
        _pick(rng, (np.int64, np.complex128, bool, np.float16, object, "U8")))),
    ("none/str/obj", lambda rng, v: _pick(rng, (None, "head", b"\x00", {"a": 1}, object(), 3.0))),
    ("non-rotation matrix", lambda rng, v: _matrix(rng.standard_normal((3, 3)))),
    ("bad last row", lambda rng, v: _matrix(last_row=rng.standard_normal(4))),
    ("reflection matrix", lambda rng, v: _matrix(-np.eye(3))),
    ("tuple wrong parts", lambda rng, v: (v[:2], v[3:]) if rng.random() < 0.5 else (v[:3],)),
    ("nested list", lambda rng, v: [[float(x)] for x in v]),
    ("far position", lambda rng, v: _with(v, slice(0, 3), rng.choice([1e3, 1e5, -1e9, 999.0], 3))),
    ("float32 nan tuple", lambda rng, v: (np.array([np.nan, 0, 0], np.float32), v[3:])),
    ("scaled rotation",
     lambda rng, v: _matrix(quat_to_matrix(v[3:]) * (1 + rng.choice([1e-4, 1e-2, 0.1])))),
    ("empty", lambda rng, v: np.array([])),
    ("5x5 matrix", lambda rng, v: np.eye(5)),
)


def _bad_timestamp(rng: np.random.Generator, last: float) -> tuple[str, Any]:
    kind = int(rng.integers(7))
    return [("equal timestamp", last), ("earlier timestamp", last - rng.uniform(1e-6, 10)),
            ("nan timestamp", np.nan), ("inf timestamp", np.inf), ("str timestamp", "1.0"),
            ("none timestamp", None), ("huge jump", last + 1e9)][kind]


def _bad_valid(rng: np.random.Generator) -> tuple[str, Any]:
    return [("valid wrong length", (True, True)), ("valid non-bool", ("yes", 1, None)),
            ("valid array 2d", np.ones((3, 3), bool)), ("valid none", None),
            ("valid all false", (False, False, False)),
            ("valid random", tuple(bool(b) for b in rng.integers(0, 2, 3)))][rng.integers(6)]


def _finite_result(res) -> str | None:
    """None if the pose is finite and well-formed, else what is wrong with it."""
    for name, shape in (("local_quat", (22, 4)), ("joints", (22, 3)), ("root_trans", (3,))):
        a = np.asarray(getattr(res, name))
        if a.shape != shape:
            return f"{name} shape {a.shape}"
        if not np.isfinite(a).all():
            return f"{name} not finite"
    n = np.linalg.norm(np.asarray(res.local_quat, dtype=np.float64), axis=-1)
    if np.abs(n - 1).max() > 1e-3:
        return f"local_quat not unit (max |norm-1| {np.abs(n - 1).max():.3g})"
    return None


def fuzz_step(model_path: str | Path, cases: int, seed: int = 0) -> dict[str, Any]:
    """Run ``cases`` step() calls (about half broken); count outcomes and failures."""
    from bpg.runtime.estimator import InputError, PoseEstimator, TimestampError

    rng = np.random.default_rng(seed)
    dev = synthetic_sequence(600, seed=seed).devices
    est = PoseEstimator(model_path)
    outcomes: Counter[str] = Counter()
    kinds: Counter[str] = Counter()
    failures: list[dict[str, Any]] = []
    t = 0.0
    for case in range(cases):
        if rng.random() < 0.01:
            est.reset()
            t = float(rng.uniform(-1e3, 1e3))
            kinds["reset"] += 1
        frame = dev[case % len(dev)]
        ts: Any = t + float(rng.choice([1 / 90, 1 / 72, 1 / 30, 0.5, 1e-6]))
        poses = [_good_pose(rng, frame[s]) for s in range(3)]
        valid: Any = (True, True, True)
        broken = []
        if rng.random() < 0.5:
            for _ in range(int(rng.integers(1, 3))):
                what = int(rng.integers(5))
                if what <= 2:
                    s = int(rng.integers(3))
                    name, make = BAD_POSES[int(rng.integers(len(BAD_POSES)))]
                    poses[s] = make(rng, frame[s].copy())
                    name = f"{DEVICE_NAMES[s]}: {name}"
                elif what == 3:
                    name, ts = _bad_timestamp(rng, t)
                else:
                    name, valid = _bad_valid(rng)
                broken.append(name)
        kinds.update(broken)
        try:
            kw = {} if valid is None and rng.random() < 0.5 else {"valid": valid}
            res = est.step(ts, *poses, **kw)
        except (InputError, TimestampError) as e:
            outcomes[type(e).__name__] += 1
            continue
        except Exception as e:  # noqa: BLE001 - anything else is what we are looking for
            outcomes["CRASH " + type(e).__name__] += 1
            failures.append({"case": case, "broken": broken, "error": repr(e)[:300],
                             "where": traceback.format_exc().splitlines()[-3:]})
            continue
        bad = _finite_result(res)
        if bad:
            outcomes["non-finite pose"] += 1
            failures.append({"case": case, "broken": broken, "error": bad})
        else:
            outcomes["ok"] += 1
        try:
            t = float(ts) if np.isfinite(float(ts)) and float(ts) > t else t
        except (TypeError, ValueError):
            pass
    return {"target": "PoseEstimator.step", "cases": cases, "seed": seed,
            "outcomes": dict(outcomes), "broken_kinds": dict(kinds),
            "failures": failures[:20], "num_failures": len(failures)}


# ------------------------------------------------------------------ file corruption


def _corrupt(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    kind = int(rng.integers(7))
    n = len(data)
    if kind == 0:
        cut = int(rng.integers(0, max(1, n)))
        return "truncated", data[:cut]
    if kind == 1:
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 64))):
            i = int(rng.integers(n))
            b[i] ^= 1 << int(rng.integers(8))
        return "bit flips", bytes(b)
    if kind == 2:
        b = bytearray(data)
        i = int(rng.integers(n))
        span = int(rng.integers(1, 4096))
        b[i:i + span] = rng.integers(0, 256, min(span, n - i), dtype=np.uint8).tobytes()
        return "random span", bytes(b)
    if kind == 3:
        return "empty", b""
    if kind == 4:
        return "garbage", rng.integers(0, 256, int(rng.integers(1, 10000)),
                                       dtype=np.uint8).tobytes()
    if kind == 5:
        i = int(rng.integers(n))
        return "bytes deleted", data[:i] + data[i + int(rng.integers(1, 1000)):]
    i = int(rng.integers(n))
    return "bytes duplicated", data[:i] + data[max(0, i - 500):i] + data[i:]


def _onnx_variants(model_path: Path, rng: np.random.Generator) -> tuple[str, bytes]:
    """Structurally valid protobufs with wrong content: metadata and I/O edits."""
    import onnx

    m = onnx.load(str(model_path))
    kind = int(rng.integers(5))
    props = list(m.metadata_props)
    if kind == 0 and props:
        del m.metadata_props[int(rng.integers(len(props)))]
        return "metadata key removed", m.SerializeToString()
    if kind == 1 and props:
        p = m.metadata_props[int(rng.integers(len(props)))]
        p.value = ["", "{", "null", "[1,2]", "-1", "1e999", "\x00"][rng.integers(7)]
        return "metadata value garbled", m.SerializeToString()
    if kind == 2:
        d = m.graph.input[0].type.tensor_type.shape.dim[int(rng.integers(3))]
        d.dim_value = int(rng.integers(2, 100))
        return "input shape changed", m.SerializeToString()
    if kind == 3:
        m.graph.input[0].name = "other"
        return "input renamed", m.SerializeToString()
    del m.graph.node[int(rng.integers(len(m.graph.node)))]
    return "node removed", m.SerializeToString()


#: (mutation, BVH header line, values put in): the frame count and frame time edits
HEADER_EDITS = (("frame count", "Frames:", [0, -1, 10**9, "x", 3.5]),
                ("frame time", "Frame Time:", ["0", "-0.1", "nan", "inf", ""]))


def _bvh_text_mutation(text: str, rng: np.random.Generator) -> tuple[str, bytes]:
    lines = text.splitlines()
    kind = int(rng.integers(6))
    if kind == 0:
        i = int(rng.integers(len(lines)))
        del lines[i:i + int(rng.integers(1, 5))]
        name = "lines deleted"
    elif kind == 1:
        i = int(rng.integers(len(lines)))
        toks = lines[i].split()
        if toks:
            toks[int(rng.integers(len(toks)))] = ["nan", "inf", "-inf", "1e999", "", "{", "}",
                                                  "JOINT", "x", "0x10", "-"][rng.integers(11)]
        lines[i] = " ".join(toks)
        name = "token replaced"
    elif kind in (2, 3):
        name, key, values = HEADER_EDITS[kind - 2]
        for i, ln in enumerate(lines):
            if ln.strip().startswith(key):
                lines[i] = f"{key} {values[rng.integers(5)]}"
    elif kind == 4:
        for i, ln in enumerate(lines):
            if "CHANNELS" in ln and rng.random() < 0.2:
                lines[i] = ln.replace("6", str(rng.integers(0, 9)), 1)
        name = "channel count"
    else:
        return "text truncated", text[:int(rng.integers(len(text)))].encode()
    return name, "\n".join(lines).encode()


def _npz_variants(good: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    with np.load(io.BytesIO(good), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    kind = int(rng.integers(6))
    if kind == 0:
        del arrays[list(arrays)[int(rng.integers(len(arrays)))]]
        name = "key removed"
    elif kind == 1:
        a = arrays["local_quat"].copy()
        a.flat[int(rng.integers(a.size))] = [np.nan, np.inf, 1e30][rng.integers(3)]
        arrays["local_quat"] = a
        name = "non-finite quaternion"
    elif kind == 2:
        arrays[["local_quat", "root_trans", "offsets"][rng.integers(3)]] = np.zeros((2, 5))
        name = "wrong shape"
    elif kind == 3:
        arrays["format_version"] = np.array(int(rng.integers(2, 99)))
        name = "format version"
    elif kind == 4:
        arrays["fps"] = np.array([0.0, -30.0, np.nan, np.inf][rng.integers(4)])
        name = "bad fps"
    else:
        arrays["local_quat"] = arrays["local_quat"].astype(object)
        name = "object array (pickle)"
    buf = io.BytesIO()
    try:
        np.savez(buf, **arrays)
    except (ValueError, TypeError):
        return name + " (unsaveable)", good[: len(good) // 2]
    return name, buf.getvalue()


def _motion_bytes() -> bytes:
    from bpg.runtime.io.motion import Motion

    rng = np.random.default_rng(0)
    q = rng.standard_normal((50, 22, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return Motion(q, rng.standard_normal((50, 3)), REST_OFFSETS.copy(), 30.0,
                  name="fuzz").to_bytes()


def _onnx_file(rng: np.random.Generator, model_path: str) -> tuple[str, bytes, str]:
    """A broken copy of the model: (mutation, its bytes, file suffix)."""
    name, blob = (_onnx_variants(Path(model_path), rng) if rng.random() < 0.3
                  else _corrupt(Path(model_path).read_bytes(), rng))
    return name, blob, ".onnx"


def _bvh_file(rng: np.random.Generator, model_path: str) -> tuple[str, bytes, str]:
    """A broken copy of the sample BVH: edited text, or the gzip file or its text corrupted."""
    raw = SAMPLE_BVH.read_bytes()
    text = gzip.decompress(raw).decode()
    r = rng.random()
    if r < 0.5:
        name, blob = _bvh_text_mutation(text, rng)
    else:
        form, data = ("gz ", raw) if r < 0.85 else ("text ", text.encode())
        name, blob = _corrupt(data, rng)
        name = form + name
    return name, blob, ".bvh.gz" if name.startswith("gz ") else ".bvh"


def _npz_file(rng: np.random.Generator, model_path: str) -> tuple[str, bytes, str]:
    """A broken bpg-motion file: edited arrays or corrupted bytes."""
    good = _motion_bytes()
    name, blob = _npz_variants(good, rng) if rng.random() < 0.5 else _corrupt(good, rng)
    return name, blob, ".npz"


def _load_onnx(path: Path) -> dict[str, str]:
    """``PoseEstimator(path)``, then 60 frames whose poses must be finite."""
    from bpg.runtime.estimator import ModelLoadError, PoseEstimator

    try:
        est = PoseEstimator(path)
    except ModelLoadError as e:
        return {"outcome": type(e).__name__}
    dev = synthetic_sequence(60).devices
    try:
        for i in range(60):
            bad = _finite_result(est.step(i / 30, *dev[i]))
            if bad:
                return {"outcome": "non-finite pose", "error": bad}
    except ValueError as e:
        return {"outcome": "CRASH step after load " + type(e).__name__, "error": repr(e)[:200]}
    return {"outcome": "ok (loaded, finite poses)"}


def _load_bvh(path: Path) -> dict[str, str]:
    """``read_bvh`` (finite values or a BVHError), then ``load_bandai`` on what it read."""
    from bpg.runtime.io.bandai import RetargetError, load_bandai
    from bpg.runtime.io.bvh import BVHError, read_bvh

    try:
        bvh = read_bvh(path)
    except BVHError as e:
        return {"outcome": type(e).__name__}
    if not np.isfinite(bvh.frames).all() or not np.isfinite(bvh.offsets).all():
        return {"outcome": "non-finite values accepted by read_bvh"}
    try:
        m = load_bandai(path)
    except (BVHError, RetargetError) as e:
        return {"outcome": "read ok, " + type(e).__name__}
    ok = all(np.isfinite(getattr(m, k)).all() for k in ("local_quat", "root_trans"))
    return {"outcome": "ok" if ok else "non-finite motion"}


def _load_npz(path: Path) -> dict[str, str]:
    from bpg.runtime.io.motion import Motion, MotionFormatError

    try:
        m = Motion.load(path)
    except MotionFormatError as e:
        return {"outcome": type(e).__name__}
    ok = all(np.isfinite(getattr(m, k)).all() for k in ("local_quat", "root_trans", "offsets"))
    return {"outcome": "ok" if ok else "non-finite motion"}


#: target -> (broken file from (rng, model path), what its loader made of it)
LOADERS = {"onnx": (_onnx_file, _load_onnx), "bvh": (_bvh_file, _load_bvh),
           "npz": (_npz_file, _load_npz)}


def loader_case(target: str, case: int, seed: int, model_path: str | None, tmp: str
                ) -> dict[str, Any]:
    """One broken file through one loader: its mutation and the outcome."""
    if target == "_selftest":  # case 1 kills its process: tests the crash bookkeeping
        if case == 1:
            os.abort()
        return {"mutation": "none", "outcome": "ok"}
    if target not in LOADERS:
        raise ValueError(f"unknown loader target {target!r}")
    make_file, load = LOADERS[target]
    name = "?"
    try:
        name, blob, suffix = make_file(np.random.default_rng([seed, case]), model_path)
        path = Path(tmp) / f"case{case}{suffix}"
        path.write_bytes(blob)
        return {"mutation": name, **load(path)}
    except Exception as e:  # noqa: BLE001 - an untyped exception is a finding
        return {"mutation": name, "outcome": "CRASH " + type(e).__name__,
                "error": repr(e)[:300]}


def _worker(target: str, start: int, stop: int, seed: int, model_path: str | None,
            out_file: str) -> None:
    """Child process: run cases [start, stop), one JSON line per case, flushed."""
    with tempfile.TemporaryDirectory(prefix="bpg-fuzz-") as tmp, open(out_file, "a") as f:
        for case in range(start, stop):
            f.write(json.dumps({"start": case}) + "\n")
            f.flush()
            r = {**loader_case(target, case, seed, model_path, tmp), "case": case}
            f.write(json.dumps(r) + "\n")
            f.flush()
            for p in Path(tmp).iterdir():
                p.unlink()


def fuzz_loader(target: str, cases: int, seed: int = 0, model_path: str | None = None,
                in_process: bool = False) -> dict[str, Any]:
    """Run ``cases`` broken files through a loader in child processes: a case that started and
    did not finish is a crash, and the next child resumes after it."""
    outcomes: Counter[str] = Counter()
    mutations: Counter[str] = Counter()
    failures: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bpg-fuzz-log-") as logdir:
        log = Path(logdir) / "log.jsonl"
        done = 0
        while done < cases:
            log.write_text("")
            if in_process:
                _worker(target, done, cases, seed, model_path, str(log))
                rc = 0
            else:
                cmd = [sys.executable, "-c", "from bpg.bench.fuzz import _worker; _worker("
                       f"{target!r}, {done}, {cases}, {seed}, {model_path!r}, {str(log)!r})"]
                try:
                    rc = subprocess.run(cmd, timeout=600, capture_output=True).returncode
                except subprocess.TimeoutExpired:
                    rc = -999
            records = [json.loads(line) for line in log.read_text().splitlines()]
            for r in records:
                if "start" in r:
                    continue
                done = r["case"] + 1
                outcomes[r["outcome"]] += 1
                mutations[r["mutation"]] += 1
                if r["outcome"].startswith(("CRASH", "non-finite")):
                    failures.append(r)
            # the case after the last finished one started and never finished, or the child
            # died between two cases
            if (records and "start" in records[-1]) or (rc != 0 and done < cases):
                outcomes[f"CRASH process died (rc {rc})"] += 1
                failures.append({"case": done, "outcome": "CRASH", "error": f"child rc {rc}"})
                done += 1
    return {"target": target, "cases": cases, "seed": seed, "outcomes": dict(outcomes),
            "mutations": dict(mutations), "failures": failures[:20],
            "num_failures": len(failures)}


def summarize_counts(results: list[dict[str, Any]]) -> dict[str, int]:
    """Total crashes (untyped exceptions, dead processes) and non-finite poses."""
    crashes = sum(n for r in results for k, n in r["outcomes"].items() if k.startswith("CRASH"))
    nonfinite = sum(n for r in results for k, n in r["outcomes"].items()
                    if k.startswith("non-finite"))
    return {"crashes": crashes, "non_finite": nonfinite,
            "cases": sum(r["cases"] for r in results)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cases", type=int, default=10000, help="step() cases")
    parser.add_argument("--file-cases", type=int, default=None,
                        help="cases per file loader (default: cases / 20, at least 50)")
    parser.add_argument("--seed", type=int, default=0)
    add_options(parser, "model")


def run(args: argparse.Namespace) -> int:
    desc = env.describe_run(args.command_line)
    model, info = resolve_model(args.model)
    file_cases = args.file_cases or max(50, args.cases // 20)
    t0 = time.perf_counter()
    results = [fuzz_step(model, args.cases, args.seed)]
    for target in ("onnx", "bvh", "npz"):
        results.append(fuzz_loader(target, file_cases, args.seed, str(model)))
    rec = {**desc, **info, "duration_s": time.perf_counter() - t0, "results": results,
           "totals": summarize_counts(results)}
    md, js = write_run(out_path(args.out), "reliability", rec, reliability_markdown, "fuzz")
    print(json.dumps(rec["totals"]))
    print(f"wrote {md} and {js}")
    return 0 if rec["totals"]["crashes"] == 0 and rec["totals"]["non_finite"] == 0 else 1
