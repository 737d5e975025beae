"""Gaussian/continuous DBMM paths: κ's ``obs_mean`` options and the ``kalman`` inference network.

Checked against closed forms: the Gaussian log-density (scipy) and the conjugate Gaussian
Bayes update (product of the prior and the likelihood).
"""
import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from dbmm_rl.dbmm import build_dbmm


def _build(obs_mean="free", inference_architecture=None, **kw):
    torch.manual_seed(0)
    return build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", obs_dim=1,
                      architecture="mlp", obs_mean=obs_mean, inference_architecture=inference_architecture, **kw)


def test_identity_mean_loglik_is_closed_form_gaussian():
    dbmm = _build("identity")
    kappa = dbmm._kappa
    bias = 0.3
    with torch.no_grad():  # constant std: softplus(bias) + min_scale for every state
        kappa.out.weight.zero_()
        kappa.out.bias.fill_(bias)
    std = math.log1p(math.exp(bias)) + kappa.config.min_scale
    state = torch.linspace(-1.0, 2.0, 7).reshape(7, 1)
    obs = torch.tensor([0.1, -0.4, 1.7, 0.9, 2.5, -1.2, 0.0]).reshape(7, 1)
    expected = norm.logpdf(obs.numpy()[:, 0], loc=state.numpy()[:, 0], scale=std)
    np.testing.assert_allclose(kappa.loglik(obs, state).detach().numpy(), expected, rtol=1e-5, atol=1e-6)


def test_identity_mean_is_the_state_for_any_std_network():
    # with random weights the density must still be symmetric about o = s, and peak there
    kappa = _build("identity")._kappa
    state = torch.tensor([[-0.5], [0.2], [1.3]])
    delta = torch.tensor([[0.07], [0.3], [0.01]])
    up, down = kappa.loglik(state + delta, state), kappa.loglik(state - delta, state)
    torch.testing.assert_close(up, down, rtol=1e-5, atol=1e-5)
    assert (kappa.loglik(state, state) > up).all()


def test_identity_residual_starts_at_identity_then_adds_residual():
    kappa = _build("identity_residual")._kappa
    state = torch.tensor([[0.0], [0.8], [-1.5]])
    dist = kappa._dist(state, None, None, None)
    torch.testing.assert_close(dist.base_dist.loc, state)
    with torch.no_grad():
        kappa.out.bias[0] = 0.25
    torch.testing.assert_close(kappa._dist(state, None, None, None).base_dist.loc, state + 0.25)


def test_free_mean_is_not_the_state():
    kappa = _build("free")._kappa
    state = torch.tensor([[0.0], [0.8], [-1.5]])
    loc = kappa._dist(state, None, None, None).base_dist.loc
    assert (loc - state).abs().max() > 1e-3


def test_obs_mean_wired_through_build_dbmm_and_validated():
    for mean in ("free", "identity", "identity_residual"):
        assert _build(mean)._kappa.obs_mean == mean
    with pytest.raises(ValueError, match="obs_mean"):
        _build("centre")
    with pytest.raises(ValueError, match="obs_mean"):  # needs a Gaussian belief
        build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="gaussian", obs_dim=1,
                   architecture="mlp", obs_mean="identity")
    with pytest.raises(ValueError, match="obs_mean"):  # needs n_states == obs_dim
        build_dbmm(belief="gaussian", n_states=2, action_dim=1, observation="gaussian", obs_dim=1,
                   architecture="mlp", obs_mean="identity")


def test_gradients_reach_the_std_network():
    dbmm = _build("identity")
    kappa = dbmm._kappa
    obs, act = torch.randn(3, 6, 1), torch.rand(3, 6, 1)
    post = dbmm.filter(obs, act)["posterior_belief"]
    state = dbmm.family.rsample(post)
    kappa.loglik(obs, state).sum().backward()
    for name in ("w_state", "b_in"):
        assert getattr(kappa, name).grad.abs().sum() > 0, name
    assert kappa.out.weight.grad.abs().sum() > 0
    # the reparameterised sample carries the gradient back into the filter's networks
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in dbmm._q.parameters())


def test_kalman_inference_is_the_conjugate_gaussian_update():
    dbmm = _build("identity", inference_architecture="kalman")
    q = dbmm._q
    k = 0.3
    with torch.no_grad():  # constant gain k
        q.trunk.w_out.zero_()
        q.trunk.b_out.fill_(math.log(k / (1 - k)))
    m = torch.tensor([[0.9], [0.4], [1.1]])
    p = torch.tensor([[0.2], [0.05], [0.5]])
    obs = torch.tensor([[0.7], [0.5], [0.2]])
    post = q(torch.cat([m, p], -1), obs)
    # gain k = p² / (p² + r²)  ⇔  r² = p² (1 − k) / k; conjugate posterior of N(m, p²)·N(o; s, r²)
    r2 = p**2 * (1 - k) / k
    loc = (m * r2 + obs * p**2) / (p**2 + r2)
    std = torch.sqrt(p**2 * r2 / (p**2 + r2)) + q.min_scale
    torch.testing.assert_close(post, torch.cat([loc, std], -1), rtol=1e-5, atol=1e-6)


def test_kalman_inference_validated():
    with pytest.raises(ValueError, match="kalman"):
        build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical", n_observations=3,
                   architecture="mlp", inference_architecture="kalman")
