"""Batched Baum–Welch and the basin search, against enumeration, the forward algorithm of
envs.inference and a synthetic HMM with well-separated states."""
import itertools
import math

import pytest
import torch
from omegaconf import OmegaConf

from envs.inference import forward_loglik
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.training.global_init import (HMMParams, baum_welch, dbmm_hmm, hmm_filter, hmm_loglik, init_search, lbfgs_fit,
                                 load_hmm,
                                 merge_states, random_hmm, split_merge_candidates, split_merge_search, split_state,
                                 polish, polish_method, structured_hmm)
from dbmm_rl.model.loss import DBMMLoss
from envs.models import DiscretePOMDP


class _Table(DiscretePOMDP):
    """The HMM of one restart as an env model (for envs.inference.forward_loglik)."""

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
               noise=0.5, significance=2.0, split_merge_loops=[], split_merge_top=4, split_merge_screen=5,
               split_merge_trials=200, split_merge_perturb=0.5, split_merge_draws=1,
               polish_from=None, polish_iterations=10, polish_lbfgs_from=None, polish_lbfgs_passes=20,
               reference="own_fit")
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
                                             ("loops", [-1], "loops"), ("bogus", 1, "bogus"),
                                             ("split_merge_loops", [1], "not a search loop"),
                                             ("split_merge_perturb", 0.0, "split_merge_perturb"),
                                             ("split_merge_screen", 0, "split_merge_screen"),
                                             ("polish_lbfgs_from", 3, "expected >= loop.init_search.polish_from"),
                                             ("polish_from", -1, "polish_from"),
                                             ("polish_lbfgs_passes", 0, "polish_lbfgs_passes")])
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
    from dbmm_rl.training.global_init import check_search

    gated = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical", n_observations=3,
                       architecture="gated", hidden=8)
    with pytest.raises(ValueError, match="loop.init_search.loops"):
        check_search(_search_cfg(), gated)
    check_search(_search_cfg(loops=[]), gated)  # off: any model
    check_search(_search_cfg(), _bridge_dbmm("bayes_kappa"))


# ----------------------------------------------------------------------------- split–merge moves
def _lumpable_hmm() -> HMMParams:
    """3 states, 2 actions, 3 symbols; states 1 and 2 emit alike and leave alike under every action."""
    g = torch.Generator().manual_seed(11)
    p = random_hmm(1, 3, 2, 3, g)
    emission, transition = p.emission.clone(), p.transition.clone()
    emission[0, 2] = emission[0, 1]
    transition[0, :, 2] = transition[0, :, 1]
    return HMMParams(p.initial, transition, emission)


def test_merging_indistinguishable_states_keeps_the_likelihood():
    p = _lumpable_hmm()
    obs, act, _ = _sample(p, 30, 12, seed=12)
    for weights in (None, torch.tensor([[1.0, 3.0, 0.5]], dtype=torch.float64)):
        merged = merge_states(p, 1, 2, weights)
        assert merged.initial.shape == (1, 2) and merged.transition.shape == (1, 2, 2, 2)
        torch.testing.assert_close(hmm_loglik(merged, obs, act), hmm_loglik(p, obs, act))
        assert _brute(merged, obs[0, :6].tolist(), act[0].tolist()) == pytest.approx(
            _brute(p, obs[0, :6].tolist(), act[0].tolist()), abs=1e-12)
    # states that do differ: the merge is a different model
    distinct = random_hmm(1, 3, 2, 3, torch.Generator().manual_seed(13))
    assert (hmm_loglik(merge_states(distinct, 1, 2), obs, act) - hmm_loglik(distinct, obs, act)).abs().max() > 1e-3


