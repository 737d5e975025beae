"""The reward model fitted from logged rewards recovers a known R[a, s]."""
import numpy as np

from dbmm_rl.benchmarks.registry import get
from dbmm_rl.decisions.solver import pomdp_arrays
from dbmm_rl.records.rewards import fit_reward_model


def _simulate(arrays, trials, steps, noise, rng):
    """States, actions (ε = 0.2 around do-nothing), observations and noisy rewards (NumPy)."""

    def draw(p):
        return (rng.random((len(p), 1)) > p.cumsum(1)).sum(1).clip(max=p.shape[1] - 1)

    s = np.zeros((trials, steps), np.int64)
    a = np.where(rng.random((trials, steps)) < 0.2, rng.integers(0, arrays.n_actions, (trials, steps)), 0)
    o = np.zeros((trials, steps), np.int64)
    s[:, 0] = draw(np.broadcast_to(arrays.initial_belief, (trials, arrays.n_states)))
    o[:, 0] = draw(arrays.first_observation[s[:, 0]])
    for t in range(1, steps):
        s[:, t] = draw(arrays.transition[a[:, t - 1], s[:, t - 1]])
        o[:, t] = draw(arrays.observation[a[:, t - 1], s[:, t]])
    r = arrays.reward[a, s] + noise * rng.normal(size=(trials, steps))
    return s, a, o, r


def _smoothed(arrays, a, o):
    """Forward-backward of the true model, written out independently: p(s_t | o_0..o_{L-1}, a)."""
    trials, steps = o.shape
    z = arrays.first_observation  # every action emits through the same table here
    alpha = np.zeros((trials, steps, arrays.n_states))
    alpha[:, 0] = arrays.initial_belief * z[:, o[:, 0]].T
    alpha[:, 0] /= alpha[:, 0].sum(1, keepdims=True)
    for t in range(1, steps):
        pred = np.einsum("ns,nst->nt", alpha[:, t - 1], arrays.transition[a[:, t - 1]])
        alpha[:, t] = pred * z[:, o[:, t]].T
        alpha[:, t] /= alpha[:, t].sum(1, keepdims=True)
    beta = np.ones((trials, steps, arrays.n_states))
    for t in range(steps - 2, -1, -1):
        nxt = beta[:, t + 1] * z[:, o[:, t + 1]].T
        beta[:, t] = np.einsum("nst,nt->ns", arrays.transition[a[:, t]], nxt)
        beta[:, t] /= beta[:, t].sum(1, keepdims=True)
    post = alpha * beta
    return post / post.sum(-1, keepdims=True)


def test_recovers_the_reward_table_to_monte_carlo_precision():
    arrays = pomdp_arrays(get("bridge_noisy").make_env(1, seed=0))
    rng = np.random.default_rng(0)
    _, a, o, r = _simulate(arrays, 400, 60, noise=20.0, rng=rng)
    post = _smoothed(arrays, a, o)
    b, act, rew = post[:, :-1].reshape(-1, 5), a[:, :-1].reshape(-1), r[:, :-1].reshape(-1)
    out = fit_reward_model(b, act, rew, 4)
    table = np.array(out["table"])
    for k in range(4):
        sel = act == k
        # the OLS standard errors of each entry (residual variance includes the belief's own uncertainty)
        resid = rew[sel] - b[sel] @ table[k]
        cov = np.linalg.inv(b[sel].T @ b[sel]) * resid.var()
        se = np.sqrt(np.diag(cov))
        determined = np.array(out["support"][k]) > 30
        z = np.abs(table[k] - arrays.reward[k]) / se
        assert (z[determined] < 4.5).all(), (k, table[k], arrays.reward[k], se)
        assert np.abs(z[determined]).mean() < 2.0  # not passing merely through large errors
    # the well-determined entries are close in absolute terms too (standard errors ≈ 9 and 5)
    assert abs(table[0, 0] - arrays.reward[0, 0]) < 40 and abs(table[0, 4] - arrays.reward[0, 4]) < 20
    assert abs(table[3, 4] - arrays.reward[3, 4]) < 200  # replacement in the failed state
    assert out["used_for_belief"] is False and out["rows"][0] > 15_000


