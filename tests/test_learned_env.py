"""LearnedPOMDPEnv against the true bridge (a DBMM holding the true model) and the reward alignment."""
import pytest
import torch

from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.decisions.learned_env import LearnedPOMDPEnv, aligned_reward_table
from dbmm_rl.decisions.heuristics import ConstantPolicy
from envs import BridgeMaintenanceEnv


class _Permuted:
    """The bridge model with its states relabelled by ``perm`` (new state i = old state perm[i])."""

    def __init__(self, model, perm):
        self.transition = model.transition[:, perm][:, :, perm]
        self.initial_belief = model.initial_belief[perm]
        self._model, self._perm = model, perm

    def obs_loglik(self, observation, *args, **kwargs):
        return self._model.obs_loglik(observation)[..., self._perm]


def _true_dbmm(model):
    dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                      n_observations=3, architecture="bayes_kappa", residual=False)
    dbmm.load_discrete_model(model)
    dbmm.requires_grad_(False)
    return dbmm


def _reward_table(env):
    states = torch.arange(env.n_states).repeat(env.n_actions)
    actions = torch.arange(env.n_actions).repeat_interleave(env.n_states)
    return env._reward(states, actions).reshape(env.n_actions, env.n_states)


def test_simulator_reproduces_the_true_env():
    true_env = BridgeMaintenanceEnv(batch_size=(4000,), seed=0)
    table = _reward_table(true_env)
    sim = LearnedPOMDPEnv(_true_dbmm(true_env.model), table, horizon=100, batch_size=(4000,), seed=1)
    with torch.no_grad():
        td = sim.rollout(12, ConstantPolicy(0), break_when_any_done=False)
    # exact state marginals under do-nothing: b_t = b_0 P_0^t
    marg = true_env.model.initial_belief.double()
    p0 = true_env.model.transition[0].double()
    obs_table = true_env.model.observation_matrix.double()
    for t in range(12):
        freq = torch.bincount(td["state"][:, t], minlength=5).double() / 4000
        assert torch.allclose(freq, marg, atol=4 * (0.25 / 4000) ** 0.5), t
        ofreq = torch.bincount(td["observation"][:, t], minlength=3).double() / 4000
        assert torch.allclose(ofreq, marg @ obs_table, atol=4 * (0.25 / 4000) ** 0.5), t
        expected_reward = marg @ table[0].double()
        assert td["next", "reward"][:, t].double().mean() == pytest.approx(float(expected_reward), abs=4 * 2004 / 4000 ** 0.5)
        marg = marg @ p0
    assert td["next", "truncated"].sum() == 0
    assert not td["next", "done"].any()


def test_alignment_recovers_a_relabelled_reward_table():
    env = BridgeMaintenanceEnv(batch_size=(600,), seed=0, ground_truth=True)
    table = _reward_table(env)
    perm = torch.tensor([3, 0, 4, 1, 2])
    fitted = aligned_reward_table(_true_dbmm(_Permuted(env.model, perm)), env, table, trials=600, seed=0)
    # learned state i is true state perm[i]: the fitted table is the true one, relabelled
    # (up to the sampling noise of the rarely visited, poorly observed state 3)
    relabelled = table[:, perm]
    scale = table.abs().max()
    assert (fitted - relabelled).abs().max() < 0.05 * scale
    assert (fitted - relabelled).abs().mean() < 0.01 * scale
    # without relabelling the fit would be far off
    assert (fitted - table).abs().max() > 0.4 * scale


def test_bad_inputs():
    dbmm = _true_dbmm(BridgeMaintenanceEnv(seed=0).model)
    with pytest.raises(ValueError, match="reward_table"):
        LearnedPOMDPEnv(dbmm, torch.zeros(4, 3), horizon=5)
    with pytest.raises(ValueError, match="horizon"):
        LearnedPOMDPEnv(dbmm, torch.zeros(4, 5), horizon=0)
    env = LearnedPOMDPEnv(dbmm, torch.zeros(4, 5), horizon=5, batch_size=(2,), seed=0)
    env.reset()
    from tensordict import TensorDict

    with pytest.raises(ValueError, match="action"):
        env.step(TensorDict({"action": torch.tensor([0, 7])}, [2]))


def test_rewards_and_states_in_learned_model_json_order():
    """A fitted model whose internal state i is bridge state perm[i], with meta state_order
    = the inverse permutation (so learned_model.json's state j is bridge state j): a cost on
    JSON state j is paid with the probability of bridge state j, and ``state`` reports j."""
    model = BridgeMaintenanceEnv(seed=0).model
    perm = [3, 0, 4, 1, 2]
    dbmm = _true_dbmm(_Permuted(model, torch.tensor(perm)))
    dbmm.meta = {"state_order": torch.argsort(torch.tensor(perm)).tolist()}
    n = 6000
    for j in (0, 1, 2):
        table = torch.zeros(4, 5)
        table[0, j] = -1.0
        sim = LearnedPOMDPEnv(dbmm, table, horizon=20, batch_size=(n,), seed=j)
        with torch.no_grad():
            td = sim.rollout(8, ConstantPolicy(0), break_when_any_done=False)
        marg = model.initial_belief.double()
        for t in range(8):
            reward = td["next", "reward"][:, t, 0].double().mean()
            assert float(reward) == pytest.approx(-float(marg[j]), abs=4 * (0.25 / n) ** 0.5), (j, t)
            freq = torch.bincount(td["state"][:, t], minlength=5).double() / n
            assert torch.allclose(freq, marg, atol=4 * (0.25 / n) ** 0.5), (j, t)
            marg = marg @ model.transition[0].double()