def test_split_without_perturbation_keeps_the_likelihood_and_with_it_stays_stochastic():
    p = random_hmm(1, 3, 2, 3, torch.Generator().manual_seed(14))
    obs, act, _ = _sample(p, 30, 12, seed=15)
    same = split_state(p, 1, torch.Generator().manual_seed(0), perturb=0.0)
    assert same.initial.shape == (1, 4)
    torch.testing.assert_close(hmm_loglik(same, obs, act), hmm_loglik(p, obs, act))
    assert _brute(same, obs[0, :5].tolist(), act[0].tolist()) == pytest.approx(
        _brute(p, obs[0, :5].tolist(), act[0].tolist()), abs=1e-12)
    moved = split_state(p, 1, torch.Generator().manual_seed(0), perturb=0.5)
    assert not torch.allclose(moved.emission[0, 1], moved.emission[0, 3])
    assert not torch.allclose(moved.transition[0, :, 1], moved.transition[0, :, 3])
    for rows in (moved.initial, moved.transition, moved.emission):
        assert (rows >= 0).all()
        torch.testing.assert_close(rows.sum(-1), torch.ones_like(rows.sum(-1)))
    # from the other states: the incoming mass of state 1 is shared by the halves, the rest unchanged
    rest = [0, 2]
    torch.testing.assert_close(moved.transition[0, :, rest, 1] + moved.transition[0, :, rest, 3],
                               p.transition[0, :, rest, 1])
    torch.testing.assert_close(moved.transition[0, :, rest][:, :, rest], p.transition[0, :, rest][:, :, rest])


def test_split_merge_candidates_are_every_move_and_stochastic():
    base = random_hmm(1, 5, 4, 3, torch.Generator().manual_seed(16))
    cand, moves = split_merge_candidates(base, torch.Generator().manual_seed(17), occupancy=torch.rand(5))
    assert len(moves) == len(set(moves)) == 30 == cand.restarts
    assert all(i < j and k not in (i, j) for i, j, k in moves)
    assert cand.transition.shape == (30, 4, 5, 5) and cand.emission.shape == (30, 5, 3)
    for rows in (cand.initial, cand.transition, cand.emission):
        assert (rows >= 0).all()
        torch.testing.assert_close(rows.sum(-1), torch.ones_like(rows.sum(-1)))
    # candidate c = merge j into i, then split k (renumbered after the merge); without perturbation
    occupancy = torch.rand(5, generator=torch.Generator().manual_seed(18))
    plain, moves = split_merge_candidates(base, torch.Generator(), perturb=0.0, occupancy=occupancy, draws=2)
    assert plain.restarts == 60 and moves[14] == moves[15]
    i, j, k = moves[14]
    by_hand = split_state(merge_states(base, i, j, occupancy[None]), k - (k > j), torch.Generator(), perturb=0.0)
    for name in ("initial", "transition", "emission"):
        torch.testing.assert_close(getattr(plain, name)[14:16], getattr(by_hand, name).expand_as(getattr(plain, name)[14:16]))
    with pytest.raises(ValueError, match="three different states"):
        split_merge_candidates(base, torch.Generator(), moves=[(0, 1, 1)])


def _separated_hmm() -> HMMParams:
    emission = torch.tensor([[0.85, 0.1, 0.05], [0.1, 0.8, 0.1], [0.05, 0.1, 0.85]], dtype=torch.float64)
    transition = torch.tensor([[[0.8, 0.15, 0.05], [0.1, 0.8, 0.1], [0.05, 0.15, 0.8]],
                               [[0.3, 0.4, 0.3], [0.5, 0.3, 0.2], [0.6, 0.2, 0.2]]], dtype=torch.float64)
    return HMMParams(torch.tensor([[0.5, 0.3, 0.2]], dtype=torch.float64), transition[None], emission[None])


def _stuck(truth: HMMParams) -> HMMParams:
    """Truth with states 1 and 2 merged and state 0 duplicated: a fixed point of EM (the two
    copies get identical posteriors, so identical updates) that models two of three states."""
    return split_state(merge_states(truth, 1, 2), 0, torch.Generator().manual_seed(0), perturb=0.0)


