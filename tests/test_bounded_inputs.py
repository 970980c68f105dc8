"""Issue 13, points 4, 7, 14-16: every bad input or call ends in one typed error (exit 2 in
`bpg run`), bounded in time and memory; defaults; GIF legend and frame timing.
All inputs are small generated files."""

from __future__ import annotations

import gzip
import io
import json
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import onnx
import pytest
from bpg.bench.fixtures import (
    REST_OFFSETS,
    device_poses,
    save_tiny_model,
    tiny_metadata,
    tiny_model,
)
from bpg.runtime import default_model_path, inference
from bpg.runtime.estimator import ModelLoadError, PoseEstimator, TimestampError
from bpg.runtime.io import bvh as bvh_mod
from bpg.runtime.io.motion import Motion, MotionFormatError, load_npz
from bpg.runtime.metadata import MetadataError, ModelMetadata
from bpg.runtime.tools.cli import main
from onnx import TensorProto, helper

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return save_tiny_model(tmp_path_factory.mktemp("m") / "tiny.onnx", window=8, fps=30.0)


def _device_npz(path: Path, t) -> Path:
    t = np.asarray(t)
    n = len(t)
    h, l, r = device_poses(np.arange(n) / 30.0)
    np.savez(path, timestamps=t, head=h, left=l, right=r)
    return path


def _run(args, capsys) -> tuple[int, str]:
    rc = main(["run", *map(str, args)])
    err = capsys.readouterr().err
    return rc, err


def _bvh_text(frame_time: str = "0.0333333", frames: int = 2) -> str:
    rows = "\n".join("0 0 0 0 0 0 0 0 0" for _ in range(frames))
    return ("HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition "
            "Zrotation Xrotation Yrotation\n JOINT b\n {\n  OFFSET 0 1 0\n  CHANNELS 3 "
            "Zrotation Xrotation Yrotation\n  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\n"
            f"MOTION\nFrames: {frames}\nFrame Time: {frame_time}\n{rows}\n")


# ------------------------------------------------------------------- defaults, extras

def test_default_model_path_is_the_shipped_model():
    p = default_model_path()
    assert p.name == "bpg_edge.onnx" and p.parent.name == "assets"
    assert p == ROOT / "runtime" / "assets" / "bpg_edge.onnx"
    if p.is_file():
        assert PoseEstimator().model_path == p


def test_serve_model_defaults_to_shipped():
    import argparse

    from bpg.runtime.serve import serve_cli

    ap = argparse.ArgumentParser()
    serve_cli.add_arguments(ap)
    assert ap.parse_args([]).model == str(default_model_path())


def test_missing_render_extra_one_line_before_output(tmp_path, model, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "matplotlib" else real(name, *a))
    src = _device_npz(tmp_path / "d.npz", np.arange(10) / 30)
    rc, err = _run(["--input", src, "--model", model, "--out", tmp_path / "p.npz",
                    "--render", tmp_path / "p.gif"], capsys)
    assert rc == 2 and "pip install 'bpg-edge[render]'" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "p.npz").exists()


def test_missing_train_extra_one_line(capsys, monkeypatch):
    import importlib

    real = importlib.import_module

    def fake(name, *a):
        if name == "bpg.models.train":
            raise ModuleNotFoundError("No module named 'torch'", name="torch")
        return real(name, *a)

    monkeypatch.setattr(importlib, "import_module", fake)
    assert main(["train", "--help"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'bpg-edge[train]'" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("flag,name", [("--input", "rec.txt"), ("--input", "rec.csv"),
                                       ("--render", "x.jpg"), ("--render", "x"),
                                       ("--out", "pred.txt"), ("--bvh-out", "p.fbx")])
def test_bad_names_rejected_before_anything(tmp_path, model, capsys, flag, name):
    src = _device_npz(tmp_path / "d.npz", np.arange(10) / 30)
    args = {"--input": src, "--out": tmp_path / "p.npz"}
    args[flag] = tmp_path / name
    if flag == "--input":
        (tmp_path / name).write_text("hello")
    cmd = ["--model", model] + [x for k, v in args.items() for x in (k, v)]
    rc, err = _run(cmd, capsys)
    assert rc == 2 and name in err
    assert not any(p.name.startswith("p") for p in tmp_path.iterdir())


def test_render_function_refuses_other_names(tmp_path):
    from bpg.runtime.tools.render import render

    with pytest.raises(ValueError, match="gif or .png"):
        render(tmp_path / "x.jpg", np.zeros((2, 22, 3)))


