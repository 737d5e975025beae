"""Bridge env and the BatchedPOMDPEnv base: physics, exact belief, reference figures, API.

The physics checks compare the env's samples with the paper's matrices (chi-square), and the
exact belief with a brute-force sum over all state paths written here in NumPy (not bayes.py).
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.data import Unbounded
from torchrl.envs.utils import check_env_specs

from dbmm_rl.training.policies import EpsilonDoNothingPolicy, UniformRandomPolicy
from envs._base import BatchedPOMDPEnv
from envs.bridge import BridgeMaintenanceEnv, BridgeModel, BridgeParams
from envs.inference import sample_trajectory
from envs.models import DiscretePOMDP

P = np.array(BridgeParams().transition)  # [A, S, S]
O = np.array(BridgeParams().observation)  # [S, O]
COST = np.array(BridgeParams().action_state_reward)  # [A, S]


def _rollout(batch, steps, seed=0, policy_cls=UniformRandomPolicy, **kwargs):
    env = BridgeMaintenanceEnv(batch_size=batch, seed=seed, ground_truth=True)
    policy = policy_cls(env.action_spec, seed=seed + 1, **kwargs)
    return env, env.rollout(steps, policy, break_when_any_done=False)


@pytest.fixture(scope="module")
def uniform_rollout():
    return _rollout(2048, 100)[1]


def _chi2_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    """Pooled chi-square p-value over the rows of ``counts`` [R, K] against ``probs`` [R, K]."""
    stat, dof = 0.0, 0
    for row_counts, row_probs in zip(counts, probs):
        n = row_counts.sum()
        if n < 200:
            continue
        assert row_counts[row_probs == 0].sum() == 0, "a zero-probability outcome was sampled"
        support = row_probs > 0
        expected = n * row_probs[support]
        stat += ((row_counts[support] - expected) ** 2 / expected).sum()
        dof += support.sum() - 1
    assert dof > 0
    return float(stats.chi2.sf(stat, dof))


def test_check_env_specs_and_keys():
    env = BridgeMaintenanceEnv(batch_size=4, seed=0, ground_truth=True)
    check_env_specs(env)
    assert env.n_states == 5 and env.n_actions == 4 and env.horizon == 100
    assert set(env.ground_truth_keys) == {"state", "exact_belief"}
    for key in env.ground_truth_keys:
        assert key in env.observation_spec.keys()
    assert isinstance(env.model, DiscretePOMDP)
    td = env.reset()
    assert td["observation"].dtype == torch.int64 and td["observation"].shape == (4,)
    assert td["exact_belief"].shape == (4, 5)
    assert td["state"].dtype == torch.int64 and td["state"].shape == (4,)


def test_transition_frequencies_match_matrices(uniform_rollout):
    s = uniform_rollout["state"].flatten().numpy()
    a = uniform_rollout["action"].flatten().numpy()
    s_next = uniform_rollout["next", "state"].flatten().numpy()
    counts = np.zeros((4, 5, 5))
    np.add.at(counts, (a, s, s_next), 1)
    assert (counts.sum(-1) >= 200).sum() >= 18  # nearly every (a, s) row is tested
    assert _chi2_pvalue(counts.reshape(20, 5), P.reshape(20, 5)) > 1e-4
    # The test can fail: a mildly perturbed matrix is rejected by the same data.
    wrong = P.copy()
    wrong[0, 1] = [0.0, 0.75, 0.12, 0.05, 0.08]
    with pytest.raises(AssertionError):
        assert _chi2_pvalue(counts.reshape(20, 5), wrong.reshape(20, 5)) > 1e-4


def test_observation_frequencies_match_matrix(uniform_rollout):
    s = torch.cat([uniform_rollout["state"][:, 0], uniform_rollout["next", "state"].flatten()]).numpy()
    o = torch.cat([uniform_rollout["observation"][:, 0], uniform_rollout["next", "observation"].flatten()]).numpy()
    counts = np.zeros((5, 3))
    np.add.at(counts, (s, o), 1)
    assert (counts.sum(-1) >= 200).all()
    assert _chi2_pvalue(counts, O) > 1e-4


def test_reset_state_and_initial_observation():
    env = BridgeMaintenanceEnv(batch_size=20000, seed=3, ground_truth=True)
    td = env.reset()
    assert (td["state"] == 0).all() and (td["step_count"] == 0).all()
    freq = torch.bincount(td["observation"], minlength=3).double() / 20000
    se = np.sqrt(O[0] * (1 - O[0]) / 20000)
    assert np.all(np.abs(freq.numpy() - O[0]) <= 5 * se + 1e-12)
    # b_0 ∝ b̃_0 · O[:, o_0] with b̃_0 = [1, 0, 0, 0, 0] is a point mass on state 0.
    assert torch.allclose(td["exact_belief"], torch.tensor([1.0, 0, 0, 0, 0]).expand(20000, 5))


def _brute_force_posteriors(b0, trans, obs_lik, actions, observations):
    """Filtering posteriors p(s_t | o_0..t, a_0..t-1) for t = 0..T by enumerating state paths.

    ``trans`` [A, S, S]; ``obs_lik(t, s_t_array) -> [paths]`` likelihood of o_t.
    """
    n_states = len(b0)
    horizon = len(actions)
    out = []
    for t in range(horizon + 1):
        paths = np.array(list(itertools.product(range(n_states), repeat=t + 1)))  # [S^(t+1), t+1]
        w = b0[paths[:, 0]] * obs_lik(0, paths[:, 0])
        for k in range(t):
            w = w * trans[actions[k], paths[:, k], paths[:, k + 1]] * obs_lik(k + 1, paths[:, k + 1])
        marginal = np.bincount(paths[:, t], weights=w, minlength=n_states)
        out.append(marginal / marginal.sum())
    return np.stack(out)  # [T+1, S]


def test_exact_belief_matches_path_enumeration():
    env, td = _rollout(16, 4, seed=5)
    b0 = np.array(BridgeParams().initial_belief)
    for row in range(16):
        obs = torch.cat([td["observation"][row, :1], td["next", "observation"][row]]).numpy()
        actions = td["action"][row].numpy()
        expected = _brute_force_posteriors(b0, P, lambda t, s, obs=obs: O[s, obs[t]], actions, obs)
        got = torch.cat([td["exact_belief"][row, :1], td["next", "exact_belief"][row]]).double().numpy()
        np.testing.assert_allclose(got, expected, atol=2e-6)


@pytest.mark.parametrize(
    "policy_cls, kwargs, paper_ce_ref, proper_ce_ref",
    [(EpsilonDoNothingPolicy, {"epsilon": 0.2}, 1.066, 0.331), (UniformRandomPolicy, {}, 1.155, 0.512)],
)
def test_reference_figures(policy_cls, kwargs, paper_ce_ref, proper_ce_ref):
    """docs/benchmarks.md: 500 trials × 100 steps; ε = 0.2: paper-CE 1.066, proper CE 0.331;
    uniform random: paper-CE 1.155, proper CE 0.512 (beliefs b_1..b_100 after each step)."""
    _, td = _rollout(500, 100, seed=0, policy_cls=policy_cls, **kwargs)
    belief = td["next", "exact_belief"]  # [500, 100, 5]
    state = td["next", "state"]
    paper_ce = torch.nn.functional.cross_entropy(belief.reshape(-1, 5), state.reshape(-1))
    per_trial_paper = torch.nn.functional.cross_entropy(
        belief.reshape(-1, 5), state.reshape(-1), reduction="none").reshape(500, 100).mean(1)
    proper = -torch.log(belief.gather(-1, state.unsqueeze(-1)).squeeze(-1))
    assert torch.isfinite(proper).all()  # the true state never gets probability 0
    per_trial_proper = proper.mean(1)
    # Trials are independent: 4 standard errors of the mean over 500 trials (≈ 0.011 and
    # ≈ 0.025 here), plus the 3-digit rounding of the reference figures.
    se_paper = per_trial_paper.std().item() / math.sqrt(500)
    se_proper = per_trial_proper.std().item() / math.sqrt(500)
    assert abs(paper_ce.item() - paper_ce_ref) < 4 * se_paper + 5e-4, (paper_ce, se_paper)
    assert abs(proper.mean().item() - proper_ce_ref) < 4 * se_proper + 5e-4, (proper.mean(), se_proper)
    if policy_cls is EpsilonDoNothingPolicy:
        # Per-class argmax accuracy, docs/benchmarks.md [0.963, 0.367, 0.435, 0.079, 0.990]; loose
        # tolerance because steps within a trial are correlated.
        s, pred = state.reshape(-1), belief.reshape(-1, 5).argmax(-1)
        acc = torch.stack([(pred[s == k] == k).float().mean() for k in range(5)])
        assert torch.allclose(acc, torch.tensor([0.963, 0.367, 0.435, 0.079, 0.990]), atol=0.05), acc
    # Sanity of the metric itself: a uniform belief scores log 5 on paper-CE.
    uniform = torch.full((10, 5), 0.2)
    assert torch.isclose(torch.nn.functional.cross_entropy(uniform, torch.zeros(10, dtype=torch.long)),
                         torch.tensor(math.log(5)))


def test_reward_values(uniform_rollout):
    s = uniform_rollout["state"].numpy()
    a = uniform_rollout["action"].numpy()
    expected = COST[a, s] - 4.0
    got = uniform_rollout["next", "reward"].squeeze(-1).numpy()
    np.testing.assert_array_equal(got, expected.astype(np.float32))
    assert uniform_rollout["next", "reward"].dtype == torch.float32


def test_horizon_truncates(uniform_rollout):
    truncated = uniform_rollout["next", "truncated"].squeeze(-1)
    assert truncated[:, -1].all() and not truncated[:, :-1].any()
    assert torch.equal(uniform_rollout["next", "done"], uniform_rollout["next", "truncated"])
    assert not uniform_rollout["next", "terminated"].any()
    assert torch.equal(uniform_rollout["next", "step_count"][0, :, 0], torch.arange(1, 101))


def test_rollout_auto_resets_after_horizon():
    env = BridgeMaintenanceEnv(batch_size=3, seed=0, ground_truth=True)
    td = env.rollout(150, UniformRandomPolicy(env.action_spec, seed=0), break_when_any_done=False)
    assert torch.equal(td["step_count"][0, :, 0], torch.cat([torch.arange(100), torch.arange(50)]))
    assert (td["state"][:, 100] == 0).all()


def test_seeding():
    _, a = _rollout(64, 30, seed=7)
    _, b = _rollout(64, 30, seed=7)
    assert (a == b).all()
    env = BridgeMaintenanceEnv(batch_size=64, seed=8, ground_truth=True)
    c = env.rollout(30, UniformRandomPolicy(env.action_spec, seed=8), break_when_any_done=False)
    assert not torch.equal(a["next", "state"], c["next", "state"])
    # Re-seeding the same env replays it.
    env.set_seed(123)
    d1 = env.rollout(30, UniformRandomPolicy(env.action_spec, seed=1), break_when_any_done=False)
    env.set_seed(123)
    d2 = env.rollout(30, UniformRandomPolicy(env.action_spec, seed=1), break_when_any_done=False)
    assert (d1 == d2).all()
    # Without a seed the generator is seeded from torch's global RNG.
    torch.manual_seed(11)
    e1 = BridgeMaintenanceEnv(batch_size=64, ground_truth=True)
    torch.manual_seed(11)
    e2 = BridgeMaintenanceEnv(batch_size=64, ground_truth=True)
    r1 = e1.rollout(10, UniformRandomPolicy(e1.action_spec, seed=0), break_when_any_done=False)
    r2 = e2.rollout(10, UniformRandomPolicy(e2.action_spec, seed=0), break_when_any_done=False)
    assert (r1 == r2).all()


def test_partial_reset_only_resets_masked_rows():
    env = BridgeMaintenanceEnv(batch_size=6, seed=0, ground_truth=True)
    env.reset()
    for _ in range(10):
        td = env.step(TensorDict({"action": torch.zeros(6, dtype=torch.int64)}, [6]))
    before = td["next"].clone()
    mask = torch.tensor([True, False, True, False, False, True]).unsqueeze(-1)
    tdr = before.clone()
    tdr["_reset"] = mask
    after = env.reset(tdr)
    rows = mask.squeeze(-1)
    for key in ("state", "observation", "exact_belief", "step_count"):
        assert torch.equal(after[key][~rows], before[key][~rows]), key
    assert (after["state"][rows] == 0).all() and (after["step_count"][rows] == 0).all()
    assert torch.allclose(after["exact_belief"][rows], torch.tensor([1.0, 0, 0, 0, 0]).expand(3, 5))
    nxt = env.step(TensorDict({"action": torch.zeros(6, dtype=torch.int64)}, [6]))["next"]
    assert torch.equal(nxt["step_count"].squeeze(-1), torch.tensor([1, 11, 1, 11, 11, 1]))


@pytest.mark.parametrize(
    "action",
    [
        torch.full((4,), 4, dtype=torch.int64),
        torch.tensor([0, -1, 0, 0]),
        torch.zeros(4, dtype=torch.int32),
        torch.zeros(4, dtype=torch.float32),
        torch.zeros(4, 1, dtype=torch.int64),
        torch.zeros(4, 4, dtype=torch.int64),  # one-hot shaped
    ],
)
def test_bad_actions_raise(action):
    env = BridgeMaintenanceEnv(batch_size=4, seed=0, ground_truth=True)
    env.reset()
    with pytest.raises(ValueError, match="'action'.*expected.*Categorical"):
        env.step(TensorDict({"action": action}, [4]))


def test_missing_action_raises():
    env = BridgeMaintenanceEnv(batch_size=4, seed=0, ground_truth=True)
    env.reset()
    with pytest.raises(ValueError, match="'action'"):
        env._step(TensorDict({}, [4]))


def test_device_respected():
    env = BridgeMaintenanceEnv(batch_size=4, seed=0, device="cpu", ground_truth=True)
    assert env.device == torch.device("cpu")
    td = env.rollout(3, UniformRandomPolicy(env.action_spec, seed=0))
    assert all(v.device == torch.device("cpu") for v in td.values(True, True))
    assert env.model.transition.device == torch.device("cpu")
    for bad in ((0,), (2, -1), "4"):
        with pytest.raises(ValueError, match="batch_size"):
            BridgeMaintenanceEnv(batch_size=bad)


def test_model_sampling_directly():
    """The model's own samplers (used by reference filters / simulators) match P and O."""
    model = BridgeModel()
    g = torch.Generator().manual_seed(0)
    n = 4000
    a = torch.arange(4).repeat_interleave(5 * n)
    s = torch.arange(5).repeat_interleave(n).repeat(4)
    s_next = model.sample_transition(s, a, g)
    counts = np.zeros((4, 5, 5))
    np.add.at(counts, (a.numpy(), s.numpy(), s_next.numpy()), 1)
    assert _chi2_pvalue(counts.reshape(20, 5), P.reshape(20, 5)) > 1e-4
    o = model.sample_observation(torch.arange(5).repeat_interleave(n), None, None, None, g)
    counts_o = np.zeros((5, 3))
    np.add.at(counts_o, (torch.arange(5).repeat_interleave(n).numpy(), o.numpy()), 1)
    assert _chi2_pvalue(counts_o, O) > 1e-4
    np.testing.assert_allclose(model.obs_loglik(torch.tensor([0, 1, 2])).exp().numpy(), O.T, atol=1e-7)