def test_split_merge_leaves_an_em_fixed_point_that_restarts_near_it_do_not():
    truth = _separated_hmm()
    obs, act, _ = _sample(truth, 300, 30, seed=18)
    stuck, hist_stuck = baum_welch(_stuck(truth), obs, act, iterations=30)
    torch.testing.assert_close(stuck.emission[0, 0], stuck.emission[0, 2])  # still two copies
    right, hist_right = baum_welch(truth, obs, act, iterations=30)
    assert hist_right[-1, 0] > hist_stuck[-1, 0] + 0.5  # nats per trial: the fixed point is far worse
    cand, moves = split_merge_search(stuck, obs, act, None, torch.Generator().manual_seed(19), top=3,
                                     screen_iterations=5)
    assert moves[0] == (0, 2, 1)  # merge the two copies, split the merged state
    fitted, hist = baum_welch(cand, obs, act, iterations=30)
    assert hist[-1, 0] > hist_stuck[-1, 0] + 0.5
    assert hist[-1, 0].item() == pytest.approx(hist_right[-1, 0].item(), abs=0.02)  # the truth's basin


def _dbmm3():
    torch.manual_seed(0)
    return build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical", n_observations=3,
                      architecture="bayes", hidden=16)


def test_init_search_with_split_merge_leaves_the_fixed_point():
    from tensordict import TensorDict

    truth = _separated_hmm()
    obs, act, _ = _sample(truth, 400, 30, seed=20)
    seq = TensorDict({"observation": obs, "action": act, "mask": torch.ones_like(obs, dtype=torch.bool)},
                     batch_size=[400])
    stuck, _ = baum_welch(_stuck(truth), obs, act, iterations=20)
    stuck = stuck.to(torch.float32)
    cfg = _search_cfg(restarts=2, keep=2, iterations=30, max_trials=400, split_merge_loops=[0], split_merge_top=3,
                      split_merge_screen=5, split_merge_draws=3)
    results = {}
    for loop in (1, 0):  # loop 1 is not a split–merge loop
        dbmm = _dbmm3()
        load_hmm(dbmm, stuck)
        loss = DBMMLoss(dbmm, estimator="enumerate")
        found, _ = init_search(dbmm, loss, seq, cfg, seed=0, population=HMMParams.cat([stuck, stuck]), loop=loop)
        results[loop] = found
        distinct = dbmm_hmm(dbmm).emission[0].argmax(-1).unique().numel()
        if loop == 1:  # whatever it loaded: still the fixed point (two copies of one state)
            assert found["best_move"] is None and distinct == 2
        else:
            assert found["loaded"] and found["best_move"] == (0, 2, 1) and found["z_own"] > 2.0
            assert distinct == 3  # three distinct states again
    assert results[0]["best_loglik"] > results[1]["best_loglik"] + 0.01  # nats per step


def _polish_case():
    """300 trials of the separated HMM and a DBMM holding an IO-HMM near the truth but off (every
    row mixed 30 % with uniform): ``(obs, act, seq, off, dbmm, loss)``."""
    from tensordict import TensorDict

    truth = _separated_hmm()
    obs, act, _ = _sample(truth, 300, 30, seed=21)
    seq = TensorDict({"observation": obs, "action": act}, batch_size=[300])
    off = HMMParams(*(0.7 * x + 0.3 / x.shape[-1] for x in (truth.initial, truth.transition, truth.emission)))
    dbmm = _dbmm3()
    load_hmm(dbmm, off)
    return obs, act, seq, off, dbmm, DBMMLoss(dbmm, estimator="enumerate")


def test_polish_climbs_to_the_top_of_the_basin_and_loads_the_exact_filter():
    obs, act, seq, off, dbmm, loss = _polish_case()
    before = loss(seq)["elbo"].item()
    info = polish(dbmm, seq, _search_cfg(polish_iterations=20))
    assert info["own_loglik"] == pytest.approx(before, abs=1e-4)  # r = g = 0: the DBMM is its own IO-HMM
    assert info["polished_loglik"] > before + 0.01
    after = loss(seq)["elbo"].item()
    assert after == pytest.approx(info["polished_loglik"], abs=1e-4)  # the DBMM is the fit's exact filter
    _, hist = baum_welch(off, obs, act, iterations=20)
    assert info["polished_loglik"] * 30 == pytest.approx(hist[-1, 0].item(), abs=1e-3)  # EM on every trial


