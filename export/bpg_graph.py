"""The BPG network written directly as a few wide ONNX ops, from the trained weights.

:func:`network_graph` emits ``features (1, W, 54) -> rot6d (1, 22, 6)`` with
:class:`bpg.export.onnx_ops.Builder`, for the BPG structures it knows (one-level SCI trees in
a trunk/limb pyramid, trunk guidance, graph layers with or without learned edges, the shared
output head, optional heading frame and standardisation); for anything else it returns None
and the exporter takes the torch lean form (``export/lean.py``). Same function, other layout:
every rewrite exact up to float rounding, and the file is checked against the training
forward at export.

- **even/odd layout.** An SCI-Block's input lives as ``[even; odd]`` channel blocks
  (channels ordered (parity, path, channel), the order of the training code's grouped
  convolutions) on a (1, channels, 1, T/2) view; one batched product with a constant 0/1
  matrix makes it, together with its block-swapped copy ``[odd; even]`` that the crossed
  gates multiply (``d = odd * exp(phi(even))``, ``c = even * exp(psi(odd))`` is one product
  ``swap(x) * exp(...)``).
- **sign folded.** ``odd' = d - P(c)``: P's last convolution is negated (tanh is odd), so the
  block result is ``swap(z) + up`` with no subtraction.
- **interleave, residual and time map as one product.** ``time(interleave(r) + x)`` is
  linear in the block's tensors: they are concatenated, their four blocks moved next to the
  steps (a single-axis transpose) and multiplied, per path, by the time map's rows taken at
  the even or odd steps (one product over (block, step)). The frame and clip levels fold
  the next block's even/odd selections into their time map's columns, so their output is
  already the next extractor's [even | odd | odd | even] input.
- **pyramid mix by concatenation.** The current-frame extractor's channels are taken in the
  order (level, channel) instead of (channel, level) (its weights permuted within each
  group), so the frame- and clip-level outputs are one Concat.
- **slots and guidance.** The node-slot cut is one Reshape/Transpose/Reshape straight into the
  guidance's channel-first node layout; selecting the kept slots and the replication pad are
  one constant product.
- **heading frame and standardisation** in the embedding: the turned window is linear in the
  window with coefficients (1, cos, sin) of the head's yaw, so one Gemm gives the three
  embeddings and a (1, 3) product combines them; standardisation is folded into the weights;
  joint 0's 6D is turned back by one (6, 6) product built from the same coefficients.
- 1xk ``Conv`` for every temporal convolution (onnxruntime's blocked-layout kernels), pads as
  constant products, BatchNorm folded, the edge MLPs and the [diag | off] split of A as in
  ``export/lean.py`` (``LeanGraphConv`` computes those weights), 2-D Gemms that onnxruntime
  fuses with their ReLU.
"""

from __future__ import annotations

import numpy as np
import onnx
import torch
from bpg.runtime.features import FEATURE_DIM, NUM_SENSORS, SENSOR_DIM
from bpg.runtime.skeleton import LIMB_JOINTS, NUM_JOINTS, TRUNK_JOINTS
from onnx import helper

from .lean import split_mean
from .onnx_ops import Builder, Sym, value_info

