"""Every model that samples gives faces inside the training data's bounding box (grown by 25%).

Random faces a metre away (a free translation left to a regression, as DR-VAE's centroid maps
once were) pass every reconstruction test but ruin DIV / SP; this test trains each closed-form
method on a small procedural store and checks its samples, whole and one factor at a time.
The neural methods are checked beside their own tests (test_dr_vae.py, test_vae_gan.py,
test_sae_cgan.py), on the runs those already train.
"""

from __future__ import annotations

import pytest
import torch

from facefactor.apps.sample import sample_faces
from facefactor.data import Store
from facefactor.metrics.generation import samples_outside_box
from facefactor.models import load_model


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    from facefactor.data.synth import SynthConfig, synthesize

    path = tmp_path_factory.mktemp("range") / "store"
    synthesize(SynthConfig(preset="fw", source="procedural", ids=8, resolution=24), path, progress=lambda m: None)
    return path


@pytest.mark.parametrize("method,overrides", [("linear", ["latent_id=5", "latent_exp=8"]),
                                              ("bilinear", ["latent_id=5", "latent_exp=8"]),
                                              ("pca", ["latent=8"])])
def test_closed_form_samples_in_the_bounding_box(store_path, tmp_path, method, overrides) -> None:
    from facefactor.workflow import train_run

    torch.set_num_threads(1)
    run = train_run(method, store_path, tmp_path / method, overrides=overrides)
    model = load_model(run)
    lo, hi = Store.open(store_path).bounding_box()
    factors = [None, "identity", "expression"] if model.supports("disentangle") else [None]
    for factor in factors:
        faces = sample_faces(model, 32, factor=factor, seed=0)
        assert not samples_outside_box(faces, lo, hi).any(), (method, factor)
