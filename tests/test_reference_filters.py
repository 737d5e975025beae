"""Reference filters against independent computations.

- ExactBayesFilter vs brute-force enumeration over all state paths (numpy, float64) on a random
  POMDP whose observation law depends on the previous observation, the previous action and on
  whether it is the first observation (so every argument of ``obs_loglik`` is exercised), and
  on the bridge env (also against the env's own ``exact_belief``).
- ParticleFilter and EnsembleKalmanFilter vs a closed-form Kalman filter on a linear-Gaussian
  model; EnKF vs the particle filter on the continuous benchmark.
- Partial resets, SerialEnv (inner and outer; ParallelEnv runs the same transform code per worker
  or on the stacked batch, and is left out for the test-time budget: its spawn costs 13-40 s here),
  specs, bad input.
"""
import itertools

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from dbmm_rl.benchmarks.reference_filters import (
    EnsembleKalmanFilter,
    ExactBayesFilter,
    ParticleFilter,
    ParticleFilterConfig,
    systematic_resample,
)
from envs._base import BatchedPOMDPEnv
from envs.bridge import BridgeMaintenanceEnv
from envs.continuous import ContinuousMaintenanceEnv
from envs.models import ContinuousPOMDP, DiscretePOMDP

# ------------------------------------------------------------------------------------ models


class _ARTableModel(DiscretePOMDP):
    """Random finite POMDP; p(o_t | s_t, a_{t-1}, o_{t-1}) is a table, with its own first-step law."""

    def __init__(self, n_states=3, n_actions=2, n_obs=3, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.transition = torch.softmax(2 * torch.randn(n_actions, n_states, n_states, generator=g), -1)
        self.initial_belief = torch.softmax(torch.randn(n_states, generator=g), -1)
        self.emission_first = torch.softmax(2 * torch.randn(n_states, n_obs, generator=g), -1)  # [S, O]
        self.emission = torch.softmax(2 * torch.randn(n_actions, n_obs, n_states, n_obs, generator=g), -1)
        self.n_obs = n_obs

    def _table(self, prev_observation, prev_action, is_first):  # -> [..., S, O]
        if prev_action is None:
            return self.emission_first.expand(*is_first.shape, -1, -1)
        table = self.emission[prev_action, prev_observation]
        return torch.where(is_first[..., None, None], self.emission_first, table)

    def obs_loglik(self, observation, prev_observation=None, prev_action=None, is_first=None):
        table = self._table(prev_observation, prev_action, is_first)
        index = observation[..., None, None].expand(*observation.shape, table.shape[-2], 1)
        return torch.log(table.gather(-1, index)).squeeze(-1)

    def sample_observation(self, state, prev_observation, prev_action, is_first, generator=None):
        table = self._table(prev_observation, prev_action, is_first)
        probs = table.gather(-2, state[..., None, None].expand(*state.shape, 1, table.shape[-1])).squeeze(-2)
        return torch.multinomial(probs.reshape(-1, self.n_obs), 1, generator=generator).reshape(state.shape)


class _TableEnv(BatchedPOMDPEnv):
    def __init__(self, model=None, batch_size=(4,), seed=0, ground_truth=True):
        super().__init__(_ARTableModel() if model is None else model, horizon=50, batch_size=batch_size, seed=seed,
                         ground_truth=ground_truth)

    def _observation_leaf_spec(self):
        return Categorical(self.model.n_obs, shape=(), dtype=torch.int64)

    def _reward(self, state, action):
        return torch.zeros(state.shape[0], 1)


class _LinearGaussianModel(ContinuousPOMDP):
    """s_0 ~ N(m0, p0²); s' = α s + β a + c + q ε; o = s + r η."""

    m0, p0, alpha, beta, c, q, r = 0.5, 0.4, 0.9, 0.5, 0.1, 0.2, 0.3

    def sample_initial_state(self, shape, generator=None):
        return self.m0 + self.p0 * torch.randn(*shape, 1, generator=generator)

    def transition_mean_std(self, state, action):
        return self.alpha * state + self.beta * action + self.c, torch.full_like(state, self.q)

    def obs_std(self, state):
        return torch.full_like(state, self.r)

    def obs_loglik(self, observation, state):
        return torch.distributions.Normal(state, self.r).log_prob(observation)

    def sample_observation(self, state, generator=None):
        return state + self.r * torch.randn(state.shape, generator=generator)


class _LinearGaussianEnv(BatchedPOMDPEnv):
    def __init__(self, batch_size=(4,), seed=0):
        super().__init__(_LinearGaussianModel(), horizon=50, batch_size=batch_size, seed=seed)

    def _observation_leaf_spec(self):
        from torchrl.data import Unbounded
        return Unbounded(shape=(1,), dtype=torch.float32)

    def _action_leaf_spec(self):
        return Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32)

    def _reward(self, state, action):
        return torch.zeros(state.shape[0], 1)