def test_exact_on_observed_states():
    rng = np.random.default_rng(1)
    states = rng.integers(0, 3, 500)
    actions = rng.integers(0, 2, 500)
    truth = np.array([[0.0, -5.0, -50.0], [-10.0, -12.0, -30.0]])
    out = fit_reward_model(np.eye(3)[states], actions, truth[actions, states], 2)
    assert np.abs(np.array(out["table"]) - truth).max() < 1e-3
    rewards = truth[actions, states].astype(float)
    rewards[::7] = np.nan  # empty reward cells are skipped
    assert np.abs(np.array(fit_reward_model(np.eye(3)[states], actions, rewards, 2)["table"]) - truth).max() < 1e-3


def test_reward_model_of_records_is_in_the_published_state_order():
    """Records → smoothed beliefs of a fitted model whose internal states are relabelled → R in
    learned_model.json's order (the true one here), and the fit's hook writes it out."""
    import pandas as pd

    from dbmm_rl.records.format import records_from_dataframe
    from dbmm_rl.records.rewards import attach_reward_model
    from tests.test_solve_learned import PERM, _Permuted

    from dbmm_rl.model.dbmm import build_dbmm

    env = get("bridge_noisy").make_env(1, seed=0)
    arrays = pomdp_arrays(env)
    rng = np.random.default_rng(2)
    _, a, o, r = _simulate(arrays, 300, 40, noise=0.0, rng=rng)
    trials, steps = a.shape
    df = pd.DataFrame({"trial": np.repeat(np.arange(trials), steps), "t": np.tile(np.arange(steps), trials),
                       "action": a.reshape(-1).astype(float), "observation": o.reshape(-1),
                       "reward": r.reshape(-1)})
    df.loc[df.t == steps - 1, ["action", "reward"]] = np.nan
    records = records_from_dataframe(df, n_actions=4, n_observations=3)
    dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                      n_observations=3, architecture="bayes_kappa", residual=False)
    dbmm.load_discrete_model(_Permuted(env.model))
    order = [PERM.index(j) for j in range(5)]  # published j = internal order[j] = true state j
    learned: dict = {}
    meta = attach_reward_model(dbmm, records, order, learned)
    table = np.array(meta["reward_model"]["table"])
    assert learned["reward_model"] is meta["reward_model"]
    # a well-supported entry per action is close to the truth, in the true (published) order
    assert abs(table[0, 0] - arrays.reward[0, 0]) < 40 and abs(table[0, 4] - arrays.reward[0, 4]) < 40
    assert abs(table[3, 0] - arrays.reward[3, 0]) < 150
    # without the order, the same table comes out in the internal order instead
    internal = np.array(attach_reward_model(dbmm, records, list(range(5)), {})["reward_model"]["table"])
    assert np.allclose(internal[:, order], table, atol=1e-9)
    assert attach_reward_model(dbmm, records_from_dataframe(df.drop(columns="reward"), n_actions=4,
                                                            n_observations=3), order, {}) == {}


# ------------------------------------------------------------------ the joint fit (reward_model=joint)
def _joint_loglik_by_enumeration(init, trans, emis, mean, sd, obs, act, rew, seen, outlier, width):
    """log p(o, r | a) of one trial, summed over every state path (the independent computation);
    each reward's law is (1 - outlier) N(mean, sd²) + outlier / width."""
    import itertools
    import math

    total = 0.0
    length, k = len(obs), len(init)
    for path in itertools.product(range(k), repeat=length):
        p = init[path[0]]
        for t, s in enumerate(path):
            if t:
                p *= trans[act[t - 1], path[t - 1], s]
            if seen[t]:
                p *= emis[s, obs[t]]
            if not math.isnan(rew[t]):
                z = (rew[t] - mean[act[t], s]) / sd[act[t], s]
                p *= ((1 - outlier) * math.exp(-0.5 * z * z) / (sd[act[t], s] * math.sqrt(2 * math.pi))
                      + outlier / width)
        total += p
    return math.log(total)


