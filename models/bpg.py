"""BPG: full-body pose from 3 sparse sensors, seen as completing a 22-node body graph.

Yao et al., "Full-Body Motion Reconstruction with Sparse Sensing from Graph Perspective",
AAAI 2024 (its Methods section). The whole network is in this file, top to bottom
in the order data flows through it:

1. Feature Integration     - position stream and rotation stream, dual interactive learning
                             (paper eq. 4) with exp gating and 1D convolutions over time.
2. Node Temporal Property  - a Temporal Pyramid of SCI-Block extractors (SCINet, Liu et al.
                             NeurIPS 2022): frame level -> clip level -> interleaved -> current
                             frame, reshaped into node vectors. One pyramid for trunk nodes,
                             one for limb nodes.
3. Node Spatial Property   - trunk-guided unidirectional interaction on the limb features, then
                             trunk/limb features placed on their 22 nodes by a constant index.
4. Node Feature Updating   - modulated graph convolutions with expressive edges
                             A = A_ss + A_ds + A_l, edges predicted per sample by MLPs and
                             placed into 22x22 by a constant 0/1 matrix (static shapes).

Input ``x`` (B, W=40, 54) from bpg.runtime.features; output dict with ``rot6d`` (B, 22, 6) local
6D rotations (joint 0 = global root orientation) and ``aux_pos`` (B, 22, 3) root-relative joint
positions from an auxiliary head (what the bone-symmetry loss acts on, see models/losses.py).
Design decisions and measured sizes: docs/model.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
from bpg.models.input_frame import input_frame_of
from bpg.runtime.features import FEATURE_DIM, NUM_SENSORS, SENSOR_DIM
from bpg.runtime.skeleton import LIMB_JOINTS, NUM_JOINTS, TRUNK_JOINTS, adjacency

# 6D of the identity rotation (first two columns of I); added to the output so that an
# untrained network starts at the rest pose instead of a random one.
_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
#: values of ``BPGConfig.temporal_ablation``
TEMPORAL_ABLATIONS = ("sci_matched", "plain")


@dataclass
class BPGConfig:
    """Every width of the network. Defaults are the ``edge`` build; ``PAPER`` is below."""

    window: int = 40            # W: input frames
    fi_width: int = 24          # E: width of each stream inside Feature Integration
    channels: int = 32          # C: fused per-frame width entering the pyramids
    fi_hidden: int = 1          # hidden expansion of the interaction convolutions
    sci_hidden: int = 1         # hidden expansion of the SCI-Block convolutions (authors: 4)
    frame_levels: int = 1       # SCI tree depth of the frame-level extractor (on W steps)
    clip_levels: int = 1        # ... of the clip-level extractor (on frame_steps steps)
    current_levels: int = 1     # ... of the current-frame extractor (on frame_steps steps)
    frame_steps: int = 16       # T1: time steps after the frame-level extractor (authors: 16)
    node_steps: int = 16        # T3: time steps after the current-frame extractor
    node_dim: int = 64          # D: width of every graph node
    edge_proj: int = 8          # per-node projection before the edge MLPs (0: raw features)
    edge_hidden: int = 128      # hidden width of the edge MLPs (paper: 22*192/2 = 2112)
    res_blocks: int = 1         # residual blocks of two graph layers (+1 output layer)
    dropout: float = 0.2        # graph layers (authors: 0.2)
    sci_dropout: float = 0.1    # inside SCI-Block / interaction convolutions (authors: 0.5)
    # ablation switches (paper, Ablation Study)
    no_feature_integration: bool = False  # plain per-frame MLP instead of eq. 4
    no_temporal: bool = False             # one SCI extractor W -> T3 of the pyramid's size
    no_pyramid: bool = False              # the same extractor at sci_hidden (fewer parameters)
    no_spatial: bool = False              # one shared pyramid for all 22 nodes, no interaction
    vanilla_gcn: bool = False             # static skeleton A_ss only, no learned edges
    no_bone_loss: bool = False            # read by models/losses.py; network unchanged
    # recipe and decoding options (docs/model.md "Variants"); the defaults are the 2026-12-14
    # network, so every older checkpoint rebuilds unchanged
    canonical_heading: bool = False  # window turned into the head's heading frame (input_frame)
    standardize: bool = False        # per-channel input standardisation (input_frame)
    aux_head: bool = True            # auxiliary position head (and with it the bone term)
    joint_head: bool = False         # output: one more graph layer, then a per-joint linear map
    non_local: bool = False          # the authors' non-local block after the residual blocks
    frame_skip: bool = False         # the current frame's 54 features mapped into every node
    #: what ``no_temporal`` builds: "sci_matched" (since 2026-12-16) or "plain", the plain CNN
    #: of the checkpoints written before the field existed (models/registry.py fills it in)
    temporal_ablation: str = "sci_matched"

    def __post_init__(self) -> None:
        if self.temporal_ablation not in TEMPORAL_ABLATIONS:
            raise ValueError(f"temporal_ablation={self.temporal_ablation!r}: expected one of "
                             f"{TEMPORAL_ABLATIONS}")
        if self.no_bone_loss and not self.aux_head:
            raise ValueError(
                "no_bone_loss with aux_head=false changes nothing: the bone term acts on the "
                "auxiliary head's positions, and without the head there is no bone term, so "
                "this network and loss are the base's (use the base run as this ablation)")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: The paper's structure with the widths of the authors' public code (docs/model.md):
#: 144 channels into the pyramids, SCI-Blocks on 144/288 channels with hidden expansion 4,
#: 40 -> 16 frames, node width 192, edge MLPs on the flattened 22*192 features (4224 -> 2112),
#: 3 graph layers. The tree depths 3/2/2 are ours (docs/model.md).
PAPER = BPGConfig(
    fi_width=72, channels=144, fi_hidden=4, sci_hidden=4,
    frame_levels=3, clip_levels=2, current_levels=2, frame_steps=16, node_steps=8,
    node_dim=192, edge_proj=0, edge_hidden=2112, res_blocks=1, dropout=0.2, sci_dropout=0.5,
)
#: The deployment build: every part kept, sized for a CPU cache and few, small ops.
EDGE = BPGConfig()
#: The edge structure with twice the widths of ``EDGE`` (same depths, same operator count):
#: a capacity probe for the comparison with AvatarPoser, not shipped (size: docs/model.md).
EDGE_LARGE = BPGConfig(fi_width=48, channels=64, node_dim=128, edge_proj=16, edge_hidden=256)


# --------------------------------------------------------------------------------------------
# Building block shared by parts 1-3: two independent convolutional branches computed at once.


class EdgePad(nn.Module):
    """Replication padding over time as a gather with constant indices: the same values as
    nn.ReplicationPad1d, but it exports to one static-shape ONNX op (the TorchScript exporter
    turns ReplicationPad1d into a Pad whose pads are computed at run time)."""

    def __init__(self, steps: int, pad: int) -> None:
        super().__init__()
        idx = torch.arange(-pad, steps + pad).clamp(0, steps - 1)
        self.register_buffer("idx", idx, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, T) -> (B, C, T + 2 pad)
        return x[..., self.idx]


class PairBranch(nn.Module):
    """``groups`` independent branches, each ReplicationPad -> Conv1d(k) -> LeakyReLU ->
    Dropout -> Conv1d(3) -> Tanh (the SCI-Block branch of SCINet, as the authors' code has it).

    Branch g acts on channels [g*C, (g+1)*C) only: one grouped convolution computes, e.g.,
    phi(even) and psi(odd) at once, the same maths as separate stacks with fewer operators.
    """

    def __init__(self, channels: int, hidden: float, kernel: int, steps: int, dropout: float,
                 groups: int = 2) -> None:
        super().__init__()
        # hidden: expansion of each branch's hidden width (any value with an integer width)
        c, h = channels * groups, round(channels * hidden) * groups
        pad = (kernel - 1) // 2 + 1  # two valid convs (k, then 3) shrink by k+1: keep length
        self.net = nn.Sequential(
            EdgePad(steps, pad),
            nn.Conv1d(c, h, kernel, groups=groups),
            nn.LeakyReLU(0.01),
            nn.Dropout(dropout),
            nn.Conv1d(h, c, 3, groups=groups),
            nn.Tanh(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, groups*C, T) -> same
        return self.net(x)


class GroupedTimeLinear(nn.Module):
    """A learned map over time T_in -> T_out with its own weights for each of ``paths``
    channel blocks (SCINet's output projection, once per parallel pyramid)."""

    def __init__(self, paths: int, channels: int, t_in: int, t_out: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(paths, t_in, t_out) / t_in**0.5)
        self.bias = nn.Parameter(torch.zeros(paths, 1, t_out))
        self.paths, self.c, self.t_in, self.t_out = paths, channels, t_in, t_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, P*C, T_in) -> (B, P*C, T_out)
        y = x.reshape(-1, self.paths, self.c, self.t_in) @ self.weight + self.bias
        return y.reshape(-1, self.paths * self.c, self.t_out)


# --------------------------------------------------------------------------------------------
# 1. Feature Integration (paper eq. 4)


class FeatureIntegration(nn.Module):
    """Dual interactive learning between the position stream F_P and the rotation stream F_A.

    F_P' = F_P * exp(phi(F_A)) - rho(F_A * exp(psi(F_P)))
    F_A' = F_A * exp(psi(F_P)) + eta(F_P * exp(phi(F_A)))
    The two streams follow different geometry (metres vs rotation-matrix entries); the exp gates
    (of tanh-bounded convolutions) rescale one by the other before they are fused.
    """

    def __init__(self, cfg: BPGConfig) -> None:
        super().__init__()
        e = cfg.fi_width
        self.embed_pos = nn.Linear(NUM_SENSORS * 6, e)   # 3 x [pos, vel]
        self.embed_rot = nn.Linear(NUM_SENSORS * 12, e)  # 3 x [rot6d, rotvel6d]
        self.phi_psi = PairBranch(e, cfg.fi_hidden, 5, cfg.window, cfg.sci_dropout)
        self.rho_eta = PairBranch(e, cfg.fi_hidden, 5, cfg.window, cfg.sci_dropout)
        self.fuse = nn.Conv1d(2 * e, cfg.channels, 1)
        self.e, self.window = e, cfg.window

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, W, 54) -> (B, C, W)
        w = self.window  # shapes from the config, never from x: a static ONNX graph
        per_sensor = x.reshape(-1, w, NUM_SENSORS, SENSOR_DIM)
        f_a = self.embed_rot(per_sensor[..., :12].reshape(-1, w, NUM_SENSORS * 12))
        f_p = self.embed_pos(per_sensor[..., 12:].reshape(-1, w, NUM_SENSORS * 6))
        f_a, f_p = f_a.transpose(1, 2), f_p.transpose(1, 2)
        gates = torch.exp(self.phi_psi(torch.cat([f_a, f_p], 1)))
        p_gated = f_p * gates[:, : self.e]   # F_P * exp(phi(F_A))
        a_gated = f_a * gates[:, self.e :]   # F_A * exp(psi(F_P))
        rho_eta = self.rho_eta(torch.cat([a_gated, p_gated], 1))
        f_p = p_gated - rho_eta[:, : self.e]
        f_a = a_gated + rho_eta[:, self.e :]
        return self.fuse(torch.cat([f_p, f_a], 1))


