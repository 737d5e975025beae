"""What a fit learned, as numbers: ``learned_model.json``, the published state order, and the
arrays of the hidden Markov model inside a DBMM.

One state order everywhere: ``dbmm-fit`` relabels the fitted network's states once
(:meth:`~dbmm_rl.model.dbmm.DBMM.permute_states` with :func:`state_order`) before saving, so the
network's own state ``k`` is state ``k`` of ``learned_model.json``, of ``dbmm-filter``'s ``b_k``,
``smoothed_k`` and ``viterbi`` columns, of the figures and of any cost table over states.
(Models saved before that carry the permutation in ``meta["state_order"]``, which the filter
applies.)

For a model with a hidden-Markov structure (:func:`dbmm_rl.records.smoothing.hmm_structure`)
the JSON *is* the model: ``initial_belief``, ``transition`` and the per-state ``observation``
parameters reproduce the filter's beliefs exactly (up to float rounding).
"""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor

from dbmm_rl.common.errors import UserError
from dbmm_rl.records.format import model_input

__all__ = ["state_order", "publish_state_order", "learned_model", "model_arrays", "observation_parameters"]


@torch.no_grad()
def state_order(dbmm, data: TensorDict) -> list[int]:
    """States sorted by how often they are the most likely state at t = 0 (then by mean posterior
    at t = 0): ``order[0]`` is the most frequent initial state.

    ``data``: records' ``[B, L]`` TensorDict (``observation``, ``action``, ``mask``, optional
    ``observed``)."""
    if not dbmm.categorical:
        return list(range(dbmm.family.n_states if hasattr(dbmm.family, "n_states") else 1))
    inp = model_input(data[:2000])
    obs = inp["observation"]
    kwargs = {"observed": inp["observed"][:, :1]} if "observed" in inp.keys() else {}
    post = dbmm.filter(obs[:, :1], inp["action"][:, :1], mask=inp["mask"][:, :1], **kwargs)["posterior_belief"][:, 0]
    k = post.shape[-1]
    counts = torch.bincount(post.argmax(-1), minlength=k).double()
    key = counts * 10 + post.mean(0).double()  # counts first, mean posterior breaks ties
    return torch.argsort(key, descending=True).tolist()


def _hmm_reason(dbmm) -> str | None:
    from dbmm_rl.records.smoothing import hmm_structure

    return hmm_structure(dbmm)


@torch.no_grad()
def model_arrays(dbmm) -> tuple[Tensor, Tensor, Tensor]:
    """The input-output HMM of a hidden-Markov-structured DBMM with a categorical, non-autoregressive
    κ, in float64 and the model's (= the published) state order: ``(initial [K], transition [A, K, K],
    observation [K, O])`` with ``transition[a, i, j] = p(s' = j | s = i, a)`` and
    ``observation[k, o] = p(o | s = k)`` — the arrays of the POMDP the decision tools solve.

    Raises :class:`~dbmm_rl.common.errors.UserError` naming what is missing for other models.

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> m = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
    ...                n_observations=4, architecture="bayes_kappa", hidden=8, residual=False)
    >>> initial, transition, observation = model_arrays(m)
    >>> tuple(initial.shape), tuple(transition.shape), tuple(observation.shape)
    ((3,), (2, 3, 3), (3, 4))
    >>> bool(torch.allclose(observation.sum(-1), torch.ones(3, dtype=torch.float64)))
    True
    """
    reason = _hmm_reason(dbmm)
    kappa = dbmm.kappa
    if reason is None and (kappa.kind != "categorical" or kappa.autoregressive):
        reason = (f"its observation model is {'an autoregressive ' if kappa.autoregressive else ''}"
                  f"{kappa.kind!r}, not a categorical table")
    if reason is not None:
        raise UserError(f"model_arrays: needs a model with a hidden-Markov structure and a categorical, "
                        f"non-autoregressive observation model, but {reason}")
    table = kappa.enumerated_loglik(torch.arange(kappa.n_params, device=dbmm.device)).T.exp()  # [K, O]
    return (dbmm.initial_prior(()).double().cpu(), dbmm.transition_net.matrices().double().cpu(),
            table.double().cpu())


