"""T_ω, Q_ψ, κ as TensorDictModules: keys, shapes, and the structured parameterisations against
independent computations."""
import pytest
import torch
from tensordict import TensorDict

from envs.inference import bayes_update, predict
from dbmm_rl.model.beliefs import CategoricalBelief, GaussianBelief
from dbmm_rl.model.inference import InferenceConfig, make_inference
from dbmm_rl.model.observation import ObservationConfig, make_observation
from dbmm_rl.model.transition import TransitionConfig, make_transition


K, A, O = 5, 4, 3


def _probs(*shape, seed=0):
    return torch.softmax(torch.randn(*shape, generator=torch.Generator().manual_seed(seed)), -1)


@pytest.mark.parametrize("arch", ["mlp", "gated", "bayes"])
def test_transition_keys_shapes_and_simplex(arch):
    fam = CategoricalBelief(K)
    module = make_transition(fam, n_actions=A, config=TransitionConfig(arch, hidden=16),
                             belief_key="b", action_key=("agent", "a"), out_key="bt")
    td = TensorDict({"b": _probs(7, 3, K), ("agent", "a"): torch.randint(0, A, (7, 3))}, [7, 3])
    module(td)
    assert td["bt"].shape == (7, 3, K)
    torch.testing.assert_close(td["bt"].sum(-1), torch.ones(7, 3))
    assert (td["bt"] >= 0).all()


def test_gated_transition_matches_explicit_formula():
    fam = CategoricalBelief(K)
    net = make_transition(fam, n_actions=A, config=TransitionConfig("gated", hidden=8)).module
    b, a = _probs(6, K), torch.randint(0, A, (6,))
    x = torch.cat([b, torch.nn.functional.one_hot(a, A).float()], -1)
    w = torch.cat([net.w_belief, net.w_context], 0)  # [K + A, 2H + K]
    z = x @ w + net.b_in
    h = 8
    gate = torch.sigmoid(torch.relu(z[:, :h]) @ net.w_gate + net.b_gate)
    proposal = torch.relu(z[:, h:2 * h]) @ net.w_prop + net.b_prop
    logits = (1 - gate) * z[:, 2 * h:] + gate * proposal
    torch.testing.assert_close(net(b, a), torch.softmax(logits, -1))


def test_bayes_transition_is_markov_prediction_at_init():
    fam = CategoricalBelief(K)
    net = make_transition(fam, n_actions=A, config=TransitionConfig("bayes", hidden=8)).module
    with torch.no_grad():
        net.matrix_logits.normal_()
    b, a = _probs(6, K), torch.randint(0, A, (6,))
    torch.testing.assert_close(net(b, a), predict(b, net.matrices(), a))


@pytest.mark.parametrize("arch", ["bayes", "bayes_kappa"])
def test_bayes_inference_at_init(arch):
    fam = CategoricalBelief(K)
    module = make_inference(fam, n_observations=O, config=InferenceConfig(arch, hidden=8))
    prior, obs = _probs(6, K), torch.randint(0, O, (6,))
    td = TensorDict({"prior_belief": prior, "observation": obs}, [6])
    loglik = torch.log_softmax(torch.randn(6, K), -1)
    if arch == "bayes_kappa":
        assert "obs_loglik" in module.in_keys
        td["obs_loglik"] = loglik
        expected = bayes_update(torch.log(prior), loglik)[0].exp()
    else:
        expected = prior  # g_ψ = 0: the posterior is the prior until g_ψ learns log p(o|s)
    module(td)
    torch.testing.assert_close(td["posterior_belief"], expected)


def test_autoregressive_inference_needs_prev_observation():
    fam = CategoricalBelief(4)
    module = make_inference(fam, obs_dim=1, autoregressive=True, config=InferenceConfig("mlp", hidden=8))
    assert module.in_keys == ["prior_belief", "observation", "prev_observation", "is_first"]
    with pytest.raises(ValueError, match="prev_observation"):
        module.module(_probs(3, 4), -torch.rand(3, 1))
    td = TensorDict({"prior_belief": _probs(3, 4), "observation": -torch.rand(3, 1),
                     "prev_observation": -torch.rand(3, 1), "is_first": torch.tensor([True, False, False])}, [3])
    assert module(td)["posterior_belief"].shape == (3, 4)