def _random_policy(action_spec, seed=0):
    g = torch.Generator().manual_seed(seed)

    def policy(td):
        if isinstance(action_spec, Categorical):
            action = torch.randint(action_spec.space.n, action_spec.shape, generator=g)
        else:
            action = torch.rand(action_spec.shape, generator=g)
        return td.set("action", action)

    return policy


# --------------------------------------------------------------------- independent references


def _brute_force_posteriors(model, obs, act):
    """p(s_t | o_0..o_t, a_0..a_{t-1}) for every t, by summing over all state paths (float64).

    ``model`` must expose tables: ``initial_belief``, ``transition``, and either
    ``emission_first``/``emission`` (_ARTableModel) or ``observation_matrix`` (bridge).
    """
    init = model.initial_belief.double().numpy()
    trans = model.transition.double().numpy()
    if hasattr(model, "emission_first"):
        first, em = model.emission_first.double().numpy(), model.emission.double().numpy()

        def lik(t, s):
            return first[s, obs[0]] if t == 0 else em[act[t - 1], obs[t - 1], s, obs[t]]
    else:
        table = model.observation_matrix.double().numpy()

        def lik(t, s):
            return table[s, obs[t]]
    n = init.shape[0]
    out = []
    for length in range(1, len(obs) + 1):
        paths = np.array(list(itertools.product(range(n), repeat=length)))  # [P, length]
        p = init[paths[:, 0]] * lik(0, paths[:, 0])
        for t in range(1, length):
            p = p * trans[act[t - 1], paths[:, t - 1], paths[:, t]] * lik(t, paths[:, t])
        marginal = np.bincount(paths[:, -1], weights=p, minlength=n)
        out.append(marginal / marginal.sum())
    return np.stack(out)


def _kalman(model, obs, act):
    """Closed-form Kalman filter means and stds ``[T]`` for _LinearGaussianModel."""
    m, P = model.m0, model.p0 ** 2
    means, stds = [], []
    for t in range(len(obs)):
        if t > 0:
            m = model.alpha * m + model.beta * act[t - 1] + model.c
            P = model.alpha ** 2 * P + model.q ** 2
        k = P / (P + model.r ** 2)
        m, P = m + k * (obs[t] - m), (1 - k) * P
        means.append(m)
        stds.append(np.sqrt(P))
    return np.array(means), np.array(stds)


def _rms(error):
    return float(np.sqrt(np.mean(np.square(error))))


def _trajectory(td, key):
    """Root values o_0..o_{T-1} plus the final ("next", key): ``[B, T+1, ...]``."""
    return torch.cat([td[key], td["next", key][:, -1:]], dim=1)


# --------------------------------------------------------------------------- exact filter


def test_exact_filter_matches_brute_force_on_autoregressive_model():
    env = TransformedEnv(_TableEnv(batch_size=(5,), seed=1), ExactBayesFilter(_ARTableModel()))
    td = env.rollout(5, _random_policy(env.action_spec, seed=2))
    beliefs = _trajectory(td, "bayes_belief")  # [B, 6, S]
    obs, act = _trajectory(td, "observation"), td["action"]
    for b in range(5):
        expected = _brute_force_posteriors(env.base_env.model, obs[b].tolist(), act[b].tolist())
        np.testing.assert_allclose(beliefs[b].numpy(), expected, atol=2e-5)
    # The env's own Bayes posterior (another model object, so the transform computes its own)
    # runs the same recursion: both must agree to the last bit.
    assert torch.equal(beliefs, _trajectory(td, "exact_belief"))