def test_bench_results_default_to_the_repo_results():
    from bpg.bench import report

    assert report.default_results() == ROOT / "bench" / "results"
    assert report.out_path(None) == ROOT / "bench" / "results"
    assert report.out_path(None, "sweep_100k") == ROOT / "bench" / "results" / "sweep_100k"


# ----------------------------------------------------------------------- npz inputs

def _zip_bytes(arrs: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrs)
    return buf.getvalue()


def _patch_local(data: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, value)
    return bytes(b)


def _bad_npz_files(tmp_path: Path) -> dict[str, Path]:
    good = _zip_bytes({"timestamps": np.arange(5) / 30.0})
    out = {}

    def put(name, data):
        out[name] = tmp_path / f"{name}.npz"
        out[name].write_bytes(data)

    put("text", b"hello, not a zip\n" * 10)
    arr = io.BytesIO()
    np.save(arr, np.arange(3.0))
    put("plain_npy", arr.getvalue())
    crc = bytearray(good)
    n_name, n_extra = struct.unpack_from("<HH", good, 26)
    crc[30 + n_name + n_extra + 130] ^= 0xFF  # an array byte of the stored member
    put("bad_crc", bytes(crc))
    cd = good.rfind(b"PK\x01\x02")
    put("method99", _patch_local(_patch_local(good, 8, "<H", 99), cd + 10, "<H", 99))
    put("encrypted", _patch_local(_patch_local(good, 6, "<H", 1), cd + 8, "<H", 1))
    put("truncated", good[: len(good) // 2])
    # a header that promises 10**12 float64 in a 100-byte member
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f8", "fortran_order": False,
                                               "shape": (10**12,)})
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("timestamps.npy", hdr.getvalue() + b"\0" * 64)
    put("lying_header", z.getvalue())
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("timestamps.npy", b"\0" * (2 << 20))  # 2 MB of zeros: a small bomb
    put("bomb", z.getvalue())
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("notes.txt", b"x")
    put("not_npy_member", z.getvalue())
    return out


def test_bad_npz_files_typed_errors(tmp_path, monkeypatch):
    from bpg.runtime.io import motion

    monkeypatch.setattr(motion, "MAX_NPZ_BYTES", 1 << 20)
    for name, path in _bad_npz_files(tmp_path).items():
        with pytest.raises(MotionFormatError) as e:
            load_npz(path)
        msg = str(e.value)
        assert str(path) in msg and "allow_pickle" not in msg, (name, msg)
        with pytest.raises(MotionFormatError):
            Motion.load(path)


def test_bad_npz_in_bpg_run(tmp_path, model, capsys):
    for name, path in _bad_npz_files(tmp_path).items():
        rc, err = _run(["--input", path, "--model", model, "--out", tmp_path / "p.npz"],
                       capsys)
        assert rc == 2 and "allow_pickle" not in err and len(err.splitlines()) == 1, name


def test_load_npz_roundtrip_and_motion(tmp_path):
    ts = np.arange(5) / 30.0
    d = load_npz(_device_npz(tmp_path / "d.npz", ts))
    np.testing.assert_array_equal(d["timestamps"], ts)
    assert d["head"].flags.writeable
    m = Motion(np.tile([1.0, 0, 0, 0], (3, 22, 1)), np.zeros((3, 3)), REST_OFFSETS, 30.0)
    m.save(tmp_path / "m.npz")
    np.testing.assert_array_equal(Motion.load(tmp_path / "m.npz").offsets, m.offsets)


@pytest.mark.parametrize("fps", [1e-6, 1e7, float("nan")])
def test_motion_fps_range(fps):
    with pytest.raises(MotionFormatError, match="fps"):
        Motion(np.tile([1.0, 0, 0, 0], (3, 22, 1)), np.zeros((3, 3)), REST_OFFSETS, fps)


# --------------------------------------------------------------------- timestamps

def test_string_timestamps_rejected(tmp_path, model, capsys):
    est = PoseEstimator(model)
    h, l, r = device_poses(np.arange(3) / 30.0)
    for bad in ("1.0", b"1.0", np.array("1.0"), True, 10**400):
        with pytest.raises(TimestampError):
            est.step(bad, h[0], l[0], r[0])
    with pytest.raises(TimestampError):
        est.estimate_sequence(np.array(["0", "0.1", "0.2"]), h, l, r)
    res = est.step(0.0, h[0], l[0], r[0])  # the stream is still usable
    assert np.isfinite(res.joints).all()
    src = tmp_path / "s.npz"
    np.savez(src, timestamps=np.array(["0", "0.1", "0.2"]), head=h, left=l, right=r)
    rc, err = _run(["--input", src, "--model", model, "--out", tmp_path / "p.npz"], capsys)
    assert rc == 2 and "timestamps" in err


