"""Parity of models/torch_geometry.py with the numpy contract, and finite gradients."""

from __future__ import annotations

import numpy as np
import torch
from bpg.models import torch_geometry as tg
from bpg.runtime import kinematics, rotations

torch.set_num_threads(1)


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    aa = rng.normal(size=(n, 3)) * rng.uniform(0, np.pi, size=(n, 1))
    return rotations.axis_angle_to_matrix(aa)


def test_sixd_to_matrix_parity_random() -> None:
    rng = np.random.default_rng(0)
    d6 = rng.normal(size=(500, 6))
    ref = rotations.sixd_to_matrix(d6)
    out = tg.sixd_to_matrix(torch.from_numpy(d6)).numpy()
    assert np.abs(out - ref).max() < 1e-6


def test_sixd_roundtrip_and_matrix_to_sixd_parity() -> None:
    rng = np.random.default_rng(1)
    r = _random_rotations(rng, 200)
    d6 = tg.matrix_to_sixd(torch.from_numpy(r))
    assert np.abs(d6.numpy() - rotations.matrix_to_6d(r)).max() < 1e-12
    assert np.abs(tg.sixd_to_matrix(d6).numpy() - r).max() < 1e-6


def test_sixd_degenerate_matches_numpy_with_finite_grad() -> None:
    d6 = np.array(
        [
            [0, 0, 0, 0, 1, 0],  # zero first column
            [1, 2, 3, 2, 4, 6],  # parallel columns
            [0, 0, 0, 0, 0, 0],  # all zero
            [0, 1e-14, 0, 0, 0, 1],
        ],
        dtype=np.float64,
    )
    ref = rotations.sixd_to_matrix(d6)
    t = torch.from_numpy(d6).requires_grad_(True)
    out = tg.sixd_to_matrix(t)
    assert np.abs(out.detach().numpy() - ref).max() < 1e-6
    assert np.abs(rotations.orthonormality_error(out.detach().numpy())).max() < 1e-9
    out.sum().backward()
    assert torch.isfinite(t.grad).all()


def test_sixd_float32_orthonormal() -> None:
    d6 = torch.randn(100, 6, generator=torch.Generator().manual_seed(0))
    m = tg.sixd_to_matrix(d6).double().numpy()
    assert rotations.orthonormality_error(m).max() < 1e-5


def test_forward_kinematics_parity_and_grad() -> None:
    rng = np.random.default_rng(2)
    b = 8
    local = _random_rotations(rng, b * 22).reshape(b, 22, 3, 3)
    offsets = rng.normal(scale=0.2, size=(b, 22, 3))
    _, ref = kinematics.forward_kinematics(local, offsets)
    ref = ref - ref[:, :1]  # torch FK is root-relative
    loc_t = torch.from_numpy(local).requires_grad_(True)
    out = tg.forward_kinematics(loc_t, torch.from_numpy(offsets))
    assert out.shape == (b, 22, 3)
    assert np.abs(out.detach().numpy() - ref).max() < 1e-6
    out.square().sum().backward()
    assert torch.isfinite(loc_t.grad).all() and loc_t.grad.abs().sum() > 0


def test_forward_kinematics_shared_offsets() -> None:
    rng = np.random.default_rng(3)
    local = _random_rotations(rng, 3 * 22).reshape(3, 22, 3, 3)
    off = rng.normal(scale=0.2, size=(22, 3))
    _, ref = kinematics.forward_kinematics(local, off)
    out = tg.forward_kinematics(torch.from_numpy(local), torch.from_numpy(off)[None])
    assert np.abs(out.numpy() - (ref - ref[:, :1])).max() < 1e-6