def test_gaussian_networks_shapes_positive_scale():
    fam = GaussianBelief(2)
    t = make_transition(fam, action_dim=1, config=TransitionConfig("gated", hidden=8))
    q = make_inference(fam, obs_dim=1, config=InferenceConfig("mlp", hidden=8))
    b = torch.cat([torch.randn(5, 2), torch.rand(5, 2) + 0.1], -1)
    td = TensorDict({"posterior_belief": b, "action": torch.rand(5, 1), "observation": torch.randn(5, 1)}, [5])
    q(t(td))
    for key in ("prior_belief", "posterior_belief"):
        assert td[key].shape == (5, 4)
        assert (td[key][:, 2:] > 0).all()
    with pytest.raises(ValueError, match="architecture"):
        make_transition(fam, action_dim=1, config=TransitionConfig("bayes"))


def test_categorical_kappa_is_normalised_over_observations():
    fam = CategoricalBelief(K)
    kappa = make_observation(fam, ObservationConfig("categorical", hidden=8), n_observations=O)
    table = torch.stack([kappa.module.enumerated_loglik(torch.full((1,), o)) for o in range(O)], -1)  # [1, K, O]
    torch.testing.assert_close(table.exp().sum(-1), torch.ones(1, K))
    td = TensorDict({"observation": torch.randint(0, O, (4, 6))}, [4, 6])
    assert kappa(td)["obs_loglik"].shape == (4, 6, K)


@pytest.mark.parametrize("family", ["truncated_normal", "truncated_student_t"])
def test_truncated_kappa_matches_distribution_and_enumeration(family):
    from envs.distributions import TruncatedNormal, TruncatedStudentT

    fam = CategoricalBelief(4)
    net = make_observation(fam, ObservationConfig(family, hidden=8, obs_upper_bound=0.0, autoregressive=True),
                           obs_dim=1, n_actions=3).module
    obs, prev = -torch.rand(6, 1), -torch.rand(6, 1)
    act, first = torch.randint(0, 3, (6,)), torch.tensor([True, False, False, False, True, False])
    enumerated = net.enumerated_loglik(obs, prev, act, first)  # [6, 4]
    for s in range(4):
        state = torch.full((6,), s)
        direct = net.loglik(obs, state, prev, act, first)
        torch.testing.assert_close(enumerated[:, s], direct)
    # the first state's law, recomputed by hand from the network's raw outputs
    raw = net._raw(net.w_state[0], net._context(prev, act, first))
    skip = (1 - first.float()) * net.ar_coef[0, act] * prev[:, 0]
    loc = raw[:, 0] + skip
    scale = torch.nn.functional.softplus(raw[:, 1]) + 1e-3
    if family == "truncated_normal":
        ref = TruncatedNormal(loc, scale, torch.tensor(0.0)).log_prob(obs[:, 0])
    else:
        df = 1 + torch.nn.functional.softplus(raw[:, 2])
        ref = TruncatedStudentT(df, loc, scale, torch.tensor(0.0)).log_prob(obs[:, 0])
    torch.testing.assert_close(enumerated[:, 0], ref)
    with pytest.raises(ValueError, match="observation"):
        net(torch.rand(6, 1) + 0.1, prev, act, first)  # above the upper bound


def test_bad_inputs_name_the_key():
    fam = CategoricalBelief(K)
    t = make_transition(fam, n_actions=A).module
    with pytest.raises(ValueError, match="action"):
        t(_probs(2, K), torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match="action"):
        t(_probs(2, K), torch.tensor([0, A]))
    with pytest.raises(ValueError, match="posterior_belief"):
        t(torch.ones(2, K), torch.tensor([0, 1]))


def test_structured_initialisations():
    from dbmm_rl.model.dbmm import build_dbmm

    model = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=O,
                       architecture="bayes_kappa", hidden=8, matrix_init="deteriorating", obs_init="ordinal")
    table = model.observation.module.enumerated_loglik(torch.arange(O)).T.exp()  # [K, O]
    torch.testing.assert_close(table.sum(-1), torch.ones(K))
    # state k emits mostly the level nearest k·(O−1)/(K−1) = 0, .5, 1, 1.5, 2 (ties: the lower)
    assert table.argmax(-1).tolist() == [0, 0, 1, 1, 2]
    m = model.transition.module.matrices()
    assert torch.allclose(torch.tril(m[0], -1), torch.zeros(K, K), atol=2e-3)  # only moves down the chain
    assert m[0, -1, -1] > 0.99
    with pytest.raises(ValueError, match="obs_init"):
        build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=O,
                   obs_init="clever")