def test_exact_filter_on_bridge_matches_env_and_brute_force():
    from envs.bridge import BridgeModel

    base = BridgeMaintenanceEnv(batch_size=(16,), seed=3, ground_truth=True)
    env = TransformedEnv(base, ExactBayesFilter(BridgeModel()))  # its own model: computes, not reuses
    td = env.rollout(100, _random_policy(env.action_spec, seed=4))
    assert td.shape == (16, 100)
    assert torch.equal(td["bayes_belief"], td["exact_belief"])
    assert torch.equal(td["next", "bayes_belief"], td["next", "exact_belief"])
    obs, act = td["observation"][:, :6], td["action"][:, :6]
    for b in range(4):
        expected = _brute_force_posteriors(base.model, obs[b].tolist(), act[b].tolist())
        np.testing.assert_allclose(td["bayes_belief"][b, :6].numpy(), expected, atol=2e-5)


def test_exact_filter_on_railway_matches_env():
    from envs.railway import RailwayMaintenanceEnv

    # Railway's observation law is autoregressive with its own t = 0 law: this checks that the
    # transform feeds obs_loglik the previous observation, previous action and is_first.
    from envs.railway import RailwayModel

    base = RailwayMaintenanceEnv(batch_size=(8,), seed=17, ground_truth=True)
    env = TransformedEnv(base, ExactBayesFilter(RailwayModel()))
    td = env.rollout(50, _random_policy(env.action_spec, seed=18), break_when_any_done=False)
    assert torch.equal(td["bayes_belief"], td["exact_belief"])
    assert torch.equal(td["next", "bayes_belief"], td["next", "exact_belief"])


def test_exact_filter_reuses_the_env_belief_instead_of_computing_it_twice():
    from envs.bridge import BridgeModel

    def counting(model):
        calls = []
        original = model.obs_loglik
        model.obs_loglik = lambda *args, **kwargs: calls.append(1) or original(*args, **kwargs)
        return calls

    base = BridgeMaintenanceEnv(batch_size=(4,), seed=0, ground_truth=True)
    calls = counting(base.model)
    env = TransformedEnv(base, ExactBayesFilter(base.model))
    td = env.rollout(10, _random_policy(env.action_spec, seed=1))
    assert len(calls) == 11  # one Bayes update per reset/step: the env's, reused by the transform
    assert torch.equal(td["next", "bayes_belief"], td["next", "exact_belief"])
    other = TransformedEnv(BridgeMaintenanceEnv(batch_size=(4,), seed=0, ground_truth=True),
                           ExactBayesFilter(BridgeModel()))
    assert torch.equal(other.rollout(10, _random_policy(env.action_spec, seed=1))["next", "bayes_belief"],
                       td["next", "bayes_belief"])
    # Without ground truth the env computes nothing and the transform is the only computation.
    base = BridgeMaintenanceEnv(batch_size=(4,), seed=0)
    calls = counting(base.model)
    env = TransformedEnv(base, ExactBayesFilter(base.model))
    td2 = env.rollout(10, _random_policy(env.action_spec, seed=1))
    assert len(calls) == 11 and "exact_belief" not in td2["next"].keys()
    assert torch.equal(td2["next", "bayes_belief"], td["next", "bayes_belief"])