class PlainIntegration(nn.Module):
    """Ablation ``no_feature_integration``: a per-frame MLP on the 54 raw values."""

    def __init__(self, cfg: BPGConfig) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(NUM_SENSORS * SENSOR_DIM, cfg.channels), nn.ReLU(),
                                 nn.Linear(cfg.channels, cfg.channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, W, 54) -> (B, C, W)
        return self.net(x).transpose(1, 2)


# --------------------------------------------------------------------------------------------
# 2. Node Temporal Property: SCI-Blocks, SCI trees, the Temporal Pyramid
#
# Every module here runs ``paths`` independent copies side by side, stacked on the channel
# axis with grouped convolutions: paths=2 is the trunk pyramid and the limb pyramid (separate
# weights, same input), computed as one network with half the operators of two.


class SCIBlock(nn.Module):
    """Split into even/odd steps and let each half rescale and correct the other (SCINet):
    d = odd * exp(phi(even)), c = even * exp(psi(odd)); even' = c + U(d), odd' = d - P(c)."""

    def __init__(self, channels: int, hidden: int, steps: int, dropout: float,
                 paths: int = 1) -> None:
        super().__init__()
        half = steps // 2  # the branches see the even or the odd steps
        self.phi_psi = PairBranch(channels, hidden, 5, half, dropout, groups=2 * paths)
        self.u_p = PairBranch(channels, hidden, 5, half, dropout, groups=2 * paths)
        self.c = channels * paths

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        even, odd = x[..., 0::2], x[..., 1::2]
        gates = torch.exp(self.phi_psi(torch.cat([even, odd], 1)))
        d = odd * gates[:, : self.c]
        c = even * gates[:, self.c :]
        up = self.u_p(torch.cat([d, c], 1))
        return c + up[:, : self.c], d - up[:, self.c :]


