"""Gaussian/continuous DBMM paths: κ's ``obs_mean`` options and the ``kalman`` inference network.

Checked against closed forms: the Gaussian log-density (scipy) and the conjugate Gaussian
Bayes update (product of the prior and the likelihood).
"""
import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from dbmm_rl.model.dbmm import build_dbmm


def _build(obs_mean="free", inference_architecture=None, **kw):
    torch.manual_seed(0)
    return build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", obs_dim=1,
                      architecture="mlp", obs_mean=obs_mean, inference_architecture=inference_architecture, **kw)


def test_identity_mean_loglik_is_closed_form_gaussian():
    dbmm = _build("identity")
    kappa = dbmm.kappa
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
    kappa = _build("identity").kappa
    state = torch.tensor([[-0.5], [0.2], [1.3]])
    delta = torch.tensor([[0.07], [0.3], [0.01]])
    up, down = kappa.loglik(state + delta, state), kappa.loglik(state - delta, state)
    torch.testing.assert_close(up, down, rtol=1e-5, atol=1e-5)
    assert (kappa.loglik(state, state) > up).all()


def test_identity_residual_starts_at_identity_then_adds_residual():
    kappa = _build("identity_residual").kappa
    state = torch.tensor([[0.0], [0.8], [-1.5]])
    dist = kappa._dist(state, None, None, None)
    torch.testing.assert_close(dist.base_dist.loc, state)
    with torch.no_grad():
        kappa.out.bias[0] = 0.25
    torch.testing.assert_close(kappa._dist(state, None, None, None).base_dist.loc, state + 0.25)


def test_free_mean_is_not_the_state():
    kappa = _build("free").kappa
    state = torch.tensor([[0.0], [0.8], [-1.5]])
    loc = kappa._dist(state, None, None, None).base_dist.loc
    assert (loc - state).abs().max() > 1e-3


def test_obs_mean_wired_through_build_dbmm_and_validated():
    for mean in ("free", "identity", "identity_residual"):
        assert _build(mean).kappa.obs_mean == mean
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
    kappa = dbmm.kappa
    obs, act = torch.randn(3, 6, 1), torch.rand(3, 6, 1)
    post = dbmm.filter(obs, act)["posterior_belief"]
    state = dbmm.family.rsample(post)
    kappa.loglik(obs, state).sum().backward()
    for name in ("w_state", "b_in"):
        assert getattr(kappa, name).grad.abs().sum() > 0, name
    assert kappa.out.weight.grad.abs().sum() > 0
    # the reparameterised sample carries the gradient back into the filter's networks
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in dbmm.inference_net.parameters())


def test_kalman_inference_is_the_conjugate_gaussian_update():
    dbmm = _build("identity", inference_architecture="kalman")
    q = dbmm.inference_net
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


# ------------------------------------------------------------- moment-matched (ADF) networks
def _moment_dbmm(hidden=16):
    return _build("identity", inference_architecture="moment", transition_architecture="moment", hidden=hidden)


def _grid_moments(density: torch.Tensor, grid: torch.Tensor) -> tuple[float, float]:
    w = density / density.sum()
    mean = (w * grid).sum()
    return float(mean), float(((w * (grid - mean) ** 2).sum()).sqrt())


@pytest.mark.parametrize("n_nodes, tolerance", [(32, 2e-3), (None, 2e-2)])  # None: the default rule
@pytest.mark.parametrize("prior, obs", [((0.7, 0.15), 0.9), ((0.0, 1.0), 1.1), ((1.0, 0.02), 0.6)])
def test_moment_inference_is_the_projected_bayes_update_of_kappa(prior, obs, n_nodes, tolerance, monkeypatch):
    # independent computation: the posterior prior(s)·κ(o | s) on a dense grid, with κ's own std
    # network (random weights: the std depends on the state, with ReLU kinks inside a broad prior)
    from dbmm_rl.model.inference import MomentInference

    if n_nodes is not None:
        monkeypatch.setattr(MomentInference, "n_nodes", n_nodes)
    dbmm = _moment_dbmm().double()
    kappa = dbmm.kappa
    m, s = prior
    grid = torch.linspace(m - 10 * s, m + 10 * s, 200_001, dtype=torch.float64).unsqueeze(-1)
    with torch.no_grad():
        r = kappa.noise_scale(grid)[:, 0]
        assert float(r.max() / r.min()) > 1.01 or s < 0.05  # the std really varies over the prior
        g = grid[:, 0]
        density = torch.exp(-0.5 * ((g - m) / s) ** 2 - 0.5 * ((obs - g) / r) ** 2) / r
        post = dbmm.inference.module(torch.tensor([[m, s]], dtype=torch.float64),
                                     torch.tensor([[obs]], dtype=torch.float64))
    mean, std = _grid_moments(density, g)
    assert float(post[0, 0]) == pytest.approx(mean, abs=tolerance * std)
    min_scale = kappa.config.min_scale
    assert float(post[0, 1]) == pytest.approx(math.sqrt(std**2 + min_scale**2), rel=tolerance)


