"""Differentiable torch twins of the numpy contract (runtime/rotations.py, runtime/kinematics.py).

Only what training must differentiate lives here: 6D <-> matrix and forward kinematics. Each
function follows the numpy convention exactly (6D = first two *columns*, Gram-Schmidt decode,
column-vector matrices) and is checked against it in tests/test_torch_geometry.py.
"""

from __future__ import annotations

import torch
from bpg.runtime.skeleton import NUM_JOINTS, PARENTS

_EPS = {torch.float32: 1e-6, torch.float64: 1e-12, torch.float16: 1e-3, torch.bfloat16: 1e-3}


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product on the last axis, written out (exports to plain ONNX arithmetic)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], -1)


def _safe_norm(v: torch.Tensor, eps: float) -> torch.Tensor:
    """Euclidean norm with a floor inside the sqrt, so the gradient at 0 is finite (not NaN)."""
    return torch.sqrt(torch.clamp((v * v).sum(-1, keepdim=True), min=eps * eps))


def sixd_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two columns; the third is their cross.

    Same result as ``bpg.runtime.rotations.sixd_to_matrix``, degenerate cases included: a zero
    first column falls back to x, a second column parallel to the first falls back to a fixed
    orthogonal vector; gradients stay finite everywhere.
    """
    eps = _EPS[d6.dtype]
    a1, a2 = d6[..., :3], d6[..., 3:]
    ex = d6.new_tensor([1.0, 0.0, 0.0]).expand_as(a1)
    ey = d6.new_tensor([0.0, 1.0, 0.0]).expand_as(a1)
    n1 = _safe_norm(a1, eps)
    b1 = torch.where(n1 > eps, a1 / n1, ex)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    n2 = _safe_norm(a2, eps)
    alt = _cross(b1, torch.where(b1[..., :1].abs() < 0.9, ex, ey))
    alt = alt / _safe_norm(alt, eps)
    b2 = torch.where(n2 > eps, a2 / n2, alt)
    b3 = _cross(b1, b2)
    return torch.stack([b1, b2, b3], -1)


def matrix_to_sixd(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): first column then second column."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], -1)


def forward_kinematics(local_rot: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Local rotations (B, 22, 3, 3) on rest offsets (B or 1, 22, 3) -> positions (B, 22, 3).

    Root-relative: the pelvis is at the origin (``offsets[:, 0]`` is ignored), which is what the
    losses compare. Joint 0's rotation is the global root orientation.
    """
    if local_rot.shape[-3:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"local_rot must be (B, 22, 3, 3), got {tuple(local_rot.shape)}")
    offsets = offsets.to(local_rot.dtype).expand(local_rot.shape[0], NUM_JOINTS, 3)
    g_rot = [local_rot[:, 0]]
    pos = [torch.zeros_like(offsets[:, 0])]
    for j in range(1, NUM_JOINTS):
        p = PARENTS[j]
        g_rot.append(g_rot[p] @ local_rot[:, j])
        pos.append(pos[p] + (g_rot[p] @ offsets[:, j, :, None])[..., 0])
    return torch.stack(pos, 1)