def _dist_params(kind: str, dist) -> dict[str, Any]:
    """Per-state parameters of κ's distribution (batch ending in the states)."""
    if kind == "categorical":
        return {"probabilities": dist.probs.double().tolist()}
    if kind == "gaussian":
        base = dist.base_dist
        return {"loc": base.loc.double().tolist(), "scale": base.scale.double().tolist()}
    inner = dist.dist
    out = {"loc": inner.loc.double().tolist(), "scale": inner.scale.double().tolist(),
           "upper_bound": float(inner.high.reshape(-1)[0])}
    if kind == "truncated_student_t":
        out["df"] = inner.df.double().tolist()
    return out


def _default_grid(first: dict[str, Any], points: int = 9) -> list[float]:
    """``points`` previous-observation values spanning the first-step laws: from the lowest
    ``loc − 2 scale`` to the highest ``loc + 2 scale`` over the states (first coordinate), cut at
    the upper bound if there is one."""
    loc = torch.tensor(first["loc"], dtype=torch.float64).reshape(len(first["loc"]), -1)[:, 0]
    scale = torch.tensor(first["scale"], dtype=torch.float64).reshape(len(first["scale"]), -1)[:, 0]
    low, high = float((loc - 2 * scale).min()), float((loc + 2 * scale).max())
    if "upper_bound" in first:
        high = min(high, first["upper_bound"])
        low = min(low, high - 1e-6)
    return torch.linspace(low, high, points, dtype=torch.float64).tolist()


@torch.no_grad()
def observation_parameters(dbmm, prev_observation_grid: list[float] | None = None) -> dict[str, Any]:
    """κ's parameters for every state, exactly (categorical beliefs).

    Non-autoregressive κ: ``probabilities [K][O]`` (categorical), or ``loc``, ``scale``
    ``[K][obs_dim]`` (Gaussian: ``N(loc, scale²)`` per dimension) or ``[K]`` (truncated normal /
    Student-t, with ``df [K]`` and ``upper_bound``: the law of the untruncated variable, cut at the
    bound). Autoregressive κ (reads ``a_{t-1}`` and ``o_{t-1}``): ``first`` (a trial's first step
    and the step after a missing observation) and ``after[a][g]`` for every previous action ``a``
    and previous observation ``g`` of ``prev_observation_grid`` (every level for categorical
    observations; for continuous ones the given grid, by default 9 values from the lowest
    ``loc − 2 scale`` to the highest ``loc + 2 scale`` of the first-step laws; written in the JSON).
    """
    kappa = dbmm.kappa
    k = dbmm.family.n_states
    states = torch.arange(k, device=dbmm.device)
    out: dict[str, Any] = {"kind": kappa.kind, "states": "per state, in the published order"}
    if not kappa.autoregressive:
        out.update(_dist_params(kappa.kind, kappa.state_distribution(states)))
        return out
    first = torch.ones(k, dtype=torch.bool, device=dbmm.device)
    prev_obs0, prev_act0 = dbmm.placeholder_observation((k,)), dbmm.placeholder_action((k,))
    out["first"] = _dist_params(kappa.kind, kappa.state_distribution(states, prev_obs0, prev_act0, first))
    if kappa.kind == "categorical":
        grid = list(range(kappa.n_params))
    else:
        if prev_observation_grid is None:
            grid = _default_grid(out["first"])
        else:
            grid = [float(g) for g in prev_observation_grid]
    n_actions = dbmm.spaces()["n_actions"]
    if n_actions is None:
        raise UserError("observation_parameters: an autoregressive κ with continuous actions has no finite table")
    out["prev_observation_grid"] = grid
    after = []
    for a in range(n_actions):
        per_g = []
        for g in grid:
            if kappa.kind == "categorical":
                prev = torch.full((k,), int(g), dtype=torch.int64, device=dbmm.device)
            else:
                prev = torch.full((k, kappa.obs_dim), float(g), dtype=dbmm.dtype, device=dbmm.device)
            act = torch.full((k,), a, dtype=torch.int64, device=dbmm.device)
            per_g.append(_dist_params(kappa.kind, kappa.state_distribution(states, prev, act, ~first)))
        after.append(per_g)
    out["after"] = after
    return out