# --------------------------------------------------------------------------- base class
class _ARModel(DiscretePOMDP):
    """Two states, continuous observations with a railway-like law: depends on o_{t-1},
    a_{t-1} and ``is_first`` (o_0 ~ N(mu_s, 1); later o_t ~ N(k_a·o_{t-1} + mu_s, sd²))."""

    mu = torch.tensor([0.0, 1.5])
    k = torch.tensor([0.6, 0.0])
    sd = 0.7

    def __init__(self):
        self.transition = torch.tensor([[[0.9, 0.1], [0.2, 0.8]], [[0.5, 0.5], [0.5, 0.5]]])
        self.initial_belief = torch.tensor([0.7, 0.3])

    def _loc_scale(self, prev_observation, prev_action, is_first):
        if prev_observation is None:
            return torch.zeros(()), torch.ones(())
        first = is_first.unsqueeze(-1)
        loc = torch.where(first, torch.zeros(()), self.k[prev_action].unsqueeze(-1) * prev_observation)
        return loc, torch.where(first, torch.ones(()), torch.full((), self.sd))

    def obs_loglik(self, observation, prev_observation=None, prev_action=None, is_first=None):
        loc, scale = self._loc_scale(prev_observation, prev_action, is_first)
        return torch.distributions.Normal(loc + self.mu, scale).log_prob(observation)  # [N, S]

    def sample_observation(self, state, prev_observation, prev_action, is_first, generator=None):
        loc, scale = self._loc_scale(prev_observation, prev_action, is_first)
        noise = torch.randn(state.shape + (1,), generator=generator)
        return loc + self.mu[state].unsqueeze(-1) + scale * noise