class SCITree(nn.Module):
    """Recursive SCI-Blocks: the even and odd halves each go down their own subtree, and the
    results are interleaved back into the original time order."""

    def __init__(self, channels: int, hidden: int, levels: int, steps: int, dropout: float,
                 paths: int = 1) -> None:
        super().__init__()
        self.block = SCIBlock(channels, hidden, steps, dropout, paths)
        sub = (lambda: SCITree(channels, hidden, levels - 1, steps // 2, dropout, paths)) \
            if levels > 1 else (lambda: None)
        self.even, self.odd = sub(), sub()
        self.shape = (-1, channels * paths, steps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, P*C, T) -> same
        even, odd = self.block(x)
        if self.even is not None:
            even, odd = self.even(even), self.odd(odd)
        return torch.stack([even, odd], -1).reshape(self.shape)


class SCIExtractor(nn.Module):
    """One pyramid level: SCI tree with a residual, then a learned map over time T_in -> T_out
    (SCINet's output projection), so the number of output steps is a free choice."""

    def __init__(self, channels: int, hidden: int, levels: int, t_in: int, t_out: int,
                 dropout: float, paths: int = 1) -> None:
        super().__init__()
        if t_in % (2**levels):
            raise ValueError(f"{t_in} time steps cannot be split {levels} times")
        self.tree = SCITree(channels, hidden, levels, t_in, dropout, paths)
        self.time = GroupedTimeLinear(paths, channels, t_in, t_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, P*C, T_in) -> (B, P*C, T_out)
        return self.time(self.tree(x) + x)


class PlainExtractor(nn.Module):
    """``no_temporal`` before 2026-12-16 (``temporal_ablation="plain"``, kept so those
    checkpoints rebuild): one plain temporal CNN with the pyramid's output shape."""

    def __init__(self, cfg: BPGConfig, t_out: int, paths: int) -> None:
        super().__init__()
        c = cfg.channels * paths
        self.net = nn.Sequential(
            EdgePad(cfg.window, 2), nn.Conv1d(c, 2 * c, 5, groups=paths), nn.LeakyReLU(0.01),
            EdgePad(cfg.window, 1), nn.Conv1d(2 * c, 2 * c, 3, groups=paths), nn.Tanh(),
        )
        self.time = GroupedTimeLinear(paths, 2 * cfg.channels, cfg.window, t_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, P*C, W) -> (B, P*2C, t_out)
        return self.time(self.net(x))


def pyramid_levels(cfg: BPGConfig, node_steps: int, paths: int) -> tuple[nn.Module, ...]:
    """The frame-level, clip-level and current-frame extractors of the Temporal Pyramid."""
    c, h, t1, drop = cfg.channels, cfg.sci_hidden, cfg.frame_steps, cfg.sci_dropout
    return (SCIExtractor(c, h, cfg.frame_levels, cfg.window, t1, drop, paths),
            SCIExtractor(c, h, cfg.clip_levels, t1, t1, drop, paths),
            SCIExtractor(2 * c, h, cfg.current_levels, t1, node_steps, drop, paths))


def single_extractor(cfg: BPGConfig, hidden: float, node_steps: int,
                     paths: int) -> nn.Sequential:
    """The pyramid replaced by one temporal feature extractor (paper, Ablation Study): a 1x1
    convolution C -> 2C and one SCI extractor (tree of ``current_levels``) from the W window
    frames straight to T3 steps, per path."""
    c = cfg.channels
    return nn.Sequential(
        nn.Conv1d(paths * c, paths * 2 * c, 1, groups=paths),
        SCIExtractor(2 * c, hidden, cfg.current_levels, cfg.window, node_steps,
                     cfg.sci_dropout, paths))


def _parameter_count(build: Callable[[], nn.Module]) -> int:
    """Parameters of a module built on the meta device: no memory, no random draws."""
    with torch.device("meta"):
        return sum(p.numel() for p in build().parameters())


def matched_hidden(cfg: BPGConfig, node_steps: int, paths: int) -> float:
    """Hidden expansion of :func:`single_extractor` whose parameter count is closest to the
    pyramid's, so the ``no_temporal`` ablation removes the structure, not the capacity.

    The count is linear in the branches' integer hidden width: two probes give the line."""
    two_c = 2 * cfg.channels
    target = _parameter_count(lambda: nn.ModuleList(pyramid_levels(cfg, node_steps, paths)))
    one, two = (_parameter_count(lambda w=w: single_extractor(cfg, w / two_c, node_steps, paths))
                for w in (1, 2))
    width = max(1, 1 + round((target - one) / (two - one)))
    return width / two_c


class TemporalPyramid(nn.Module):
    """Window features -> ``num_nodes`` node vectors of width D per path (paper Fig. "Temporal
    Pyramid").

    frame level: SCI extractor on the W frames -> T1 steps;
    clip level:  SCI extractor on those T1 steps (each summarises a clip of W/T1 frames);
    interleaved: channel 2i is frame-level channel i, channel 2i+1 clip-level channel i;
    current:     SCI extractor on 2C channels, T1 -> T3 steps, the motion of the current frame.
    The (2C, T3) result is cut into node slots: every node gets 2C/slots channels of every step
    (slots = 2C*T3/D), the first ``num_nodes`` slots are kept (authors: 12 slots, 11 kept).
    """

    def __init__(self, cfg: BPGConfig, num_nodes: int, node_steps: int, paths: int) -> None:
        super().__init__()
        c, h, t1, p = cfg.channels, cfg.sci_hidden, cfg.frame_steps, paths
        # ``plain``: the one extractor of an ablation (the name is in checkpoints' keys)
        if cfg.no_temporal and cfg.temporal_ablation == "plain":
            self.plain = PlainExtractor(cfg, node_steps, p)
        elif cfg.no_temporal:  # the paper's "no temporal property", at the pyramid's size
            self.plain = single_extractor(cfg, matched_hidden(cfg, node_steps, p),
                                          node_steps, p)
        elif cfg.no_pyramid:  # the same extractor at sci_hidden: fewer parameters
            self.plain = single_extractor(cfg, h, node_steps, p)
        else:
            self.plain = None
            self.frame, self.clip, self.current = pyramid_levels(cfg, node_steps, p)
        total = 2 * c * node_steps
        self.slots, rem = divmod(total, cfg.node_dim)
        if rem or (2 * c) % self.slots or self.slots < num_nodes:
            raise ValueError(f"2C*T3={total} does not cut into >= {num_nodes} nodes of "
                             f"width {cfg.node_dim} with 2C divisible by the slot count")
        self.paths, self.num_nodes, self.node_dim = p, num_nodes, cfg.node_dim
        self.c, self.t1, self.steps = c, t1, node_steps

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, W) -> (B, P*num_nodes, D)
        p, c, t1, slots = self.paths, self.c, self.t1, self.slots
        x = torch.cat([x] * p, 1)  # every path sees the same fused features
        if self.plain is not None:
            y = self.plain(x)
        else:
            frame = self.frame(x)
            clip = self.clip(frame)
            mixed = torch.stack([frame.reshape(-1, p, c, t1), clip.reshape(-1, p, c, t1)], 3)
            y = self.current(mixed.reshape(-1, p * 2 * c, t1))
        # (B, P*2C, T3) -> per path, per slot, per step -> (B, P, slots, D)
        y = y.reshape(-1, p, slots, 2 * c // slots, self.steps).transpose(3, 4)
        y = y.reshape(-1, p, slots, self.node_dim)[:, :, : self.num_nodes]
        return y.reshape(-1, p * self.num_nodes, self.node_dim)


# --------------------------------------------------------------------------------------------
# 3. Node Spatial Property


class TrunkGuidance(nn.Module):
    """Trunk-guided, one-way interaction: F_L = F_L * exp(phi(F_T)) + rho(F_T * exp(psi(F_L))).

    Limb joints hang off trunk joints, so limb features are rescaled and corrected by trunk
    features but not the reverse. The convolutions run over the node axis (nodes in joint-index
    order, D channels), mixing features of neighbouring nodes: "sub-structure level" features.
    """

    def __init__(self, cfg: BPGConfig) -> None:
        super().__init__()
        d = cfg.node_dim
        n = len(LIMB_JOINTS)
        self.phi_psi = PairBranch(d, cfg.fi_hidden, 3, n, cfg.sci_dropout)
        self.rho = PairBranch(d, cfg.fi_hidden, 3, n, cfg.sci_dropout, groups=1)
        self.d = d

    def forward(self, f_t: torch.Tensor, f_l: torch.Tensor) -> torch.Tensor:
        t, lb = f_t.transpose(1, 2), f_l.transpose(1, 2)  # (B, D, 11)
        gates = torch.exp(self.phi_psi(torch.cat([t, lb], 1)))
        out = lb * gates[:, : self.d] + self.rho(t * gates[:, self.d :])
        return out.transpose(1, 2)


# --------------------------------------------------------------------------------------------
# 4. Node Feature Updating: GCN with expressive edges


def _static_adjacency() -> torch.Tensor:
    """A_ss: SMPL skeleton with self loops, row-normalised (as SemGCN / modulated GCN do)."""
    a = adjacency(self_loops=True)
    return torch.from_numpy(a / a.sum(1, keepdims=True))


def _placement() -> tuple[torch.Tensor, int]:
    """Constant (253, 484) 0/1 matrix P: vec @ P = A + A^T for the upper-triangular values vec.

    Rows 0..42 are the skeleton entries (22 self loops + 21 bones, A_ds), rows 43..252 the
    other 210 upper-triangular pairs (latent edges, A_l). A matmul with a constant keeps the
    22x22 graph static for ONNX: no mask assignment, no data-dependent scatter.
    """
    skel = adjacency(self_loops=True)
    iu, ju = np.triu_indices(NUM_JOINTS)
    on = skel[iu, ju] > 0
    pairs = list(zip(iu[on], ju[on], strict=True)) + list(zip(iu[~on], ju[~on], strict=True))
    p = np.zeros((len(pairs), NUM_JOINTS * NUM_JOINTS), dtype=np.float32)
    for k, (i, j) in enumerate(pairs):
        p[k, i * NUM_JOINTS + j] += 1.0
        p[k, j * NUM_JOINTS + i] += 1.0  # symmetrise: the diagonal gets 2 a_ii, as A + A^T
    return torch.from_numpy(p), int(on.sum())


class EdgePredictor(nn.Module):
    """A_ds + A_l for one graph layer, from that layer's node features (paper eq. "MLP").

    Two MLPs, hidden ReLU layer each, on the flattened node features (paper), optionally
    after a shared per-node projection to ``edge_proj`` values (edge build: 22*8 inputs
    instead of 22*192), so the MLPs stay small enough for a CPU cache.
    """

    def __init__(self, cfg: BPGConfig, dim: int) -> None:
        super().__init__()
        place, n_skel = _placement()
        self.register_buffer("place", place, persistent=False)
        self.proj = nn.Linear(dim, cfg.edge_proj) if cfg.edge_proj else nn.Identity()
        n_in = self.n_in = NUM_JOINTS * (cfg.edge_proj or dim)
        self.skeleton = self._mlp(n_in, cfg.edge_hidden, n_skel)                # A_ds
        self.latent = self._mlp(n_in, cfg.edge_hidden, place.shape[0] - n_skel)  # A_l

    @staticmethod
    def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
        mlp = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, n_out))
        nn.init.normal_(mlp[2].weight, std=1e-3)  # start near the static skeleton
        nn.init.zeros_(mlp[2].bias)
        return mlp

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 22, D) -> (B, 22, 22)
        z = self.proj(x).reshape(-1, self.n_in)
        vec = torch.cat([self.skeleton(z), self.latent(z)], 1)
        return (vec @ self.place).reshape(-1, NUM_JOINTS, NUM_JOINTS)


