"""The lean inference form of a trained network: the same function, fewer and faster ONNX ops.

Rewritten from the trained weights at export (the training network is not changed), each
rewrite exact up to float rounding and the whole checked against the training forward
(:func:`lean_network` raises if any output differs by more than :data:`LEAN_TOL`):

- every temporal convolution branch (``models.bpg.PairBranch``) runs as 1xk ``Conv2d`` on a
  (B, C, 1, T) view (onnxruntime's blocked-layout kernels: about twice as fast as the same
  grouped ``Conv1d``), its replication padding as one product with a constant 0/1 matrix
  (no element-indexed Gather, no ``Pad``);
- every other replication pad (``EdgePad``) the same constant product;
- every graph layer (``GraphLayer``): BatchNorm folded into the convolution's weights and
  bias; both edge MLPs as one hidden Gemm and one output Gemm whose weights already hold the
  0/1 placement into the 22x22 graph, the static skeleton A_ss, and the split of A into its
  diagonal and off-diagonal parts laid out as one 22x44 matrix ``[diag(A) | A - diag(A)]``;
  the self and neighbour transforms as one batched product, so the layer is
  ``[diag | off] @ [h_self; h_nb] + b`` with no slicing;
- the output head: only its six 6D channels (the auxiliary position head is dropped), the
  identity 6D folded into the bias;
- the heading frame (``models/input_frame.py``): the turned and standardised window is linear
  in the window with coefficients (1, cos, sin) of the head's yaw, so it is one product with a
  constant 54x162 matrix (standardisation folded in) and two scalings, the yaw itself from the
  training code's own ``_yaw_cos_sin``.

Modules without a rewrite (SCI splits, time maps, AvatarPoser's encoder, the ablations' extra
parts) are kept as they are.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from bpg.runtime.skeleton import NUM_JOINTS
from torch import nn

#: Largest accepted |Δ rot6d| between the lean and the training network on the check windows.
LEAN_TOL = 1e-5


def _pad_matrix(steps: int, idx: torch.Tensor) -> torch.Tensor:
    """(steps, len(idx)) 0/1: ``x @ P == x[..., idx]``."""
    p = torch.zeros(steps, len(idx))
    p[idx, torch.arange(len(idx))] = 1.0
    return p


class MatPad(nn.Module):
    """Replication padding over the last axis as one product with a constant 0/1 matrix."""

    def __init__(self, idx: torch.Tensor, steps: int) -> None:
        super().__init__()
        self.register_buffer("p", _pad_matrix(steps, idx.cpu()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.p


def _conv2d(conv: nn.Conv1d) -> nn.Conv2d:
    """The same convolution over time as a 1xk Conv2d (input (B, C, 1, T))."""
    c = nn.Conv2d(conv.in_channels, conv.out_channels, (1, conv.kernel_size[0]),
                  groups=conv.groups, bias=conv.bias is not None)
    with torch.no_grad():
        c.weight.copy_(conv.weight[:, :, None, :])
        if conv.bias is not None:
            c.bias.copy_(conv.bias)
    return c


class LeanPairBranch(nn.Module):
    """``PairBranch`` (pad -> Conv1d(k) -> LeakyReLU -> Conv1d(3) -> Tanh) on a 4-D view."""

    def __init__(self, branch: nn.Module) -> None:
        super().__init__()
        pad, conv1, act, _drop, conv2, _tanh = branch.net
        steps = int(pad.idx.max()) + 1
        self.pad = MatPad(pad.idx, steps)
        self.conv1, self.conv2 = _conv2d(conv1), _conv2d(conv2)
        self.slope = float(act.negative_slope)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T) -> same
        h = self.pad(x.unsqueeze(2))
        h = nn.functional.leaky_relu(self.conv1(h), self.slope)
        return torch.tanh(self.conv2(h)).squeeze(2)


def _bn_affine(bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Eval-mode BatchNorm as y * s + t."""
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return s, bn.bias - bn.running_mean * s


def _split_map() -> torch.Tensor:
    """(484, 968) 0/1: a flat 22x22 A -> the flat 22x44 ``[diag(A) | A - diag(A)]``."""
    n = NUM_JOINTS
    e = torch.zeros(n * n, n * 2 * n)
    for i in range(n):
        for j in range(n):
            col = i * 2 * n + (j if i == j else n + j)
            e[i * n + j, col] = 1.0
    return e