class _AREnv(BatchedPOMDPEnv):
    def __init__(self, batch_size, seed):
        super().__init__(_ARModel(), horizon=5, batch_size=batch_size, seed=seed, ground_truth=True)

    def _observation_leaf_spec(self):
        return Unbounded(shape=(1,), dtype=torch.float32)

    def _reward(self, state, action):
        return -(state + action).float().unsqueeze(-1)


def test_base_class_autoregressive_observation_law():
    env = _AREnv(batch_size=8, seed=0)
    check_env_specs(env)
    td = env.rollout(5, UniformRandomPolicy(env.action_spec, seed=0), break_when_any_done=False)
    model = env.model
    trans = model.transition.double().numpy()
    for row in range(8):
        obs = torch.cat([td["observation"][row, :1], td["next", "observation"][row]]).squeeze(-1).double().numpy()
        actions = td["action"][row].numpy()

        def lik(t, s, obs=obs, actions=actions):
            if t == 0:
                return stats.norm.pdf(obs[0], model.mu.numpy()[s], 1.0)
            loc = model.k.numpy()[actions[t - 1]] * obs[t - 1]
            return stats.norm.pdf(obs[t], loc + model.mu.numpy()[s], model.sd)

        expected = _brute_force_posteriors(model.initial_belief.double().numpy(), trans, lik, actions, obs)
        got = torch.cat([td["exact_belief"][row, :1], td["next", "exact_belief"][row]]).double().numpy()
        np.testing.assert_allclose(got, expected, atol=1e-5)
    np.testing.assert_array_equal(td["next", "reward"].squeeze(-1).numpy(),
                                  -(td["state"] + td["action"]).float().numpy())


