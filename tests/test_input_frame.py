"""The shared input frame (models/input_frame.py): heading frame against the numpy contract,
exact yaw equivariance of models that use it, standardisation fitted from windows, and the
new BPG options building, running and round-tripping through a checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from bpg.models.input_frame import HeadingFrame, fit_standardizer
from bpg.models.registry import build_model
from bpg.runtime.features import canonicalize_window, frame_features
from bpg.runtime.rotations import heading_angle, yaw_matrix

torch.set_num_threads(1)


def _random_rotations(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=shape + (3, 3)))
    return q * np.sign(np.linalg.det(q))[..., None, None]


def _raw_window(rng: np.random.Generator, w: int = 40):
    """Sensor rotations/positions of a window and the frame before each frame."""
    rot = _random_rotations(rng, (w + 1, 3))
    pos = rng.normal(size=(w + 1, 3, 3))
    return rot[1:], pos[1:], rot[:-1], pos[:-1]


def _window_and_turned(rng: np.random.Generator, yaw: float = 0.7):
    """Network inputs of a random window and of the same motion turned by ``yaw`` about +Y,
    and that turn's matrix."""
    rot, pos, prot, ppos = _raw_window(rng)
    y = yaw_matrix(yaw)
    a = canonicalize_window(frame_features(rot, pos, prot, ppos))
    b = canonicalize_window(frame_features(y @ rot, pos @ y.T, y @ prot, ppos @ y.T))
    return a, b, y


def test_heading_frame_equals_numpy_on_turned_sensors() -> None:
    """to_heading(features) == features of the sensors turned by -heading(head, last frame),
    computed with the numpy contract only (frame_features, heading_angle, yaw_matrix)."""
    rng = np.random.default_rng(0)
    for _ in range(5):
        rot, pos, prot, ppos = _raw_window(rng)
        win = canonicalize_window(frame_features(rot, pos, prot, ppos))
        got, (cos, sin) = HeadingFrame().to_heading(torch.from_numpy(win[None]).float())
        yaw = heading_angle(rot[-1, 0])
        inv = yaw_matrix(-yaw)
        head_xz = pos[-1, 0] * np.array([1.0, 0.0, 1.0])
        want = frame_features(inv @ rot, (pos - head_xz) @ inv.T, inv @ prot,
                              (ppos - head_xz) @ inv.T)
        np.testing.assert_allclose(got[0].numpy(), want, atol=2e-5)
        np.testing.assert_allclose([cos.item(), sin.item()], [np.cos(yaw), np.sin(yaw)],
                                   atol=1e-6)


@pytest.mark.parametrize("name,extra", [
    ("edge", {}),
    ("edge", {"joint_head": True, "non_local": True, "frame_skip": True, "res_blocks": 2}),
    ("avatarposer", {"layers": 1, "feedforward": 64, "width": 32, "heads": 2}),
])
def test_heading_models_are_exactly_yaw_equivariant(name: str, extra: dict) -> None:
    """Turning the recorded motion about +Y turns the predicted root orientation (and aux
    positions) by the same yaw and leaves every other joint's local rotation unchanged."""
    rng = np.random.default_rng(1)
    model = build_model(name, canonical_heading=True, standardize=True, **extra).eval()
    a, b, y = _window_and_turned(rng)
    with torch.no_grad():
        oa = model(torch.from_numpy(a[None]).float())
        ob = model(torch.from_numpy(b[None]).float())
    ra, rb = oa["rot6d"][0].numpy(), ob["rot6d"][0].numpy()
    np.testing.assert_allclose(rb[1:], ra[1:], atol=2e-4)
    turned = (y @ ra[0].reshape(2, 3).T).T.reshape(6)
    np.testing.assert_allclose(rb[0], turned, atol=2e-4)
    if "aux_pos" in oa:
        np.testing.assert_allclose(ob["aux_pos"][0].numpy(), oa["aux_pos"][0].numpy() @ y.T,
                                   atol=2e-4)


def test_without_heading_the_model_is_not_equivariant() -> None:
    """The check above can fail: a model without the heading frame sees the turn."""
    rng = np.random.default_rng(2)
    model = build_model("edge").eval()
    a, b, _ = _window_and_turned(rng)
    with torch.no_grad():
        ra = model(torch.from_numpy(a[None]).float())["rot6d"][0].numpy()
        rb = model(torch.from_numpy(b[None]).float())["rot6d"][0].numpy()
    assert np.abs(rb[1:] - ra[1:]).max() > 1e-3


def test_fit_standardizer_sets_mean_and_std() -> None:
    model = build_model("edge", standardize=True)
    rng = np.random.default_rng(3)
    x = rng.normal(2.0, 3.0, size=(64, 40, 54)).astype(np.float32)
    x[..., 5] = 1.0  # a constant channel: std floored, not zero
    assert fit_standardizer(model, x)
    std = model.input_frame.standardizer
    np.testing.assert_allclose(std.mean.numpy()[:5], x[..., :5].reshape(-1, 5).mean(0),
                               rtol=1e-4)
    assert std.std.numpy()[5] == pytest.approx(1e-3)
    out = std(torch.from_numpy(x)).numpy()
    assert abs(out[..., 0].mean()) < 1e-3 and abs(out[..., 0].std() - 1.0) < 1e-2
    assert not fit_standardizer(build_model("edge"), x)


def test_new_options_build_run_and_reload(tmp_path) -> None:
    from bpg.models.registry import load_checkpoint, model_spec

    model = build_model("edge", aux_head=False, joint_head=True, non_local=True,
                        frame_skip=True, res_blocks=2, canonical_heading=True,
                        standardize=True).eval()
    out = model(torch.randn(2, 40, 54))
    assert out["rot6d"].shape == (2, 22, 6) and "aux_pos" not in out
    path = tmp_path / "m.pt"
    torch.save({**model_spec(model), "model_state": model.state_dict()}, path)
    again, _ = load_checkpoint(path)
    x = torch.randn(3, 40, 54)
    with torch.no_grad():
        torch.testing.assert_close(again(x)["rot6d"], model(x)["rot6d"])


def test_unknown_config_field_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown config field"):
        build_model("edge", no_such_field=1)
