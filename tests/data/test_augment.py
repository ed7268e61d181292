"""New-identity augmentation (facefactor.data.augment): the bank, the transfer, the draws, the
collate, the recipe switch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facefactor.data import Store
from facefactor.data.augment import IdentityAugment, chain_collate


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("augment") / "proc"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=4, resolution=24), path)
    return Store.open(path)


def _batch(store, rows):
    from torch.utils.data import default_collate

    ds = store.torch_dataset(rows)
    return [ds[k] for k in range(len(rows))], default_collate([ds[k] for k in range(len(rows))])


def _table(store):
    table = store.neutral_table()
    return {int(store.identity_ids[i]): np.asarray(store.vertices[i], dtype=np.float64) for i in table.neutral_index}


@pytest.mark.parametrize("kind", ["linear", "interpolate"])
def test_bank_is_made_of_the_training_neutrals(store, kind):
    aug = IdentityAugment.from_store(store, np.arange(len(store)), kind=kind, bank=16, seed=2)
    x = aug.neutrals.reshape(len(aug.neutrals), -1)
    bank = aug.bank.reshape(16, -1)
    if kind == "linear":
        # samples of the linear identity model: in the affine span of the training neutrals
        mean = x.mean(0)
        _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
        basis = vt[s > 1e-9 * s[0]]
        off = bank - mean
        assert np.abs(off - (off @ basis.T) @ basis).max() < 1e-8 * np.abs(off).max()
        # new faces, not copies: each at least 1% of the identity spread away from every neutral
        spread = np.abs(x - mean).max()
        gaps = np.abs(bank[:, None] - x[None]).max(-1)
        assert gaps.min() > 0.01 * spread
    else:
        a, b = aug.bank_source.T
        assert np.all(a != b) and np.all((aug.bank_t >= 0) & (aug.bank_t <= 1))
        np.testing.assert_allclose(bank, x[a] + aug.bank_t[:, None] * (x[b] - x[a]), rtol=0, atol=1e-12)
    again = IdentityAugment.from_store(store, np.arange(len(store)), kind=kind, bank=16, seed=2)
    np.testing.assert_array_equal(again.bank, aug.bank)
    other = IdentityAugment.from_store(store, np.arange(len(store)), kind=kind, bank=16, seed=3)
    assert not np.array_equal(other.bank, aug.bank)


@pytest.mark.parametrize("transfer", ["deformation", "offset"])
def test_a_neutral_becomes_the_new_neutral_and_an_expression_moves_it(store, transfer):
    aug = IdentityAugment.from_store(store, np.arange(len(store)), bank=4, prob=1.0, transfer=transfer, seed=0)
    neutral = _table(store)
    nid = int(np.flatnonzero(np.asarray(store.samples.is_neutral))[0])
    ident = int(store.identity_ids[nid])
    out = aug.carry(np.asarray(store.vertices[nid]), ident, 1)
    np.testing.assert_allclose(out, aug.bank[1], rtol=0, atol=1e-6)
    # an expression of that identity: the new face moves from the new neutral by about as much
    exp = int(np.flatnonzero((store.identity_ids == ident) & ~np.asarray(store.samples.is_neutral))[0])
    face = np.asarray(store.vertices[exp], dtype=np.float64)
    moved = aug.carry(face, ident, 1)
    src_disp = np.linalg.norm(face - neutral[ident], axis=1)
    new_disp = np.linalg.norm(moved - aug.bank[1], axis=1)
    if transfer == "offset":
        np.testing.assert_allclose(moved - aug.bank[1], face - neutral[ident], rtol=0, atol=1e-9)
    assert src_disp.mean() > 0.1
    assert 0.5 < new_disp.mean() / src_disp.mean() < 2.0
    with pytest.raises(ValueError, match="identity 999 is not among the training identities"):
        aug.carry(face, 999, 0)


def test_collate_draws_reproducibly_and_marks_the_new_identities(store):
    rows = np.arange(min(12, len(store)))
    items, plain = _batch(store, rows)
    none = IdentityAugment.from_store(store, np.arange(len(store)), prob=0.0, transfer="offset")
    kept = none.collate(items)
    assert torch.equal(kept["vertices"], plain["vertices"]) and (kept["new_identity"] == -1).all()
    aug = IdentityAugment.from_store(store, np.arange(len(store)), prob=0.5, bank=8, transfer="offset", seed=5)
    batch = aug.collate(items)
    hit = batch["new_identity"].numpy() >= 0
    assert 0 < hit.sum() < len(rows)  # 12 draws at 0.5: neither none nor all (this seed)
    assert torch.equal(batch["vertices"][~hit], plain["vertices"][~hit])
    assert not torch.allclose(batch["vertices"][hit], plain["vertices"][hit])
    assert batch["vertices"].dtype == plain["vertices"].dtype
    # from scratch with the same seed: the same draws (per sample index and call count)
    again = IdentityAugment.from_store(store, np.arange(len(store)), prob=0.5, bank=8, transfer="offset", seed=5)
    assert torch.equal(again.collate(items)["vertices"], batch["vertices"])
    # chained after a part swap, the composites are left alone
    from facefactor.data import PartSwapAugment

    swap = PartSwapAugment.from_store(store, np.arange(len(store)), prob=0.5, seed=1)
    both = chain_collate(swap, IdentityAugment.from_store(store, np.arange(len(store)), prob=1.0, bank=8,
                                                          transfer="offset"))(items)
    donor, new = both["part_donor"].numpy(), both["new_identity"].numpy()
    assert (donor >= 0).any() and np.all((donor >= 0) != (new >= 0))
    assert chain_collate(None, None) is None


def test_bad_arguments_are_refused(store):
    faces, x = store.faces, np.zeros((3, store.num_vertices, 3))
    with pytest.raises(ValueError, match="kind expected one of"):
        IdentityAugment(faces, x, [0, 1, 2], kind="pca")
    with pytest.raises(ValueError, match="prob expected a probability"):
        IdentityAugment(faces, x, [0, 1, 2], prob=1.5)
    with pytest.raises(ValueError, match="expected 3 distinct identity ids"):
        IdentityAugment(faces, x, [0, 0, 2])
    with pytest.raises(ValueError, match="training neutrals are not finite"):
        IdentityAugment(faces, np.full_like(x, np.nan), [0, 1, 2])
    with pytest.raises(ValueError, match=r"expected \(I >= 2, V, 3\)"):
        IdentityAugment(faces, x[:1], [0])


def test_recipe_switch_validates_and_is_refused_where_not_wired():
    from facefactor.models.coma import ComaConfig
    from facefactor.models.dr_vae import DRVAEConfig

    ComaConfig(new_ids=0.3, new_ids_kind="interpolate").validate()
    with pytest.raises(ValueError, match="config new_ids: expected a probability"):
        ComaConfig(new_ids=2.0).validate()
    with pytest.raises(ValueError, match="config new_ids_kind: expected one of"):
        ComaConfig(new_ids_kind="pca").validate()
    with pytest.raises(ValueError, match="config new_ids: DRVAEConfig's training has no new-identity"):
        DRVAEConfig(new_ids=0.5).validate()