def test_filters_across_auto_resets_in_rollout():
    from envs.bridge import BridgeParams
    from envs.continuous import ContinuousParams

    from envs.bridge import BridgeModel

    base = BridgeMaintenanceEnv(BridgeParams(horizon=4), batch_size=(6,), seed=13, ground_truth=True)
    env = TransformedEnv(base, ExactBayesFilter(BridgeModel(BridgeParams(horizon=4))))
    td = env.rollout(11, _random_policy(env.action_spec, seed=14), break_when_any_done=False)
    assert bool(td["next", "done"].any())
    assert torch.equal(td["bayes_belief"], td["exact_belief"])
    # Bridge resets to state 0 with certainty: every trial's first belief is [1, 0, 0, 0, 0].
    first = td["step_count"].squeeze(-1) == 0
    assert int(first.sum()) == 18  # t = 0, 4, 8 for 6 envs
    expected = torch.zeros(18, 5).index_fill_(1, torch.tensor([0]), 1.0)
    torch.testing.assert_close(td["bayes_belief"][first], expected, atol=1e-6, rtol=0)

    cont = ContinuousMaintenanceEnv(ContinuousParams(horizon=4), batch_size=(3,), seed=15)
    env = TransformedEnv(cont, ParticleFilter(cont.model, particles=200))
    td = env.rollout(9, _random_policy(env.action_spec, seed=16), break_when_any_done=False)
    first = td["step_count"].squeeze(-1) == 0
    assert int(first.sum()) == 9  # t = 0, 4, 8 for 3 envs
    torch.testing.assert_close(td["pf_belief"][first][:, 0], torch.ones(9), atol=1e-4, rtol=0)
    assert bool((td["pf_belief"][~first][:, 1] > 1e-3).all())  # later beliefs have spread


def test_exact_filter_partial_reset():
    model = _ARTableModel()
    env = TransformedEnv(_TableEnv(model, batch_size=(4,), seed=5), ExactBayesFilter(model))
    policy = _random_policy(env.action_spec, seed=6)
    td = env.reset()
    history_obs = [[o] for o in td["observation"].tolist()]
    history_act = [[] for _ in range(4)]
    for _ in range(3):
        td = env.step(policy(td))
        for b in range(4):
            history_act[b].append(td["action"][b].item())
            history_obs[b].append(td["next", "observation"][b].item())
        td = step_mdp(td)
    before = td["bayes_belief"].clone()
    mask = torch.tensor([True, False, True, False])
    td.set("_reset", mask.unsqueeze(-1))
    td = env.reset(td)
    torch.testing.assert_close(td["bayes_belief"][~mask], before[~mask])
    for b in mask.nonzero().squeeze(-1).tolist():
        history_obs[b], history_act[b] = [td["observation"][b].item()], []
    for _ in range(2):
        td = env.step(policy(td))
        for b in range(4):
            history_act[b].append(td["action"][b].item())
            history_obs[b].append(td["next", "observation"][b].item())
        td = step_mdp(td)
    for b in range(4):
        expected = _brute_force_posteriors(model, history_obs[b], history_act[b])[-1]
        np.testing.assert_allclose(td["bayes_belief"][b].numpy(), expected, atol=2e-5)
    torch.testing.assert_close(td["bayes_belief"], td["exact_belief"], atol=1e-5, rtol=0)


def _make_table_env_with_filter():
    model = _ARTableModel()
    return TransformedEnv(_TableEnv(model, batch_size=(3,), seed=7), ExactBayesFilter(model))


def _make_table_env():
    return _TableEnv(batch_size=(3,), seed=7)


def test_exact_filter_in_serial_env_inner_and_outer():
    model = _ARTableModel()
    inner = SerialEnv(2, _make_table_env_with_filter)
    outer = TransformedEnv(SerialEnv(2, _make_table_env), ExactBayesFilter(model))
    for env in (inner, outer):
        env.set_seed(11)
        td = env.rollout(4, _random_policy(env.action_spec, seed=8))
        assert td.shape == (2, 3, 4)
        beliefs = torch.cat([td["bayes_belief"], td["next", "bayes_belief"][..., -1:, :]], dim=-2)
        obs = torch.cat([td["observation"], td["next", "observation"][..., -1:]], dim=-1)
        for i, b in itertools.product(range(2), range(3)):
            expected = _brute_force_posteriors(model, obs[i, b].tolist(), td["action"][i, b].tolist())
            np.testing.assert_allclose(beliefs[i, b].numpy(), expected, atol=2e-5)
        env.close()


