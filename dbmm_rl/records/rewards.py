"""A reward model over learned states, fitted from the records' ``reward`` column.

The records log the reward (= −cost) of each step's action. With a fitted hidden-Markov model,
the reward of action a in learned state k is estimated by least squares of the logged reward on
the smoothed belief, one regression per action:

    r_t ≈ Σ_k p(s_t = k | the whole trial) · R[a_t, k]

When the reward depends on (a, s) only, the error ``r_t − E[R(a_t, s_t) | trial]`` has mean zero
given the regressors (the smoothed belief is the posterior given everything the regressors
depend on), so the estimate is consistent: it recovers R up to Monte-Carlo error. The belief
itself is not informed by the reward (the policy acts on inspections only, as in the field).

With ``reward_model=joint`` (and by default, ``auto``, whenever the records have a reward column
and the model is a hidden Markov model) the logged rewards inform the fit as well
(:func:`joint_reward_fit`):
EM on inspections and rewards together, each step emitting its inspection and, given its action,
a Gaussian reward per (action, state). A reward that depends on the state tells the states apart
where noisy inspections hardly do (on the noisy bridge, failed and poor states are far apart in
cost and close in inspections), so the states the fit finds are the ones the costs distinguish.
The belief the policy acts on still reads the inspections only.

States are in learned_model.json's order (that of the smoothed beliefs passed in).
"""
from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
import torch
from scipy.optimize import lsq_linear

from dbmm_rl.common.errors import UserError
from dbmm_rl.records.format import model_input
from dbmm_rl.records.smoothing import smooth_records
from dbmm_rl.training import global_init as gi

__all__ = ["logged_rewards", "fit_reward_model", "reward_model_for", "joint_reward_fit", "joint_in_order",
           "check_joint", "uses_joint", "attach_reward_model"]

log = logging.getLogger(__name__)

METHOD = "least squares of the logged reward on the smoothed belief, per action"
JOINT_METHOD = "EM on the inspections and the logged rewards together (Gaussian reward per action and state)"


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
            mean instead of an arbitrary value; negligible for determined entries. Each entry is
            also bounded to the range of the rewards logged with its action.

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
        # least squares with the ridge rows appended, each entry bounded to the range of the
        # rewards logged with that action (a learned state cannot earn more than any logged step)
        design = np.concatenate([b, np.sqrt(ridge * len(r)) * np.eye(k)])
        target = np.concatenate([r - mean, np.zeros(k)])
        lo, hi = r.min() - mean, r.max() - mean
        if hi - lo < 1e-12:
            table[a] = mean
        else:
            table[a] = mean + lsq_linear(design, target, bounds=(lo, hi), method="bvls").x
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


def reward_model_for(dbmm, records, order: list[int] | None = None) -> dict[str, Any] | None:
    """The reward model of ``records`` (a :class:`~dbmm_rl.records.format.Records` with a
    ``reward`` column) under the fitted hidden-Markov ``dbmm``, with states in the published
    order ``order`` (learned_model.json's: published j = internal ``order[j]``; default the
    model's ``meta["state_order"]``); None when the records have no reward column.

    Raises:
        UserError: the model has no hidden-Markov structure (no smoothed belief).
    """
    if "reward" not in records.data.keys():
        return None
    previous = getattr(dbmm, "meta", None)
    if order is not None:
        dbmm.meta = {**(previous or {}), "state_order": list(order)}
    try:
        smoothed = smooth_records(dbmm, records)
    finally:
        if order is not None:
            dbmm.meta = previous
    mask = records.data["mask"].numpy()
    b_idx, t_idx = np.nonzero(mask)  # the rows of smooth_records, in its order
    actions = records.data["action"].numpy()[b_idx, t_idx]
    rewards = records.data["reward"].numpy()[b_idx, t_idx].astype(np.float64)
    # a trial's last row has no action (the padding placeholder): its reward is not used
    last = t_idx == records.lengths.numpy()[b_idx] - 1
    rewards = np.where(last, np.nan, rewards)
    k = sum(1 for c in smoothed.columns if c.startswith("smoothed_"))
    beliefs = smoothed[[f"smoothed_{j}" for j in range(k)]].to_numpy()
    return fit_reward_model(beliefs, actions, rewards, dbmm.spaces()["n_actions"])


