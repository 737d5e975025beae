"""Belief families against closed forms and torch.distributions."""
import math

import pytest
import torch

from dbmm_rl.model.beliefs import CategoricalBelief, GaussianBelief


def test_categorical_kl_matches_torch_and_handles_zeros():
    fam = CategoricalBelief(4)
    g = torch.Generator().manual_seed(0)
    q = torch.softmax(torch.randn(6, 4, generator=g), -1)
    p = torch.softmax(torch.randn(6, 4, generator=g), -1)
    ref = torch.distributions.kl_divergence(torch.distributions.Categorical(q), torch.distributions.Categorical(p))
    torch.testing.assert_close(fam.kl(q, p), ref)
    # q(s) = 0 contributes nothing even where p(s) = 0; q(s) > 0 with p(s) = 0 is infinite
    q0 = torch.tensor([0.5, 0.5, 0.0, 0.0])
    p0 = torch.tensor([0.25, 0.25, 0.5, 0.0])
    assert fam.kl(q0, p0).item() == pytest.approx(math.log(2.0))
    assert torch.isinf(fam.kl(p0, q0))


def test_categorical_sample_frequencies_and_log_prob():
    fam = CategoricalBelief(3)
    probs = torch.tensor([0.2, 0.5, 0.3]).expand(20000, 3)
    s = fam.sample(probs, torch.Generator().manual_seed(1))
    freq = torch.bincount(s, minlength=3).float() / s.numel()
    torch.testing.assert_close(freq, probs[0], atol=0.015, rtol=0)
    torch.testing.assert_close(fam.log_prob(probs[:3], torch.tensor([0, 1, 2])), torch.log(torch.tensor([0.2, 0.5, 0.3])))
    assert fam.point_mass(torch.tensor([2])).tolist() == [[0.0, 0.0, 1.0]]


def test_gaussian_kl_closed_form_against_torch():
    fam = GaussianBelief(2)
    g = torch.Generator().manual_seed(0)
    q = torch.cat([torch.randn(5, 2, generator=g), torch.rand(5, 2, generator=g) + 0.1], -1)
    p = torch.cat([torch.randn(5, 2, generator=g), torch.rand(5, 2, generator=g) + 0.1], -1)
    dq = torch.distributions.Independent(torch.distributions.Normal(q[:, :2], q[:, 2:]), 1)
    dp = torch.distributions.Independent(torch.distributions.Normal(p[:, :2], p[:, 2:]), 1)
    torch.testing.assert_close(fam.kl(q, p), torch.distributions.kl_divergence(dq, dp))
    x = torch.randn(5, 2, generator=g)
    torch.testing.assert_close(fam.log_prob(q, x), dq.log_prob(x))
    assert fam.kl(q, q).abs().max() < 1e-6


def test_gaussian_rsample_moments_and_pathwise_gradient():
    fam = GaussianBelief(1)
    params = torch.tensor([[1.5, 0.3]], requires_grad=True)
    x = fam.rsample(params.expand(40000, 2), torch.Generator().manual_seed(2))
    assert x.mean().item() == pytest.approx(1.5, abs=0.01)
    assert x.std().item() == pytest.approx(0.3, abs=0.01)
    # d E[x] / d loc = 1, d E[x^2] / d scale = 2 scale
    (x ** 2).mean().backward()
    assert params.grad[0, 1].item() == pytest.approx(0.6, abs=0.02)
    assert params.grad[0, 0].item() == pytest.approx(3.0, abs=0.03)


def test_validate_names_the_key():
    with pytest.raises(ValueError, match="prior_belief"):
        CategoricalBelief(3).validate(torch.tensor([0.5, 0.6, 0.1]), "prior_belief")
    with pytest.raises(ValueError, match="posterior_belief"):
        GaussianBelief(1).validate(torch.tensor([0.0, -1.0]), "posterior_belief")
    with pytest.raises(ValueError, match="belief"):
        CategoricalBelief(3).validate(torch.ones(2) / 2)
