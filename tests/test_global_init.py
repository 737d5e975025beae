"""Batched Baum–Welch and the basin search, against enumeration, the forward algorithm of
dbmm_rl.bayes and a synthetic HMM with well-separated states."""
import itertools
import math

import pytest
import torch
from omegaconf import OmegaConf

from dbmm_rl.bayes import forward_loglik
from dbmm_rl.dbmm import build_dbmm
from dbmm_rl.global_init import (HMMParams, baum_welch, dbmm_hmm, hmm_filter, hmm_loglik, init_search, load_hmm,
                                 random_hmm, structured_hmm)
from dbmm_rl.loss import DBMMLoss
from envs.models import DiscretePOMDP


class _Table(DiscretePOMDP):
    """The HMM of one restart as an env model (for dbmm_rl.bayes.forward_loglik)."""

    def __init__(self, p: HMMParams):
        self.transition, self.initial_belief, self.emission = p.transition[0], p.initial[0], p.emission[0]

    def obs_loglik(self, observation, prev_observation=None, prev_action=None, is_first=None):
        return torch.log(self.emission[:, observation]).movedim(0, -1)

    def sample_observation(self, *args, **kwargs):
        raise NotImplementedError


def _sample(p: HMMParams, n: int, length: int, seed: int):
    """Trials of restart 0 with uniformly random actions: (observation, action, state) [n, L]."""
    g = torch.Generator().manual_seed(seed)
    a_count = p.transition.shape[1]
    state = torch.multinomial(p.initial[0].float(), n, replacement=True, generator=g)
    obs, acts, states = [], [], []
    for _ in range(length):
        obs.append(torch.multinomial(p.emission[0, state].float(), 1, generator=g).squeeze(-1))
        states.append(state)
        a = torch.randint(0, a_count, (n,), generator=g)
        acts.append(a)
        state = torch.multinomial(p.transition[0, a, state].float(), 1, generator=g).squeeze(-1)
    return torch.stack(obs, 1), torch.stack(acts, 1), torch.stack(states, 1)


def _brute(p: HMMParams, obs, act) -> float:
    k = p.initial.shape[1]
    total = 0.0
    for path in itertools.product(range(k), repeat=len(obs)):
        q = p.initial[0, path[0]] * p.emission[0, path[0], obs[0]]
        for t in range(1, len(obs)):
            q = q * p.transition[0, act[t - 1], path[t - 1], path[t]] * p.emission[0, path[t], obs[t]]
        total += float(q)
    return math.log(total)


def test_loglik_matches_enumeration_and_forward_algorithm_with_padding():
    p = random_hmm(3, 3, 2, 4, torch.Generator().manual_seed(1))
    obs, act, _ = _sample(p, 6, 5, seed=2)
    mask = torch.ones_like(obs, dtype=torch.bool)
    mask[0, 3:] = False  # trial 0 has 3 steps, the rest is padding
    ll = hmm_loglik(p, obs, act, mask)
    for r in range(3):
        one = p.select(r)
        expected = forward_loglik(_Table(one), obs, act, mask).sum(1)
        torch.testing.assert_close(ll[r], expected)
        assert ll[r, 0].item() == pytest.approx(_brute(one, obs[0, :3].tolist(), act[0].tolist()), abs=1e-10)
        assert ll[r, 1].item() == pytest.approx(_brute(one, obs[1].tolist(), act[1].tolist()), abs=1e-10)


def test_filter_matches_enumeration():
    p = random_hmm(1, 2, 2, 3, torch.Generator().manual_seed(3))
    obs, act, _ = _sample(p, 1, 4, seed=4)
    belief = hmm_filter(p, obs, act)[0, 0]  # [L, K]
    for t in range(4):
        joint = torch.zeros(2, dtype=torch.float64)
        for path in itertools.product(range(2), repeat=t + 1):
            q = p.initial[0, path[0]] * p.emission[0, path[0], obs[0, 0]]
            for s in range(1, t + 1):
                q = q * p.transition[0, act[0, s - 1], path[s - 1], path[s]] * p.emission[0, path[s], obs[0, s]]
            joint[path[-1]] += q
        torch.testing.assert_close(belief[t], joint / joint.sum())


def test_baum_welch_climbs_and_reports_the_final_loglik():
    g = torch.Generator().manual_seed(5)
    truth = random_hmm(1, 3, 2, 3, g)
    obs, act, _ = _sample(truth, 200, 20, seed=6)
    mask = torch.ones_like(obs, dtype=torch.bool)
    mask[:50, 12:] = False
    fitted, hist = baum_welch(random_hmm(6, 3, 2, 3, g), obs, act, mask, iterations=15, pseudo_count=0.0)
    assert hist.shape == (16, 6)
    assert (hist[1:] - hist[:-1] >= -1e-9).all()
    assert (hist[-1] - hist[0] > 1.0).all()  # it learns
    torch.testing.assert_close(hist[-1], hmm_loglik(fitted, obs, act, mask).mean(1))
    for row in (fitted.initial, fitted.transition, fitted.emission):
        torch.testing.assert_close(row.sum(-1), torch.ones_like(row.sum(-1)))