OPSET = 18


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def supported(model: torch.nn.Module) -> bool:
    """Whether :func:`network_graph` can write ``model``."""
    from bpg.models.bpg import BPG

    if not isinstance(model, BPG):
        return False
    c = model.config
    pyr = model.pyramid
    return (not (c.no_feature_integration or c.no_temporal or c.no_pyramid or c.no_spatial
                 or c.joint_head or c.non_local or c.frame_skip)
            and c.frame_levels == c.clip_levels == c.current_levels == 1
            and c.window % 2 == 0 and c.frame_steps % 2 == 0
            and (2 * c.channels // pyr.slots) % 2 == 0
            and len(TRUNK_JOINTS) == len(LIMB_JOINTS))


# ----------------------------------------------------------------------------- helpers

def _pad_matrix(steps: int, pad: int, keep: int | None = None) -> np.ndarray:
    """(steps, keep + 2 pad) 0/1: replication padding of the first ``keep`` of ``steps``."""
    keep = steps if keep is None else keep
    idx = np.clip(np.arange(-pad, keep + pad), 0, keep - 1)
    p = np.zeros((steps, len(idx)))
    p[idx, np.arange(len(idx))] = 1.0
    return p


def _conv(b: Builder, x: Sym, w: np.ndarray, bias: np.ndarray, groups: int) -> Sym:
    """1xk Conv on (1, C, 1, T) (valid), weight (out, in / groups, k)."""
    k = w.shape[-1]
    shape = (1, w.shape[0], 1, x.shape[-1] - k + 1)
    return b.node("Conv", [x.name, b.const(w[:, :, None, :]).name, b.const(bias).name], shape,
                  group=groups, kernel_shape=[1, k])


class _Branch:
    """A ``PairBranch``'s weights with its groups reordered (``order[i]`` = old group of new
    group i), channels inside each group permuted (``within``: new -> old) and the output of
    the groups in ``negate`` (new numbering) negated."""

    def __init__(self, branch: torch.nn.Module, order=None, within=None, negate=()) -> None:
        pad, conv1, act, _drop, conv2, _tanh = branch.net
        g = conv1.groups
        order = list(range(g)) if order is None else list(order)
        w1, b1, w2, b2 = (_np(t) for t in (conv1.weight, conv1.bias, conv2.weight, conv2.bias))
        if within is not None:
            w1 = w1[:, within]
            ci = w2.shape[0] // g
            rows = np.concatenate([gi * ci + np.asarray(within) for gi in range(g)])
            w2, b2 = w2[rows], b2[rows]

        def blocks(a: np.ndarray) -> np.ndarray:
            n = a.shape[0] // g
            return np.concatenate([a[o * n:(o + 1) * n] for o in order])

        w1, b1, w2, b2 = blocks(w1), blocks(b1), blocks(w2), blocks(b2)
        n2 = w2.shape[0] // g
        for i in negate:
            w2[i * n2:(i + 1) * n2] *= -1
            b2[i * n2:(i + 1) * n2] *= -1
        self.w1, self.b1, self.w2, self.b2, self.groups = w1, b1, w2, b2, g
        self.pad = int(pad.idx.numel() - int(pad.idx.max()) - 1) // 2
        self.slope = float(act.negative_slope)

    def __call__(self, b: Builder, x: Sym, padded: Sym | None = None) -> Sym:
        """tanh(conv2(leaky(conv1(pad(x))))) on (1, C, 1, T); ``padded`` if already made."""
        if padded is None:
            padded = x @ b.const(_pad_matrix(x.shape[-1], self.pad))
        h = _conv(b, padded, self.w1, self.b1, self.groups)
        h = b.node("LeakyRelu", [h.name], h.shape, alpha=self.slope)
        y = _conv(b, h, self.w2, self.b2, self.groups)
        return b.node("Tanh", [y.name], y.shape)


def _exp(b: Builder, x: Sym) -> Sym:
    return b.node("Exp", [x.name], x.shape)


def _reshape(b: Builder, x: Sym, shape) -> Sym:
    return b.ops.reshape(x, shape)


# ------------------------------------------------------------------------ the network parts

def _yaw(b: Builder, x2d: Sym) -> Sym:
    """(1, 3) ``[1, cos, sin]`` of the head's last-frame yaw (``models.input_frame._yaw_cos_sin``:
    the forward axis col0 x col1 of the head's 6D projected on the floor; yaw 0 when it has
    no horizontal part)."""
    w = x2d.shape[0]
    last = x2d[w - 1:w, 0:6]                              # head col0, col1
    e = np.eye(6)
    a = e[:, [1, 2, 0, 1]]                                # c0y, c0z, c0x, c0y
    c = e[:, [5, 4, 4, 3]]                                # c1z, c1y, c1y, c1x
    d = np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])  # -> [fz, fx]
    f = ((last @ b.const(a)) * (last @ b.const(c))) @ b.const(d)
    n = b.ops.sqrt(b.ops.sum_sq_last(f))
    ok = n > 1e-6
    cs = b.ops.where(ok, f / b.ops.where(ok, n, 1.0), b.const([[1.0, 0.0]]))
    return b.ops.cat([b.const([[1.0]]), cs], 1)


