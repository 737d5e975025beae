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
