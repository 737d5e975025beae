"""The DBMM composition: filter vs step, the fused Bayes-structured loop vs the generic loop,
the true bridge model plugged in vs an independent Bayes filter, masks, generation, bad input."""
import pytest
import torch

from envs.inference import bayes_update, predict
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.model.recursion import fused_bayes_filter
from envs.bridge import BridgeModel


ARCHS = ["mlp", "gated", "bayes", "bayes_kappa"]


def bridge(arch="bayes", hidden=16, **kw):
    return build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                      n_observations=3, architecture=arch, hidden=hidden, **kw)


def perturb(model, scale=0.3, seed=0):
    """Move every parameter off its (partly zero) initialisation."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return model


def bridge_data(batch, length, seed=0):
    model = BridgeModel()
    g = torch.Generator().manual_seed(seed)
    state = model.sample_initial_state((batch,), g)
    obs, act = [], torch.randint(0, 4, (batch, length), generator=g)
    for t in range(length):
        obs.append(model.sample_observation(state, generator=g))
        state = model.sample_transition(state, act[:, t], g)
    return torch.stack(obs, 1), act


@pytest.mark.parametrize("arch", ARCHS)
def test_filter_equals_repeated_step(arch):
    model = perturb(bridge(arch))
    obs, act = bridge_data(4, 7)
    td = model.filter(obs, act)
    assert td.batch_size == (4, 7)
    prior, post = model.initial_posterior(obs[:, 0])
    torch.testing.assert_close(prior, td["prior_belief"][:, 0])
    torch.testing.assert_close(post, td["posterior_belief"][:, 0])
    for t in range(1, 7):
        prior, post = model.step(post, act[:, t - 1], obs[:, t])
        torch.testing.assert_close(prior, td["prior_belief"][:, t], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(post, td["posterior_belief"][:, t], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("backend", ["numba", "numpy", "torch"])
@pytest.mark.parametrize("arch", ["bayes", "bayes_kappa"])
def test_fused_loop_matches_generic_loop_values_and_gradients(arch, backend):
    model = perturb(bridge(arch, hidden=6)).double()
    obs, act = bridge_data(3, 6, seed=1)
    g = torch.Generator().manual_seed(3)
    w1, w2 = torch.randn(2, 3, 6, 5, generator=g, dtype=torch.float64)

    def objective(fused):
        model.fused = fused
        td = model.filter(obs, act)
        return (td["log_prior_belief"] * w1).sum() + (td["posterior_belief"] * w2).sum()

    fused, generic = objective(backend), objective(False)
    torch.testing.assert_close(fused, generic)
    params = list(model.parameters())
    g_fused = torch.autograd.grad(objective(backend), params, allow_unused=True)
    g_generic = torch.autograd.grad(objective(False), params, allow_unused=True)
    for (name, _), a, b in zip(model.named_parameters(), g_fused, g_generic):
        assert (a is None) == (b is None), name
        if a is not None:
            torch.testing.assert_close(a, b, msg=name)


@pytest.mark.parametrize("gaps", [False, True])
@pytest.mark.parametrize("backend", ["numba", "numpy", "torch"])
def test_fused_function_gradcheck(backend, gaps):
    g = torch.Generator().manual_seed(0)
    b, k, a, h, length = 2, 3, 2, 4, 4
    d = dict(dtype=torch.float64)
    lp0 = torch.log_softmax(torch.randn(b, k, generator=g, **d), -1).requires_grad_()
    m = torch.softmax(torch.randn(k, a * k, generator=g, **d).reshape(k, a, k), -1).reshape(k, a * k).requires_grad_()
    actions = torch.randint(0, a, (length - 1, b), generator=g)
    index = actions.unsqueeze(-1) * k + torch.arange(k)
    args = [lp0, m, index]
    for shape in [(length - 1, b, h), (k, h), (h, k), (k,), (length, b, h), (k, h), (h, k), (k,), (length, b, k)]:
        args.append(torch.randn(*shape, generator=g, **d).requires_grad_())
    observed = torch.rand(b, length, generator=g) > 0.4 if gaps else None
    if gaps:
        observed[0, 1] = False  # at least one gap
    assert torch.autograd.gradcheck(
        lambda *x: fused_bayes_filter(*x, observed=observed, backend=backend), args, eps=1e-6, atol=1e-5)


def exact_bayes_filter(model, obs, act):
    """Independent reference: the textbook prediction/update loop on the true matrices."""
    log_b = torch.log(model.initial_belief).expand(obs.shape[0], -1)
    out = []
    for t in range(obs.shape[1]):
        if t > 0:
            log_b = torch.log(predict(log_b.exp(), model.transition, act[:, t - 1]))
        log_b, _ = bayes_update(log_b, model.obs_loglik(obs[:, t]))
        out.append(log_b.exp())
    return torch.stack(out, 1)


@pytest.mark.parametrize("fused", ["numba", "numpy", "torch", False])
def test_true_bridge_model_reproduces_exact_belief(fused):
    true = BridgeModel()
    model = bridge("bayes_kappa")
    model.load_discrete_model(true)
    model.fused = fused
    obs, act = bridge_data(16, 40, seed=2)
    td = model.filter(obs, act)
    torch.testing.assert_close(td["posterior_belief"], exact_bayes_filter(true, obs, act), atol=1e-5, rtol=0)


def test_initial_prior_override_and_mask_padding_is_not_read():
    model = perturb(bridge("bayes_kappa"))
    obs, act = bridge_data(3, 8, seed=3)
    mask = torch.ones(3, 8, dtype=torch.bool)
    mask[1, 5:] = False
    garbage = obs.clone()
    garbage[1, 5:] = 99  # not a valid observation: must not be read
    td = model.filter(garbage, act, mask=mask)
    ref = model.filter(obs, act)
    torch.testing.assert_close(td["posterior_belief"][:, :5], ref["posterior_belief"][:, :5])
    start = torch.tensor([[0.1, 0.2, 0.3, 0.2, 0.2]]).expand(3, 5)
    td = model.filter(obs, act, initial_prior=start)
    torch.testing.assert_close(td["prior_belief"][:, 0], start)
    # a slice from t = 3 with the filtered prior at t = 3 continues the full-sequence filter
    sliced = model.filter(obs[:, 3:], act[:, 3:], initial_prior=ref["prior_belief"][:, 3])
    torch.testing.assert_close(sliced["posterior_belief"], ref["posterior_belief"][:, 3:], atol=1e-5, rtol=1e-5)


def test_autoregressive_railway_like_model():
    model = build_dbmm(belief="categorical", n_states=4, n_actions=3, observation="truncated_student_t",
                       obs_upper_bound=0.0, autoregressive_obs=True, architecture="bayes_kappa", hidden=8)
    perturb(model, 0.1)
    assert model.autoregressive
    obs, act = -torch.rand(2, 6, 1) * 3, torch.randint(0, 3, (2, 6))
    td = model.filter(obs, act)
    assert td["obs_loglik"].shape == (2, 6, 4) and td["is_first"][:, 0].all() and not td["is_first"][:, 1:].any()
    prior, post = model.initial_posterior(obs[:, 0])
    for t in range(1, 6):
        prior, post = model.step(post, act[:, t - 1], obs[:, t], prev_observation=obs[:, t - 1])
        torch.testing.assert_close(post, td["posterior_belief"][:, t], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="prev_observation"):
        model.step(post, act[:, 0], obs[:, 1])
    # a mid-trial slice with the previous observation/action equals the full filter
    sliced = model.filter(obs[:, 2:], act[:, 2:], initial_prior=td["prior_belief"][:, 2],
                          prev_observation=obs[:, 1], prev_action=act[:, 1])
    torch.testing.assert_close(sliced["posterior_belief"], td["posterior_belief"][:, 2:], atol=1e-5, rtol=1e-5)
    gen = model.generate(act, torch.Generator().manual_seed(0))
    assert gen["observation"].shape == (2, 6, 1) and (gen["observation"] <= 0).all()


def test_generate_with_true_model_matches_observation_marginals():
    true = BridgeModel()
    model = bridge("bayes")
    model.load_discrete_model(true)
    batch, length = 4000, 4
    act = torch.zeros(batch, length, dtype=torch.int64)
    act[:, 1] = 2
    sim = model.generate(act, torch.Generator().manual_seed(0))
    assert sim["observation"].dtype == torch.int64 and sim["state"].shape == (batch, length)
    marginal = true.initial_belief
    for t in range(length):
        if t > 0:
            marginal = marginal @ true.transition[act[0, t - 1]]
        expected = marginal @ true.observation_matrix
        freq = torch.bincount(sim["observation"][:, t], minlength=3).float() / batch
        torch.testing.assert_close(freq, expected, atol=0.03, rtol=0)
    # temporal structure: P(o_0 = 0, o_1 = 0) under the true chain (state mode) vs simulation
    joint = torch.einsum("s,s,st,t->", true.initial_belief, true.observation_matrix[:, 0], true.transition[0],
                         true.observation_matrix[:, 0])
    sim_joint = ((sim["observation"][:, 0] == 0) & (sim["observation"][:, 1] == 0)).float().mean()
    assert abs(sim_joint.item() - joint.item()) < 0.03


def test_gaussian_dbmm_filter_and_generate():
    model = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", obs_dim=1,
                       architecture="gated", hidden=8)
    obs, act = torch.randn(3, 5, 1), torch.rand(3, 5, 1)
    td = model.filter(obs, act)
    assert td["posterior_belief"].shape == (3, 5, 2) and (td["posterior_belief"][..., 1] > 0).all()
    prior, post = model.initial_posterior(obs[:, 0])
    prior, post = model.step(post, act[:, 0], obs[:, 1])
    torch.testing.assert_close(post, td["posterior_belief"][:, 1])
    assert model.generate(act)["observation"].shape == (3, 5, 1)


def test_bad_input_names_the_key():
    model = bridge("gated")
    obs, act = bridge_data(2, 5)
    with pytest.raises(ValueError, match="observation"):
        model.filter(obs.float(), act)
    with pytest.raises(ValueError, match="observation"):
        model.filter(obs + 3, act)
    with pytest.raises(ValueError, match="action"):
        model.filter(obs, act[:, :4])
    with pytest.raises(ValueError, match="action"):
        model.filter(obs, act.float())
    with pytest.raises(ValueError, match="mask"):
        model.filter(obs, act, mask=torch.ones(2, 5))
    cont = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", hidden=8)
    bad = torch.randn(2, 5, 1)
    bad[0, 2] = float("nan")
    with pytest.raises(ValueError, match="observation"):
        cont.filter(bad, torch.rand(2, 5, 1))
    with pytest.raises(ValueError, match="architecture"):
        bridge("transformer")


def test_no_residual_model_is_the_bayes_filter_of_its_own_hmm():
    model = bridge("bayes_kappa", residual=False)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert not any("residual" in n or "trunk" in n for n in trainable)
    with torch.no_grad():
        model.transition.module.matrix_logits.normal_()
    obs, act = bridge_data(4, 12, seed=11)
    td = model.filter(obs, act)
    kappa = model.observation.module.enumerated_loglik(obs)  # [B, L, K]
    matrices = model.transition.module.matrices()
    log_b = torch.log(model.initial_prior((4,)))
    for t in range(12):
        if t > 0:
            log_b = torch.log(predict(log_b.exp(), matrices, act[:, t - 1]))
        log_b, _ = bayes_update(log_b, kappa[:, t])
        torch.testing.assert_close(td["posterior_belief"][:, t], log_b.exp(), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="residual"):
        bridge("gated", residual=False)


@pytest.mark.parametrize("kwargs", [
    dict(belief="categorical", n_states=5, n_actions=4, observation="categorical", n_observations=3,
         architecture="bayes_kappa", hidden=8),
    dict(belief="categorical", n_states=4, n_actions=3, observation="truncated_student_t", obs_upper_bound=2.0,
         autoregressive_obs=True, architecture="gated", hidden=8),
    dict(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", architecture="mlp",
         obs_mean="identity", inference_architecture="kalman", hidden=8),
])
def test_build_kwargs_rebuild_an_identical_architecture(kwargs):
    import json
    model = build_dbmm(**kwargs)
    rebuilt = build_dbmm(**json.loads(json.dumps(model.build_kwargs)))
    assert model.build_kwargs == rebuilt.build_kwargs
    assert {k: v.shape for k, v in model.state_dict().items()} == {k: v.shape for k, v in rebuilt.state_dict().items()}
    rebuilt.load_state_dict(model.state_dict())
    assert model.build_kwargs["hidden"] == 8 and model.build_kwargs["architecture"] == kwargs["architecture"]
    assert model.device == torch.device("cpu") and model.dtype == torch.float32
    assert model.double().dtype == torch.float64
