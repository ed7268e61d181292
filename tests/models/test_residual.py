"""The linear prior of ``residual="linear"`` (facefactor.models.residual)."""

import numpy as np
import pytest
import torch
from torch import nn

from facefactor.models.linear import LinearConfig, LinearModel
from facefactor.models.residual import LinearPrior, zero_last_layer


def _data(n_id=6, n_exp=5, v=20, seed=0):
    """Faces of n_id identities x n_exp expressions (expression 0 neutral) of a bilinear-free
    linear model: identity + expression offsets, so the linear model reconstructs them exactly."""
    rng = np.random.default_rng(seed)
    ids, exps = rng.normal(size=(n_id, v * 3)), rng.normal(size=(n_exp, v * 3))
    exps[0] = 0.0
    x = (ids[:, None] + exps[None]).reshape(n_id * n_exp, v, 3)
    identity = np.repeat(np.arange(n_id), n_exp)
    neutral = np.tile(np.arange(n_exp) == 0, n_id)
    return x, identity, neutral


def test_prior_matches_the_linear_model():
    x, identity, neutral = _data()
    idx = np.arange(len(x))
    lin = LinearModel.fit(x, np.zeros((1, 3), dtype=np.int64), identity, neutral,
                          LinearConfig(latent_id=4, latent_exp=3), idx)
    prior = LinearPrior.from_linear(lin, 4, 3)
    t = torch.tensor(x, dtype=torch.float32)
    zi, ze = prior.codes(t)
    with torch.no_grad():
        want = lin.decode(lin.encode(t)).reshape(len(x), -1)
    assert torch.allclose(prior(zi, ze), want, atol=1e-4)
    # codes are standardised: unit spread over the training neutrals' identity codes
    assert torch.allclose(zi[torch.tensor(neutral)].std(0, unbiased=True), torch.ones(4), atol=1e-3)


def test_fit_pads_codes_beyond_the_rank_and_reconstructs_exactly():
    x, identity, neutral = _data(n_id=5, n_exp=4)  # identity rank 4, expression rank 3
    prior = LinearPrior.fit(x.reshape(len(x), -1), identity, neutral, np.arange(len(x)), latent_id=8, latent_exp=6)
    assert prior.basis_id[:, 4:].abs().max() == 0 and prior.basis_exp[:, 3:].abs().max() == 0
    assert torch.all(prior.sd_id[4:] == 1) and torch.all(prior.pinv[4:8] == 0)
    t = torch.tensor(x, dtype=torch.float32)
    zi, ze = prior.codes(t)
    assert zi.shape == (len(x), 8) and ze.shape == (len(x), 6)
    np.testing.assert_allclose(prior(zi, ze).numpy(), x.reshape(len(x), -1), atol=1e-3)
    # the identity part of a neutral is the neutral; expression offset of z_exp = 0 is zero
    assert prior.expression(torch.zeros(2, 6)).abs().max() == 0


def test_fit_rejects_features_not_in_triples():
    x, identity, neutral = _data()
    with pytest.raises(ValueError, match="multiple of 3"):
        LinearPrior.fit(x.reshape(len(x), -1)[:, :-1], identity, neutral, np.arange(len(x)), 3, 3)


def test_zero_last_layer_makes_the_branch_zero():
    net = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 3))
    zero_last_layer(net)
    assert net(torch.randn(5, 4)).abs().max() == 0
    assert net[0].weight.abs().max() > 0  # the earlier layers keep their initialisation