class ModulatedGraphConv(nn.Module):
    """Graph convolution with separate self / neighbour weights and a learned per-node
    modulation of the transformed features (Zou & Tang, ICCV 2021; the authors' choice):
    out_i = a_ii (m_i * W0 x_i) + sum_{j != i} a_ij (m_j * W1 x_j) + b."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.w = nn.Linear(c_in, 2 * c_out, bias=False)  # [W0 | W1] in one matmul
        self.m = nn.Parameter(torch.ones(NUM_JOINTS, c_out))
        self.bias = nn.Parameter(torch.zeros(c_out))
        eye = torch.eye(NUM_JOINTS)
        self.register_buffer("eye", eye, persistent=False)
        self.register_buffer("off", 1.0 - eye, persistent=False)
        self.c_out = c_out

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        h = self.w(x) * self.m.repeat(1, 2)
        h_self, h_nb = h[..., : self.c_out], h[..., self.c_out :]
        a_self = (a * self.eye).sum(-1, keepdim=True)  # (B or 1, 22, 1) diagonal
        return a_self * h_self + (a * self.off) @ h_nb + self.bias


class GraphLayer(nn.Module):
    """Modulated graph conv -> BatchNorm -> ReLU -> Dropout, with its own expressive edges.

    BatchNorm over channels (statistics over batch and nodes) as the authors do: at inference
    it is a constant per-channel affine, foldable into the preceding weights at export, unlike
    LayerNorm which needs statistics of every sample at run time.
    """

    def __init__(self, cfg: BPGConfig, c_in: int, c_out: int) -> None:
        super().__init__()
        self.edges = None if cfg.vanilla_gcn else EdgePredictor(cfg, c_in)
        self.conv = ModulatedGraphConv(c_in, c_out)
        self.norm = nn.BatchNorm1d(c_out)
        self.act = nn.Sequential(nn.ReLU(), nn.Dropout(cfg.dropout))
        self.c_out = c_out

    def forward(self, x: torch.Tensor, a_ss: torch.Tensor) -> torch.Tensor:
        a = a_ss if self.edges is None else a_ss + self.edges(x)
        y = self.conv(x, a)
        y = self.norm(y.reshape(-1, self.c_out)).reshape(-1, NUM_JOINTS, self.c_out)
        return self.act(y)


class ResGraphBlock(nn.Module):
    """Two graph layers with a residual connection."""

    def __init__(self, cfg: BPGConfig) -> None:
        super().__init__()
        d = cfg.node_dim
        self.g1, self.g2 = GraphLayer(cfg, d, d), GraphLayer(cfg, d, d)

    def forward(self, x: torch.Tensor, a_ss: torch.Tensor) -> torch.Tensor:
        return x + self.g2(self.g1(x, a_ss), a_ss)


class NonLocalBlock(nn.Module):
    """Embedded-Gaussian non-local block over the 22 nodes (Wang et al., CVPR 2018), as the
    BPG authors place one after the residual graph block: every node attends to every other
    node with weights from its own features. The output map starts at zero (the block starts
    as the identity)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        inner = max(1, dim // 2)
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.out = nn.Linear(inner, dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.inner = inner

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 22, D) -> same
        q, k, v = self.qkv(x).split(self.inner, -1)
        attn = torch.softmax(q @ k.transpose(1, 2), -1)
        return x + self.out(attn @ v)


class JointLinear(nn.Module):
    """A separate linear map D -> k with its own bias for each of the 22 joints."""

    def __init__(self, dim: int, k: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(NUM_JOINTS, dim, k) * 0.01)
        self.bias = nn.Parameter(torch.zeros(NUM_JOINTS, k))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, 22, D) -> (B, 22, k)
        return (x.unsqueeze(2) @ self.weight).squeeze(2) + self.bias


