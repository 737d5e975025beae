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