@pytest.mark.parametrize("n_nodes, tolerance", [(32, 1.0), (None, 3.0)])  # None: the default rule
@pytest.mark.parametrize("belief, action", [((0.8, 0.2), 0.3), ((0.4, 0.05), 0.9)])
def test_moment_transition_is_the_projected_predict_step(belief, action, n_nodes, tolerance, monkeypatch):
    # independent computation: mean and variance of s' under ∫ N(s; m, S) N(s'; μ(s), σ(s)²) ds
    # on a dense grid over s, with the network's own state transition μ, σ
    from dbmm_rl.model.transition import MomentTransition

    if n_nodes is not None:
        monkeypatch.setattr(MomentTransition, "n_nodes", n_nodes)
    dbmm = _moment_dbmm().double()
    t = dbmm.transition_net
    m, s = belief
    grid = torch.linspace(m - 9 * s, m + 9 * s, 20_001, dtype=torch.float64).unsqueeze(-1)
    a = torch.full_like(grid, action)
    with torch.no_grad():
        mu, sigma = t.state_transition(grid, t.encode(a)[0])
        prior = t(torch.tensor([[m, s]], dtype=torch.float64), torch.tensor([[action]], dtype=torch.float64))
    w = torch.exp(-0.5 * ((grid[:, 0] - m) / s) ** 2)
    w = w / w.sum()
    mean = (w * mu[:, 0]).sum()
    var = (w * (sigma[:, 0] ** 2 + (mu[:, 0] - mean) ** 2)).sum()
    assert float(prior[0, 0]) == pytest.approx(float(mean), abs=tolerance * 2e-3 * s)
    assert float(prior[0, 1]) == pytest.approx(float(var.sqrt()), rel=tolerance * 5e-3)
    # a point mass gives the transition law of its state
    with torch.no_grad():
        point = t(torch.tensor([[m, 0.0]], dtype=torch.float64), torch.tensor([[action]], dtype=torch.float64))
        mu0, sigma0 = t.state_transition(torch.tensor([[m]], dtype=torch.float64),
                                         t.encode(torch.tensor([[action]], dtype=torch.float64))[0])
    torch.testing.assert_close(point, torch.cat([mu0, sigma0], -1))


def test_moment_networks_validated():
    with pytest.raises(ValueError, match="'moment' inference needs a gaussian observation model with obs_mean"):
        _build("free", inference_architecture="moment")
    with pytest.raises(ValueError, match="'moment' transition needs a gaussian belief"):
        build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical", n_observations=2,
                   transition_architecture="moment")
    with pytest.raises(ValueError, match="n_nodes"):
        build_dbmm(belief="gaussian", n_states=5, action_dim=1, observation="gaussian", obs_dim=5, architecture="mlp",
                   obs_mean="identity", inference_architecture="moment")


def test_moment_dbmm_learns_to_filter_the_continuous_benchmark():
    # end to end on true-model data: 60 Adam steps take the moment-form DBMM from a
    # random start to beliefs better than reading the sensor, with a better ELBO
    from tensordict import TensorDict

    from dbmm_rl.model.loss import DBMMLoss
    from envs.continuous import ContinuousMaintenanceModel
    from envs.inference import sample_trajectory

    torch.manual_seed(0)
    model = ContinuousMaintenanceModel()
    g = torch.Generator().manual_seed(1)
    actions = torch.rand(64, 25, 1, generator=g)
    traj = sample_trajectory(model, actions, g)
    dbmm = _moment_dbmm(hidden=16)
    loss = DBMMLoss(dbmm)
    data = TensorDict({"observation": traj["observation"], "action": actions}, [64, 25])
    opt = torch.optim.Adam(dbmm.parameters(), lr=2e-2)

    def score():
        with torch.no_grad():
            loc = dbmm.filter(traj["observation"], actions)["posterior_belief"][..., :1]
            torch.manual_seed(2)
            return float(((loc - traj["state"]) ** 2).mean()), float(loss(data)["elbo"])

    mse0, elbo0 = score()
    for _ in range(60):
        out = loss(data)
        opt.zero_grad()
        (out["loss_nll"] + out["loss_kl"]).backward()
        opt.step()
    mse1, elbo1 = score()
    mse_obs = float(((traj["observation"] - traj["state"]) ** 2).mean())
    assert elbo1 > elbo0 + 1.0  # measured -1.08 -> 0.56
    assert mse1 < 0.35 * mse_obs < mse0  # measured 0.038 -> 0.0033, sensor 0.0138
