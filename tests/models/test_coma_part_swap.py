"""CoMA with part-swap augmentation (``part_swap``): it trains, reproducibly, and needs part labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from facefactor.config import resolve_config
from facefactor.data import Store, StoreWriter
from facefactor.models.coma import Coma, ComaConfig

TINY = Path(__file__).resolve().parents[2] / "configs" / "coma-tiny.yaml"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("coma_swap") / "proc"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=3, resolution=24), path)
    return Store.open(path)


def _config(**kw):
    return resolve_config(ComaConfig, TINY, [f"{k}={v}" for k, v in kw.items()])


def test_coma_trains_with_part_swap_reproducibly(store, tmp_path):
    torch.set_num_threads(1)
    # 3 identities x 4 expressions: every face has donors of its expression and another identity
    idx = np.flatnonzero(np.asarray(store.expression_ids) < 4)
    assert idx.size == 12
    cfg = _config(epochs=1, part_swap=1.0)
    runs = []
    for name in ("a", "b"):
        run = tmp_path / name
        run.mkdir()
        runs.append(Coma.train_model(store, idx, cfg, run))
    for p, q in zip(runs[0].parameters(), runs[1].parameters()):
        assert torch.equal(p, q)
    plain = tmp_path / "plain"
    plain.mkdir()
    base = Coma.train_model(store, idx, _config(epochs=1), plain)
    assert any(not torch.equal(p, q) for p, q in zip(base.parameters(), runs[0].parameters()))


def test_part_swap_needs_labels_and_a_probability(store, tmp_path):
    with pytest.raises(ValueError, match="part_swap"):
        _config(part_swap=1.5).validate()
    bare = tmp_path / "bare"
    with StoreWriter(bare, name="bare", faces=store.faces, num_vertices=store.num_vertices) as w:
        w.add(np.asarray(store.vertices[:4]), identity=["a", "b", "c", "d"], expression="n",
              is_neutral=True)
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(ValueError, match="regions.npy"):
        Coma.train_model(Store.open(bare), np.arange(4), _config(epochs=1, part_swap=0.5), run)