def _turn_back(b: Builder, y: Sym, coef: Sym) -> Sym:
    """``HeadingFrame.to_world`` on the 6D (22, 6): joint 0's two columns turned by the yaw
    (row vectors times T = T0 + cos Tc + sin Ts, twice on the block diagonal)."""
    t0, tc, ts = np.diag([0.0, 1, 0]), np.diag([1.0, 0, 1]), np.zeros((3, 3))
    ts[2, 0], ts[0, 2] = 1.0, -1.0
    stack = np.stack([np.kron(np.eye(2), t).reshape(-1) for t in (t0, tc, ts)])  # (3, 36)
    t6 = _reshape(b, coef @ b.const(stack), (6, 6))
    root, rest = b.ops.split(y, [1, NUM_JOINTS - 1], 0)
    return b.ops.cat([root @ t6, rest], 0)


def _feature_integration(b: Builder, fi, x2d: Sym, scale: np.ndarray, shift: np.ndarray,
                         paths: int, coef: Sym | None = None) -> Sym:
    """(W, 54) -> fused features (1, paths * C, 1, W) (the C channels repeated per path).

    Embedding columns [f_a | f_p | f_p | f_a] in one Gemm (the sensor slices folded into its
    rows, standardisation folded in), channel-first; z = [f_p; f_a] * exp([phi(f_a);
    psi(f_p)]) = [p_gated; a_gated]; rho_eta with its groups swapped and rho negated gives
    [eta(p_gated); -rho(a_gated)]; fuse(cat([f_p', f_a'])) is one 1x1 Conv on cat([z, that])."""
    e, w = fi.e, fi.window
    rot_cols = [s * SENSOR_DIM + j for s in range(NUM_SENSORS) for j in range(12)]
    pos_cols = [s * SENSOR_DIM + 12 + j for s in range(NUM_SENSORS) for j in range(6)]
    wa = np.zeros((FEATURE_DIM, e))
    wa[rot_cols] = _np(fi.embed_rot.weight).T
    wp = np.zeros((FEATURE_DIM, e))
    wp[pos_cols] = _np(fi.embed_pos.weight).T
    ba, bp = _np(fi.embed_rot.bias), _np(fi.embed_pos.bias)
    wcat = np.concatenate([wa, wp, wp, wa], 1)           # (54, 4E) on standardised input
    bcat = np.concatenate([ba, bp, bp, ba])
    bcat = bcat + shift @ wcat                            # x' = x * scale + shift
    wcat = wcat * scale[:, None]
    if coef is None:
        emb = b.node("Gemm", [b.const(wcat.T).name, x2d.name, b.const(bcat[:, None]).name],
                     (4 * e, w), transB=1)
    else:  # heading frame: turn(x) W = x (A0 W + cos Ac W + sin As W): the weight is mixed
        # from the three by the (1, 3) coefficients, then one Gemm a third of the former
        # three-embeddings Gemm's size
        from .lean import _heading_maps

        maps = np.stack([(_np(m) @ wcat).T.reshape(-1) for m in _heading_maps()])  # (3, 4E*54)
        mixed = _reshape(b, coef @ b.const(maps), (4 * e, FEATURE_DIM))
        emb = b.node("Gemm", [mixed.name, x2d.name, b.const(bcat[:, None]).name], (4 * e, w),
                     transB=1)
    emb = _reshape(b, emb, (1, 4 * e, 1, w))
    xs, xsw = b.ops.split(emb, [2 * e, 2 * e], 1)           # [f_a; f_p], [f_p; f_a]
    gates = _exp(b, _Branch(fi.phi_psi)(b, xs))         # [phi(f_a); psi(f_p)]
    z = xsw * gates                                       # [p_gated; a_gated]
    re = _Branch(fi.rho_eta, order=[1, 0], negate=[1])(b, z)  # [eta(p_g); -rho(a_g)]
    wf = _np(fi.fuse.weight)[:, :, 0]                    # (C, 2E) on [f_p' | f_a']
    wf_p, wf_a = wf[:, :e], wf[:, e:]
    # f_p' = z0 + re1, f_a' = z1 + re0
    wz = np.concatenate([wf_p, wf_a, wf_a, wf_p], 1)
    wz = np.tile(wz, (paths, 1))
    bf = np.tile(_np(fi.fuse.bias), paths)
    cat = b.ops.cat([z, re], 1)
    return _conv(b, cat, wz[:, :, None], bf, 1)


