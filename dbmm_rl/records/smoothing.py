"""Smoothing and decoding of records: p(s_t | the whole trial) and the most likely state path.

A DBMM with a hidden-Markov structure — a categorical belief, T_ω the per-action stochastic
matrices (no residual network), Q_ψ the exact Bayes update with κ (``architecture="bayes_kappa"``,
no correction network) — *is* an input-output HMM: its filter is the forward algorithm of
``(b̃_0, T[a], κ)``. Its smoothed beliefs and Viterbi path are then exact, computed by
:mod:`envs.hmm` from the initial prior, the matrices and κ's per-state log-likelihood of every
step (the ``obs_loglik`` that :meth:`~dbmm_rl.model.dbmm.DBMM.filter` returns, so missing steps,
padding and κ laws that read the previous observation or action are handled exactly as in the
filter). Models without that structure are refused with a :class:`~dbmm_rl.common.errors.UserError`
saying which part is missing: their belief is not a posterior of an HMM, so "smoothed" would
have no definition.

State order: ``smoothed_k`` and ``viterbi`` use the order of the filter's ``b_k`` columns and of
``learned_model.json`` (``dbmm.meta["state_order"]`` when a saved model has one).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from dbmm_rl.common.errors import UserError
from dbmm_rl.records.format import model_input, records_for_model
from envs import hmm

__all__ = ["hmm_structure", "smooth_batch", "smooth_records", "published_order"]


def _zero(module) -> bool:
    return bool((module.w_out == 0).all() and (module.b_out == 0).all())


def hmm_structure(dbmm) -> str | None:
    """Why ``dbmm`` is not an input-output HMM, or None if it is one.

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> m = build_dbmm(belief="categorical", n_states=2, n_actions=2, observation="categorical",
    ...                n_observations=3, architecture="bayes_kappa", hidden=4, residual=False)
    >>> hmm_structure(m) is None
    True
    >>> hmm_structure(build_dbmm(belief="categorical", n_states=2, n_actions=2, observation="categorical",
    ...                          n_observations=3, architecture="gated", hidden=4))
    "its transition network is 'GatedTransition', not the per-action stochastic matrices (architecture 'bayes_kappa')"
    """
    from dbmm_rl.model.inference import BayesInference
    from dbmm_rl.model.transition import BayesTransition

    if not dbmm.categorical:
        return f"its belief is {type(dbmm.family).__name__}, not categorical"
    t_net, q_net = dbmm.transition_net, dbmm.inference_net
    if not isinstance(t_net, BayesTransition):
        return (f"its transition network is {type(t_net).__name__!r}, not the per-action stochastic matrices "
                "(architecture 'bayes_kappa')")
    if not hasattr(t_net.action_input, "n"):
        return "its actions are continuous"
    if t_net.use_residual and not _zero(t_net.residual):
        return "its transition has a non-zero residual network (fit with model.residual=false)"
    if not isinstance(q_net, BayesInference) or not q_net.uses_obs_loglik:
        return (f"its inference network is {type(q_net).__name__!r} without κ's likelihood, not the Bayes "
                "update with κ (architecture 'bayes_kappa')")
    if not _zero(q_net.trunk):
        return "its inference network has a non-zero correction g_ψ (fit with model.residual=false)"
    return None


def _require_hmm(dbmm, what: str) -> None:
    reason = hmm_structure(dbmm)
    if reason is not None:
        raise UserError(f"{what}: needs a model with a hidden-Markov structure (categorical belief, "
                        f"architecture 'bayes_kappa', no residual networks), but {reason}")


def published_order(dbmm) -> list[int]:
    """The internal state index of every published state: ``b_j`` / ``smoothed_j`` / state ``j`` of
    ``learned_model.json`` is internal state ``order[j]`` (identity without ``meta["state_order"]``)."""
    k = dbmm.family.n_states
    order = (getattr(dbmm, "meta", None) or {}).get("state_order")
    if order is None:
        return list(range(k))
    if sorted(order) != list(range(k)):
        raise UserError(f"model meta 'state_order' = {order!r} is not a permutation of 0..{k - 1}")
    return list(order)


@torch.no_grad()
def smooth_batch(dbmm, observation: Tensor, action: Tensor, mask: Tensor, observed: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Exact forward–backward and Viterbi of a hidden-Markov-structured DBMM on ``[B, L]`` trials.

    Returns ``(filtered, smoothed [B, L, K], viterbi [B, L] int64 (-1 on padding), log_likelihood
    [B])`` in float64 and the model's internal state order.
    """
    _require_hmm(dbmm, "smooth")
    out = dbmm.filter(observation, action, mask=mask, observed=observed)
    initial = dbmm.initial_prior(()).double()
    transition = dbmm.transition_net.matrices().double()
    obs_loglik = out["obs_loglik"].double()
    action = action if action.shape[1] == observation.shape[1] else action[:, : observation.shape[1]]
    post = hmm.hmm_smoother(initial, transition, obs_loglik, action, observed=observed & mask, mask=mask)
    path, _ = hmm.hmm_viterbi(initial, transition, obs_loglik, action, observed=observed & mask, mask=mask)
    return post.filtered, post.smoothed, path, post.log_likelihood