def test_baum_welch_recovers_well_separated_states_up_to_permutation():
    k = 3
    emission = torch.full((k, k), 0.05, dtype=torch.float64).fill_diagonal_(0.9)
    transition = torch.stack([torch.full((k, k), 0.1, dtype=torch.float64).fill_diagonal_(0.8),
                              torch.tensor([[0.1, 0.8, 0.1], [0.1, 0.1, 0.8], [0.8, 0.1, 0.1]], dtype=torch.float64)])
    truth = HMMParams(torch.tensor([[0.6, 0.3, 0.1]], dtype=torch.float64), transition[None], emission[None])
    obs, act, _ = _sample(truth, 400, 30, seed=7)
    fitted, hist = baum_welch(random_hmm(8, k, 2, k, torch.Generator().manual_seed(8)), obs, act, iterations=60)
    best = fitted.select(int(hist[-1].argmax()))
    errors = []
    for perm in itertools.permutations(range(k)):
        perm = list(perm)
        err = max((best.emission[0, perm] - emission).abs().max().item(),
                  (best.transition[0][:, perm][:, :, perm] - transition).abs().max().item())
        errors.append(err)
    assert min(errors) < 0.06


def _bridge_dbmm(architecture: str):
    torch.manual_seed(0)
    return build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                      n_observations=3, architecture=architecture, hidden=16)


@pytest.mark.parametrize("architecture", ["bayes", "bayes_kappa"])
def test_load_hmm_makes_the_dbmm_the_exact_filter(architecture):
    from envs.bridge import BridgeModel

    model = BridgeModel()
    p = HMMParams(model.initial_belief.double()[None], model.transition.double()[None],
                  model.observation_matrix.double()[None])
    obs, act, _ = _sample(p, 40, 25, seed=9)
    dbmm = _bridge_dbmm(architecture)
    load_hmm(dbmm, p)
    filtered = dbmm.filter(obs, act)
    exact = hmm_filter(p, obs, act)[0].float()
    torch.testing.assert_close(filtered["posterior_belief"], exact, atol=1e-5, rtol=1e-4)
    loss = DBMMLoss(dbmm, estimator="enumerate")
    from tensordict import TensorDict
    elbo = loss(TensorDict({"observation": obs, "action": act}, batch_size=[40]))["elbo"].item()
    assert elbo == pytest.approx(forward_loglik(model, obs, act).mean().item(), abs=1e-4)
    back = dbmm_hmm(dbmm)
    torch.testing.assert_close(back.emission, p.emission, atol=1e-5, rtol=0)


def _search_cfg(**over):
    cfg = dict(loops=[0], restarts=4, keep=3, iterations=10, max_trials=200, holdout=0.25, concentration=5.0,
               noise=0.5, significance=2.0)
    cfg.update(over)
    return OmegaConf.create(cfg)


def test_init_search_replaces_a_random_dbmm_by_a_more_likely_fit():
    from tensordict import TensorDict
    from envs.bridge import BridgeModel

    model = BridgeModel()
    p = HMMParams(model.initial_belief.double()[None], model.transition.double()[None],
                  model.observation_matrix.double()[None])
    obs, act, _ = _sample(p, 200, 40, seed=10)
    seq = TensorDict({"observation": obs, "action": act, "mask": torch.ones_like(obs, dtype=torch.bool)},
                     batch_size=[200])
    held = seq[torch.arange(0, 200, 4)].select("observation", "action", "mask")
    dbmm = _bridge_dbmm("bayes")
    loss = DBMMLoss(dbmm, estimator="enumerate")
    found, population = init_search(dbmm, loss, seq, _search_cfg(), seed=0)
    assert population.restarts == 3 and found["z"] > 2.0
    assert found["loaded"] and found["best_loglik"] > found["dbmm_elbo"] + 0.05
    after = loss(held)["elbo"].item()
    assert after == pytest.approx(found["best_loglik"], abs=1e-4)  # the DBMM is now the fit's exact filter
    assert after > found["dbmm_elbo"] + 0.05
    # already at the fit: a second search finds nothing significantly better and leaves it alone
    before = {k: v.clone() for k, v in dbmm.state_dict().items()}
    again, _ = init_search(dbmm, loss, seq, _search_cfg(significance=3.0), seed=0, population=population)
    assert not again["loaded"]
    assert all(torch.equal(before[k], v) for k, v in dbmm.state_dict().items())


@pytest.mark.parametrize("key,value,match", [("restarts", 0, "restarts"), ("holdout", 1.5, "holdout"),
                                             ("significance", -1.0, "significance"), ("keep", 0, "keep"),
                                             ("loops", [-1], "loops"), ("bogus", 1, "bogus")])
def test_init_search_rejects_bad_config(key, value, match):
    from tensordict import TensorDict

    seq = TensorDict({"observation": torch.zeros(4, 3, dtype=torch.long), "action": torch.zeros(4, 3, dtype=torch.long)},
                     batch_size=[4])
    dbmm = _bridge_dbmm("bayes")
    with pytest.raises(ValueError, match=match):
        init_search(dbmm, DBMMLoss(dbmm), seq, _search_cfg(**{key: value}), seed=0)


def test_structured_starts_are_stochastic_and_seeded():
    a = structured_hmm(4, 5, 4, 3, torch.Generator().manual_seed(0))
    b = structured_hmm(4, 5, 4, 3, torch.Generator().manual_seed(0))
    assert torch.equal(a.transition, b.transition)
    assert (a.transition > 0).all()
    # around the deterioration model: more mass above the diagonal than below
    upper = torch.triu(a.transition[:, 0], 1).sum()
    lower = torch.tril(a.transition[:, 0], -1).sum()
    assert upper > 1.5 * lower


def test_check_search_rejects_a_model_the_search_cannot_fit():
    from dbmm_rl.global_init import check_search

    gated = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical", n_observations=3,
                       architecture="gated", hidden=8)
    with pytest.raises(ValueError, match="loop.init_search.loops"):
        check_search(_search_cfg(), gated)
    check_search(_search_cfg(loops=[]), gated)  # off: any model
    check_search(_search_cfg(), _bridge_dbmm("bayes_kappa"))