@pytest.mark.parametrize("t", [[0.0, 1e5], [0.0, 1e7], [0.0, 1e308], [-1e10, 0.0]])
def test_huge_time_span_rejected(model, t):
    est = PoseEstimator(model)
    h, l, r = device_poses(np.arange(2) / 30.0)
    with pytest.raises(TimestampError):
        est.estimate_sequence(np.array(t), h, l, r)


def test_sparse_recording_costs_its_frames_not_its_span(model):
    """[0, 1e4] s in 3 frames used to allocate a model tick per 1/30 s (300 000 ticks)."""
    est = PoseEstimator(model)
    ts = np.array([0.0, 5000.0, 1e4])
    h, l, r = device_poses(np.arange(3) / 30.0)
    t0 = time.perf_counter()
    res = est.estimate_sequence(ts, h, l, r)
    assert time.perf_counter() - t0 < 5.0
    est.reset()
    for i in range(3):  # equals the streaming path
        s = est.step(ts[i], h[i], l[i], r[i])
        np.testing.assert_allclose(s.joints, res.joints[i], atol=1e-5)


def test_step_huge_timestamp_after_stream(model):
    est = PoseEstimator(model)
    h, l, r = device_poses(np.arange(3) / 30.0)
    est.step(0.0, h[0], l[0], r[0])
    for bad in (1e308, 10**400, float("inf")):
        with pytest.raises(TimestampError):
            est.step(bad, h[1], l[1], r[1])


# --------------------------------------------------------------------------- BVH

@pytest.mark.parametrize("ft", ["1e-320", "1e7", "0", "-1", "nan", "1e999"])
def test_bvh_frame_time_range(tmp_path, ft):
    p = tmp_path / "a.bvh"
    p.write_text(_bvh_text(ft))
    with pytest.raises(bvh_mod.BVHError, match="frame time"):
        bvh_mod.read_bvh(p)


def test_bvh_gzip_bomb_capped(tmp_path, monkeypatch):
    monkeypatch.setattr(bvh_mod, "MAX_BVH_TEXT_BYTES", 1 << 20)
    p = tmp_path / "z.bvh.gz"
    p.write_bytes(gzip.compress(b"\0" * (4 << 20)))
    with pytest.raises(bvh_mod.BVHError, match="MAX_BVH_TEXT_BYTES"):
        bvh_mod.read_bvh(p)


def test_bvh_declared_values_capped(tmp_path, monkeypatch):
    monkeypatch.setattr(bvh_mod, "MAX_BVH_VALUES", 1000)
    p = tmp_path / "big.bvh"
    p.write_text(_bvh_text(frames=200))
    with pytest.raises(bvh_mod.BVHError, match="MAX_BVH_VALUES"):
        bvh_mod.read_bvh(p)


def test_bvh_many_gzip_members_linear(tmp_path):
    text = _bvh_text(frames=20000).encode()
    lines = text.splitlines(keepends=True)
    members = b"".join(gzip.compress(ln, mtime=0) for ln in lines)  # one member per line
    p = tmp_path / "m.bvh.gz"
    p.write_bytes(members)
    t0 = time.perf_counter()
    b = bvh_mod.read_bvh(p)
    assert b.num_frames == 20000
    assert time.perf_counter() - t0 < 5.0  # quadratic took minutes at this count


def test_bvh_truncated_gzip_names_line(tmp_path):
    p = tmp_path / "t.bvh.gz"
    p.write_bytes(gzip.compress(_bvh_text(frames=500).encode())[:-40])
    with pytest.raises(bvh_mod.BVHError, match="truncated"):
        bvh_mod.read_bvh(p)


# ----------------------------------------------------------------- model metadata

def _props(**over) -> dict[str, str]:
    props = tiny_metadata().to_props()
    props.update({f"bpg.{k}": v for k, v in over.items()})
    return props