def smooth_records(dbmm, records: Any, *, batch_size: int = 512, **load_kwargs):
    """Smoothed beliefs and the most likely state path of every trial: one row per (trial, t).

    Args:
        dbmm: a model with a hidden-Markov structure (``dbmm-fit`` builds one for discrete
            observations by default); others raise :class:`~dbmm_rl.common.errors.UserError`.
        records: :class:`~dbmm_rl.records.format.Records`, or a DataFrame in the record format
            (``load_kwargs`` go to :func:`~dbmm_rl.records.format.records_from_dataframe`).
        batch_size: trials per call.

    Returns:
        a DataFrame ``trial, t, smoothed_0..smoothed_{K-1}, viterbi``: p(s_t | every observation
        and action of the trial) and the state of the most likely path, in the state order of the
        filter's ``b_k`` and of ``learned_model.json``. Rows follow :func:`filter_records`'s.

    >>> import pandas as pd
    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> m = build_dbmm(belief="categorical", n_states=2, n_actions=2, observation="categorical",
    ...                n_observations=3, architecture="bayes_kappa", hidden=4, residual=False)
    >>> df = pd.DataFrame({"trial": ["x", "x", "x"], "t": [0, 1, 2], "action": [0, 1, None],
    ...                    "observation": [2, None, 1]})
    >>> out = smooth_records(m, df)
    >>> list(out.columns), len(out), bool(abs(out[["smoothed_0", "smoothed_1"]].sum(1) - 1).max() < 1e-9)
    (['trial', 't', 'smoothed_0', 'smoothed_1', 'viterbi'], 3, True)
    """
    import pandas as pd

    _require_hmm(dbmm, "smooth")
    records = records_for_model(dbmm, records, **load_kwargs)
    if batch_size < 1:
        raise UserError(f"batch_size = {batch_size!r}: expected an int >= 1")
    smoothed, paths = [], []
    for lo in range(0, len(records), batch_size):
        data = model_input(records.data[lo:lo + batch_size])
        _, sm, path, _ = smooth_batch(dbmm, data["observation"], data["action"], data["mask"], data["observed"])
        smoothed.append(sm)
        paths.append(path)
    smoothed_all, path_all = torch.cat(smoothed), torch.cat(paths)
    order = published_order(dbmm)
    rank = np.argsort(order)  # internal state -> published index
    mask = records.data["mask"].numpy()
    b, t = np.nonzero(mask)
    cols: dict[str, Any] = {"trial": np.asarray(records.trials, dtype=object)[b], "t": t}
    flat = smoothed_all.numpy()[b, t][:, order]
    for k in range(flat.shape[-1]):
        cols[f"smoothed_{k}"] = flat[:, k]
    cols["viterbi"] = rank[path_all.numpy()[b, t]].astype(np.int64)
    return pd.DataFrame(cols)
