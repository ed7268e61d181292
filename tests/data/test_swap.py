"""Part swapping (Gu 2024, section 4.1.4): exactness, the seam, the augmentation, the CLI."""

from __future__ import annotations

import numpy as np
import pytest

from facefactor.cli.main import main
from facefactor.data import PartSwapAugment, PartSwapper, Store, StoreWriter, seam_metrics
from facefactor.data.swap import part_ring, write_swap_store


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("swap") / "proc"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24), path)
    return Store.open(path)


def _neutrals(store):
    idx = np.flatnonzero(np.asarray(store.samples.is_neutral))
    return [np.asarray(store.vertices[i], dtype=np.float64) for i in idx]


@pytest.mark.parametrize("blend", ["laplacian", "affine"])
@pytest.mark.parametrize("fit", ["affine", "similarity"])
def test_swap_onto_itself_is_identity(store, blend, fit):
    a = _neutrals(store)[0]
    sw = PartSwapper(store.faces, store.regions, store.region_names, blend=blend, fit=fit)
    np.testing.assert_allclose(sw.swap(a, a), a, atol=1e-9, rtol=0)
    np.testing.assert_allclose(sw.swap(a, a, "mouth"), a, atol=1e-9, rtol=0)


@pytest.mark.parametrize("blend", ["laplacian", "affine"])
def test_affine_copy_is_reproduced_exactly(store, blend):
    a = _neutrals(store)[1]
    lin = np.array([[1.1, 0.05, -0.02], [0.03, 0.93, 0.1], [0.01, -0.04, 1.07]])
    b = a @ lin.T + np.array([3.0, -2.0, 5.0])
    sw = PartSwapper(store.faces, store.regions, store.region_names, blend=blend)
    np.testing.assert_allclose(sw.swap(a, b), b, atol=1e-9, rtol=0)


def test_similarity_copy_with_similarity_fit(store):
    a = _neutrals(store)[1]
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    b = 1.2 * a @ rot.T + 4.0
    sw = PartSwapper(store.faces, store.regions, store.region_names, fit="similarity")
    np.testing.assert_allclose(sw.swap(a, b), b, atol=1e-9, rtol=0)


def test_rest_is_b_and_part_follows_a(store):
    a, b = _neutrals(store)[:2]
    sw = PartSwapper(store.faces, store.regions, store.region_names)
    out = sw.swap(a, b, ["nose"])
    nose = sw.masks["nose"]
    np.testing.assert_array_equal(out[~nose], b[~nose])
    # the nose moved from b's towards a's shape (after the fit): closer to T(a) than b is
    lin, t = sw.transform("nose", a, b)
    ta = a @ lin.T + t
    assert np.abs(out[nose] - ta[nose]).mean() < np.abs(b[nose] - ta[nose]).mean()


def test_laplacian_blend_reduces_the_seam(store):
    a, b = _neutrals(store)[:2]
    template = store.mean_face(np.flatnonzero(np.asarray(store.samples.is_neutral)))
    lap = PartSwapper(store.faces, store.regions, store.region_names, blend="laplacian")
    aff = PartSwapper(store.faces, store.regions, store.region_names, blend="affine")
    x_lap, x_aff = lap.swap(a, b), aff.swap(a, b)
    for part, mask in lap.masks.items():
        m_lap = seam_metrics(x_lap, store.faces, mask, template)
        m_aff = seam_metrics(x_aff, store.faces, mask, template)
        assert m_lap.dihedral_deg < m_aff.dihedral_deg, part
        assert m_lap.edge_distortion < m_aff.edge_distortion, part