# --------------------------------------------------------------------------- ground truth, batch shapes
@pytest.mark.parametrize("env_cls", ["bridge", "railway", "continuous"])
def test_ground_truth_is_opt_in(env_cls):
    from envs.continuous import ContinuousMaintenanceEnv
    from envs.railway import RailwayMaintenanceEnv

    cls = {"bridge": BridgeMaintenanceEnv, "railway": RailwayMaintenanceEnv, "continuous": ContinuousMaintenanceEnv}[env_cls]
    env = cls(batch_size=(3,), seed=0)
    # What a policy built from the env's observation keys would read: nothing true.
    assert sorted(env.observation_keys) == ["observation", "step_count"] and env.ground_truth_keys == ()
    td = env.rollout(4, UniformRandomPolicy(env.action_spec, seed=1))
    leaves = {k if isinstance(k, str) else k[-1] for k in td.keys(True, True)}
    assert not {"state", "exact_belief"} & leaves
    truth = cls(batch_size=(3,), seed=0, ground_truth=True)
    assert set(truth.ground_truth_keys) == ({"state", "exact_belief"} if truth.is_discrete else {"state"})
    assert set(truth.ground_truth_keys) <= set(truth.observation_keys)
    td_truth = truth.rollout(4, UniformRandomPolicy(env.action_spec, seed=1))
    # Ground truth adds keys but changes no draw.
    assert torch.equal(td_truth["next", "observation"], td["next", "observation"])
    with pytest.raises(ValueError, match="ground_truth"):
        cls(batch_size=(3,), ground_truth="yes")


