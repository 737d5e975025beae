"""The mixture-of-Gaussians belief family against brute-force computations."""
import math

import pytest
import torch
from tensordict import TensorDict

from dbmm_rl.model.belief_mixture import MixtureGaussianBelief
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.model.loss import DBMMLoss

FAM = MixtureGaussianBelief(1, n_components=3)
Q = torch.tensor([0.2, 0.5, 0.3, -1.5, 0.0, 2.0, 0.4, 0.7, 0.3], dtype=torch.float64)
P = torch.tensor([0.4, 0.4, 0.2, -1.0, 0.5, 1.0, 0.8, 0.5, 1.2], dtype=torch.float64)
GRID = torch.linspace(-12, 12, 200001, dtype=torch.float64)


def brute_density(params, s):
    """Σ_c w_c N(s; μ_c, σ_c²) written out term by term."""
    w, mu, sd = params[:3], params[3:6], params[6:9]
    return sum(w[c] * torch.exp(-0.5 * ((s - mu[c]) / sd[c]) ** 2) / (sd[c] * math.sqrt(2 * math.pi)) for c in range(3))


def test_log_prob_matches_brute_force_and_integrates_to_one():
    s = torch.linspace(-3, 3, 13, dtype=torch.float64)
    torch.testing.assert_close(FAM.log_prob(Q, s.unsqueeze(-1)), brute_density(Q, s).log())
    dens = FAM.log_prob(Q, GRID.unsqueeze(-1)).exp()
    assert torch.trapezoid(dens, GRID).item() == pytest.approx(1.0, abs=1e-8)


def test_sampling_matches_the_mixture():
    g = torch.Generator().manual_seed(0)
    draws = FAM.sample(Q.expand(200000, -1), g)[:, 0]
    mean, std = FAM.split(Q)
    assert draws.mean().item() == pytest.approx(mean.item(), abs=0.01)
    assert draws.std().item() == pytest.approx(std.item(), abs=0.01)
    # the CDF at a few points against the brute-force CDF
    for x in (-1.5, 0.0, 1.0, 2.0):
        cdf = torch.trapezoid(brute_density(Q, GRID[GRID <= x]), GRID[GRID <= x]).item()
        assert (draws <= x).double().mean().item() == pytest.approx(cdf, abs=0.005)


def kl_quadrature(q, p):
    lq, lp = FAM.log_prob(q, GRID.unsqueeze(-1)), FAM.log_prob(p, GRID.unsqueeze(-1))
    return torch.trapezoid(lq.exp() * (lq - lp), GRID).item()


def test_mc_kl_is_unbiased_and_the_analytic_kl_an_upper_bound():
    exact = kl_quadrature(Q, P)
    states, weights = FAM.mc_states(Q, 20000, torch.Generator().manual_seed(1))  # [N, C, D], [C]
    per_draw = FAM.log_prob(Q.unsqueeze(-2), states) - FAM.log_prob(P.unsqueeze(-2), states)  # [N, C]
    estimate = (per_draw.mean(0) * weights).sum().item()
    se = ((per_draw * weights).sum(-1).std() / 20000 ** 0.5).item()
    assert estimate == pytest.approx(exact, abs=4 * se + 1e-4)
    assert FAM.kl(Q, P).item() >= exact - 1e-9
    assert FAM.kl(Q, Q).item() == pytest.approx(0.0, abs=1e-12)
    # one component: the bound is the exact Gaussian KL
    one = MixtureGaussianBelief(1, n_components=1)
    q1, p1 = torch.tensor([1.0, 0.3, 0.5], dtype=torch.float64), torch.tensor([1.0, -0.2, 1.5], dtype=torch.float64)
    closed = math.log(1.5 / 0.5) + (0.5**2 + 0.5**2) / (2 * 1.5**2) - 0.5
    assert one.kl(q1, p1).item() == pytest.approx(closed, rel=1e-12)


def test_mc_states_expectation_of_a_function():
    states, weights = FAM.mc_states(Q, 50000, torch.Generator().manual_seed(2))
    estimate = ((states[..., 0] ** 2).mean(0) * weights).sum().item()
    exact = torch.trapezoid(brute_density(Q, GRID) * GRID**2, GRID).item()
    assert estimate == pytest.approx(exact, rel=0.01)


def test_raw_round_trip_head_and_validation():
    raw = FAM.to_raw(Q)
    torch.testing.assert_close(FAM.from_raw(raw)[0], Q)
    head, log = FAM.head(torch.zeros(4, FAM.raw_dim), min_scale=1e-3)
    assert log is None and head.shape == (4, 9)
    FAM.validate(head)
    with pytest.raises(ValueError, match="weights"):
        FAM.validate(torch.tensor([0.5, 0.6, 0.1, 0, 0, 0, 1, 1, 1.0]))
    point = FAM.point_mass(torch.tensor([[0.7]]))
    assert FAM.mean(point).item() == pytest.approx(0.7)


def continuous_batch(n=20, length=30, seed=0):
    """Sequences of a linear-Gaussian state with a sensor: s' = 0.9 s + a, o = s + noise."""
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, generator=g)
    act = torch.rand(n, length, 1, generator=g) * 0.2
    obs = []
    for t in range(length):
        obs.append(s + 0.3 * torch.randn(n, generator=g))
        s = 0.9 * s + act[:, t, 0] + 0.1 * torch.randn(n, generator=g)
    return TensorDict({"observation": torch.stack(obs, 1).unsqueeze(-1), "action": act}, [n, length])


def test_mixture_dbmm_trains():
    torch.manual_seed(0)
    model = build_dbmm(belief="mixture", n_states=1, n_components=2, action_dim=1, observation="gaussian",
                       architecture="mlp", obs_mean="identity", hidden=16)
    assert model.family.param_dim == 6 and model.build_kwargs["n_components"] == 2
    loss = DBMMLoss(model, generator=torch.Generator().manual_seed(0))
    assert not loss.analytic_kl  # no closed-form KL for mixtures: Monte Carlo
    data = continuous_batch()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    elbos = []
    for _ in range(60):
        out = loss(data)
        opt.zero_grad()
        (out["loss_nll"] + out["loss_kl"]).backward()
        opt.step()
        elbos.append(out["elbo"].item())
    assert sum(elbos[-10:]) / 10 > sum(elbos[:10]) / 10 + 0.3
    sim = model.generate(data["action"][:3], torch.Generator().manual_seed(0))
    assert sim["observation"].shape == (3, 30, 1) and torch.isfinite(sim["observation"]).all()


def test_mixture_needs_components_and_other_families_refuse_them():
    with pytest.raises(ValueError, match="n_components"):
        build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", n_components=2)
    with pytest.raises(ValueError, match="belief"):
        build_dbmm(belief="flow", n_states=1, action_dim=1, observation="gaussian")