def test_specs_pass_check_env_specs():
    bridge = BridgeMaintenanceEnv(batch_size=(3,), seed=0)
    check_env_specs(TransformedEnv(bridge, ExactBayesFilter(bridge.model)))
    cont = ContinuousMaintenanceEnv(batch_size=(3,), seed=0)
    env = TransformedEnv(cont, EnsembleKalmanFilter(cont.model, members=50))
    env.append_transform(ParticleFilter(cont.model, particles=100))
    check_env_specs(env)
    assert env.observation_spec["enkf_belief"].shape == (3, 2)
    assert env.observation_spec["pf_belief"].shape == (3, 2)


def test_exact_filter_bad_input():
    model = BridgeMaintenanceEnv(batch_size=(2,), seed=0).model
    filt = ExactBayesFilter(model)
    # Bridge starts in state 0 with certainty and O[0, 2] = 0: o_0 = 2 is impossible.
    with pytest.raises(ValueError, match="observation.*impossible"):
        filt._reset(TensorDict({}, [2]), TensorDict({"observation": torch.tensor([0, 2])}, [2]))
    root = TensorDict({"observation": torch.tensor([0, 0]), "action": torch.tensor([0, 0])}, [2])
    nxt = TensorDict({"observation": torch.tensor([1, 1])}, [2])
    with pytest.raises(ValueError, match="bayes_belief"):
        filt._step(root, nxt.clone())
    root["bayes_belief"] = torch.tensor([[1.0, 0, 0, 0, 0]] * 2)
    with pytest.raises(ValueError, match="action.*\\[0, 3\\]"):
        filt._step(root.clone().set("action", torch.tensor([0, 4])), nxt.clone())
    with pytest.raises(ValueError, match="action.*integer"):
        filt._step(root.clone().set("action", torch.tensor([0.0, 1.0])), nxt.clone())
    with pytest.raises(ValueError, match="DiscretePOMDP"):
        ExactBayesFilter(_LinearGaussianModel())


# -------------------------------------------------------------------- ensemble/particle filters


def _rollout_linear_gaussian(transforms, steps=10, batch=4, seed=0):
    env = TransformedEnv(_LinearGaussianEnv(batch_size=(batch,), seed=seed))
    for t in transforms:
        env.append_transform(t)
    td = env.rollout(steps, _random_policy(env.action_spec, seed=seed + 1))
    obs = _trajectory(td, "observation")[..., 0].double().numpy()
    act = td["action"][..., 0].double().numpy()
    kf = [_kalman(env.base_env.model, obs[b], act[b]) for b in range(batch)]
    return td, np.stack([m for m, _ in kf]), np.stack([s for _, s in kf])


@pytest.mark.parametrize("resample", ["always", "ess"])
def test_particle_filter_matches_kalman_filter(resample):
    model = _LinearGaussianModel()
    td, kf_mean, kf_std = _rollout_linear_gaussian([ParticleFilter(model, particles=20_000, resample=resample)])
    belief = _trajectory(td, "pf_belief").double().numpy()  # [B, T+1, 2]
    # Measured Monte Carlo RMS error at 2e4 particles: 0.0023 (mean), 0.0015 (std), shrinking as
    # 1/sqrt(N) with no bias down to 6e-4 at 3.2e5; the KF std is ≈ 0.19.
    assert _rms(belief[..., 0] - kf_mean) < 0.005
    assert _rms(belief[..., 1] - kf_std) < 0.0035


def test_enkf_matches_kalman_filter():
    model = _LinearGaussianModel()
    td, kf_mean, kf_std = _rollout_linear_gaussian([EnsembleKalmanFilter(model, members=4000)])
    belief = _trajectory(td, "enkf_belief").double().numpy()
    # Measured RMS error at 4000 members: 0.005 (mean), 0.002 (std), shrinking as 1/sqrt(M).
    assert _rms(belief[..., 0] - kf_mean) < 0.01
    assert _rms(belief[..., 1] - kf_std) < 0.005