@pytest.mark.parametrize("key,raw", [
    ("schema_version", "1e999"), ("schema_version", "1.0"), ("schema_version", "true"),
    ("metrics", "[" * 100000 + "]" * 100000), ("normalization", "[" * 50 + "]" * 50),
    ("window", "1e999"), ("fps", "1e999"), ("fps", "1e-9"), ("fps", '"30"'),
    ("rest_offsets", json.dumps((np.ones((22, 3)) * 1e300).tolist())),
    ("rest_offsets", json.dumps((np.ones((22, 3)) * 40.0).tolist())),
    ("metrics", '"x"'), ("input_name", ""),
])
def test_metadata_values_typed(key, raw):
    with pytest.raises(MetadataError):
        ModelMetadata.from_props(_props(**{key: raw}))


def _save_with_props(path: Path, props: dict[str, str]) -> Path:
    m = tiny_model()
    del m.metadata_props[:]
    helper.set_model_props(m, props)
    onnx.save(m, str(path))
    return path


def test_metadata_attacks_in_bpg_run(tmp_path, capsys):
    src = _device_npz(tmp_path / "d.npz", np.arange(10) / 30)
    for i, (k, raw) in enumerate([("schema_version", "1e999"),
                                  ("metrics", "[" * 100000 + "]" * 100000),
                                  ("rest_offsets", json.dumps((np.ones((22, 3)) * 1e300)
                                                              .tolist()))]):
        m = _save_with_props(tmp_path / f"m{i}.onnx", _props(**{k: raw}))
        rc, err = _run(["--input", src, "--model", m, "--out", tmp_path / "p.npz"], capsys)
        assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, k