def _weak_hmm() -> HMMParams:
    """Three states, two of them nearly alike in what they emit: EM is slow along their boundary."""
    initial = torch.tensor([[0.6, 0.3, 0.1]], dtype=torch.float64)
    transition = torch.tensor([[[[0.8, 0.15, 0.05], [0.05, 0.8, 0.15], [0.1, 0.1, 0.8]],
                                [[0.9, 0.05, 0.05], [0.6, 0.3, 0.1], [0.5, 0.1, 0.4]]]], dtype=torch.float64)
    emission = torch.tensor([[[0.7, 0.2, 0.1], [0.3, 0.5, 0.2], [0.25, 0.45, 0.3]]], dtype=torch.float64)
    return HMMParams(initial, transition, emission)


def _objective(p: HMMParams, obs, act, pseudo_count=1e-3) -> float:
    """What both optimisers maximise: the total log-likelihood plus the pseudo-count prior."""
    prior = sum((pseudo_count * x.log()).sum().item() for x in (p.initial, p.transition, p.emission))
    return hmm_loglik(p, obs, act).sum().item() + prior


def test_lbfgs_fit_climbs_as_far_in_60_passes_as_em_in_400_and_stops_at_an_em_fixed_point():
    truth = _weak_hmm()
    obs, act, _ = _sample(truth, 200, 25, seed=3)
    start = random_hmm(1, 3, 2, 3, torch.Generator().manual_seed(4))
    start, _ = baum_welch(start, obs, act, iterations=30)  # on the ridge, as the polish finds it
    em_60, _ = baum_welch(start, obs, act, iterations=60)
    em_400, _ = baum_welch(em_60, obs, act, iterations=340)
    fit, hist = lbfgs_fit(start, obs, act, evaluations=60)
    f_em_60, f_em_400, f_fit = (_objective(p, obs, act) for p in (em_60, em_400, fit))
    # measured: EM 60 / 400 iterations −4780.26 / −4776.84, L-BFGS 60 passes −4776.60
    assert f_fit > f_em_400 + 0.1 and f_fit > f_em_60 + 3.0
    # the history reports the data log-likelihood before and after, per trial
    assert hist[0, 0].item() == pytest.approx(hmm_loglik(start, obs, act).mean().item(), abs=1e-9)
    assert hist[1, 0].item() == pytest.approx(hmm_loglik(fit, obs, act).mean().item(), abs=1e-9)
    # 120 passes end at a fixed point of EM's map (same objective): one more EM iteration moves a
    # probability by < 1e-4 (at the start: 7e-3)
    fit, _ = lbfgs_fit(start, obs, act, evaluations=120)
    again, _ = baum_welch(fit, obs, act, iterations=1)
    for name in ("initial", "transition", "emission"):
        assert (getattr(again, name) - getattr(fit, name)).abs().max() < 1e-4, name


def test_lbfgs_fit_never_returns_a_worse_point_and_fits_restarts_independently():
    truth = _weak_hmm()
    obs, act, _ = _sample(truth, 60, 15, seed=5)
    starts = random_hmm(3, 3, 2, 3, torch.Generator().manual_seed(6))
    fit, hist = lbfgs_fit(starts, obs, act, evaluations=12)
    assert fit.restarts == 3 and bool((hist[1] >= hist[0]).all())
    for r in range(3):  # restart r alone gives the same fit
        alone, _ = lbfgs_fit(starts.select(r), obs, act, evaluations=12)
        torch.testing.assert_close(alone.transition[0], fit.transition[r])
    one, hist_one = lbfgs_fit(starts.select(0), obs, act, evaluations=1)  # one pass: only the start is scored
    torch.testing.assert_close(one.emission, starts.select(0).emission)
    assert hist_one[1, 0] == hist_one[0, 0]
    with pytest.raises(ValueError, match="evaluations"):
        lbfgs_fit(starts, obs, act, evaluations=0)


