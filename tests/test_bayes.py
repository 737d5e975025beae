"""Known-model inference (envs.inference) against brute-force enumeration and the envs."""
import itertools
import math

import pytest
import torch

from envs.inference import (
    bayes_update,
    exact_filter,
    exact_filter_step,
    forward_loglik,
    log_predict,
    predict,
    sample_trajectory,
)
from envs.models import DiscretePOMDP


class _TableModel(DiscretePOMDP):
    """A random finite POMDP with a categorical observation table."""

    def __init__(self, n_states=3, n_actions=2, n_obs=3, seed=0):
        g = torch.Generator().manual_seed(seed)
        self.transition = torch.softmax(torch.randn(n_actions, n_states, n_states, generator=g, dtype=torch.float64), -1)
        self.initial_belief = torch.softmax(torch.randn(n_states, generator=g, dtype=torch.float64), -1)
        self.emission = torch.softmax(torch.randn(n_states, n_obs, generator=g, dtype=torch.float64), -1)

    def obs_loglik(self, observation, prev_observation=None, prev_action=None, is_first=None):
        return torch.log(self.emission[:, observation]).movedim(0, -1)

    def sample_observation(self, state, prev_observation, prev_action, is_first, generator=None):
        raise NotImplementedError


def _brute_force(model, obs, act, observed=None):
    """Per-step log-evidence and filtered beliefs by summing over all state paths; a missing
    observation (``observed[t]`` False) contributes no likelihood factor."""
    n = model.n_states
    observed = [True] * len(obs) if observed is None else observed
    totals, beliefs = [], []
    for length in range(1, len(obs) + 1):
        joint = torch.zeros(n, dtype=torch.float64)
        for path in itertools.product(range(n), repeat=length):
            p = model.initial_belief[path[0]] * (model.emission[path[0], obs[0]] if observed[0] else 1.0)
            for t in range(1, length):
                p = p * model.transition[act[t - 1], path[t - 1], path[t]]
                if observed[t]:
                    p = p * model.emission[path[t], obs[t]]
            joint[path[-1]] += float(p)
        totals.append(math.log(float(joint.sum())))
        beliefs.append(joint / joint.sum())
    evidence = [totals[0]] + [totals[t] - totals[t - 1] for t in range(1, len(totals))]
    return evidence, torch.stack(beliefs)


def _brute_force_loglik(model, obs, act):
    return _brute_force(model, obs, act)[0]


def test_forward_loglik_matches_enumeration():
    model = _TableModel()
    g = torch.Generator().manual_seed(1)
    obs = torch.randint(0, 3, (4, 5), generator=g)
    act = torch.randint(0, 2, (4, 5), generator=g)
    result = forward_loglik(model, obs, act)
    for b in range(4):
        expected = _brute_force_loglik(model, obs[b].tolist(), act[b].tolist())
        torch.testing.assert_close(result[b], torch.tensor(expected, dtype=result.dtype), rtol=1e-9, atol=1e-9)


def test_forward_loglik_mask_zeroes_padding():
    model = _TableModel()
    obs = torch.zeros(2, 4, dtype=torch.long)
    act = torch.zeros(2, 4, dtype=torch.long)
    mask = torch.tensor([[True, True, False, False], [True, True, True, True]])
    result = forward_loglik(model, obs, act, mask)
    assert torch.all(result[0, 2:] == 0)
    torch.testing.assert_close(result[0, :2], result[1, :2])


def test_bayes_update_is_normalised_and_handles_zeros():
    prior = torch.tensor([[0.5, 0.5, 0.0], [0.2, 0.3, 0.5]], dtype=torch.float64)
    lik = torch.tensor([[0.1, 0.0, 0.9], [0.3, 0.3, 0.4]], dtype=torch.float64)
    log_post, log_ev = bayes_update(torch.log(prior), torch.log(lik))
    post = log_post.exp()
    expected = prior * lik / (prior * lik).sum(-1, keepdim=True)
    torch.testing.assert_close(post, expected)
    torch.testing.assert_close(log_ev.exp(), (prior * lik).sum(-1))
    assert torch.isfinite(log_ev).all()


def test_predict_and_log_predict_agree():
    model = _TableModel(n_states=4, n_actions=3)
    belief = torch.softmax(torch.randn(6, 4, dtype=torch.float64), -1)
    action = torch.tensor([0, 1, 2, 0, 1, 2])
    direct = torch.stack([belief[i] @ model.transition[action[i]] for i in range(6)])
    torch.testing.assert_close(predict(belief, model.transition, action), direct)
    torch.testing.assert_close(log_predict(belief.log(), model.transition.log(), action).exp(), direct)


def test_exact_filter_with_missing_observations_matches_enumeration():
    model = _TableModel(n_states=3, n_actions=2, n_obs=3, seed=3)
    g = torch.Generator().manual_seed(4)
    obs = torch.randint(0, 3, (5, 6), generator=g)
    act = torch.randint(0, 2, (5, 6), generator=g)
    observed = torch.rand(5, 6, generator=g) < 0.6
    observed[0] = torch.tensor([False, True, False, False, True, True])  # a missing o_0 too
    placeholder = torch.where(observed, obs, torch.full_like(obs, -7))  # never evaluated
    result = exact_filter(model, placeholder, act, observed=observed)
    for b in range(5):
        evidence, beliefs = _brute_force(model, obs[b].tolist(), act[b].tolist(), observed[b].tolist())
        torch.testing.assert_close(result.log_evidence[b], torch.tensor(evidence, dtype=torch.float64))
        torch.testing.assert_close(result.filtered[b], beliefs)
    missing = ~observed
    assert bool((result.log_evidence[missing] == 0).all())
    assert torch.equal(result.filtered[missing], result.predicted[missing])
    torch.testing.assert_close(result.predicted[:, 0], model.initial_belief.expand(5, -1))
    torch.testing.assert_close(forward_loglik(model, placeholder, act, observed=observed), result.log_evidence)
    # Padding is "not observed" too, and the two masks combine.
    mask = torch.ones(5, 6, dtype=torch.bool)
    mask[:, 4:] = False
    both = exact_filter(model, placeholder, act, mask, observed=observed)
    torch.testing.assert_close(both.log_evidence[:, :4], result.log_evidence[:, :4])
    assert bool((both.log_evidence[:, 4:] == 0).all())