@pytest.mark.parametrize("batch_size", [(), (2, 3)])
def test_unbatched_and_multidim_batch(batch_size):
    env = BridgeMaintenanceEnv(batch_size=batch_size, seed=4, ground_truth=True)
    check_env_specs(env)
    env.set_seed(4)  # check_env_specs drew from the env's generator
    td = env.rollout(100, UniformRandomPolicy(env.action_spec, seed=5), break_when_any_done=False)
    assert td.batch_size == (*batch_size, 100)
    assert td["next", "exact_belief"].shape == (*batch_size, 100, 5) and td["action"].shape == (*batch_size, 100)
    assert bool(td["next", "truncated"][..., -1, 0].all()) and not bool(td["next", "truncated"][..., :-1, :].any())
    # The same trials as a flat batch of prod(batch_size) rows with the same seeds.
    n = max(1, int(np.prod(batch_size)))
    flat = BridgeMaintenanceEnv(batch_size=(n,), seed=4, ground_truth=True)
    actions = td["action"].reshape(n, 100)
    traj = sample_trajectory(flat.model, actions, torch.Generator().manual_seed(4))
    assert torch.equal(traj["observation"], td["observation"].reshape(n, 100))
    assert torch.equal(traj["state"], td["state"].reshape(n, 100))
    rewards = flat._reward_table[actions * 5 + traj["state"]]
    assert torch.equal(rewards, td["next", "reward"].reshape(n, 100))
