"""A reward model over learned states, fitted from the records' ``reward`` column.

The records log the reward (= −cost) of each step's action. With a fitted hidden-Markov model,
the reward of action a in learned state k is estimated by least squares of the logged reward on
the smoothed belief, one regression per action:

    r_t ≈ Σ_k p(s_t = k | the whole trial) · R[a_t, k]

When the reward depends on (a, s) only, the error ``r_t − E[R(a_t, s_t) | trial]`` has mean zero
given the regressors (the smoothed belief is the posterior given everything the regressors
depend on), so the estimate is consistent: it recovers R up to Monte-Carlo error. The belief
itself is not informed by the reward (the policy acts on inspections only, as in the field).

States are in learned_model.json's order (that of the smoothed beliefs passed in).
"""
from __future__ import annotations

import logging
from typing import Any

import numpy as np

__all__ = ["fit_reward_model", "reward_model_for"]

log = logging.getLogger(__name__)

METHOD = "least squares of the logged reward on the smoothed belief, per action"


def fit_reward_model(beliefs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, n_actions: int,
                     ridge: float = 1e-6) -> dict[str, Any]:
    """Least-squares reward table ``R[a, k]`` from rows (belief, action, reward).

    Args:
        beliefs: ``[N, K]`` smoothed beliefs p(s_t | trial) of the rows.
        actions: ``[N]`` int, the action of each row (a_t).
        rewards: ``[N]`` the logged reward of that action; rows with a non-finite reward are skipped.
        n_actions: A.
        ridge: a penalty ``ridge · rows`` pulling each entry toward the action's mean reward, so that
            an entry the data do not determine (a state never seen with that action) takes that
            mean instead of an arbitrary value; negligible for determined entries.

    Returns:
        ``{"table": [A][K], "method", "rows": [A], "support": [A][K] (expected rows per (a, k):
        Σ_t p(s_t = k) over the rows of a; entries with little support are poorly determined),
        "residual_sd": [A], "used_for_belief": False}``.

    >>> b = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [1.0, 0.0]])
    >>> out = fit_reward_model(b, np.array([0, 0, 0, 1]), np.array([-1.0, -3.0, -2.0, -5.0]), 2)
    >>> np.round(out["table"], 3).tolist(), out["rows"]
    ([[-1.0, -3.0], [-5.0, -5.0]], [3, 1])
    """
    beliefs = np.asarray(beliefs, dtype=np.float64)
    actions = np.asarray(actions)
    rewards = np.asarray(rewards, dtype=np.float64)
    if beliefs.ndim != 2 or actions.shape != beliefs.shape[:1] or rewards.shape != beliefs.shape[:1]:
        raise ValueError(f"beliefs [N, K], actions [N] and rewards [N] expected, got {beliefs.shape}, "
                         f"{actions.shape}, {rewards.shape}")
    k = beliefs.shape[1]
    keep = np.isfinite(rewards)
    table = np.zeros((n_actions, k))
    support = np.zeros((n_actions, k))
    rows, residual_sd = [], []
    for a in range(n_actions):
        sel = keep & (actions == a)
        b, r = beliefs[sel], rewards[sel]
        rows.append(int(sel.sum()))
        if len(r) == 0:
            table[a] = np.nan
            residual_sd.append(None)
            continue
        mean = r.mean()
        gram = b.T @ b + ridge * len(r) * np.eye(k)
        table[a] = mean + np.linalg.solve(gram, b.T @ (r - mean))
        support[a] = b.sum(0)
        residual_sd.append(float(np.sqrt(np.mean((r - b @ table[a]) ** 2))))
    missing = [a for a in range(n_actions) if rows[a] == 0]
    if missing:
        # an action never taken: nothing is known of its reward; pay the worst reward seen for it
        worst = np.nanmin(table) if np.isfinite(table).any() else 0.0
        log.warning("reward model: action(s) %s never appear with a reward in the records; their reward is "
                    "set to the worst fitted entry (%.6g): give costs=FILE to state them", missing, worst)
        table[missing] = worst
    return {"table": table.tolist(), "method": METHOD, "rows": rows, "support": support.tolist(),
            "residual_sd": residual_sd, "used_for_belief": False}


def reward_model_for(dbmm, records) -> dict[str, Any] | None:
    """The reward model of ``records`` (a :class:`~dbmm_rl.records.format.Records` with a
    ``reward`` column) under the fitted hidden-Markov ``dbmm``, in learned_model.json's order; None
    when the records have no reward column."""
    from dbmm_rl.records.smoothing import smooth_records

    if "reward" not in records.data.keys():
        return None
    smoothed = smooth_records(dbmm, records)
    mask = records.data["mask"].numpy()
    b_idx, t_idx = np.nonzero(mask)
    actions = records.data["action"].numpy()[b_idx, t_idx]
    rewards = records.data["reward"].numpy()[b_idx, t_idx].astype(np.float64)
    # a trial's last row has no action (the padding placeholder): its reward cell is empty too
    last = t_idx == records.lengths.numpy()[b_idx] - 1
    rewards = np.where(last, np.nan, rewards)
    k = sum(1 for c in smoothed.columns if c.startswith("smoothed_"))
    beliefs = smoothed[[f"smoothed_{j}" for j in range(k)]].to_numpy()
    return fit_reward_model(beliefs, actions, rewards, dbmm.spaces()["n_actions"])