def _split_columns(t: int) -> np.ndarray:
    """(T, 4 T/2): the step selections [even | odd | odd | even] side by side."""
    h = t // 2
    s = np.zeros((2, t, h))
    s[0, 2 * np.arange(h), np.arange(h)] = 1.0
    s[1, 2 * np.arange(h) + 1, np.arange(h)] = 1.0
    return np.concatenate([s[0], s[1], s[1], s[0]], 1)


def _sci_extractor(b: Builder, ext, y: Sym, within=None, split_in: bool = False,
                   split_out: bool = False) -> Sym:
    """One-level SCI extractor (block + residual + time map), (..., P, C, T) -> (P, C, T_out).

    ``split_in``: ``y`` is (P, C, 2 T) with the steps already as the four selections
    [even | odd | odd | even] side by side (``_split_columns``); ``split_out``: the output
    the same way, (P, C, 2 T_out) (the selections folded into the time map's weights, so the
    next extractor needs no product of its own)."""
    block, time = ext.tree.block, ext.time
    p, c_all = y.shape[-3], y.shape[-2]
    t = y.shape[-1] // 2 if split_in else y.shape[-1]
    h = t // 2
    # the four step selections side by side (one 2-D product, unless the producer wrote them),
    # the blocks moved to the front by a single-axis transpose
    wide = y if split_in else _reshape(b, y, (p * c_all, t)) @ b.const(_split_columns(t))
    wide = _reshape(b, wide, (p * c_all, 4, h))
    parts = b.node("Transpose", [wide.name], (4, p * c_all, h), perm=[1, 0, 2])
    parts = _reshape(b, parts, (1, 4 * p * c_all, 1, h))
    xs, xsw = b.ops.split(parts, [2 * p * c_all] * 2, 1)    # [even; odd], [odd; even]
    g = 2 * p
    gates = _exp(b, _Branch(block.phi_psi, within=within)(b, xs))
    z = xsw * gates                                       # [d; c]
    up = _Branch(block.u_p, within=within, negate=range(p, g))(b, z)  # [U(d); -P(c)]
    v = up + xs                                           # r = swap(z) + up; r + x
    cat = _reshape(b, b.ops.cat([z, v], 1), (4, p, c_all, h))
    # the four blocks next to the steps (a single-axis transpose), then one product per path
    # over (block, step) (a batch of 4 P small products and a sum over the blocks before)
    cat = b.node("Transpose", [cat.name], (p, c_all, 4, h), perm=[1, 2, 0, 3])
    cat = _reshape(b, cat, (p, c_all, 4 * h))
    wt = _np(time.weight)                                 # (P, T, T_out)
    bias = _np(time.bias)                                 # (P, 1, T_out)
    if split_out:
        sel = _split_columns(wt.shape[-1])
        wt, bias = wt @ sel, bias @ sel
    even, odd = wt[:, 0::2], wt[:, 1::2]
    # block result r = [even'; odd'] = swap(z) + up: z's first half (d) belongs to the odd
    # steps, its second (c) to the even ones; v = up + x is already in step order
    wq = np.concatenate([odd, even, even, odd], 1)        # (P, 4 h, T_out)
    out = cat @ b.const(wq)                               # (P, C, T_out)
    return out + b.const(bias)