def test_enkf_close_to_particle_filter_on_continuous_env():
    base = ContinuousMaintenanceEnv(batch_size=(4,), seed=21, ground_truth=True)
    env = TransformedEnv(base, EnsembleKalmanFilter(base.model, seed=1))
    env.append_transform(ParticleFilter(base.model, particles=20_000, seed=2))
    td = env.rollout(20, _random_policy(env.action_spec, seed=22))
    enkf, pf = _trajectory(td, "enkf_belief"), _trajectory(td, "pf_belief")
    state = _trajectory(td, "state")[..., 0]
    # docs/benchmarks.md: posterior sd ≈ 0.04, 1000-member EnKF within RMSE 0.002 of the exact mean.
    assert (enkf[..., 0] - pf[..., 0]).pow(2).mean().sqrt() < 0.006
    assert (enkf[:, 1:, 1] - pf[:, 1:, 1]).pow(2).mean().sqrt() < 0.005
    assert (pf[..., 0] - state).pow(2).mean() < (_trajectory(td, "observation")[..., 0] - state).pow(2).mean()


def test_ensemble_filters_partial_reset_and_seed():
    base = ContinuousMaintenanceEnv(batch_size=(4,), seed=31, ground_truth=True)
    model = base.model
    pf = ParticleFilter(model, particles=500, seed=5)
    env = TransformedEnv(base, pf)
    policy = _random_policy(env.action_spec, seed=32)
    td = env.reset()
    for _ in range(5):
        td = step_mdp(env.step(policy(td)))
    particles, weights, belief = pf.ensemble.clone(), pf.log_weights.clone(), td["pf_belief"].clone()
    mask = torch.tensor([False, True, False, True])
    td = env.reset(td.set("_reset", mask.unsqueeze(-1)))
    torch.testing.assert_close(pf.ensemble[~mask], particles[~mask])
    torch.testing.assert_close(pf.log_weights[~mask], weights[~mask])
    torch.testing.assert_close(td["pf_belief"][~mask], belief[~mask])
    # Reset rows start again from s_0 ~ N(1, 1e-5²).
    torch.testing.assert_close(td["pf_belief"][mask, 0], torch.ones(2), atol=1e-4, rtol=0)
    assert (pf.ensemble[mask] - 1).abs().max() < 1e-3
    # Same seed, same filter output.
    outs = []
    for _ in range(2):
        env = TransformedEnv(ContinuousMaintenanceEnv(batch_size=(2,), seed=3), ParticleFilter(model, particles=300))
        env.append_transform(EnsembleKalmanFilter(model, members=100))
        outs.append(env.rollout(5, _random_policy(env.action_spec, seed=4)))
    torch.testing.assert_close(outs[0]["next", "pf_belief"], outs[1]["next", "pf_belief"], atol=0, rtol=0)
    torch.testing.assert_close(outs[0]["next", "enkf_belief"], outs[1]["next", "enkf_belief"], atol=0, rtol=0)


def test_enkf_partial_reset():
    base = ContinuousMaintenanceEnv(batch_size=(3,), seed=41, ground_truth=True)
    enkf = EnsembleKalmanFilter(base.model, members=200)
    env = TransformedEnv(base, enkf)
    policy = _random_policy(env.action_spec, seed=42)
    td = env.reset()
    for _ in range(4):
        td = step_mdp(env.step(policy(td)))
    members = enkf.ensemble.clone()
    mask = torch.tensor([True, False, False])
    td = env.reset(td.set("_reset", mask.unsqueeze(-1)))
    torch.testing.assert_close(enkf.ensemble[~mask], members[~mask])
    assert (enkf.ensemble[mask] - 1).abs().max() < 1e-3


def test_ensemble_filters_bad_input():
    model = _LinearGaussianModel()
    for filt in (EnsembleKalmanFilter(model, members=10), ParticleFilter(model, particles=10)):
        with pytest.raises(ValueError, match="observation.*NaN"):
            filt._reset(TensorDict({}, [2]), TensorDict({"observation": torch.tensor([[0.0], [float("nan")]])}, [2]))
        with pytest.raises(ValueError, match="observation.*shape"):
            filt._reset(TensorDict({}, [2]), TensorDict({"observation": torch.zeros(2, 3)}, [2]))
        root = TensorDict({"observation": torch.zeros(2, 1), "action": torch.zeros(2, 1)}, [2])
        with pytest.raises(ValueError, match="reset"):
            filt._step(root, TensorDict({"observation": torch.zeros(2, 1)}, [2]))
        filt._reset(TensorDict({}, [2]), TensorDict({"observation": torch.zeros(2, 1)}, [2]))
        with pytest.raises(ValueError, match="action.*floating"):
            filt._step(root.clone().set("action", torch.zeros(2, 1, dtype=torch.int64)),
                       TensorDict({"observation": torch.zeros(2, 1)}, [2]))
    with pytest.raises(ValueError, match="particles"):
        ParticleFilter(model, particles=1)
    with pytest.raises(ValueError, match="resample"):
        ParticleFilterConfig(resample="sometimes")
    with pytest.raises(ValueError, match="unknown"):
        EnsembleKalmanFilter(model, member=10)
    with pytest.raises(ValueError, match="ContinuousPOMDP"):
        ParticleFilter(_ARTableModel())