def test_sequential_targets(store):
    a, b = _neutrals(store)[:2]
    t = store.mean_face()
    sw = PartSwapper(store.faces, store.regions, store.region_names)
    seq = sw.sequential_targets(a, b, t)
    assert seq.shape == (4, store.num_vertices, 3)
    np.testing.assert_allclose(seq[0], sw.swap(a, b))
    np.testing.assert_allclose(seq[1], sw.put("nose", t, seq[0]))
    np.testing.assert_allclose(seq[3], sw.put("mouth", t, seq[2]))
    rest = ~(sw.masks["nose"] | sw.masks["eyes"] | sw.masks["mouth"])
    for row in seq:
        np.testing.assert_array_equal(row[rest], b[rest])
    # swapping the template's parts onto a face that already has them changes nothing
    np.testing.assert_allclose(sw.sequential_targets(t, t, t)[3], t, atol=1e-9)


def test_part_ring_on_a_grid():
    n = 5
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)])
    mask = np.zeros(n * n, dtype=bool)
    block = [r * n + c for r in range(1, 4) for c in range(1, 4)]
    mask[block] = True
    # every block vertex but the centre has a neighbour outside the block
    np.testing.assert_array_equal(part_ring(faces, mask), sorted(set(block) - {2 * n + 2}))


def test_seam_metrics_known_answers():
    # two triangles folded by 90 degrees along the edge (0, 1); the part is vertex 2
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    f = np.array([[0, 1, 2], [1, 0, 3]])
    flat = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0]])
    mask = np.array([False, False, True, False])
    m = seam_metrics(v, f, mask, flat)
    assert m.dihedral_abs_deg == pytest.approx(90.0)
    assert m.dihedral_deg == pytest.approx(90.0)
    assert m.edge_distortion == pytest.approx(0.0)
    same = seam_metrics(v, f, mask, v)
    assert same.dihedral_deg == 0.0 and same.edge_distortion == 0.0
    stretched = v.copy()
    stretched[2] *= 2.0
    # crossing edges (0, 2): 1 -> 2, and (1, 2): sqrt 2 -> sqrt 5
    want = (1.0 + (np.sqrt(5 / 2) - 1.0)) / 2
    assert seam_metrics(stretched, f, mask, v).edge_distortion == pytest.approx(want)


def test_augment(store):
    pool = np.stack(_neutrals(store))
    x = np.asarray(store.vertices[:4], dtype=np.float32)
    none = PartSwapAugment(store.faces, store.regions, store.region_names, pool, prob=0.0)
    np.testing.assert_array_equal(none(x), x)
    aug = PartSwapAugment(store.faces, store.regions, store.region_names, pool, prob=1.0, seed=3)
    rng = np.random.default_rng(3)
    rng.random(4)
    donors = rng.integers(0, len(pool), size=4)
    out = aug(x)
    assert out.dtype == np.float32 and out.shape == x.shape
    for i in range(4):
        want = aug.swapper.swap(pool[donors[i]], x[i].astype(np.float64))
        np.testing.assert_allclose(out[i], want, atol=1e-4)
    torch = pytest.importorskip("torch")
    tx = torch.from_numpy(x.copy())
    again = PartSwapAugment(store.faces, store.regions, store.region_names, pool, prob=1.0, seed=3)
    ty = again(tx)
    assert isinstance(ty, torch.Tensor) and ty.dtype == torch.float32
    np.testing.assert_array_equal(ty.numpy(), out)


