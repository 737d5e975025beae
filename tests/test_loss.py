"""DBMMLoss: the enumerated ELBO against the forward algorithm, the Monte-Carlo estimator
against the enumerated one (values and gradients), masks, keys, annealing, bad input."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType

from envs.inference import forward_loglik
from dbmm_rl.model.beliefs import CategoricalBelief
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.model.loss import DBMMLoss, elbo_terms
from envs.bridge import BridgeModel

from tests.test_dbmm import bridge, bridge_data, perturb  # noqa: E402


def batch(obs, act, mask=None):
    td = TensorDict({"observation": obs, "action": act}, batch_size=obs.shape[:2])
    if mask is not None:
        td["mask"] = mask
    return td


@pytest.mark.parametrize("fused", ["numba", "numpy", "torch", False])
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


def forward_algorithm_with_gaps(true, obs, act, observed):
    """Independent reference: log p(observed o's | actions) of the true bridge HMM, [B]."""
    alpha = true.initial_belief.expand(obs.shape[0], -1).double()
    table = true.obs_loglik(torch.arange(3)).double().exp()  # [n_obs, K] p(o | s)
    trans = true.transition.double()  # [A, K, K]
    total = torch.zeros(obs.shape[0], dtype=torch.float64)
    for t in range(obs.shape[1]):
        if t > 0:
            alpha = torch.einsum("bk,bkj->bj", alpha, trans[act[:, t - 1]])
        like = table[obs[:, t]]  # [B, K]
        joint = alpha * like
        evidence = joint.sum(-1)
        seen = observed[:, t]
        total = total + torch.where(seen, evidence.log(), torch.zeros_like(evidence))
        alpha = torch.where(seen.unsqueeze(-1), joint / evidence.unsqueeze(-1), alpha)
    return total


@pytest.mark.parametrize("fused", ["numba", "numpy", "torch", False])
def test_enumerated_elbo_with_gaps_is_loglik_with_those_steps_skipped(fused):
    true = BridgeModel()
    model = bridge("bayes_kappa")
    model.load_discrete_model(true)
    model.fused = fused
    obs, act = bridge_data(16, 40, seed=7)
    g = torch.Generator().manual_seed(1)
    observed = torch.rand(16, 40, generator=g) > 0.3
    observed[:, 0] = False  # a gap at the very first step too
    placeholder = torch.where(observed, obs, torch.randint(0, 3, obs.shape, generator=g))
    exact = forward_algorithm_with_gaps(true, obs, act, observed)
    filtered = model.filter(placeholder, act, observed=observed)
    exp_ll, kl = elbo_terms(filtered)
    torch.testing.assert_close((exp_ll - kl).sum(1).double(), exact, atol=1e-4, rtol=0)
    torch.testing.assert_close((exp_ll - kl).double(), (exp_ll - kl).double() * observed, atol=1e-6, rtol=0)
    # the masked step's posterior is its prior, exactly
    assert torch.equal(filtered["posterior_belief"][~observed], filtered["prior_belief"][~observed])
    out = DBMMLoss(model)(batch(placeholder, act).set("observed", observed))
    assert out["elbo"].item() == pytest.approx(exact.sum().item() / observed.sum().item(), abs=1e-5)
    # the placeholders are never read: another placeholder gives the same numbers
    other = torch.where(observed, obs, (obs + 1) % 3)
    torch.testing.assert_close(model.filter(other, act, observed=observed)["posterior_belief"],
                               filtered["posterior_belief"], atol=0, rtol=0)


def test_fused_loop_with_gaps_matches_generic_gradients():
    model = perturb(bridge("bayes_kappa"), 0.3)
    obs, act = bridge_data(6, 12, seed=8)
    observed = torch.rand(6, 12, generator=torch.Generator().manual_seed(2)) > 0.4
    params = [p for p in model.parameters() if p.requires_grad]
    grads = {}
    for fused in ("numba", "numpy", "torch", False):
        model.fused = fused
        out = DBMMLoss(model)(batch(obs, act).set("observed", observed))
        grads[fused] = torch.autograd.grad(out["loss_nll"] + out["loss_kl"], params, allow_unused=True)
    for fused in ("numba", "numpy", "torch"):
        for a, b in zip(grads[fused], grads[False]):
            if b is not None:
                torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_gaussian_mc_elbo_with_gaps_drops_the_likelihood_term():
    model = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", architecture="mlp",
                       obs_mean="identity", inference_architecture="kalman", hidden=8)
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(4, 6, 1, generator=g), torch.rand(4, 6, 1, generator=g)
    observed = torch.ones(4, 6, dtype=torch.bool)
    observed[1, 2] = observed[3, 0] = False
    nan_obs = obs.clone()
    nan_obs[~observed] = float("nan")
    loss = DBMMLoss(model, generator=torch.Generator().manual_seed(0))
    out = loss(batch(nan_obs, act).set("observed", observed))
    assert torch.isfinite(out["elbo"])
    td = model.filter(nan_obs, act, observed=observed)
    assert torch.equal(td["posterior_belief"][~observed], td["prior_belief"][~observed])


