"""DBMMLoss: the enumerated ELBO against the forward algorithm, the Monte-Carlo estimator
against the enumerated one (values and gradients), masks, keys, annealing, bad input."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType

from dbmm_rl.bayes import forward_loglik
from dbmm_rl.beliefs import CategoricalBelief
from dbmm_rl.dbmm import build_dbmm
from dbmm_rl.loss import DBMMLoss, elbo_terms
from envs.bridge import BridgeModel

from tests.test_dbmm import bridge, bridge_data, perturb  # noqa: E402


def batch(obs, act, mask=None):
    td = TensorDict({"observation": obs, "action": act}, batch_size=obs.shape[:2])
    if mask is not None:
        td["mask"] = mask
    return td


@pytest.mark.parametrize("fused", ["numpy", "torch", False])
def test_enumerated_elbo_of_true_model_is_exact_loglik(fused):
    true = BridgeModel()
    model = bridge("bayes_kappa")
    model.load_discrete_model(true)
    model.fused = fused
    obs, act = bridge_data(32, 50, seed=4)
    exact = forward_loglik(true, obs, act)  # [B, L]
    exp_ll, kl = elbo_terms(model.filter(obs, act))
    torch.testing.assert_close(exp_ll - kl, exact, atol=1e-5, rtol=0)
    out = DBMMLoss(model)(batch(obs, act))
    assert out["elbo"].item() == pytest.approx(exact.mean().item(), abs=1e-5)
    # with a mask, the mean runs over unmasked steps only
    mask = torch.ones(32, 50, dtype=torch.bool)
    mask[::2, 30:] = False
    out = DBMMLoss(model)(batch(obs, act, mask))
    assert out["elbo"].item() == pytest.approx(exact[mask].mean().item(), abs=1e-5)


def test_enumerated_elbo_below_loglik_for_a_wrong_model():
    true = BridgeModel()
    model = perturb(bridge("bayes_kappa"), 0.5)
    obs, act = bridge_data(16, 30, seed=5)
    out = DBMMLoss(model)(batch(obs, act))
    assert out["elbo"] < forward_loglik(true, obs, act).mean()
    torch.testing.assert_close(out["elbo"], -(out["nll"] + out["kl"]))


@pytest.mark.parametrize("prior", ["filtering", "open_loop"])
def test_mc_estimator_mean_matches_enumeration(prior):
    model = perturb(bridge("gated", hidden=8), 0.5)
    obs, act = bridge_data(4, 10, seed=6)
    enumerated = DBMMLoss(model, prior=prior)(batch(obs, act))["elbo"].item()
    mc = DBMMLoss(model, estimator="mc", prior=prior, generator=torch.Generator().manual_seed(0))
    mc.n_samples = 100  # each call averages 100 draws per step; 40 calls give the spread
    draws = torch.tensor([mc(batch(obs, act))["elbo"].item() for _ in range(40)])
    se = draws.std() / 40 ** 0.5
    assert se > 0  # it really samples
    assert abs(draws.mean().item() - enumerated) < 4 * se + 1e-6


def test_open_loop_prior_is_the_observation_free_chain():
    model = perturb(bridge("mlp", hidden=8))
    obs, act = bridge_data(3, 6, seed=7)
    td = model.filter(obs, act, open_loop=True)
    chain = model.initial_prior((3,))
    kl = []
    for t in range(6):
        if t > 0:
            chain = model.transition.module(chain, act[:, t - 1])
        kl.append(CategoricalBelief(5).kl(td["posterior_belief"][:, t], chain))
    _, kl_open = elbo_terms(td, "open_loop")
    torch.testing.assert_close(kl_open, torch.stack(kl, 1), atol=1e-5, rtol=1e-5)
    out = DBMMLoss(model, prior="open_loop")(batch(obs, act))
    assert out["kl"].item() == pytest.approx(kl_open.mean().item(), abs=1e-5)


@pytest.mark.parametrize("score_cost", ["sequence", "local"])
def test_score_function_gradient_is_unbiased(score_cost):
    torch.manual_seed(0)
    model = perturb(bridge("mlp", hidden=4), 0.5).double()
    obs, act = bridge_data(2, 4, seed=8)
    params = list(model.parameters())

    def grads(loss_fn):
        out = loss_fn(batch(obs, act))
        return torch.cat([g.flatten() for g in torch.autograd.grad(out["loss_nll"] + out["loss_kl"], params)])

    exact = grads(DBMMLoss(model))
    mc = grads(DBMMLoss(model, estimator="mc", n_samples=200000, score_cost=score_cost,
                        generator=torch.Generator().manual_seed(1)))
    rel = (mc - exact).norm() / exact.norm()
    assert rel < 0.05, rel


def test_gaussian_mc_reparameterised_and_mc_kl_agree():
    model = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", hidden=8)
    obs, act = torch.randn(3, 6, 1), torch.rand(3, 6, 1)
    analytic = DBMMLoss(model, n_samples=20000, generator=torch.Generator().manual_seed(0))(batch(obs, act))
    sampled = DBMMLoss(model, n_samples=20000, analytic_kl=False, generator=torch.Generator().manual_seed(1))(batch(obs, act))
    assert analytic["kl"].item() == pytest.approx(sampled["kl"].item(), abs=0.02)
    assert analytic["nll"].item() == pytest.approx(sampled["nll"].item(), rel=0.02)
    with pytest.raises(ValueError, match="enumerate"):
        DBMMLoss(model, estimator="enumerate")


@pytest.mark.parametrize("arch,estimator", [("mlp", "enumerate"), ("gated", "mc"), ("bayes", "enumerate"),
                                            ("bayes_kappa", "enumerate"), ("bayes_kappa", "mc")])
def test_gradients_reach_every_parameter(arch, estimator):
    model = perturb(bridge(arch, hidden=8), 0.2)
    obs, act = bridge_data(4, 8, seed=9)
    out = DBMMLoss(model, estimator=estimator)(batch(obs, act))
    (out["loss_nll"] + out["loss_kl"]).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_gradients_reach_railway_like_model():
    model = build_dbmm(belief="categorical", n_states=4, n_actions=3, observation="truncated_normal",
                       obs_upper_bound=0.0, autoregressive_obs=True, architecture="bayes_kappa", hidden=8)
    perturb(model, 0.2)
    obs, act = -torch.rand(3, 6, 1) * 2, torch.randint(0, 3, (3, 6))
    out = DBMMLoss(model)(batch(obs, act))
    (out["loss_nll"] + out["loss_kl"]).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_padded_steps_contribute_nothing():
    model = perturb(bridge("bayes_kappa", hidden=8))
    obs, act = bridge_data(2, 10, seed=10)
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[1, 6:] = False
    garbage = obs.clone()
    garbage[1, 6:] = 17
    loss = DBMMLoss(model)
    out = loss(batch(garbage, act, mask))
    first = loss(batch(obs[:1], act[:1]))
    second = loss(batch(obs[1:, :6], act[1:, :6]))
    expected = (10 * first["elbo"] + 6 * second["elbo"]) / 16
    assert out["elbo"].item() == pytest.approx(expected.item(), abs=1e-5)
    # and no gradient flows from padded steps: the loss is the same function of the parameters
    total = out["loss_nll"] + out["loss_kl"]
    ref = (10 * (first["loss_nll"] + first["loss_kl"]) + 6 * (second["loss_nll"] + second["loss_kl"])) / 16
    g1 = torch.autograd.grad(total, list(model.parameters()))
    g2 = torch.autograd.grad(ref, list(model.parameters()))
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_keys_kl_weight_and_sampling_mode():
    model = perturb(bridge("gated", hidden=8))
    obs, act = bridge_data(2, 5)
    loss = DBMMLoss(model, kl_weight=0.25)
    assert loss.deterministic_sampling_mode == ExplorationType.RANDOM
    loss.set_keys(observation=("data", "obs"), action="act", mask="valid")
    td = TensorDict({("data", "obs"): obs, "act": act, "valid": torch.ones(2, 5, dtype=torch.bool)}, [2, 5])
    out = loss(td)
    assert set(out.keys()) == {"loss_nll", "loss_kl", "elbo", "nll", "kl"}
    assert out["loss_kl"].item() == pytest.approx(0.25 * out["kl"].item(), rel=1e-5)
    assert not out["elbo"].requires_grad and out["loss_nll"].requires_grad
    with pytest.raises(ValueError, match="obs"):
        loss(TensorDict({"act": act}, [2, 5]))


def test_bad_input_names_the_key():
    model = bridge("bayes_kappa", hidden=8)
    loss = DBMMLoss(model)
    obs, act = bridge_data(2, 5)
    with pytest.raises(ValueError, match="observation"):
        loss(batch(obs.float(), act))
    with pytest.raises(ValueError, match="action"):
        loss(batch(obs, act + 4))
    with pytest.raises(ValueError, match="prior"):
        DBMMLoss(model, prior="smoothing")
    with pytest.raises(ValueError, match="estimator"):
        DBMMLoss(model, estimator="iwae")