def test_augment_collate_matches_expressions_and_is_reproducible(store):
    idx = np.arange(len(store))
    items = [store.torch_dataset(idx)[k] for k in (0, 50, 100, 140)]
    aug = PartSwapAugment.from_store(store, idx, prob=1.0, seed=1)
    batch = aug.collate(items)
    assert batch["vertices"].shape == (4, store.num_vertices, 3)
    exp = np.asarray(store.expression_ids)
    for r in range(4):
        i = int(batch["index"][r])
        g = np.random.default_rng([1, i, 0])
        g.random()
        ident = np.asarray(store.identity_ids)
        same = np.flatnonzero((aug.pool_expressions == exp[i]) & (aug.pool_identities != ident[i]))
        assert same.size  # 3 identities, every expression: another identity's face is there
        d = same[g.integers(same.size)]
        want = aug.swapper.swap(aug.pool[d], np.asarray(store.vertices[i], dtype=np.float64))
        np.testing.assert_allclose(batch["vertices"][r].numpy(), want, atol=1e-4)
        # the labels stay the base face's; the donor is reported, for a method to relabel
        assert int(batch["part_donor"][r]) == d and int(batch["identity"][r]) == ident[i]
    fresh = PartSwapAugment.from_store(store, idx, prob=1.0, seed=1)
    np.testing.assert_array_equal(fresh.collate(items)["vertices"].numpy(),
                                  batch["vertices"].numpy())
    # the second draw of a sample is a new one
    second = aug.collate(items)["vertices"].numpy()
    assert not np.array_equal(second, batch["vertices"].numpy())
    neutral = PartSwapAugment.from_store(store, neutral_only=True, prob=0.5)
    assert neutral.pool.shape == (3, store.num_vertices, 3) and neutral.pool_expressions is None
    # draw alone gives the donors apply composites with; -1 for faces kept
    half = PartSwapAugment.from_store(store, idx, prob=0.5, seed=2)
    keys = np.arange(40)
    donors = half.draw(40, indices=keys, expressions=exp[keys], identities=np.asarray(store.identity_ids)[keys])
    again = PartSwapAugment.from_store(store, idx, prob=0.5, seed=2)
    x = np.asarray(store.vertices[:40], dtype=np.float64)
    out, applied = again.apply(x, indices=keys, expressions=exp[keys],
                               identities=np.asarray(store.identity_ids)[keys])
    np.testing.assert_array_equal(applied, donors)
    assert 0 < (donors >= 0).sum() < 40
    kept = donors < 0
    np.testing.assert_array_equal(out[kept], x[kept])
    r = int(np.flatnonzero(~kept)[0])
    np.testing.assert_allclose(out[r], half.composite(x[r], half.pool[donors[r]]), atol=1e-12)


def test_bad_input(store, tmp_path):
    with pytest.raises(ValueError, match="regions.npy"):
        PartSwapper(store.faces, None, None)
    sw = PartSwapper(store.faces, store.regions, store.region_names)
    a = _neutrals(store)[0]
    with pytest.raises(ValueError, match="unknown part 'ears'"):
        sw.swap(a, a, "nose,ears")
    with pytest.raises(ValueError, match=r"expected vertices of shape \(747, 3\)"):
        sw.swap(a[:-1], a)
    with pytest.raises(ValueError, match="blend"):
        PartSwapper(store.faces, store.regions, store.region_names, blend="poisson")
    with pytest.raises(ValueError, match="prob"):
        PartSwapAugment(store.faces, store.regions, store.region_names, a[None], prob=2)


