"""The discrete Bayes filter, written once.

Used by the environments' ``exact_belief``, the :class:`~dbmm_rl.reference_filters.ExactBayesFilter`
transform, the forward-algorithm log-likelihood of the metrics, and the Bayes-structured
belief-inference network. Everything is in log-space so that vanishing probabilities stay finite.
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["bayes_update", "predict", "log_predict", "forward_loglik"]


def predict(belief: Tensor, transition: Tensor, action: Tensor) -> Tensor:
    """Belief transition with a known model: ``b̃(s') = Σ_s b(s) P[a, s, s']``.

    Args:
        belief: ``[..., S]`` probabilities.
        transition: ``[A, S, S]`` with ``transition[a, s, s'] = p(s' | s, a)``.
        action: ``[...]`` int64 action indices.

    Returns:
        ``[..., S]`` prior belief.
    """
    n_actions, n_states, _ = transition.shape
    if belief.shape[:-1] != action.shape:
        matrices = transition[action]  # [..., S, S], broadcasting belief against action
        return (belief.unsqueeze(-2) @ matrices).squeeze(-2)
    # One [.., S] x [S, A*S] matmul for every action at once, then pick each row's action: about
    # 4x faster than gathering a [..., S, S] matrix per row at batch 4096 (measured, CPU time).
    every_action = belief @ transition.permute(1, 0, 2).reshape(n_states, n_actions * n_states)
    index = action.reshape(*action.shape, 1, 1).expand(*action.shape, 1, n_states)
    return every_action.view(*action.shape, n_actions, n_states).gather(-2, index).squeeze(-2)


def log_predict(log_belief: Tensor, log_transition: Tensor, action: Tensor) -> Tensor:
    """Log-space :func:`predict`: ``log Σ_s exp(log b(s) + log P[a, s, s'])``."""
    return torch.logsumexp(log_belief.unsqueeze(-1) + log_transition[action], dim=-2)


def bayes_update(log_prior: Tensor, obs_loglik: Tensor) -> tuple[Tensor, Tensor]:
    """Bayes' rule ``b(s) ∝ b̃(s) p(o | s)`` in log-space.

    Args:
        log_prior: ``[..., S]`` log prior belief (``-inf`` allowed for impossible states).
        obs_loglik: ``[..., S]`` log p(o | s).

    Returns:
        ``(log_posterior [..., S], log_evidence [...])`` where the evidence is
        ``log Σ_s b̃(s) p(o | s)``. An observation impossible under every state gives
        ``log_evidence = -inf``; callers decide whether that is an error.
    """
    joint = log_prior + obs_loglik
    log_evidence = torch.logsumexp(joint, dim=-1)
    return joint - log_evidence.unsqueeze(-1), log_evidence


def forward_loglik(model, observation: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
    """Per-step predictive log-likelihood ``log p(o_t | o_<t, a_<t)`` by the forward algorithm.

    Args:
        model: a :class:`envs.models.DiscretePOMDP`.
        observation: ``[B, L, *obs_shape]``; ``observation[:, 0]`` is a trial's first observation.
        action: ``[B, L]`` int64; ``action[:, t]`` is taken after ``observation[:, t]``.
        mask: optional ``[B, L]`` bool, False on padding (those steps get 0).

    Returns:
        ``[B, L]`` log-likelihood of each step.
    """
    batch, length = observation.shape[:2]
    log_transition = torch.log(model.transition)
    log_belief = torch.log(model.initial_belief).expand(batch, -1)
    out = []
    for t in range(length):
        if t == 0:
            log_prior = log_belief
            loglik = model.obs_loglik(observation[:, 0], None, None, is_first=torch.ones(batch, dtype=torch.bool))
        else:
            log_prior = log_predict(log_belief, log_transition, action[:, t - 1])
            loglik = model.obs_loglik(
                observation[:, t], observation[:, t - 1], action[:, t - 1],
                is_first=torch.zeros(batch, dtype=torch.bool),
            )
        log_belief, log_evidence = bayes_update(log_prior, loglik)
        out.append(log_evidence)
    result = torch.stack(out, dim=1)
    if mask is not None:
        result = torch.where(mask, result, torch.zeros_like(result))
    return result
