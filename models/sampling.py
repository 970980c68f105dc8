"""Which training frames a batch draws: uniform epochs, or epochs balanced over motion groups.

Dataset-2 holds up to ~90 takes of one content in one style ("raise-up-right-hand, active");
dataset-1 holds 15 styles of 20 contents with about one take each. Drawn uniformly over frames,
dataset-1 is a small share of the samples (docs/training.md has the figures) and every
dataset-2 group of near-repeats weighs by its number of takes. The balanced sampler weighs
**groups** instead of frames:

- a group is one (dataset, content, style) of a Bandai name ``dataset-N_content_style_take``
  (:func:`bpg.models.splits.parse_name`); a sequence whose name has another form is its own
  group; its domain is :func:`bpg.models.splits.domain_of` (``dataset-1``, ``dataset-2``, ...);
- group ``g`` with ``F_g`` training frames gets the mass ``F_g ** group_power``; within a group
  every frame is equally likely. ``group_power = 1`` is the uniform frame distribution,
  ``0`` gives every group the same mass however many takes it has;
- ``domain_shares`` (e.g. ``{"dataset-1": 0.3}``) then fixes the total mass of the listed
  domains; the domains not listed share the rest in proportion to their group masses. Without
  it each domain's share is what the group masses give.

Each epoch is ``len(dataset)`` draws with replacement from these probabilities, by a generator
seeded with (seed, epoch): like the uniform sampler it is a pure function of (seed, epoch) and
the data, its state is (epoch, position), and it does not depend on the model, so every model
of a comparison trained with the same flags sees the same frames in the same order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from bpg.models.dataset import ResumableSampler
from bpg.models.splits import domain_of, parse_name, sequence_name

SAMPLERS = ("uniform", "balanced")
DEFAULT_GROUP_POWER = 0.5


def parse_shares(spec: str | dict | None) -> dict[str, float]:
    """``"dataset-1=0.3,dataset-2=0.7"`` (or a dict) -> {domain: share}; checks the values."""
    if not spec:
        return {}
    if isinstance(spec, dict):
        items = list(spec.items())
    else:
        items = []
        for part in str(spec).split(","):
            if not part.strip():
                continue
            key, sep, val = part.partition("=")
            if not sep or not key.strip():
                raise ValueError(f"--domain-shares: expected DOMAIN=SHARE, got {part!r}")
            try:
                items.append((key.strip(), float(val)))
            except ValueError:
                raise ValueError(f"--domain-shares: {val!r} is not a number") from None
    shares = {str(k): float(v) for k, v in items}
    for k, v in shares.items():
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"--domain-shares: share of {k} is {v}, expected 0..1")
    if sum(shares.values()) > 1.0 + 1e-9:
        raise ValueError(f"--domain-shares: shares sum to {sum(shares.values()):g} > 1")
    return shares


def group_of(name: str) -> tuple[str, str]:
    """(domain, group key) of a sequence name."""
    ds, content, style = parse_name(name)
    dom = domain_of(name)
    return dom, (f"{ds}/{content}/{style}" if ds else f"{dom}/{sequence_name(name)}")


def frame_probabilities(names: Sequence[str], lengths: Sequence[int],
                        group_power: float = DEFAULT_GROUP_POWER,
                        domain_shares: dict[str, float] | None = None) -> np.ndarray:
    """Probability of every frame (concatenated in ``names`` order), summing to 1."""
    lengths = np.asarray(lengths, dtype=np.int64)
    if len(names) != len(lengths) or not len(names):
        raise ValueError("need one length per sequence and at least one sequence")
    if not np.isfinite(group_power) or group_power < 0:
        raise ValueError(f"--group-power must be >= 0, got {group_power}")
    doms, groups = zip(*(group_of(n) for n in names), strict=True)
    g_frames: dict[str, int] = {}
    for g, n in zip(groups, lengths, strict=True):
        g_frames[g] = g_frames.get(g, 0) + int(n)
    g_mass = {g: float(f) ** group_power for g, f in g_frames.items()}
    g_dom = dict(zip(groups, doms, strict=True))
    d_mass: dict[str, float] = {}
    for g, m in g_mass.items():
        d_mass[g_dom[g]] = d_mass.get(g_dom[g], 0.0) + m
    shares = dict(domain_shares or {})
    unknown = sorted(set(shares) - set(d_mass))
    if unknown:
        raise ValueError(f"--domain-shares names {unknown}, not in the training data "
                         f"(domains: {sorted(d_mass)})")
    free = [d for d in d_mass if d not in shares]
    rest = 1.0 - sum(shares.values())
    if not free and abs(rest) > 1e-6:
        raise ValueError(f"--domain-shares covers every domain but sums to {1 - rest:g}, not 1")
    free_mass = sum(d_mass[d] for d in free)
    d_share = {d: shares[d] if d in shares else rest * d_mass[d] / free_mass for d in d_mass}
    per_seq = np.array([d_share[d] * g_mass[g] / d_mass[d] / g_frames[g]
                        for d, g in zip(doms, groups, strict=True)])
    p = np.repeat(per_seq, lengths)
    return p / p.sum()


def describe(names: Sequence[str], lengths: Sequence[int], p: np.ndarray) -> dict:
    """Per domain: sequences, groups, frames, natural frame share and sampled share."""
    lengths = np.asarray(lengths, dtype=np.int64)
    seq_p = np.add.reduceat(p, np.concatenate([[0], np.cumsum(lengths)[:-1]]))
    out: dict[str, dict] = {}
    for n, f, q in zip(names, lengths, seq_p, strict=True):
        d, g = group_of(n)
        e = out.setdefault(d, {"sequences": 0, "groups": set(), "frames": 0, "share": 0.0})
        e["sequences"] += 1
        e["groups"].add(g)
        e["frames"] += int(f)
        e["share"] += float(q)
    total = int(lengths.sum())
    return {d: {"sequences": e["sequences"], "groups": len(e["groups"]), "frames": e["frames"],
                "frame_share": e["frames"] / total, "sampled_share": e["share"]}
            for d, e in sorted(out.items())}


class BalancedSampler(ResumableSampler):
    """Epochs of ``num_samples`` draws with replacement from fixed frame probabilities.

    Same interface and state as :class:`ResumableSampler` (sharded by rank the same way);
    the draws are a pure function of (seed, epoch) and the probabilities.
    """

    kind = "balanced"

    def __init__(self, probabilities: np.ndarray, seed: int = 0, rank: int = 0,
                 world: int = 1) -> None:
        p = np.asarray(probabilities, dtype=np.float64)
        if p.ndim != 1 or not np.all(np.isfinite(p)) or (p < 0).any() or p.sum() <= 0:
            raise ValueError("sampling probabilities must be finite, >= 0 and not all 0")
        super().__init__(len(p), seed=seed, rank=rank, world=world)
        self.p = p / p.sum()

    def shard(self, epoch: int) -> np.ndarray:
        if self._cache is None or self._cache[0] != epoch:
            rng = np.random.default_rng([self.seed, int(epoch), 0xBA1])
            draw = rng.choice(self.num_samples, size=self.num_samples, replace=True, p=self.p)
            self._cache = (epoch, draw[: self.shard_size * self.world][self.rank :: self.world])
        return self._cache[1]

    def state_dict(self) -> dict:
        return {**super().state_dict(), "kind": self.kind}

    def load_state_dict(self, state: dict) -> None:
        if state.get("kind", "uniform") != self.kind:
            raise ValueError(f"sampler state is {state.get('kind', 'uniform')!r}, this run "
                             f"{self.kind!r}: resume with the same --sampler")
        super().load_state_dict(state)


def make_sampler(kind: str, names: Sequence[str], lengths: Sequence[int], seed: int = 0,
                 rank: int = 0, world: int = 1, group_power: float = DEFAULT_GROUP_POWER,
                 domain_shares: dict[str, float] | None = None
                 ) -> tuple[ResumableSampler, dict]:
    """The sampler of ``--sampler KIND`` and its per-domain description (for the logs)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    if kind == "uniform":
        if domain_shares:
            raise ValueError("--domain-shares needs --sampler balanced")
        n = int(lengths.sum())
        return (ResumableSampler(n, seed=seed, rank=rank, world=world),
                describe(names, lengths, np.full(n, 1.0 / n)))
    if kind != "balanced":
        raise ValueError(f"unknown sampler {kind!r} (choose from {SAMPLERS})")
    p = frame_probabilities(names, lengths, group_power, domain_shares)
    return BalancedSampler(p, seed=seed, rank=rank, world=world), describe(names, lengths, p)