def _loop_model(path: Path) -> Path:
    """The tiny model with a Loop of 2**62 iterations feeding a dead output."""
    m = tiny_model()
    body = helper.make_graph(
        [helper.make_node("Identity", ["c_in"], ["c_out"]),
         helper.make_node("Add", ["x_in", "one"], ["x_out"])], "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []),
         helper.make_tensor_value_info("c_in", TensorProto.BOOL, []),
         helper.make_tensor_value_info("x_in", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("c_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("x_out", TensorProto.FLOAT, [1])],
        [helper.make_tensor("one", TensorProto.FLOAT, [1], [1.0])])
    g = m.graph
    g.initializer.extend([helper.make_tensor("M", TensorProto.INT64, [], [2**62]),
                          helper.make_tensor("cond", TensorProto.BOOL, [], [True]),
                          helper.make_tensor("x0", TensorProto.FLOAT, [1], [0.0])])
    g.node.append(helper.make_node("Loop", ["M", "cond", "x0"], ["xf"], body=body))
    g.output.append(helper.make_tensor_value_info("xf", TensorProto.FLOAT, [1]))
    onnx.save(m, str(path))
    return path


def test_loop_model_refused(tmp_path):
    p = _loop_model(tmp_path / "loop.onnx")
    t0 = time.perf_counter()
    with pytest.raises(ModelLoadError, match="Loop"):
        PoseEstimator(p)
    assert time.perf_counter() - t0 < 5.0


def test_load_timeout_stops_a_slow_model(tmp_path, monkeypatch):
    """The byte scan bypassed: the load-time inference is stopped by its timeout."""
    p = _loop_model(tmp_path / "loop.onnx")
    monkeypatch.setattr(inference, "UNBOUNDED_OPS", ())
    monkeypatch.setattr(inference, "LOAD_RUN_TIMEOUT_S", 0.5)
    with pytest.raises(ModelLoadError, match="did not finish"):
        PoseEstimator(p)


def test_rest_offsets_argument_range(model):
    with pytest.raises(ValueError, match="metres"):
        PoseEstimator(model, rest_offsets=REST_OFFSETS * 100)


# ------------------------------------------------------------------- peak memory

# VmHWM (peak RSS of this process image; ru_maxrss would carry the parent's over exec)
_RSS_CHILD = r"""
import sys
from bpg.runtime.tools.cli import main
rc = main(["run", "--input", sys.argv[1], "--model", sys.argv[2], "--out", sys.argv[3]])
hwm = [ln for ln in open("/proc/self/status") if ln.startswith("VmHWM")][0]
print(rc, int(hwm.split()[1]) // 1024)
"""


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="needs Linux /proc")
def test_rejected_inputs_peak_rss_under_200mb(tmp_path, model):
    files = [_device_npz(tmp_path / "span.npz", [0.0, 1e7])]
    lying = _bad_npz_files(tmp_path)["lying_header"]
    files.append(lying)
    z = tmp_path / "bomb.bvh.gz"
    z.write_bytes(gzip.compress(b"\0" * (64 << 20)))  # 64 MB of zeros in 64 KB
    files.append(z)
    ft = tmp_path / "ft.bvh"
    ft.write_text(_bvh_text("1e-7"))
    files.append(ft)
    hdr = _bvh_text(frames=0).split("MOTION")[0] + "MOTION\n"
    short = tmp_path / "lines.bvh.gz"  # 15 M two-byte lines in 29 KB
    short.write_bytes(gzip.compress((hdr + "Frames: 1\nFrame Time: 0.03\n" + "0\n" * 15_000_000)
                                    .encode()))
    files.append(short)
    # near every cap at once (32 MB of text, 3.6 M values, 400 k lines), bad at the end
    n, row = 400_000, " ".join(["0.000000"] * 9) + "\n"
    big = tmp_path / "near_caps.bvh.gz"
    big.write_bytes(gzip.compress((hdr + f"Frames: {n}\nFrame Time: 0.03\n" + row * (n - 1)
                                   + row.replace("0.000000\n", "x\n")).encode(), 1))
    files.append(big)
    for f in files:
        out = subprocess.run([sys.executable, "-c", _RSS_CHILD, str(f), str(model),
                              str(tmp_path / "p.npz")], capture_output=True, text=True,
                             timeout=120, cwd=Path(__file__).parent)
        rc, mb = map(int, out.stdout.split()[-2:])
        assert rc == 2 and mb < 200, (f.name, rc, mb, out.stderr[-300:])


# ------------------------------------------------------------------------- render

def test_gif_frame_timing_and_legend(tmp_path):
    pytest.importorskip("matplotlib")
    from bpg.runtime.tools.render import frame_durations_ms, render
    from PIL import Image

    d = frame_durations_ms(30, 2, 30.0)  # 15 fps
    assert set(d) <= {60, 70} and abs(sum(d) - 2000) <= 5
    for n, stride, fps in ((100, 1, 30.0), (50, 6, 90.0), (40, 1, 24.0)):
        d = frame_durations_ms(n, stride, fps)
        assert all(x % 10 == 0 for x in d)
        assert np.abs(np.cumsum(d) - 1000 * np.arange(1, n + 1) * stride / fps).max() <= 5
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 0.3, (8, 22, 3))
    render(tmp_path / "a.gif", gt, gt, fps=30.0)  # zero error: joints dark
    im = Image.open(tmp_path / "a.gif")
    durs = []
    for i in range(im.n_frames):
        im.seek(i)
        durs.append(im.info["duration"])
    assert abs(sum(durs) - 1000 * len(durs) * 2 / 30) <= 10
    rgb = np.asarray(im.convert("RGB")).reshape(-1, 3).astype(int)
    yellow = np.array([240, 249, 33])  # plasma(1.0): only the colour bar holds it
    assert (np.abs(rgb - yellow).sum(-1) < 60).any()


def test_bad_models_in_bpg_serve(tmp_path, capsys):
    for m in (_save_with_props(tmp_path / "s.onnx", _props(schema_version="1e999")),
              _loop_model(tmp_path / "loop.onnx")):
        assert main(["serve", "--model", str(m), "--port", "0"]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_npz_corrupt_npy_header_typed(tmp_path):
    """A bit flip inside the .npy header's dict (found by `bpg bench fuzz`: TokenError)."""
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("timestamps.npy", b"\x93NUMPY\x01\x00\x76\x00{'descr': '<f8', 'fortran_"
                    b"order': False, 'shape': (5,\n" + b" " * 60 + b"\n" + b"\0" * 40)
    p = tmp_path / "h.npz"
    p.write_bytes(z.getvalue())
    with pytest.raises(MotionFormatError, match="header"):
        load_npz(p)


def test_unix_time_timestamps_accepted(model):
    """Devices that stamp frames with Unix time (1.8e9 s) are not caught by the range."""
    est = PoseEstimator(model)
    ts = 1.7659e9 + np.arange(6) / 30.0
    h, l, r = device_poses(np.arange(6) / 30.0)
    seq = est.estimate_sequence(ts, h, l, r)
    est.reset()
    last = [est.step(float(t), h[i], l[i], r[i]) for i, t in enumerate(ts)][-1]
    np.testing.assert_allclose(last.joints, seq.joints[-1], atol=1e-5)