class LeanGraphConv(nn.Module):
    """A modulated graph convolution (+ folded affine) with its expressive edges:
    ``[diag(A) | A - diag(A)] @ [h_self; h_nb] + b``, A from the fused edge MLPs."""

    def __init__(self, conv: nn.Module, edges: nn.Module | None, a_ss: torch.Tensor,
                 scale: torch.Tensor | None = None, shift: torch.Tensor | None = None,
                 channels: int | None = None) -> None:
        super().__init__()
        c = channels or conv.c_out
        with torch.no_grad():
            w = conv.w.weight  # (2 c_out, D): [W0; W1]
            w0, w1 = w[:conv.c_out][:c], w[conv.c_out:][:c]
            m = conv.m[:, :c]
            bias = conv.bias[:c].clone()
            if scale is not None:
                w0, w1 = w0 * scale[:, None], w1 * scale[:, None]
                bias = bias * scale + shift
            self.register_buffer("w", torch.stack([w0.T, w1.T]).contiguous())  # (2, D, c)
            self.register_buffer("m", m.clone())
            self.register_buffer("bias", bias)
            split = _split_map()
            a_flat = a_ss.reshape(1, -1).float()
            if edges is None:
                self.edges = None
                self.register_buffer("a_cat", (a_flat @ split).reshape(NUM_JOINTS, 2 * NUM_JOINTS))
            else:
                self.proj = copy.deepcopy(edges.proj)
                s1, s2 = edges.skeleton, edges.latent
                hid = nn.Linear(s1[0].in_features, s1[0].out_features + s2[0].out_features)
                hid.weight.copy_(torch.cat([s1[0].weight, s2[0].weight], 0))
                hid.bias.copy_(torch.cat([s1[0].bias, s2[0].bias], 0))
                h1, h2 = s1[0].out_features, s2[0].out_features
                n1, n2 = s1[2].out_features, s2[2].out_features
                w2 = torch.zeros(h1 + h2, n1 + n2)  # block-diagonal second layers
                w2[:h1, :n1] = s1[2].weight.T
                w2[h1:, n1:] = s2[2].weight.T
                b2 = torch.cat([s1[2].bias, s2[2].bias])
                place = edges.place
                out = nn.Linear(h1 + h2, split.shape[1])
                out.weight.copy_((w2 @ place @ split).T)
                out.bias.copy_(((b2[None] @ place + a_flat) @ split)[0])
                self.edges = nn.Sequential(hid, nn.ReLU(), out)
                self.n_in = edges.n_in
        self.c = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 22, D) -> (B, 22, c)
        h = (x.unsqueeze(1) @ self.w) * self.m                  # (B, 2, 22, c)
        h = h.reshape(-1, 2 * NUM_JOINTS, self.c)
        if self.edges is None:
            a = self.a_cat
        else:
            z = self.proj(x).reshape(-1, self.n_in)
            a = self.edges(z).reshape(-1, NUM_JOINTS, 2 * NUM_JOINTS)
        return a @ h + self.bias


class LeanGraphLayer(nn.Module):
    """``GraphLayer`` (edges, graph conv, BatchNorm, ReLU) with the BatchNorm folded."""

    def __init__(self, layer: nn.Module, a_ss: torch.Tensor) -> None:
        super().__init__()
        s, t = _bn_affine(layer.norm)
        self.conv = LeanGraphConv(layer.conv, layer.edges, a_ss, s, t)

    def forward(self, x: torch.Tensor, a_ss: torch.Tensor | None = None) -> torch.Tensor:
        return torch.relu(self.conv(x))


class LeanOutputHead(nn.Module):
    """``OutputHead`` without a joint head: the 6D channels only, identity 6D in the bias."""

    def __init__(self, head: nn.Module, a_ss: torch.Tensor) -> None:
        super().__init__()
        self.conv = LeanGraphConv(head.out, head.edges, a_ss, channels=6)
        with torch.no_grad():
            self.conv.bias += head.identity

    def forward(self, x: torch.Tensor, a_ss: torch.Tensor | None = None) -> dict:
        return {"rot6d": self.conv(x)}


def _heading_maps() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(54, 54) constants A0, Ac, As with turn(x) = x A0 + cos x Ac + sin x As: the window
    turned about +Y by yaw^-1 (x' = cos x - sin z, z' = sin x + cos z for the two rotation
    columns, the position and the velocity of each sensor; everything else unchanged)."""
    from bpg.runtime.features import FEATURE_DIM, NUM_SENSORS, SENSOR_DIM

    a0, ac, a_s = (torch.zeros(FEATURE_DIM, FEATURE_DIM) for _ in range(3))
    turned = set()
    for s in range(NUM_SENSORS):
        for off in (0, 3, 12, 15):  # col 0, col 1, position, velocity
            x, y, z = (s * SENSOR_DIM + off + i for i in range(3))
            ac[x, x] = ac[z, z] = 1.0
            a_s[z, x] = -1.0  # x' = cos x - sin z
            a_s[x, z] = 1.0   # z' = sin x + cos z
            a0[y, y] = 1.0
            turned.update((x, y, z))
    for i in range(FEATURE_DIM):
        if i not in turned:
            a0[i, i] = 1.0
    return a0, ac, a_s


def split_mean(mean: np.ndarray, scale: np.ndarray, heading: bool
               ) -> tuple[np.ndarray, np.ndarray]:
    """``(x - mean) * scale`` as ``(x - pre) * scale + shift``: ``pre`` is subtracted from the
    raw window before any product, ``shift`` folded into the embedding's bias.

    Folding the whole mean into the bias cancels catastrophically in float32 for channels whose
    mean is hundreds of standard deviations (a rotation-velocity entry near 1, the head height):
    so every channel the heading turn leaves alone is centred first (turn(x - pre) =
    turn(x) - pre for them), and only the turned x/z channels' means go into the bias."""
    keep = np.ones_like(mean, dtype=bool)
    if heading:
        keep = np.diag(_heading_maps()[1].numpy()) == 0  # Ac touches exactly the turned x/z
    pre = np.where(keep, mean, 0.0)
    return pre, -(mean - pre) * scale