def node_order(slots: int, steps: int, cps: int) -> np.ndarray:
    """(D,) the written graph's node-feature order: entry (level, r, step) holds the training
    network's feature (step, r, level) (D = steps * cps; ``r`` < cps / 2 the channel within a
    slot, ``level`` frame or clip)."""
    half = cps // 2
    lv, r, st = np.meshgrid(np.arange(2), np.arange(half), np.arange(steps), indexing="ij")
    return (st * (half * 2) + r * 2 + lv).reshape(-1)


def _pyramid_and_guidance(b: Builder, model, fused: Sym) -> tuple[Sym, np.ndarray]:
    """Fused features (1, P*C, 1, W) -> node features (22, D) in joint order, the features
    in the order :func:`node_order`, and that order (for the graph layers' weights)."""
    pyr, guide = model.pyramid, model.guide
    p, c = pyr.paths, pyr.c
    w = fused.shape[-1]
    f = _reshape(b, fused, (1, p, c, w))
    # the frame and clip levels write their steps as the next block's four selections
    frame = _sci_extractor(b, pyr.frame, f, split_out=True)
    clip = _sci_extractor(b, pyr.clip, frame, split_in=True, split_out=True)
    mixed = b.ops.cat([frame, clip], -2)                  # channels (level, channel)
    within = [ch * 2 + k for k in range(2) for ch in range(c)]  # new (k, c) <- old (c, k)
    y = _sci_extractor(b, pyr.current, mixed, within=within, split_in=True)  # (P, [k, c], T3)
    slots, steps, d = pyr.slots, pyr.steps, pyr.node_dim
    cps = 2 * c // slots
    perm = node_order(slots, steps, cps)
    # the slot axis moved to the end (onnxruntime's single-axis transpose; a general one of
    # the training order (steps, r, level) cost ~14 µs): node values in the order (level, r,
    # steps), ``perm``, which every consumer's weights take
    y = _reshape(b, y, (p, 2, slots, cps // 2, steps))
    y = b.node("Transpose", [y.name], (p, 2, cps // 2, steps, slots), perm=[0, 1, 3, 4, 2])
    ncf = _reshape(b, y, (1, p * d, 1, slots))            # [trunk; limb] nodes as columns
    n = len(TRUNK_JOINTS)
    br = _Branch(guide.phi_psi, within=perm)
    gates = _exp(b, br(b, ncf, padded=ncf @ b.const(_pad_matrix(slots, br.pad, keep=n))))
    sel = np.eye(slots)[:, :n]
    t_nodes, l_nodes = b.ops.split(ncf @ b.const(sel), [d, d], 1)
    g0, g1 = b.ops.split(gates, [d, d], 1)
    out = l_nodes * g0 + _Branch(guide.rho, within=perm)(b, t_nodes * g1)
    nodes = _reshape(b, b.ops.cat([t_nodes, out], 3), (d, 2 * n))  # cat([trunk, limb]) order
    order = list(TRUNK_JOINTS) + list(LIMB_JOINTS)
    to_joints = np.zeros((NUM_JOINTS, 2 * n))
    to_joints[np.arange(NUM_JOINTS), [order.index(j) for j in range(NUM_JOINTS)]] = 1.0
    return b.const(to_joints) @ b.ops.t(nodes), perm


def _edge_gather(edges: torch.nn.Module, a_ss: torch.Tensor):
    """The second edge layers, their placement into the 22x22 graph and the [diag | off]
    layout as a (H, n + 1) weight, its bias, the (968,) indices into the n + 1 values (the
    last one 0, for the layout's structural zeros) and the (968,) constant A_ss part: the
    placed values are gathered instead of multiplied by a 968-column matrix (a quarter of
    the weights, and a product of one row is bound by their size)."""
    from .lean import _split_map

    s1, s2 = edges.skeleton, edges.latent
    h1, h2 = s1[0].out_features, s2[0].out_features
    n1, n2 = s1[2].out_features, s2[2].out_features
    w2 = np.zeros((h1 + h2, n1 + n2))
    w2[:h1, :n1] = _np(s1[2].weight).T
    w2[h1:, n1:] = _np(s2[2].weight).T
    b2 = np.concatenate([_np(s1[2].bias), _np(s2[2].bias)])
    place = _np(edges.place)                              # (n, 484), 2 on the diagonal
    split = _np(_split_map())                              # (484, 968)
    n = n1 + n2
    k_of = place.argmax(0)                                 # the one value at each of 484
    w_of = place[k_of, np.arange(place.shape[1])]         # 1 or 2 (diagonal)
    scale = np.zeros(n)
    scale[k_of] = w_of
    if not np.allclose(place, (np.arange(n)[:, None] == k_of[None]) * w_of[None]):
        raise ValueError("edge placement is not one value per entry")
    q_of = split.argmax(1)                                 # 484 -> its column of 968
    idx = np.full(split.shape[1], n, dtype=np.int64)
    idx[q_of] = k_of
    const = np.zeros(split.shape[1])
    const[q_of] = _np(a_ss).reshape(-1)
    weight = np.concatenate([w2 * scale[None], np.zeros((h1 + h2, 1))], 1)
    bias = np.concatenate([b2 * scale, [0.0]])
    return weight, bias, idx, const


def _graph_conv(b: Builder, lg, edges, a_ss: torch.Tensor, x: Sym, relu: bool,
                perm_in=None, perm_out=None) -> Sym:
    """A ``LeanGraphConv`` (its ``edges``: the training ``EdgePredictor``) on (22, D) ->
    (22, c); ``x``'s features in the order ``perm_in`` (new -> training index), the output's
    in the order ``perm_out`` (None: the training order)."""
    c = lg.c
    w = _np(lg.w)                                         # (2, D, c): self, neighbour
    m = _np(lg.m)
    bias_c = _np(lg.bias)
    pin = np.arange(w.shape[1]) if perm_in is None else np.asarray(perm_in)
    pout = np.arange(c) if perm_out is None else np.asarray(perm_out)
    w, m, bias_c = w[:, pin][:, :, pout], m[:, pout], bias_c[pout]
    # one product: per node [W0 x | W1 x], modulated; as (44, c) its rows are (node, s)
    h = (x @ b.const(np.concatenate([w[0], w[1]], 1))) * b.const(np.concatenate([m, m], 1))
    h = _reshape(b, h, (2 * NUM_JOINTS, c))
    n = NUM_JOINTS
    cols = np.array([s * n + j for j in range(n) for s in range(2)])  # (node, s) <- s*22+j
    if lg.edges is None:
        a = b.const(_np(lg.a_cat)[:, cols])
    else:
        proj = lg.proj
        hid_w = _np(lg.edges[0].weight)
        if isinstance(proj, torch.nn.Linear):
            z = b.node("Gemm", [x.name, b.const(_np(proj.weight)[:, pin]).name,
                                b.const(_np(proj.bias)).name], (NUM_JOINTS, proj.out_features),
                       transB=1)
        else:  # the hidden layer reads the node features themselves
            z = x
            hid_w = hid_w.reshape(len(hid_w), NUM_JOINTS, -1)[:, :, pin].reshape(len(hid_w), -1)
        z = _reshape(b, z, (1, lg.n_in))
        hid = lg.edges[0]
        z = b.node("Gemm", [z.name, b.const(hid_w).name, b.const(_np(hid.bias)).name],
                   (1, hid.out_features), transB=1)
        z = b.node("Relu", [z.name], z.shape)
        weight, bias, idx, const = _edge_gather(edges, a_ss)
        idx = idx.reshape(n, 2 * n)[:, cols].reshape(-1)
        const = const.reshape(n, 2 * n)[:, cols].reshape(-1)
        # the two second layers as their own Gemms (the combined weight is block-diagonal:
        # half of it zeros, and a one-row product costs what its weights' bytes cost), their
        # values and a zero (the layout's structural zeros) in one row
        h1, n1 = edges.skeleton[0].out_features, edges.skeleton[2].out_features
        zs, zl = b.ops.split(z, [h1, z.shape[1] - h1], 1)
        ys = b.node("Gemm", [zs.name, b.const(weight[:h1, :n1]).name, b.const(bias[:n1]).name],
                    (1, n1))
        yl = b.node("Gemm", [zl.name, b.const(weight[h1:, n1:-1]).name,
                             b.const(bias[n1:-1]).name], (1, weight.shape[1] - 1 - n1))
        z = b.ops.cat([ys, yl, b.const(np.zeros((1, 1)))], 1)
        z = b.node("Gather", [z.name, b.ints(idx)], (1, len(idx)), axis=1)
        a = _reshape(b, z + b.const(const[None]), (NUM_JOINTS, 2 * NUM_JOINTS))
    y = b.node("Gemm", [a.name, h.name, b.const(bias_c).name], (NUM_JOINTS, c))
    return b.node("Relu", [y.name], y.shape) if relu else y


def network_graph(model: torch.nn.Module) -> onnx.ModelProto | None:
    """``features (1, W, 54) -> rot6d (1, 22, 6)`` of ``model`` as ONNX, or None when its
    structure is not one :func:`supported` knows."""
    from .lean import LeanGraphLayer, LeanOutputHead

    if not supported(model):
        return None
    model = model.eval()
    cfg = model.config
    w = cfg.window
    b = Builder("n")
    x = b.input("features", (1, w, FEATURE_DIM))
    scale, shift = np.ones(FEATURE_DIM), np.zeros(FEATURE_DIM)
    frame = model.input_frame
    heading = frame is not None and frame.heading is not None
    x2d = _reshape(b, x, (w, FEATURE_DIM))
    coef = _yaw(b, x2d) if heading else None
    centred = x2d
    if frame is not None and frame.standardizer is not None:
        scale = 1.0 / _np(frame.standardizer.std)
        pre, shift = split_mean(_np(frame.standardizer.mean), scale, heading)
        centred = x2d - b.const(pre[None, :])
    with torch.no_grad():
        fused = _feature_integration(b, model.integrate, centred, scale, shift,
                                     model.pyramid.paths, coef)
        nodes, perm = _pyramid_and_guidance(b, model, fused)
        a_ss = model.a_ss
        for block in model.blocks:
            g1, g2 = block.g1, block.g2
            h = _graph_conv(b, LeanGraphLayer(g1, a_ss).conv, g1.edges, a_ss, nodes, True,
                            perm_in=perm)
            nodes = nodes + _graph_conv(b, LeanGraphLayer(g2, a_ss).conv, g2.edges, a_ss, h,
                                        True, perm_out=perm)
        head = model.head
        y = _graph_conv(b, LeanOutputHead(head, a_ss).conv, head.edges, a_ss, nodes, False,
                        perm_in=perm)
    if coef is not None:
        y = _turn_back(b, y, coef)
    y = _reshape(b, y, (1, NUM_JOINTS, 6))
    b.nodes[-1].output[0] = "rot6d"  # the last Reshape writes the output
    graph = helper.make_graph(b.nodes, "bpg_network", [value_info("features", x.shape)],
                              [value_info("rot6d", (1, NUM_JOINTS, 6))], b.inits)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="bpg-edge")
    proto.ir_version = 8
    return proto