def logged_rewards(records) -> torch.Tensor:
    """``[N, L]`` float64 rewards, NaN where none is logged and on a trial's last row (no action)."""
    reward = records.data["reward"].double().clone()
    last = torch.arange(reward.shape[1]).unsqueeze(0) == (records.lengths - 1).unsqueeze(1)
    reward[last | ~records.data["mask"]] = float("nan")
    return reward


def check_joint(dbmm, records) -> None:
    """Raise :class:`UserError` unless ``reward_model=joint`` can refit ``dbmm`` on ``records``: a
    ``reward`` column and a hidden Markov model (checked before the fit spends its time)."""
    if "reward" not in records.data.keys():
        raise UserError("reward_model = 'joint': the records have no 'reward' column; expected one, or "
                        "reward_model=least_squares")
    if not gi.is_hidden_markov(dbmm):
        raise UserError("reward_model = 'joint': needs a hidden Markov model (categorical beliefs and observations, "
                        "architecture bayes or bayes_kappa without residual networks); expected one, or "
                        "reward_model=least_squares")


def uses_joint(mode: str, dbmm, records) -> bool:
    """Whether ``dbmm-fit``'s ``reward_model`` = ``mode`` refits ``dbmm`` with the rewards: always for
    ``joint`` (:func:`check_joint` raises when it cannot), for ``auto`` when the records have a
    ``reward`` column and the model is a hidden Markov model, never for ``least_squares``."""
    if mode == "joint":
        check_joint(dbmm, records)
        return True
    return mode == "auto" and "reward" in records.data.keys() and gi.is_hidden_markov(dbmm)


