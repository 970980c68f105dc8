"""The balanced sampler: group masses, domain shares, determinism, resume, sharding."""

from __future__ import annotations

import numpy as np
import pytest
from bpg.models import sampling as S
from bpg.models.dataset import ResumableSampler

# dataset-2: one group of 4 long takes, one of 1 take; dataset-1: three single-take groups
NAMES = ["dataset-2/dataset-2_walk_active_001", "dataset-2/dataset-2_walk_active_002",
         "dataset-2/dataset-2_walk_active_003", "dataset-2/dataset-2_walk_active_004",
         "dataset-2/dataset-2_run_old_001",
         "dataset-1/dataset-1_walk_happy_001", "dataset-1/dataset-1_bye_sad_001",
         "dataset-1/dataset-1_run_old_001"]
LENGTHS = [100, 100, 100, 100, 50, 30, 20, 50]


def _group_mass(p):
    starts = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])
    seq = np.add.reduceat(p, starts)
    return {"walk2": seq[:4].sum(), "run2": seq[4], "d1": seq[5:].tolist()}


def test_group_power_interpolates_between_uniform_frames_and_equal_groups():
    p1 = S.frame_probabilities(NAMES, LENGTHS, group_power=1.0)
    np.testing.assert_allclose(p1, 1.0 / sum(LENGTHS))  # power 1 = uniform over frames
    p0 = S.frame_probabilities(NAMES, LENGTHS, group_power=0.0)
    g = _group_mass(p0)
    np.testing.assert_allclose([g["walk2"], g["run2"], *g["d1"]], 1 / 5)  # 5 groups alike
    # within a group frames stay uniform
    np.testing.assert_allclose(p0[:400], p0[0])
    ph = S.frame_probabilities(NAMES, LENGTHS, group_power=0.5)
    g = _group_mass(ph)
    masses = np.sqrt([400, 50, 30, 20, 50])
    np.testing.assert_allclose([g["walk2"], g["run2"], *g["d1"]], masses / masses.sum())
    assert ph.sum() == pytest.approx(1.0)


def test_domain_shares_fix_the_listed_domains():
    p = S.frame_probabilities(NAMES, LENGTHS, 0.5, {"dataset-1": 0.4})
    info = S.describe(NAMES, LENGTHS, p)
    assert info["dataset-1"]["sampled_share"] == pytest.approx(0.4)
    assert info["dataset-2"]["sampled_share"] == pytest.approx(0.6)
    assert info["dataset-1"]["groups"] == 3 and info["dataset-2"]["groups"] == 2
    assert info["dataset-1"]["frame_share"] == pytest.approx(100 / 550)
    # inside dataset-1 the group masses keep their ratio
    g = _group_mass(p)
    np.testing.assert_allclose(np.array(g["d1"]) / 0.4, np.sqrt([30, 20, 50]) / np.sqrt(
        [30, 20, 50]).sum())
    for bad in ({"dataset-3": 0.2}, {"dataset-1": 0.5, "dataset-2": 0.4}):
        with pytest.raises(ValueError):
            S.frame_probabilities(NAMES, LENGTHS, 0.5, bad)
    assert S.parse_shares("dataset-1=0.3, dataset-2=0.7") == {"dataset-1": 0.3,
                                                               "dataset-2": 0.7}
    for bad in ("dataset-1", "dataset-1=x", "dataset-1=1.5", "a=0.6,b=0.6"):
        with pytest.raises(ValueError):
            S.parse_shares(bad)
    with pytest.raises(ValueError):
        S.frame_probabilities(NAMES, LENGTHS, -1.0)


def test_balanced_epochs_are_deterministic_resumable_sharded_and_follow_p():
    p = S.frame_probabilities(NAMES, LENGTHS, 0.0)
    a = S.BalancedSampler(p, seed=3)
    b = S.BalancedSampler(p, seed=3)
    got_a = [a.next_batch(55)[0] for _ in range(40)]  # 4 epochs of 550 draws
    got_b = [b.next_batch(55)[0] for _ in range(40)]
    np.testing.assert_array_equal(np.concatenate(got_a), np.concatenate(got_b))
    assert a.epoch == 4 and a.position == 0
    # a resumed sampler continues exactly
    c = S.BalancedSampler(p, seed=3)
    for _ in range(17):
        c.next_batch(55)
    state = c.state_dict()
    d = S.BalancedSampler(p, seed=3)
    d.load_state_dict(state)
    np.testing.assert_array_equal(d.next_batch(55)[0], got_a[17])
    with pytest.raises(ValueError, match="sampler"):
        S.BalancedSampler(p, seed=3).load_state_dict({**state, "kind": "uniform"})
    # other seed, other draws; the empirical group masses follow p
    assert not np.array_equal(S.BalancedSampler(p, seed=4).next_batch(55)[0], got_a[0])
    many = np.concatenate([S.BalancedSampler(p, seed=5).shard(e) for e in range(30)])
    emp = np.bincount(many, minlength=len(p)) / len(many)
    g = _group_mass(emp)
    np.testing.assert_allclose([g["walk2"], g["run2"], *g["d1"]], 0.2, atol=0.01)
    # two ranks read disjoint halves of the same epoch draw
    r0, r1 = (S.BalancedSampler(p, seed=3, rank=r, world=2) for r in (0, 1))
    full = S.BalancedSampler(p, seed=3).shard(0)
    np.testing.assert_array_equal(r0.shard(0), full[0::2])
    np.testing.assert_array_equal(r1.shard(0), full[1::2])


def test_make_sampler_uniform_is_the_old_sampler():
    s, info = S.make_sampler("uniform", NAMES, LENGTHS, seed=1)
    ref = ResumableSampler(sum(LENGTHS), seed=1)
    np.testing.assert_array_equal(s.next_batch(100)[0], ref.next_batch(100)[0])
    assert info["dataset-1"]["sampled_share"] == pytest.approx(100 / 550)
    with pytest.raises(ValueError):
        S.make_sampler("uniform", NAMES, LENGTHS, domain_shares={"dataset-1": 0.3})
    with pytest.raises(ValueError):
        S.make_sampler("weird", NAMES, LENGTHS)