def test_joint_loglik_matches_enumeration_with_gaps():
    import torch

    from dbmm_rl.training import global_init as gi

    g = torch.Generator().manual_seed(3)
    params = gi.random_hmm(2, 3, 2, 3, g)
    obs = torch.randint(0, 3, (3, 5), generator=g)
    act = torch.randint(0, 2, (3, 5), generator=g)
    rew = torch.randn(3, 5, generator=g, dtype=torch.float64) * 3
    rew[0, 2] = rew[:, -1] = float("nan")  # a missing reward and the trials' last rows
    observed = torch.ones(3, 5, dtype=torch.bool)
    observed[1, 1] = observed[2, 0] = False
    rewards = gi.RewardParams(torch.randn(2, 2, 3, generator=g, dtype=torch.float64) * 3,
                              0.5 + torch.rand(2, 2, 3, generator=g, dtype=torch.float64) * 2)
    ones = torch.ones(3, 5, dtype=torch.bool)
    logged = rew[~torch.isnan(rew)]
    width = float(logged.max() - logged.min())  # the uniform part spans the logged rewards
    for outlier in (0.0, 0.05):
        _, _, hist = gi.baum_welch_rewards(params, rewards, obs, act, ones, rew, observed=observed, iterations=0,
                                           outlier=outlier)
        for r in range(2):
            brute = np.mean([_joint_loglik_by_enumeration(
                params.initial[r].numpy(), params.transition[r].numpy(), params.emission[r].numpy(),
                rewards.mean[r].numpy(), rewards.sd[r].numpy(), obs[n].tolist(), act[n].tolist(), rew[n].tolist(),
                observed[n].tolist(), outlier, width) for n in range(3)])
            assert abs(float(hist[0, r]) - brute) < 1e-9, (outlier, r)
    # EM climbs the joint likelihood (no pseudo-count), missing values included
    _, _, hist = gi.baum_welch_rewards(params, rewards, obs, act, ones, rew, observed=observed, iterations=20,
                                       pseudo_count=0.0)
    assert bool((hist[1:] >= hist[:-1] - 1e-9).all()) and bool((hist[-1] > hist[0] + 1e-3).all())


def _records_of(arrays, rng, trials, steps):
    import pandas as pd

    from dbmm_rl.records.format import records_from_dataframe

    _, a, o, r = _simulate(arrays, trials, steps, noise=0.0, rng=rng)
    df = pd.DataFrame({"trial": np.repeat(np.arange(trials), steps), "t": np.tile(np.arange(steps), trials),
                       "action": a.reshape(-1).astype(float), "observation": o.reshape(-1),
                       "reward": r.reshape(-1)})
    df.loc[df.t == steps - 1, ["action", "reward"]] = np.nan
    return records_from_dataframe(df, n_actions=4, n_observations=3), df


def test_joint_fit_recovers_the_costs_and_publishes_them_in_the_state_order():
    """Records of the noisy bridge whose do-nothing cost differs by state: the joint EM, started from
    the true model with relabelled states (and from random and structured starts), finds the exact
    cost of every (action, state) and the true transitions, written in learned_model.json's order."""
    import dataclasses
    import itertools

    from omegaconf import OmegaConf

    from dbmm_rl.model.dbmm import build_dbmm
    from dbmm_rl.records.learned import state_order
    from dbmm_rl.records.rewards import attach_reward_model, joint_in_order, joint_reward_fit
    from dbmm_rl.training import global_init as gi
    from tests.test_solve_learned import _Permuted

    env = get("bridge_noisy").make_env(1, seed=0)
    arrays = pomdp_arrays(env)
    cost = arrays.reward.copy()
    cost[0] = [-4, -10, -30, -300, -2000]  # do-nothing (most rows) tells the states apart by its cost
    arrays = dataclasses.replace(arrays, reward=cost)
    records, _ = _records_of(arrays, np.random.default_rng(4), 300, 40)
    dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                      n_observations=3, architecture="bayes_kappa", residual=False)
    dbmm.load_discrete_model(_Permuted(env.model))
    cfg = OmegaConf.create({"random": 2, "structured": 2, "screen_iterations": 5, "keep": 2, "iterations": 40,
                            "tol": 1e-7, "sd_floor": 1e-3, "pseudo_count": 1e-3})
    joint = joint_reward_fit(dbmm, records, cfg)
    published = state_order(dbmm, records.data)
    meta = attach_reward_model(dbmm, records, published, learned := {}, joint_in_order(joint, published))
    table = np.array(meta["reward_model"]["table"])
    assert learned["reward_model"]["used_for_fit"] and not learned["reward_model"]["used_for_belief"]
    # the published states matched to the true ones by do-nothing's transitions (all 120 relabellings)
    fitted = gi.dbmm_hmm(dbmm).transition[0, 0].numpy()[published][:, published]
    match = list(min(itertools.permutations(range(5)),
                     key=lambda p: np.abs(fitted[list(p)][:, list(p)] - arrays.transition[0]).max()))
    assert np.abs(fitted[match][:, match] - arrays.transition[0]).max() < 0.05
    # every entry within 2 of the exact cost (costs range over -4 ... -5004)
    assert np.abs(table[:, match] - arrays.reward).max() < 2.0, np.round(table[:, match] - arrays.reward, 2)


