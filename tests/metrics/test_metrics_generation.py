"""DIV, DIV-ID, DIV-EXP and SP against known answers and slow loops."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from facefactor.metrics import (
    diversity,
    generation_metrics,
    paired_diversity,
    specificity,
    training_diversity,
)
from facefactor.models import CapabilityError, Codes
from facefactor.metrics.generation import SamplesOutOfRangeError, check_samples_in_range, samples_outside_box


def _avd(a, b):
    return sum(math.dist(a[i], b[i]) for i in range(len(a))) / len(a)


def test_paired_diversity_of_offsets(grid_mesh):
    v, _ = grid_mesh
    a = np.stack([v, v, v])
    b = a + np.array([[3.0, 4, 0], [0, 0, 1], [0, 2, 0]])[:, None]
    assert paired_diversity(a, b) == pytest.approx((5 + 1 + 2) / 3)
    assert paired_diversity(a, a) == 0.0


def test_diversity_of_a_pool():
    # three meshes at x offsets 0, 1, 2: distinct pairs have distances 1, 1, 2 -> mean 4/3
    v = np.zeros((4, 3))
    pool = np.stack([v + [k, 0, 0] for k in range(3)])
    assert diversity(pool[:2], 50) == pytest.approx(1.0)
    assert diversity(pool, 20000, seed=0) == pytest.approx(4 / 3, abs=0.02)


def _labelled_training():
    # identity k shifts every vertex by 10 k along x, expression j by j along y
    v = np.random.default_rng(0).standard_normal((6, 3))
    ids, exps, meshes = [], [], []
    for k in range(3):
        for j in range(2):
            ids.append(f"id{k}")
            exps.append(f"e{j}")
            meshes.append(v + [10.0 * k, 1.0 * j, 0])
    return np.stack(meshes), np.array(ids), np.array(exps)


def test_training_diversity_modes():
    x, ids, exps = _labelled_training()
    # same expression, different identity: |10 (k1 - k2)|, pairs of {0,1,2}: mean (10+10+20)/3
    assert training_diversity(x, ids, exps, mode="identity", n_pairs=20000, seed=1) == \
        pytest.approx(40 / 3, rel=0.02)
    # same identity, different expression: always exactly 1
    assert training_diversity(x, ids, exps, mode="expression", n_pairs=500, seed=1) == pytest.approx(1.0)
    # all distinct ordered pairs
    n = len(x)
    expect = np.mean([_avd(x[i], x[j]) for i in range(n) for j in range(n) if i != j])
    assert training_diversity(x, mode="all", n_pairs=40000, seed=2) == pytest.approx(expect, rel=0.02)


def test_training_diversity_draws_only_valid_pairs():
    # unbalanced: id0 shows e0, e1, e2; id1 shows only e0. The only pairs with a shared
    # expression and different identities are (id0/e0, id1/e0), 10 apart.
    v = np.zeros((3, 3))
    x = np.stack([v, v + [0, 1, 0], v + [0, 2, 0], v + [10, 0, 0]])
    ids = np.array(["id0", "id0", "id0", "id1"])
    exps = np.array(["e0", "e1", "e2", "e0"])
    assert training_diversity(x, ids, exps, mode="identity", n_pairs=300, seed=0) == 10.0
    # same identity, different expression: only within id0, distances 1, 1, 2 -> mean 4/3
    assert training_diversity(x, ids, exps, mode="expression", n_pairs=30000, seed=0) == \
        pytest.approx(4 / 3, rel=0.02)


def test_training_diversity_errors():
    x, ids, exps = _labelled_training()
    with pytest.raises(ValueError, match="needs identity and expression labels"):
        training_diversity(x, mode="identity")
    with pytest.raises(ValueError, match="share an identity and differ in expression"):
        training_diversity(x, ids, np.full(len(x), "same"), mode="expression")
    with pytest.raises(ValueError, match="mode: expected"):
        training_diversity(x, mode="pairs")


def _naive_specificity(samples, train):
    d = [min(_avd(s, t) for t in train) for s in samples]
    return sum(d) / len(d)


def test_specificity_against_loop(rng):
    train = rng.standard_normal((30, 8, 3))
    samples = rng.standard_normal((7, 8, 3))
    ref = _naive_specificity(samples, train)
    exact = specificity(samples, train, candidates=None)
    assert exact.exact and exact.value == pytest.approx(ref, rel=1e-12)
    assert specificity(samples, train, candidates=30).value == pytest.approx(ref, rel=1e-12)
    mean = specificity(samples, train, reduction="mean")
    assert mean.nearest is None
    assert mean.value == pytest.approx(np.mean([[_avd(s, t) for t in train] for s in samples]), rel=1e-12)


def test_specificity_of_training_members_is_zero(rng):
    train = rng.standard_normal((20, 5, 3))
    r = specificity(train[[3, 11, 11]], train, candidates=4)
    assert r.value == 0.0 and r.nearest.tolist() == [3, 11, 11]


def test_candidate_search_is_by_frobenius_norm():
    # A: one vertex off by 3 -> E_avd 0.75, Frobenius 3.0; B: all four off by 1.4 -> E_avd 1.4,
    # Frobenius 2.8. The exact search finds A; one Frobenius candidate finds B.
    s = np.zeros((1, 4, 3))
    a = np.zeros((4, 3))
    a[0, 0] = 3.0
    b = np.full((4, 3), 0.0)
    b[:, 1] = 1.4
    train = np.stack([a, b])
    assert specificity(s, train, candidates=None).value == pytest.approx(0.75)
    approx = specificity(s, train, candidates=1)
    assert not approx.exact and approx.value == pytest.approx(1.4)


def test_specificity_reads_memmaps_in_blocks(tmp_path, rng):
    train = rng.standard_normal((25, 6, 3)).astype(np.float32)
    np.save(tmp_path / "t.npy", train)
    mm = np.load(tmp_path / "t.npy", mmap_mode="r")
    s = rng.standard_normal((4, 6, 3))
    assert specificity(s, mm, candidates=5).value == pytest.approx(
        _naive_specificity(s, train.astype(np.float64)), rel=1e-9)


class _LinearToy:
    """Decodes identity code z_i (1,) as a shift along x, expression z_e (1,) as 0.5 z_e along y."""

    def __init__(self, verts):
        self.verts = torch.tensor(verts)

    def supports(self, capability):
        return capability in ("sample", "disentangle")

    def require(self, capability):
        if not self.supports(capability):
            raise CapabilityError(capability)

    def sample(self, n, generator=None):
        return Codes(identity=torch.randn(n, 1, generator=generator, dtype=torch.float64),
                     expression=torch.randn(n, 1, generator=generator, dtype=torch.float64))

    def decode(self, codes):
        shift = torch.cat([codes.identity, 0.5 * codes.expression, torch.zeros_like(codes.identity)], 1)
        return self.verts[None] + shift[:, None]


def test_generation_metrics_on_a_linear_toy(grid_mesh):
    v, _ = grid_mesh
    x, ids, exps = _labelled_training()
    train = np.concatenate([x, x[:, :1].repeat(24, axis=1)], axis=1)[:, :30]  # 30 vertices like grid
    model = _LinearToy(v)
    # the toy's samples are not faces near the training meshes: no range check here
    r = generation_metrics(model, train, ids, exps, n_pairs=4000, n_specificity=50, seed=3,
                           batch_size=1000, range_margin=None)
    # |z1 - z2| with z ~ N(0, 1): E = 2 / sqrt(pi)
    assert r.div_id == pytest.approx(2 / math.sqrt(math.pi), rel=0.05)
    assert r.div_exp == pytest.approx(1 / math.sqrt(math.pi), rel=0.05)
    assert r.div > r.div_id
    assert r.div_id_norm == pytest.approx(r.div_id / r.train_div_id)
    assert r.div_norm == pytest.approx(r.div / r.train_div)
    assert r.sp.value > 0 and r.sp.distances.shape == (50,)
    assert set(r.as_dict()) >= {"div", "div_id_norm", "sp", "sp_exact"}


def test_generation_metrics_needs_sampling(grid_mesh):
    class NoSample(_LinearToy):
        def supports(self, capability):
            return False

    with pytest.raises(CapabilityError):
        generation_metrics(NoSample(grid_mesh[0]), np.zeros((2, 30, 3)), n_pairs=2)


def test_bad_input(rng):
    x = rng.standard_normal((3, 4, 3))
    with pytest.raises(ValueError, match="at least 2 meshes"):
        diversity(x[:1])
    with pytest.raises(ValueError, match="vertex counts differ"):
        specificity(x, x[:, :3])
    with pytest.raises(ValueError, match="reduction"):
        specificity(x, x, reduction="median")
    with pytest.raises(ValueError, match="n_pairs"):
        diversity(x, 0)


def test_samples_outside_box_known_answer():
    lo, hi = np.zeros(3), np.full(3, 10.0)
    s = np.full((4, 2, 3), 5.0)
    s[1, 0] = [12.4, 5, 5]   # inside the box grown by 25% (2.5 mm)
    s[2, 1] = [5, -2.6, 5]   # just outside
    s[3] += 1000.0           # far away
    assert samples_outside_box(s, lo, hi, margin=0.25).tolist() == [False, False, True, True]
    assert samples_outside_box(s, lo, hi, margin=0.0).tolist() == [False, True, True, True]


def test_generation_metrics_refuses_far_off_samples(grid_mesh):
    v, _ = grid_mesh
    x, ids, exps = _labelled_training()
    train = np.concatenate([x, x[:, :1].repeat(24, axis=1)], axis=1)[:, :30]

    class Shifted(_LinearToy):
        def decode(self, codes):
            return super().decode(codes) + 1000.0  # a metre off, as a free translation can put it

    with pytest.raises(SamplesOutOfRangeError, match=r"50 of 50 samples leave the training data's bounding box"):
        generation_metrics(Shifted(v), train, ids, exps, n_pairs=10, n_specificity=50, progress=False)
    with pytest.raises(SamplesOutOfRangeError, match="DIV / SP not reported"):
        check_samples_in_range(np.full((5, 2, 3), 100.0), np.zeros(3), np.ones(3))
    check_samples_in_range(np.full((5, 2, 3), 0.5), np.zeros(3), np.ones(3))  # inside: no error
