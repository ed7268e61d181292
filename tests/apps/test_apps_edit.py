"""Editing along principal directions of a code: statistics against numpy, the move in code space."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.apps import (
    CodeStatistics,
    code_statistics,
    edit_face,
    parse_direction,
    run_code_statistics,
    source_code_statistics,
    statistics_indices,
)
from facefactor.data import Store
from facefactor.models import CapabilityError


def _naive_pca(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvectors of the sample covariance, by decreasing eigenvalue."""
    c = codes - codes.mean(axis=0)
    cov = c.T @ c / (len(c) - 1)
    evals, evecs = np.linalg.eigh(cov)
    return np.sqrt(evals[::-1]), evecs[:, ::-1].T


def test_statistics_match_a_naive_covariance_pca(toy, kit) -> None:
    rng = np.random.default_rng(0)
    ids = rng.normal(size=(40, kit.L_ID)) @ np.diag([9.0, 4.0, 1.0]) @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
    from facefactor.models import Codes

    verts = toy.decode(Codes(identity=torch.from_numpy(ids), expression=torch.from_numpy(rng.normal(size=(40, 2)))))
    stats = code_statistics(toy, verts, "identity", source="test")
    std, dirs = _naive_pca(ids)
    np.testing.assert_allclose(stats.std, std, rtol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(stats.directions * dirs, axis=1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(stats.mean, ids.mean(axis=0), atol=1e-9)
    assert stats.n == 40 and stats.source == "test"
    assert (stats.directions[np.arange(3), np.abs(stats.directions).argmax(axis=1)] > 0).all()
    cov = (ids - ids.mean(0)).T @ (ids - ids.mean(0)) / 39
    moments = CodeStatistics.from_moments(ids.mean(0), cov, "identity")
    np.testing.assert_allclose(moments.std, stats.std, rtol=1e-9)
    np.testing.assert_allclose(moments.directions, stats.directions, atol=1e-9)


@pytest.mark.parametrize("factor,k,amount", [("identity", 1, 2.0), ("identity", 3, -1.5), ("expression", 2, 0.7)])
def test_edit_moves_the_code_by_amount_std_along_the_direction(toy, toy_store: Path, kit, factor, k, amount) -> None:
    stats = source_code_statistics(toy, toy_store, factor)
    face = torch.from_numpy(np.asarray(Store.open(toy_store).vertices[5], dtype=np.float64))
    out = edit_face(toy, face, factor, k, amount, stats)
    before, after = toy.encode(face[None]), toy.encode(out)
    d, s = stats.direction(k)
    moved = getattr(after, factor) - getattr(before, factor)
    torch.testing.assert_close(moved[0], torch.from_numpy(amount * s * d), rtol=0, atol=1e-9)
    other = "expression" if factor == "identity" else "identity"
    torch.testing.assert_close(getattr(after, other), getattr(before, other), rtol=0, atol=1e-9)


def test_which_store_samples_give_the_statistics(toy, toy_store: Path, kit) -> None:
    store = Store.open(toy_store)
    ident, neu = store.samples.identity, store.samples.is_neutral
    idx, what = statistics_indices(ident, neu, "identity")
    assert list(idx) == [0, 3, 6, 9] and what == "4 neutral samples (one per identity)"
    idx, what = statistics_indices(ident, neu, "expression", indices=np.arange(3, 12))
    assert list(idx) == [4, 5, 7, 8, 10, 11] and what == "6 expressive samples"
    assert len(statistics_indices(ident, neu, "latent")[0]) == 12
    assert statistics_indices(ident, np.zeros(12, bool), "identity")[1] == "all 12 samples (no neutral sample)"
    stats = source_code_statistics(toy, toy_store, "identity")
    ids, _ = kit.toy_codes()
    std, _ = _naive_pca(ids)
    np.testing.assert_allclose(stats.std, std, rtol=1e-5)


def test_run_statistics_precedence(toy, toy_store: Path, toy_run: Path, tmp_path: Path, kit) -> None:
    with pytest.raises(FileNotFoundError, match="no training record"):
        run_code_statistics(toy, "identity", run_dir=toy_run)
    (toy_run / "config.json").write_text(json.dumps({"store": str(toy_store), "split": "default", "part": "train"}))
    stats = run_code_statistics(toy, "identity", run_dir=toy_run)
    assert stats.n == 3 and stats.source.endswith("3 neutral samples (one per identity)")  # train: id1..id3
    assert run_code_statistics(toy, "identity", run_dir=toy_run, source=toy_store).n == 4
    toy.code_moments = lambda factor: (np.zeros(3), np.diag([4.0, 9.0, 1.0])) if factor == "identity" else None
    stats = run_code_statistics(toy, "identity", run_dir=toy_run)
    np.testing.assert_allclose(stats.std, [3.0, 2.0, 1.0])
    np.testing.assert_allclose(np.abs(stats.directions), np.eye(3)[[1, 0, 2]])
    assert run_code_statistics(toy, "expression", run_dir=toy_run).n == 6
    (toy_run / "config.json").write_text(json.dumps({"store": str(tmp_path / "gone")}))
    with pytest.raises(FileNotFoundError, match="is not there any more"):
        run_code_statistics(toy, "expression", run_dir=toy_run)


def test_edit_errors(toy, toy_pca, toy_store: Path) -> None:
    assert parse_direction("pc1") == 1 and parse_direction("PC12") == 12
    for bad in ("pc0", "1", "pcx", "pc-1"):
        with pytest.raises(ValueError, match="expected pcK"):
            parse_direction(bad)
    stats = source_code_statistics(toy, toy_store, "identity")
    assert stats.num_directions == 3
    face = torch.from_numpy(np.asarray(Store.open(toy_store).vertices[1], dtype=np.float64))
    with pytest.raises(ValueError, match=r"pc4: the identity codes have 3 principal directions \(pc1..pc3\)"):
        edit_face(toy, face, "identity", 4, 1.0, stats)
    with pytest.raises(ValueError, match="statistics of 'identity' codes given for factor 'expression'"):
        edit_face(toy, face, "expression", 1, 1.0, stats)
    with pytest.raises(CapabilityError, match="model '_toy_pca' has no 'identity' code"):
        source_code_statistics(toy_pca, toy_store, "identity")
    with pytest.raises(ValueError, match="at least 2 codes"):
        CodeStatistics.from_codes(np.zeros((1, 3)), "identity")
    latent = source_code_statistics(toy_pca, toy_store, "latent")
    out = edit_face(toy_pca, face, "latent", 1, 1.0, latent)
    moved = (toy_pca.encode(out).latent - toy_pca.encode(face[None]).latent)[0].numpy()
    np.testing.assert_allclose(moved, latent.std[0] * latent.directions[0], atol=1e-9)