class OutputHead(nn.Module):
    """Last graph layer: 6D rotation per node, and, from the same features and the same
    expressive edges, the auxiliary root-relative joint positions (``aux_head``).

    ``joint_head``: one more graph layer D -> D (with its own edges), then a per-joint linear
    map with per-joint bias, instead of one shared graph convolution D -> 9."""

    def __init__(self, cfg: BPGConfig) -> None:
        super().__init__()
        d = cfg.node_dim
        k = 6 + 3 if cfg.aux_head else 6
        self.aux = cfg.aux_head
        if cfg.joint_head:
            self.edges = None
            self.layer = GraphLayer(cfg, d, d)
            self.out = JointLinear(d, k)
        else:
            self.layer = None
            self.edges = None if cfg.vanilla_gcn else EdgePredictor(cfg, d)
            self.out = ModulatedGraphConv(d, k)  # [rot6d | position], one layer
            nn.init.normal_(self.out.w.weight, std=0.01)  # start near identity / a point
        self.register_buffer("identity", torch.tensor(_IDENTITY_6D), persistent=False)

    def forward(self, x: torch.Tensor, a_ss: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.layer is not None:
            y = self.out(self.layer(x, a_ss))
        else:
            a = a_ss if self.edges is None else a_ss + self.edges(x)
            y = self.out(x, a)
        out = {"rot6d": y[..., :6] + self.identity}
        if self.aux:
            pos = y[..., 6:]
            out["aux_pos"] = pos - pos[:, :1]
        return out


# --------------------------------------------------------------------------------------------
# The network


class BPG(nn.Module):
    """Sensor window (B, W, 54) -> {"rot6d": (B, 22, 6), "aux_pos": (B, 22, 3)}."""

    def __init__(self, cfg: BPGConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or BPGConfig()
        self.config = cfg
        n_t, n_l = len(TRUNK_JOINTS), len(LIMB_JOINTS)
        self.integrate = (PlainIntegration(cfg) if cfg.no_feature_integration
                          else FeatureIntegration(cfg))
        if cfg.no_spatial:  # one pyramid cut into 22 nodes (twice the output steps)
            self.pyramid = TemporalPyramid(cfg, NUM_JOINTS, 2 * cfg.node_steps, paths=1)
            self.guide = None
        else:  # path 0: trunk pyramid, path 1: limb pyramid
            if n_t != n_l:
                raise ValueError("trunk and limb pyramids share one shape")
            self.pyramid = TemporalPyramid(cfg, n_t, cfg.node_steps, paths=2)
            self.guide = TrunkGuidance(cfg)
        # node k of cat([trunk, limb]) is joint (TRUNK + LIMB)[k]; gather back to joint order
        order = list(TRUNK_JOINTS) + list(LIMB_JOINTS)
        self.register_buffer("to_joint_order",
                             torch.tensor([order.index(j) for j in range(NUM_JOINTS)]),
                             persistent=False)
        self.register_buffer("a_ss", _static_adjacency()[None], persistent=False)
        self.skip = nn.Linear(FEATURE_DIM, NUM_JOINTS * cfg.node_dim) if cfg.frame_skip \
            else None
        self.blocks = nn.ModuleList(ResGraphBlock(cfg) for _ in range(cfg.res_blocks))
        self.non_local = NonLocalBlock(cfg.node_dim) if cfg.non_local else None
        self.head = OutputHead(cfg)
        self.input_frame = input_frame_of(cfg)                 # heading frame, standardisation

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        yaw = None
        if self.input_frame is not None:
            x, yaw = self.input_frame.prepare(x)
        f = self.integrate(x)                                   # (B, C, W)
        nodes = self.pyramid(f)                                 # (B, 22, D)
        if self.guide is not None:                              # trunk nodes, then limb nodes
            n_t = len(TRUNK_JOINTS)
            f_t, f_l = nodes[:, :n_t], self.guide(nodes[:, :n_t], nodes[:, n_t:])
            nodes = torch.cat([f_t, f_l], 1)[:, self.to_joint_order]
        if self.skip is not None:                               # the current frame, per node
            nodes = nodes + self.skip(x[:, -1]).reshape(-1, NUM_JOINTS, self.config.node_dim)
        for block in self.blocks:
            nodes = block(nodes, self.a_ss)
        if self.non_local is not None:
            nodes = self.non_local(nodes)
        out = self.head(nodes, self.a_ss)
        return out if self.input_frame is None else self.input_frame.finish(out, yaw)