def test_systematic_resample_counts():
    weights = torch.tensor([[0.5, 0.3, 0.2, 0.0], [0.0, 0.0, 0.0, 1.0], [0.1, 0.1, 0.1, 0.7]]).repeat(50, 1)
    n = 4
    idx = systematic_resample(torch.log(weights), torch.Generator().manual_seed(0))
    counts = torch.nn.functional.one_hot(idx, n).sum(1).double()  # [rows, N]
    expected = weights.double() * n
    # Systematic resampling gives floor or ceil of N·w copies, never a zero-weight particle.
    assert bool(((counts >= expected.floor()) & (counts <= expected.ceil())).all())
    assert bool((counts[weights == 0] == 0).all())
    # Unbiased: the mean count over many draws approaches N·w.
    many = systematic_resample(torch.log(weights[:1]).expand(20000, -1), torch.Generator().manual_seed(1))
    mean_counts = torch.nn.functional.one_hot(many, n).sum(1).double().mean(0)
    torch.testing.assert_close(mean_counts, expected[0], atol=0.02, rtol=0)
    # Same draws as a binary search of the points (u + k)/N in the CDF (an independent algorithm).
    log_w = 3 * torch.randn(5, 1000, generator=torch.Generator().manual_seed(2))
    idx = systematic_resample(log_w, torch.Generator().manual_seed(3)).numpy()
    u = torch.rand(5, 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64).numpy()
    w = np.exp(log_w.double().numpy())
    cdf = np.cumsum(w / w.sum(-1, keepdims=True), -1)
    for r in range(5):
        expected = np.searchsorted(cdf[r], (u[r] + np.arange(1000)) / 1000, side="right").clip(max=999)
        np.testing.assert_array_equal(idx[r], expected)


@pytest.mark.parametrize("cls, size", [(ParticleFilter, {"particles": 300}), (EnsembleKalmanFilter, {"members": 100})])
def test_ensemble_filter_on_an_evaluation_subset_equals_the_filter_of_those_trials(cls, size):
    # trials=k on a batch of n: rows < k are bit-identical to the same filter run on those k trials
    # alone (same seed, same draws); rows >= k are NaN.
    base = ContinuousMaintenanceEnv(batch_size=(5,), seed=51, ground_truth=True)
    td = base.rollout(6, _random_policy(base.action_spec, seed=52))
    obs = torch.cat([td["observation"][:, :1], td["next", "observation"]], 1)
    subset, alone = cls(base.model, seed=7, trials=2, **size), cls(base.model, seed=7, **size)
    outs = []
    for filt, rows in ((subset, 5), (alone, 2)):
        beliefs = [filt._reset(TensorDict({}, [rows]), TensorDict({"observation": obs[:rows, 0]}, [rows]))[filt.out_key]]
        for t in range(6):
            root = TensorDict({"observation": obs[:rows, t], "action": td["action"][:rows, t]}, [rows])
            beliefs.append(filt._step(root, TensorDict({"observation": obs[:rows, t + 1]}, [rows]))[filt.out_key])
        outs.append(torch.stack(beliefs, 1))
    torch.testing.assert_close(outs[0][:2], outs[1], atol=0, rtol=0)
    assert torch.isnan(outs[0][2:]).all() and subset.ensemble.shape[0] == 2
    with pytest.raises(ValueError, match="trials must be a positive int"):
        cls(base.model, trials=0, **size)