def joint_reward_fit(dbmm, records, cfg, seed: int = 0) -> dict[str, Any]:
    """Refit the hidden-Markov ``dbmm`` on the inspections and the logged rewards together and load
    the result into it; returns the reward model (internal state order) and what the refit did.

    Starts: the model as fitted on the inspections (its reward from :func:`reward_model_for`) and
    ``cfg.random`` + ``cfg.structured`` random starts (:func:`~dbmm_rl.training.global_init.random_hmm`,
    :func:`~dbmm_rl.training.global_init.structured_hmm`, reward means among the logged rewards).
    All run ``cfg.screen_iterations`` EM iterations, the ``cfg.keep`` most likely continue to
    ``cfg.iterations`` (or until no gain above ``cfg.tol``), and the most likely on all records
    is kept.

    Returns:
        ``{"table": [A][K], "sd": [A][K], "rows": [A], "info": {...}}`` with states in the
        network's order (the caller publishes them).

    Raises:
        UserError: the records have no reward column, or the model is not a hidden Markov model.
    """
    check_joint(dbmm, records)
    t0, cpu0 = time.perf_counter(), time.process_time()
    data = model_input(records.data)
    obs, act, mask, observed = data["observation"], data["action"], data["mask"], data["observed"]
    reward = logged_rewards(records)
    present = mask & observed
    n_actions, k = dbmm.spaces()["n_actions"], dbmm.family.n_states
    own = gi.dbmm_hmm(dbmm)
    before = reward_model_for(dbmm, records, list(range(k)))
    sd0 = gi.reward_starts(1, k, act, reward, n_actions, torch.Generator().manual_seed(seed)).sd
    starts_r = [gi.RewardParams(torch.tensor(before["table"], dtype=torch.float64).unsqueeze(0), sd0)]
    starts = [own]
    g = torch.Generator().manual_seed(seed)
    n_obs = own.emission.shape[-1]
    if cfg.random:
        starts.append(gi.random_hmm(int(cfg.random), k, n_actions, n_obs, g))
        starts_r.append(gi.reward_starts(int(cfg.random), k, act, reward, n_actions, g))
    if cfg.structured:
        starts.append(gi.structured_hmm(int(cfg.structured), k, n_actions, n_obs, g))
        starts_r.append(gi.reward_starts(int(cfg.structured), k, act, reward, n_actions, g, ordered=True))
    params, rewards = gi.HMMParams.cat(starts), gi.RewardParams.cat(starts_r)
    em = {"observed": observed, "pseudo_count": float(cfg.pseudo_count), "sd_floor": float(cfg.sd_floor)}
    params, rewards, hist = gi.baum_welch_rewards(params, rewards, obs, act, mask, reward,
                                                  iterations=int(cfg.screen_iterations), **em)
    screened = torch.nan_to_num(hist[-1], nan=-math.inf)  # a start that broke down is never kept
    kept = torch.argsort(screened, descending=True)[:max(int(cfg.keep), 1)]
    params, rewards, hist = gi.baum_welch_rewards(
        params.select(kept), rewards.select(kept), obs, act, mask, reward,
        iterations=max(int(cfg.iterations) - int(cfg.screen_iterations), 0), tol=float(cfg.tol), **em)
    best = int(torch.nan_to_num(hist[-1], nan=-math.inf).argmax())
    fitted, fitted_r = params.select(best), rewards.select(best)
    per_step = obs.shape[0] / max(int(present.sum()), 1)
    inspect_before = float(gi.hmm_loglik(own, obs, act, present).mean()) * per_step
    inspect_after = float(gi.hmm_loglik(fitted, obs, act, present).mean()) * per_step
    gi.load_hmm(dbmm, fitted)
    logged = ~torch.isnan(reward)
    rows = [int((logged & (act == a)).sum()) for a in range(n_actions)]
    info = {"method": JOINT_METHOD, "starts": int(len(screened)), "kept": int(len(kept)),
            "best_start": int(kept[best]), "from_inspection_fit": int(kept[best]) == 0,
            "joint_loglik_per_trial": float(hist[-1, best]),
            "screened_loglik_per_trial": [float(x) for x in screened],
            "inspection_loglik_per_step_before": inspect_before, "inspection_loglik_per_step_after": inspect_after,
            "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - cpu0}
    log.info("reward model (joint EM): %d starts, best %d, joint log-likelihood %.4f per trial; inspection "
             "log-likelihood per step %.5f -> %.5f (%.1f s)", info["starts"], info["best_start"],
             info["joint_loglik_per_trial"], inspect_before, inspect_after, info["seconds"])
    return {"table": fitted_r.mean[0].tolist(), "sd": fitted_r.sd[0].tolist(), "rows": rows, "info": info}


def joint_in_order(joint: dict[str, Any], order: list[int]) -> dict[str, Any]:
    """:func:`joint_reward_fit`'s result with its states relabelled: published ``j`` = the states
    the fit returned ``order[j]`` (the order :func:`~dbmm_rl.records.learned.state_order` gives
    the network as the fit left it)."""
    return {**joint, **{key: np.asarray(joint[key])[:, list(order)].tolist() for key in ("table", "sd")}}


def attach_reward_model(dbmm, records, order: list[int], learned: dict[str, Any],
                        joint: dict[str, Any] | None = None) -> dict[str, Any]:
    """The fit's hook: the reward model of ``records`` written into ``learned`` (learned_model.json)
    and returned as model meta (``{"reward_model": ...}``; ``{}`` without a reward column or when the
    model has no hidden-Markov structure, which is logged). ``joint``: the result of
    :func:`joint_reward_fit` in learned_model.json's order (:func:`joint_in_order`), published
    instead of least squares."""
    if joint is not None:
        model = {"table": joint["table"], "sd": joint["sd"], "method": JOINT_METHOD, "rows": joint["rows"],
                 "used_for_belief": False, "used_for_fit": True}
    else:
        try:
            model = reward_model_for(dbmm, records, order)
        except UserError as err:
            if "reward" in records.data.keys():
                log.warning("reward model: not fitted (%s)", err)
            return {}
        if model is None:
            return {}
        model["used_for_fit"] = False
    learned["reward_model"] = model
    log.info("reward model R[a, k] (learned_model.json's state order): %s", np.round(model["table"], 3).tolist())
    return {"reward_model": model}