def test_fit_with_joint_reward_model_needs_a_reward_column(tmp_path):
    from tests.test_apps import _assert_one_line, _run

    arrays = pomdp_arrays(get("bridge_noisy").make_env(1, seed=0))
    _, df = _records_of(arrays, np.random.default_rng(5), 20, 10)
    df.drop(columns="reward").to_csv(tmp_path / "r.csv", index=False)
    _assert_one_line(_run("dbmm-fit", "data=r.csv", "reward_model=joint", f"hydra.run.dir={tmp_path / 'run'}",
                          cwd=tmp_path), "dbmm-fit", "reward_model = 'joint'", "no 'reward' column")
    assert not (tmp_path / "run" / "model.pt").exists()


def test_fit_refits_with_the_rewards_by_default_and_by_least_squares_on_request(tmp_path):
    """dbmm-fit on cost-identified noisy-bridge records: by default (reward_model=auto) the joint EM
    runs and learned_model.json holds its exact costs on the states of its transitions; with
    reward_model=least_squares the rewards do not touch the fit."""
    import dataclasses
    import itertools
    import json

    from dbmm_rl.records.fit import fit
    from dbmm_rl.records.rewards import JOINT_METHOD, METHOD
    from tests.test_fit import _cfg

    arrays = pomdp_arrays(get("bridge_noisy").make_env(1, seed=0))
    cost = arrays.reward.copy()
    cost[0] = [-4, -10, -30, -300, -2000]
    arrays = dataclasses.replace(arrays, reward=cost)
    _, df = _records_of(arrays, np.random.default_rng(6), 200, 30)
    df.to_csv(tmp_path / "r.csv", index=False)
    small = ["model.n_states=5", "reward_em.random=2", "reward_em.structured=2", "reward_em.screen_iterations=5",
             "reward_em.keep=2", "reward_em.iterations=60"]
    summary = fit(_cfg(tmp_path / "r.csv", *small), tmp_path / "auto")
    learned = json.loads((tmp_path / "auto" / "learned_model.json").read_text())
    model = learned["reward_model"]
    assert model["method"] == JOINT_METHOD and model["used_for_fit"] and "reward_fit" in summary
    written = json.loads((tmp_path / "auto" / "summary.json").read_text())
    assert written["wall_seconds"] > written["reward_fit"]["seconds"] > 0  # the run's time includes the refit
    transition = np.array(learned["transition"])[0]
    match = list(min(itertools.permutations(range(5)),
                     key=lambda p: np.abs(transition[list(p)][:, list(p)] - arrays.transition[0]).max()))
    assert np.abs(transition[match][:, match] - arrays.transition[0]).max() < 0.05
    # do-nothing's costs (every state seen often) exact; the rare repairs' within 100 (of -9 ... -5004)
    error = np.abs(np.array(model["table"])[:, match] - arrays.reward)
    assert error[0].max() < 2.0 and error.max() < 100.0, np.round(error, 2)
    summary = fit(_cfg(tmp_path / "r.csv", *small, "reward_model=least_squares"), tmp_path / "ls")
    model = json.loads((tmp_path / "ls" / "learned_model.json").read_text())["reward_model"]
    assert model["method"] == METHOD and not model["used_for_fit"] and "reward_fit" not in summary