def test_lbfgs_fit_climbs_from_probabilities_at_the_floor_as_a_dbmm_leaves_them():
    truth = _weak_hmm()
    obs, act, _ = _sample(truth, 200, 25, seed=3)
    start, _ = baum_welch(random_hmm(1, 3, 2, 3, torch.Generator().manual_seed(4)), obs, act, iterations=30)
    # gradient steps leave entries at load_hmm's 1e-12 floor: the three smallest transition entries
    transition = start.transition.clone().reshape(-1)
    transition[transition.argsort()[:3]] = 1e-12
    transition = transition.reshape(start.transition.shape)
    start = HMMParams(start.initial, transition / transition.sum(-1, keepdim=True), start.emission)
    em, _ = baum_welch(start, obs, act, iterations=10)
    fit, _ = lbfgs_fit(start, obs, act, evaluations=10)
    # measured: start −4794.6, EM 10 iterations −4786.8, L-BFGS 10 passes −4786.6
    f_start = _objective(start, obs, act)
    assert _objective(fit, obs, act) - f_start > 0.8 * (_objective(em, obs, act) - f_start) > 5.0


def test_polish_runs_after_every_loop_from_its_first_one():
    cfg = _search_cfg(polish_from=2, polish_lbfgs_from=5)
    assert [polish_method(cfg, i) for i in range(7)] == [None, None, "em", "em", "em", "lbfgs", "lbfgs"]
    assert polish_method(cfg, 39) == "lbfgs"  # a run longer than the default polishes to its end
    assert {polish_method(_search_cfg(polish_from=0), i) for i in range(40)} == {"em"}
    assert {polish_method(_search_cfg(), i) for i in range(40)} == {None}


def test_polish_by_lbfgs_loads_its_fit():
    obs, act, seq, off, dbmm, loss = _polish_case()
    cfg = _search_cfg(polish_from=0, polish_lbfgs_from=1, polish_lbfgs_passes=20)
    info = polish(dbmm, seq, cfg, loop=1)
    assert info["method"] == "lbfgs"
    expected, hist = lbfgs_fit(off, obs, act, evaluations=20)
    assert info["polished_loglik"] * 30 == pytest.approx(hist[-1, 0].item(), abs=1e-3)
    assert loss(seq)["elbo"].item() == pytest.approx(info["polished_loglik"], abs=1e-4)  # its exact filter
    torch.testing.assert_close(dbmm_hmm(dbmm).emission.double(), expected.emission, atol=1e-4, rtol=0)
    load_hmm(dbmm, off)  # loop 0 is a polish loop but not an L-BFGS one: EM's polish_iterations
    info = polish(dbmm, seq, cfg, loop=0)
    assert info["method"] == "em"
    _, hist = baum_welch(off, obs, act, iterations=10)
    assert info["polished_loglik"] * 30 == pytest.approx(hist[-1, 0].item(), abs=1e-3)


def test_trainer_polishes_after_every_loop_from_polish_from(tmp_path, caplog):
    import re

    from hydra import compose, initialize_config_dir

    from dbmm_rl.training.config import CONF_DIR
    from dbmm_rl.training.train import run

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("config", overrides=[
            "env=bridge", "env.horizon=30", "loop.evaluations=4", "loop.trials=16", "loop.updates=3",
            "loop.batch_size=8", "loop.simulator_trials=16", "loop.progress=false", "loop.figures=false",
            "loop.init_search.loops=[]", "loop.init_search.split_merge_loops=[]", "loop.init_search.polish_from=1",
            "loop.init_search.polish_lbfgs_from=2", "loop.init_search.polish_lbfgs_passes=5"])
    with caplog.at_level("INFO", logger="dbmm_rl.training"):
        run(cfg, tmp_path)
    polished = {int(m[1]): m[2] for m in re.finditer(r"loop (\d+): polish \{'method': '(\w+)'", caplog.text)}
    assert polished == {1: "em", 2: "lbfgs", 3: "lbfgs"}  # none before polish_from, L-BFGS to the last loop