def main(argv: list[str] | None = None) -> int:
    """Print the per-domain sample shares a sampler setting gives on a split (no training)."""
    import argparse
    import json

    from bpg.models.dataset import find_motion_files, load_split_stems

    ap = argparse.ArgumentParser(prog="python -m bpg.models.sampling", description=main.__doc__)
    ap.add_argument("--data", default="cache")
    ap.add_argument("--split", default="train_v2")
    ap.add_argument("--sampler", choices=SAMPLERS, default="balanced")
    ap.add_argument("--group-power", type=float, default=DEFAULT_GROUP_POWER)
    ap.add_argument("--domain-shares", default=None)
    args = ap.parse_args(argv)
    files = find_motion_files(args.data, load_split_stems(args.split))
    names = [f"{f.parent.name}/{f.stem}" for f in files]
    lengths = []
    for f in files:
        with np.load(f) as z:
            lengths.append(int(z["local_quat"].shape[0]))
    _, info = make_sampler(args.sampler, names, lengths, group_power=args.group_power,
                           domain_shares=parse_shares(args.domain_shares))
    print(json.dumps(info, indent=2))
    return 0


__all__ = ["BalancedSampler", "SAMPLERS", "describe", "frame_probabilities", "group_of",
           "make_sampler", "parse_shares"]


if __name__ == "__main__":
    raise SystemExit(main())