def test_exact_filter_bad_input():
    model = _TableModel()
    obs = torch.zeros(2, 4, dtype=torch.long)
    with pytest.raises(ValueError, match="'observed'"):
        exact_filter(model, obs, obs, observed=torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="'action'"):
        exact_filter(model, obs, obs[:, :2])
    from envs.railway import RailwayModel

    railway = RailwayModel()
    z = -torch.ones(1, 3, 1)
    with pytest.raises(ValueError, match="step 2 follows a missing one"):
        exact_filter(railway, z, torch.zeros(1, 3, dtype=torch.long), observed=torch.tensor([[True, False, True]]))


@pytest.mark.parametrize("name", ["bridge", "railway"])
def test_exact_filter_reproduces_the_env_belief_bit_for_bit(name):
    from dbmm_rl.training.policies import UniformRandomPolicy
    from envs.bridge import BridgeMaintenanceEnv
    from envs.railway import RailwayMaintenanceEnv

    env_cls = BridgeMaintenanceEnv if name == "bridge" else RailwayMaintenanceEnv
    env = env_cls(batch_size=(6,), seed=5, ground_truth=True)
    td = env.rollout(env.horizon, UniformRandomPolicy(env.action_spec, seed=6), break_when_any_done=False)
    obs = torch.cat([td["observation"], td["next", "observation"][:, -1:]], 1)
    belief = torch.cat([td["exact_belief"], td["next", "exact_belief"][:, -1:]], 1)
    result = exact_filter(env.model, obs, td["action"])
    assert torch.equal(result.filtered, belief)
    # One online step is the same function.
    ev, b1, _ = exact_filter_step(env.model, belief[:, 0], obs[:, 1], obs[:, 0], td["action"][:, 0])
    assert torch.equal(b1, belief[:, 1]) and torch.equal(ev, result.log_evidence[:, 1])


@pytest.mark.parametrize("name", ["bridge", "railway", "continuous"])
def test_sample_trajectory_makes_the_env_draws(name):
    """Same seed, same actions: sample_trajectory reproduces an env rollout's states and observations."""
    from dbmm_rl.training.policies import UniformRandomPolicy
    from envs.bridge import BridgeMaintenanceEnv
    from envs.continuous import ContinuousMaintenanceEnv
    from envs.railway import RailwayMaintenanceEnv

    env_cls = {"bridge": BridgeMaintenanceEnv, "railway": RailwayMaintenanceEnv,
               "continuous": ContinuousMaintenanceEnv}[name]
    env = env_cls(batch_size=(7,), seed=11, ground_truth=True)
    td = env.rollout(20, UniformRandomPolicy(env.action_spec, seed=12), break_when_any_done=False)
    traj = sample_trajectory(env.model, td["action"], torch.Generator().manual_seed(11))
    assert traj.batch_size == (7, 20)
    assert torch.equal(traj["state"], td["state"]) and torch.equal(traj["observation"], td["observation"])
    assert torch.equal(traj["action"], td["action"])
    # A TensorDict policy with its own generator gives the same trial as the env rollout.
    policy = UniformRandomPolicy(env.action_spec, seed=12)
    traj = sample_trajectory(env.model, policy, torch.Generator().manual_seed(11), n=7, length=20)
    assert torch.equal(traj["action"], td["action"]) and torch.equal(traj["observation"], td["observation"])


def test_sample_trajectory_policy_sees_observations_and_validates():
    from envs.bridge import BridgeModel

    seen = []

    def policy(observation, t, g):
        seen.append((t, observation.clone()))
        return torch.full((observation.shape[0],), 3, dtype=torch.int64)  # replace: back to state 0

    traj = sample_trajectory(BridgeModel(), policy, torch.Generator().manual_seed(0), n=5, length=4)
    assert [t for t, _ in seen] == [0, 1, 2, 3]
    assert all(torch.equal(o, traj["observation"][:, t]) for t, o in seen)
    assert bool((traj["action"] == 3).all())
    with pytest.raises(ValueError, match="positive n and length"):
        sample_trajectory(BridgeModel(), policy, None, n=5)
    with pytest.raises(ValueError, match="disagree"):
        sample_trajectory(BridgeModel(), torch.zeros(2, 3, dtype=torch.long), None, n=4)


def test_simulate_observations_is_sample_trajectory():
    from dbmm_rl.training.train import simulate_observations
    from envs.railway import RailwayModel

    action = torch.randint(0, 3, (4, 9), generator=torch.Generator().manual_seed(1))
    got = simulate_observations(RailwayModel(), action, torch.Generator().manual_seed(2))
    want = sample_trajectory(RailwayModel(), action, torch.Generator().manual_seed(2))["observation"]
    assert torch.equal(got, want) and got.shape == (4, 9, 1)