def test_autoregressive_gap_uses_the_first_step_branch():
    model = perturb(build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="truncated_student_t",
                               obs_upper_bound=2.0, autoregressive_obs=True, architecture="bayes_kappa", hidden=8))
    g = torch.Generator().manual_seed(0)
    obs, act = 2.0 - 2 * torch.rand(2, 6, 1, generator=g), torch.randint(0, 2, (2, 6), generator=g)
    observed = torch.ones(2, 6, dtype=torch.bool)
    observed[0, 2] = False
    nan_obs = obs.clone()
    nan_obs[0, 2] = float("nan")
    td = model.filter(nan_obs, act, observed=observed)
    assert td["is_first"][0, 3] and not td["is_first"][1, 3] and td["is_first"][:, 0].all()
    # κ at the step after the gap is κ's first-step law: the trial restarted from o_3 on ...
    restart = model.kappa.enumerated_loglik(obs[0, 3], obs[0, 2], act[0, 2], torch.tensor(True))
    torch.testing.assert_close(td["obs_loglik"][0, 3], restart)
    # ... and the online step with a NaN o_{t-1} does the same as filter
    prior, post = model.initial_posterior(obs[:, 0])
    for t in range(1, 6):
        prev = nan_obs[:, t - 1]
        prior, post_new = model.step(post, act[:, t - 1], obs[:, t], prev_observation=prev)
        post = torch.where(observed[:, t].unsqueeze(-1), post_new, prior)
        torch.testing.assert_close(post, td["posterior_belief"][:, t], atol=1e-5, rtol=1e-5)


def continuous_model(**kw):
    torch.manual_seed(0)
    return build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", architecture="mlp",
                      obs_mean="identity", hidden=8, action_bounds=(0.0, 1.0), **kw)


def continuous_batch(seed=0, batch_size=3, length=5):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(batch_size, length, 1, generator=g),
                       "action": torch.rand(batch_size, length, 1, generator=g)}, [batch_size, length])


@pytest.mark.parametrize("case, match", [
    ("inf", "observation.*inf.*expected finite"),
    ("float64", "observation.*float32.*float64"),
    ("action_out_of_range", r"action.*\[0.0, 1.0\].*2.0"),
    ("all_masked", "mask.*all False"),
    ("all_missing", "observed.*all False"),
])
def test_continuous_loss_bad_input_raises_naming_the_key(case, match):
    loss = DBMMLoss(continuous_model())
    td = continuous_batch()
    if case == "inf":
        td["observation"][1, 2] = float("inf")
    elif case == "float64":
        td["observation"] = td["observation"].double()
    elif case == "action_out_of_range":
        td["action"][0, 1] = 2.0
    elif case == "all_masked":
        td["mask"] = torch.zeros(3, 5, dtype=torch.bool)
    else:
        td["observed"] = torch.zeros(3, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match=match):
        loss(td)


def test_loss_repr_and_keys():
    loss = DBMMLoss(continuous_model())
    assert loss.in_keys[:2] == ["observation", "action"] and "observed" in loss.in_keys
    assert loss.out_keys == ["loss_nll", "loss_kl", "elbo", "nll", "kl"]
    text = repr(loss)
    assert "estimator='mc'" in text and "in_keys" in text and "GaussianBelief" in text
    loss.set_keys(observation="obs")
    assert loss.in_keys[0] == "obs"


def test_gaussian_mc_expected_loglik_matches_closed_form():
    # κ with identity mean and a state-independent std r: E_{s~N(m, v)}[log N(o; s, r²)] =
    # −½ log(2π r²) − ((o − m)² + v) / (2 r²). Evaluating κ at the posterior mean misses v / (2 r²).
    model = continuous_model(inference_architecture="mlp")
    kappa = model.kappa
    with torch.no_grad():
        kappa.w_state.zero_()  # κ's hidden layer no longer sees the state: r is a constant
        kappa.out.bias.fill_(-1.5)  # r = softplus(·) + min_scale ≈ 0.2 (against a posterior sd ~ 1)
        model.inference_net.head.min_scale = 0.8  # wide posteriors: v / (2 r²) is large
    td = continuous_batch(seed=3, batch_size=4, length=6)
    filtered = model.filter(td["observation"], td["action"])
    m, sd = model.family.split(filtered["posterior_belief"])
    r = kappa.distribution(kappa._raw(kappa.state_input.project(m, kappa.w_state), None), state=m).base_dist.scale
    o = td["observation"]
    closed = (-0.5 * torch.log(2 * torch.pi * r**2) - ((o - m) ** 2 + sd**2) / (2 * r**2)).mean()
    loss = DBMMLoss(model, n_samples=4000, generator=torch.Generator().manual_seed(0))
    nll = loss(td)["nll"]
    assert (-nll).item() == pytest.approx(closed.item(), rel=0.02)
    at_mean = (-0.5 * torch.log(2 * torch.pi * r**2) - (o - m) ** 2 / (2 * r**2)).mean()
    assert abs(at_mean.item() - closed.item()) > 0.2 * abs(closed.item())  # the test can tell the two apart