def _permuted(value, perm: list[int], depth: int):
    """``value`` (nested lists, states on the first ``depth`` levels... see callers) with the state
    axis at nesting ``depth`` reordered by ``perm``."""
    if depth == 0:
        return [value[i] for i in perm]
    return [_permuted(v, perm, depth - 1) for v in value]


def _permute_observation(obs: dict[str, Any], perm: list[int]) -> dict[str, Any]:
    out = dict(obs)
    for key in ("probabilities", "loc", "scale", "df"):
        if key in out:
            out[key] = _permuted(out[key], perm, 0)
    if "first" in out:
        out["first"] = _permute_observation(out["first"], perm)
    if "after" in out:
        out["after"] = [[_permute_observation(o, perm) for o in per_a] for per_a in out["after"]]
    return out


def publish_state_order(dbmm, data: TensorDict, order: list[int] | None = None) -> list[int]:
    """Relabel ``dbmm``'s states in place into the published order (``order``, default
    :func:`state_order`) when its networks allow it (:meth:`~dbmm_rl.model.dbmm.DBMM.permute_states`):
    returns the permutation still to apply on output — the identity then, ``order`` for other
    networks (which ``dbmm-fit`` stores in ``meta["state_order"]``)."""
    order = state_order(dbmm, data) if order is None else [int(i) for i in order]
    if dbmm.categorical:
        try:
            dbmm.permute_states(order)
        except ValueError:  # networks without per-state layers to permute: relabel on output
            return order
        return list(range(len(order)))
    return order


@torch.no_grad()
def learned_model(dbmm, order: list[int] | None = None, prev_observation_grid: list[float] | None = None
                  ) -> dict[str, Any]:
    """What was learned, as numbers (published state ``j`` = the network's state ``order[j]``;
    ``dbmm-fit`` has already made its network's order the published one, :func:`publish_state_order`).

    Categorical beliefs: ``hmm`` (True when the model has a hidden-Markov structure: then the file
    is the model), ``transition[a][i][j]`` = p(s' = j | s = i, a) (for an HMM its matrices; otherwise
    T_ω applied to point masses, residual networks included), ``bayes_matrices`` (the structured
    networks' own stochastic matrices), ``observation`` (:func:`observation_parameters`) and
    ``initial_belief``; ``state_order`` is the ``order`` applied.

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> m = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
    ...                n_observations=4, architecture="bayes_kappa", hidden=4, residual=False)
    >>> d = learned_model(m)
    >>> d["hmm"], len(d["transition"]), len(d["transition"][0]), len(d["observation"]["probabilities"][0])
    (True, 2, 3, 4)
    """
    kw = dict(getattr(dbmm, "build_kwargs", {}) or {})
    out: dict[str, Any] = {"build_kwargs": kw}
    if not dbmm.categorical:
        out["initial_belief"] = dbmm.initial_prior().tolist()
        return out
    k = dbmm.family.n_states
    perm = list(range(k)) if order is None else [int(i) for i in order]
    if sorted(perm) != list(range(k)):
        raise ValueError(f"order = {perm!r} is not a permutation of 0..{k - 1}")
    out["state_order"] = perm
    reason = _hmm_reason(dbmm)
    out["hmm"] = reason is None
    if reason is not None:
        out["not_hmm_because"] = reason

    def both(m: Tensor) -> list:  # [A, K, K] with both state axes permuted
        return m[:, perm][:, :, perm].double().tolist()

    t_net = dbmm.transition_net
    if hasattr(t_net.action_input, "n"):
        if reason is None:
            out["transition"] = both(t_net.matrices())
        else:
            eye = torch.eye(k, dtype=dbmm.dtype, device=dbmm.device)
            rows = []
            for a in range(t_net.action_input.n):
                prior, _ = t_net.log_forward(eye, torch.log(eye), torch.full((k,), a, dtype=torch.int64,
                                                                           device=dbmm.device))
                rows.append(prior)
            out["transition"] = both(torch.stack(rows))
    if hasattr(t_net, "matrices"):
        out["bayes_matrices"] = both(t_net.matrices())
    out["observation"] = _permute_observation(observation_parameters(dbmm, prev_observation_grid), perm)
    out["initial_belief"] = dbmm.initial_prior()[perm].double().tolist()
    return out
