"""The shared Bayes update and forward algorithm against brute-force enumeration."""
import itertools
import math

import torch

from dbmm_rl.bayes import bayes_update, forward_loglik, log_predict, predict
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


def _brute_force_loglik(model, obs, act):
    """log p(o_0..o_t | a) for every prefix, by summing over all state paths."""
    n = model.n_states
    out = []
    for length in range(1, len(obs) + 1):
        total = 0.0
        for path in itertools.product(range(n), repeat=length):
            p = model.initial_belief[path[0]] * model.emission[path[0], obs[0]]
            for t in range(1, length):
                p = p * model.transition[act[t - 1], path[t - 1], path[t]] * model.emission[path[t], obs[t]]
            total += float(p)
        out.append(math.log(total))
    return [out[0]] + [out[t] - out[t - 1] for t in range(1, len(out))]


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