class LeanInputFrame(nn.Module):
    """``InputFrame`` with a heading frame: the turn (and standardisation) as one product with
    a constant (54, 162) matrix; ``finish`` is the training code's."""

    def __init__(self, frame: nn.Module) -> None:
        super().__init__()
        a0, ac, a_s = _heading_maps()
        scale = torch.ones(a0.shape[0])
        shift = torch.zeros(a0.shape[0])
        pre = torch.zeros(a0.shape[0])
        if frame.standardizer is not None:
            scale = 1.0 / frame.standardizer.std
            pre_np, shift_np = split_mean(frame.standardizer.mean.double().numpy(),
                                          scale.double().numpy(), heading=True)
            pre, shift = torch.from_numpy(pre_np).float(), torch.from_numpy(shift_np).float()
        self.register_buffer("w", torch.cat([a0 * scale, ac * scale, a_s * scale], 1))
        self.register_buffer("b", shift.clone())
        self.register_buffer("pre", pre)  # centred before the product (split_mean)
        self.frame = frame
        self.n = a0.shape[0]

    def prepare(self, x: torch.Tensor):
        from bpg.models.input_frame import _yaw_cos_sin

        cos, sin = _yaw_cos_sin(x)
        y = (x - self.pre) @ self.w
        n = self.n
        out = y[..., :n] + cos[:, :, None] * y[..., n:2 * n] + sin[:, :, None] * y[..., 2 * n:]
        return out + self.b, (cos, sin)

    def finish(self, out, yaw):
        return self.frame.finish(out, yaw)


def _rewrite(module: nn.Module, a_ss: torch.Tensor | None) -> None:
    """Replace, in place, every submodule that has a lean form."""
    from bpg.models import bpg as B
    from bpg.models.input_frame import InputFrame

    for name, child in list(module.named_children()):
        if isinstance(child, InputFrame) and child.heading is not None:
            setattr(module, name, LeanInputFrame(child))
        elif isinstance(child, B.PairBranch):
            setattr(module, name, LeanPairBranch(child))
        elif isinstance(child, B.EdgePad):
            setattr(module, name, MatPad(child.idx, int(child.idx.max()) + 1))
        elif isinstance(child, B.GraphLayer) and a_ss is not None:
            setattr(module, name, LeanGraphLayer(child, a_ss))
        elif (isinstance(child, B.OutputHead) and a_ss is not None
              and getattr(child, "layer", None) is None
              and isinstance(child.out, B.ModulatedGraphConv)):
            setattr(module, name, LeanOutputHead(child, a_ss))
        else:
            _rewrite(child, a_ss)


class _Rot6d(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.model(x)
        return out["rot6d"] if isinstance(out, dict) else out


def lean_network(model: nn.Module, windows: torch.Tensor | None = None,
                 tol: float = LEAN_TOL) -> nn.Module:
    """``features -> rot6d`` module of ``model`` in its lean form, checked on ``windows``
    (default: 32 windows of real motion, ``parity.sample_clip_windows``) against the training
    forward."""
    from bpg.models.bpg import BPG

    model = model.eval()
    lean = copy.deepcopy(model).eval()
    a_ss = model.a_ss if isinstance(model, BPG) else None
    with torch.no_grad():
        _rewrite(lean, a_ss)
    out = _Rot6d(lean).eval()
    if windows is None:
        from .parity import sample_clip_windows

        window = int(getattr(getattr(model, "config", None), "window", 0)
                     or getattr(model, "window", 40))
        windows = torch.from_numpy(sample_clip_windows(32, window, seed=11))
    with torch.no_grad():
        want = _Rot6d(model)(windows)
        got = out(windows)
    err = float((got - want).abs().max())
    if not err <= tol:
        raise RuntimeError(f"lean rewrite of {type(model).__name__} differs from the training "
                           f"forward: max |d rot6d| {err:.3g} > {tol:g}")
    return out