def test_swap_store_and_cli(store, tmp_path, capsys):
    out = tmp_path / "swapped"
    assert main(["data", "swap", str(store.path), str(out), "--pairs", "2", "--sequential"]) == 0
    s = Store.open(out)
    assert len(s) == 8
    assert s.expressions() == ["swap", "seq_nose", "seq_eyes", "seq_mouth"]
    np.testing.assert_array_equal(s.regions, store.regions)
    pairs = s.meta["provenance"]["swap"]["pairs"]
    a, b = (np.asarray(store.vertices[i], dtype=np.float64) for i in pairs[0])
    sw = PartSwapper(store.faces, store.regions, store.region_names)
    np.testing.assert_allclose(s.vertices[0], sw.swap(a, b), atol=1e-4)
    one = tmp_path / "one.obj"
    assert main(["data", "swap", str(store.path), str(one), "--a", "0", "--b", "47", "--parts", "nose"]) == 0
    assert one.exists()
    capsys.readouterr()
    assert main(["data", "swap", str(store.path), str(tmp_path / "x"), "--parts", "ears"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("facefactor: error: unknown part 'ears'") and "\n" not in err
    assert not (tmp_path / "x").exists()


def test_cli_store_without_regions(store, tmp_path, capsys):
    bare = tmp_path / "bare"
    with StoreWriter(bare, name="bare", faces=store.faces, num_vertices=store.num_vertices) as w:
        w.add(np.asarray(store.vertices[:2]), identity=["a", "b"], expression="n", is_neutral=True)
    assert main(["data", "swap", str(bare), str(tmp_path / "y")]) == 1
    err = capsys.readouterr().err.strip()
    assert "regions.npy" in err and "\n" not in err
    with pytest.raises(ValueError, match="regions.npy"):
        write_swap_store(Store.open(bare), tmp_path / "z", [[0, 1]])


def test_augment_as_a_dataloader_collate(store):
    torch = pytest.importorskip("torch")
    idx = np.flatnonzero(np.asarray(store.expression_ids) < 2)  # 3 identities x 2 expressions
    aug = PartSwapAugment.from_store(store, idx, prob=1.0, seed=0)
    loader = torch.utils.data.DataLoader(store.torch_dataset(idx), batch_size=3, shuffle=False,
                                         collate_fn=aug.collate)
    batches = list(loader)
    assert [b["vertices"].shape[0] for b in batches] == [3, 3]
    for b in batches:
        plain = torch.from_numpy(np.asarray(store.vertices[b["index"].numpy()], dtype=np.float32))
        rest = ~(aug.swapper.masks["nose"] | aug.swapper.masks["eyes"] | aug.swapper.masks["mouth"])
        assert torch.equal(b["vertices"][:, rest], plain[:, rest])  # b's rest is kept
        assert not torch.equal(b["vertices"], plain)  # the parts came from other identities


def test_random_pairs_keep_to_the_training_identities(store, tmp_path):
    """`data swap`'s random pairs come from the default split's training identities unless told
    otherwise: composites made for training never carry a test identity's parts."""
    from facefactor.data.swap import random_pairs

    _, train = store.resolve(None, "train")
    train_ids = set(np.asarray(store.samples.identity)[train])
    all_ids = set(np.asarray(store.samples.identity))
    assert train_ids < all_ids  # the fixture has test identities
    pairs = random_pairs(store, 40, seed=1, indices=train)
    assert set(np.asarray(store.samples.identity)[pairs.ravel()]) <= train_ids
    assert set(np.asarray(store.samples.identity)[random_pairs(store, 40, seed=1).ravel()]) == all_ids
    out = tmp_path / "train-only"
    assert main(["data", "swap", str(store.path), str(out), "--pairs", "3"]) == 0
    used = Store.open(out).meta["provenance"]["swap"]["pairs"]
    assert set(np.asarray(store.samples.identity)[np.ravel(used)]) <= train_ids


def test_sequential_template_is_the_mean_neutral_of_the_given_samples(store, tmp_path):
    # the template of the sequential targets: the training part's mean neutral, no test identity
    neutral = np.flatnonzero(np.asarray(store.samples.is_neutral))
    train = np.flatnonzero(np.isin(store.identity_ids, store.identity_ids[neutral[:2]]))  # two identities
    out = write_swap_store(store, tmp_path / "seq", [[neutral[0], neutral[1]]], sequential=True,
                           template_indices=train)
    s = Store.open(out)
    sw = PartSwapper(store.faces, store.regions, store.region_names)
    a, b = (np.asarray(store.vertices[i], dtype=np.float64) for i in neutral[:2])
    ours = store.mean_face(neutral[:2])
    np.testing.assert_allclose(np.asarray(s.vertices[1:]), sw.sequential_targets(a, b, ours)[1:], atol=1e-4)
    every = sw.sequential_targets(a, b, store.mean_face(neutral))  # all identities' template: other targets
    assert np.abs(np.asarray(s.vertices[3]) - every[3]).max() > 1e-3
    with pytest.raises(ValueError, match="no neutral face among them"):
        write_swap_store(store, tmp_path / "none", [[neutral[0], neutral[1]]], sequential=True,
                         template_indices=np.flatnonzero(~np.asarray(store.samples.is_neutral))[:1])
