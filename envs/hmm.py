"""Known-model inference for discrete hidden Markov models: forward, forward–backward, Viterbi.

One implementation that every caller shares (the exact filter of the benchmarks, the basin search
of the trainer, the smoothing and decoding of records), in the spirit of dynamax's
``hmm_filter`` / ``hmm_smoother`` / ``hmm_posterior_mode``. A model is three arrays:

* ``initial [*P, K]``: p(s_0);
* ``transition [*P, A, K, K]``: ``transition[..., a, s, s'] = p(s_{t+1} = s' | s_t = s, a_t = a)``
  (an input-output HMM; ``A = 1`` for a plain HMM);
* ``obs_loglik [*P, N, L, K]``: ``log p(o_t | s_t = k, ...)`` of every step of ``N`` trials of
  ``L`` steps, so any emission family works (categorical tables, Gaussians, laws that read the
  previous observation or action). Or, keyword ``obs_lik``, the likelihoods themselves (e.g. a
  lookup in an emission table: no log and exp per entry; only where they cannot underflow).

``*P`` is an optional batch of models sharing the same ``N`` trials (e.g. restarts of a fit).
``action [N, L]`` (or ``[*P, N, L]``, or ``[.., L - 1]``) int64: ``action[:, t]`` is taken after
o_t, so ``s_{t+1} ~ transition[a_t, s_t]``. Two kinds of absent steps:

* ``observed [N, L]`` bool, False where o_t is missing: the state still moves, the step has no
  likelihood term (the belief is only predicted).
* ``mask [N, L]`` bool, False on padding after a trial's end (True up to the end, then False):
  padding adds no likelihood, and no transition into it is counted. Filtered and smoothed beliefs
  on padding are the belief predicted past the end; the Viterbi path is ``-1`` there.

Numerics: the recursions run on probabilities rescaled at every step (``exp(obs_loglik − max_k)``
and a normaliser per step, whose logs sum to the log-likelihood), which is exact in log-space terms
for any magnitude of the log-likelihoods; Viterbi runs on log-probabilities. Every function works
in the dtype and on the device of its inputs.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["hmm_filter", "hmm_smoother", "hmm_viterbi", "HMMFilterResult", "HMMSmootherResult",
           "predict", "update"]


class HMMFilterResult(NamedTuple):
    """Output of :func:`hmm_filter`.

    Attributes:
        log_likelihood: ``[*P, N]`` ``log p(o_observed | a)`` of every trial.
        log_evidence: ``[*P, N, L]`` ``log p(o_t | o_<t, a_<t)``; 0 where nothing was observed.
        filtered: ``[*P, N, L, K]`` p(s_t | o_≤t, a_<t) (= ``predicted`` where o_t is absent).
        predicted: ``[*P, N, L, K]`` p(s_t | o_<t, a_<t) (``initial`` at t = 0).
    """

    log_likelihood: Tensor
    log_evidence: Tensor
    filtered: Tensor
    predicted: Tensor


class HMMSmootherResult(NamedTuple):
    """Output of :func:`hmm_smoother`.

    Attributes:
        log_likelihood: ``[*P, N]`` as in :class:`HMMFilterResult`.
        filtered: ``[*P, N, L, K]`` the filtered beliefs (None with ``filtered=False``).
        smoothed: ``[*P, N, L, K]`` p(s_t | every observation and action of the trial).
        pairwise: ``[*P, A, K, K]`` expected transition counts summed over trials and steps,
            ``Σ_{n,t: a_t = a} p(s_t = i, s_{t+1} = j | trial n)`` (transitions into padding
            excluded); None unless asked for. With ``smoothed[..., 0, :]`` (initial counts) and
            ``smoothed`` weighted by the observations (emission counts) they are EM's statistics.
    """

    log_likelihood: Tensor
    filtered: Tensor | None
    smoothed: Tensor
    pairwise: Tensor | None


# ---------------------------------------------------------------------------------- primitives
def predict(belief: Tensor, transition: Tensor, action: Tensor) -> Tensor:
    """One prediction ``b̃(s') = Σ_s b(s) transition[a, s, s']`` for every row.

    Args:
        belief: ``[*P, N, K]`` probabilities.
        transition: ``[*P, A, K, K]``.
        action: ``[*P, N]`` (or ``[N]``) int64.

    Returns:
        ``[*P, N, K]``.

    >>> T = torch.tensor([[[0.9, 0.1], [0.0, 1.0]], [[1.0, 0.0], [1.0, 0.0]]])
    >>> predict(torch.tensor([[1.0, 0.0], [0.5, 0.5]]), T, torch.tensor([0, 1]))
    tensor([[0.9000, 0.1000],
            [1.0000, 0.0000]])
    """
    n_actions, k = transition.shape[-3], transition.shape[-1]
    # All actions' matrices side by side [*P, K, A*K]: one matmul for every action, then each row
    # takes its action's block (faster than gathering a [K, K] matrix per row).
    stacked = transition.transpose(-3, -2).reshape(*transition.shape[:-3], k, n_actions * k)
    every = (belief @ stacked).unflatten(-1, (n_actions, k))  # [*P, N, A, K]
    index = action.expand(belief.shape[:-1]).unsqueeze(-1).unsqueeze(-1).expand(*belief.shape[:-1], 1, k)
    return every.gather(-2, index).squeeze(-2)


def update(predicted: Tensor, obs_loglik: Tensor) -> tuple[Tensor, Tensor]:
    """Bayes' rule ``b(s) ∝ b̃(s) p(o | s)`` with the likelihood given as logs.

    Args:
        predicted: ``[..., K]`` prior probabilities.
        obs_loglik: ``[..., K]`` ``log p(o | s)`` (``-inf`` allowed).

    Returns:
        ``(filtered [..., K], log_evidence [...])``, ``log_evidence = log Σ_s b̃(s) p(o | s)``.
        An observation impossible under every state gives ``-inf`` evidence and NaN beliefs;
        callers decide whether that is an error.

    >>> b, ev = update(torch.tensor([0.5, 0.5]), torch.tensor([0.8, 0.2]).log())
    >>> b, round(ev.exp().item(), 6)
    (tensor([0.8000, 0.2000]), 0.5)
    """
    lik, shift = _scaled(obs_loglik)
    joint = predicted * lik
    total = joint.sum(-1, keepdim=True)
    return joint / total, torch.log(total.squeeze(-1)) + shift


def _scaled(obs_loglik: Tensor) -> tuple[Tensor, Tensor]:
    """``(exp(obs_loglik − shift) [..., K], shift [...])`` with ``shift`` the finite max over K
    (0 when every state is impossible)."""
    shift = obs_loglik.amax(-1)
    shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
    return torch.exp(obs_loglik - shift.unsqueeze(-1)), shift


# ---------------------------------------------------------------------------------- validation
def _prepare(initial: Tensor, transition: Tensor, obs_loglik: Tensor, action: Tensor | None,
             observed: Tensor | None, mask: Tensor | None):
    """Check shapes; return ``(action, observed or None, mask or None)``, each ``[*P, N, L]``, with
    ``observed`` already combined with ``mask``."""
    batch = tuple(initial.shape[:-1])
    k = initial.shape[-1]
    if transition.ndim != len(batch) + 3 or tuple(transition.shape[:-3]) != batch or transition.shape[-2:] != (k, k):
        raise ValueError(f"hmm: 'transition' must be [*P, A, K, K] = [{', '.join(map(str, batch + ('A', k, k)))}], "
                         f"got {list(transition.shape)}")
    if obs_loglik.ndim != len(batch) + 3 or tuple(obs_loglik.shape[:len(batch)]) != batch or obs_loglik.shape[-1] != k:
        raise ValueError(f"hmm: 'obs_loglik' must be [*P, N, L, K] with *P = {list(batch)} and K = {k}, "
                         f"got {list(obs_loglik.shape)}")
    n, length = obs_loglik.shape[-3:-1]
    n_actions = transition.shape[-3]
    if action is None:
        if n_actions != 1:
            raise ValueError(f"hmm: 'action' is required with {n_actions} actions")
        action = torch.zeros(n, length, dtype=torch.int64, device=obs_loglik.device)
    if action.dtype != torch.int64 or action.shape[-2] != n or action.shape[-1] not in (length, length - 1):
        raise ValueError(f"hmm: 'action' must be int64 [N, L] or [N, L-1] with N = {n}, L = {length}, "
                         f"got {action.dtype} {list(action.shape)}")
    if action.shape[-1] == length - 1:
        action = torch.cat([action, torch.zeros_like(action[..., :1])], -1)
    if action.numel() and (int(action.min()) < 0 or int(action.max()) >= n_actions):
        raise ValueError(f"hmm: 'action' must be in [0, {n_actions}), got values in "
                         f"[{int(action.min())}, {int(action.max())}]")
    action = action.expand(*batch, n, length)
    for name, flags in (("observed", observed), ("mask", mask)):
        if flags is not None and (flags.dtype != torch.bool or tuple(flags.shape[-2:]) != (n, length)):
            raise ValueError(f"hmm: {name!r} must be a bool tensor [N, L] = [{n}, {length}], "
                             f"got {flags.dtype} {list(flags.shape)}")
    if mask is not None:
        if bool((mask[..., 1:] & ~mask[..., :-1]).any()):
            raise ValueError("hmm: 'mask' must be True up to a trial's end and False after it (padding); "
                             "mark missing steps inside a trial with 'observed'")
        observed = mask if observed is None else observed & mask
        mask = mask.expand(*batch, n, length)
    if observed is not None:
        observed = observed.expand(*batch, n, length)
    return action, observed, mask


def _likelihoods(obs_loglik: Tensor | None, obs_lik: Tensor | None, observed: Tensor | None) -> tuple[Tensor, Tensor]:
    """Rescaled likelihoods, time-major ``[L, *P, N, K]`` (1 where absent), and their shifts
    ``[L, *P, N]``."""
    if obs_lik is not None:
        lik = obs_lik.movedim(-2, 0).contiguous()
        shift = torch.zeros(lik.shape[:-1], dtype=lik.dtype, device=lik.device)
    else:
        lik, shift = _scaled(obs_loglik.movedim(-2, 0))
    if observed is not None:
        absent = ~observed.movedim(-1, 0)
        lik = lik.masked_fill(absent.unsqueeze(-1), 1.0)
        shift = shift.masked_fill(absent, 0.0)
    return lik, shift


def _inputs(obs_loglik: Tensor | None, obs_lik: Tensor | None) -> Tensor:
    if (obs_loglik is None) == (obs_lik is None):
        raise ValueError("hmm: give exactly one of 'obs_loglik' (log p(o_t | s)) and 'obs_lik' (p(o_t | s))")
    return obs_loglik if obs_lik is None else obs_lik


def _forward(initial: Tensor, transition: Tensor, lik: Tensor, shift: Tensor, action: Tensor,
             observed: Tensor | None, keep_predicted: bool):
    """The forward pass on time-major arrays (``lik [L, *P, N, K]``, ``action [L, *P, N]``,
    ``observed [L, ..., N]``): ``(log_evidence [L, *P, N], filtered [L, *P, N, K], predicted or None)``.
    Time-major keeps every step's slice contiguous."""
    filtered = torch.empty_like(lik)
    predicted_all = torch.empty_like(lik) if keep_predicted else None
    log_c = torch.empty_like(shift)
    for t in range(lik.shape[0]):
        if t == 0:
            predicted = initial.unsqueeze(-2).expand(lik.shape[1:])
        else:
            predicted = predict(filtered[t - 1], transition, action[t - 1])
        if keep_predicted:
            predicted_all[t] = predicted
        joint = predicted * lik[t]
        total = joint.sum(-1, keepdim=True)
        if observed is not None:  # nothing observed (likelihood 1): the belief is the prediction
            total = total.masked_fill(~observed[t].unsqueeze(-1), 1.0)
        torch.div(joint, total, out=filtered[t])
        torch.log(total.squeeze(-1), out=log_c[t])
    return log_c + shift, filtered, predicted_all


def _batch_major(x: Tensor, event: int) -> Tensor:
    """``[L, *P, N, ...]`` → ``[*P, N, L, ...]`` (a view) with ``event`` trailing event dims."""
    return x.movedim(0, x.ndim - 1 - event)


# ---------------------------------------------------------------------------------- public API
def hmm_filter(initial: Tensor, transition: Tensor, obs_loglik: Tensor | None, action: Tensor | None = None, *,
               obs_lik: Tensor | None = None,
               observed: Tensor | None = None, mask: Tensor | None = None,
               keep_predicted: bool = True) -> HMMFilterResult:
    """The forward algorithm: filtered and predicted beliefs and the log-likelihood of every trial.

    Args: see the module docstring (``initial [*P, K]``, ``transition [*P, A, K, K]``,
    ``obs_loglik [*P, N, L, K]`` or ``obs_lik``, ``action [N, L]``, ``observed``/``mask [N, L]``);
    ``keep_predicted=False`` skips storing the predicted beliefs (``predicted`` is then None).

    Returns:
        :class:`HMMFilterResult` ``(log_likelihood [*P, N], log_evidence [*P, N, L],
        filtered [*P, N, L, K], predicted [*P, N, L, K])``.

    >>> initial = torch.tensor([0.5, 0.5], dtype=torch.float64)
    >>> T = torch.tensor([[[0.9, 0.1], [0.2, 0.8]]], dtype=torch.float64)
    >>> table = torch.tensor([[0.7, 0.3], [0.1, 0.9]], dtype=torch.float64)  # p(o | s)
    >>> obs = torch.tensor([[0, 1, 1]])
    >>> result = hmm_filter(initial, T, table.log().T[obs], observed=torch.tensor([[True, False, True]]))
    >>> result.filtered[0, 1].tolist() == result.predicted[0, 1].tolist()  # o_1 missing
    True
    >>> round(result.log_likelihood[0].item(), 6) == round(result.log_evidence[0].sum().item(), 6)
    True
    """
    action, observed, _ = _prepare(initial, transition, _inputs(obs_loglik, obs_lik), action, observed, mask)
    lik, shift = _likelihoods(obs_loglik, obs_lik, observed)
    log_evidence, filtered, predicted = _forward(initial, transition, lik, shift, action.movedim(-1, 0),
                                                 None if observed is None else observed.movedim(-1, 0),
                                                 keep_predicted)
    return HMMFilterResult(log_evidence.sum(0), _batch_major(log_evidence, 0), _batch_major(filtered, 1),
                           None if predicted is None else _batch_major(predicted, 1))


def hmm_smoother(initial: Tensor, transition: Tensor, obs_loglik: Tensor | None, action: Tensor | None = None, *,
                 obs_lik: Tensor | None = None,
                 observed: Tensor | None = None, mask: Tensor | None = None, pairwise: bool = False,
                 filtered: bool = True) -> HMMSmootherResult:
    """Forward–backward: p(s_t | the whole trial) and, with ``pairwise=True``, EM's transition counts.

    Args: as :func:`hmm_filter`, and

        pairwise: also return the expected transition counts ``[*P, A, K, K]``.
        filtered: also return the filtered beliefs (False saves a ``[*P, N, L, K]`` tensor: the
            smoothed beliefs are written over them).

    Returns:
        :class:`HMMSmootherResult` ``(log_likelihood [*P, N], filtered, smoothed [*P, N, L, K],
        pairwise)``.

    >>> initial = torch.tensor([0.5, 0.5], dtype=torch.float64)
    >>> T = torch.tensor([[[0.9, 0.1], [0.2, 0.8]]], dtype=torch.float64)
    >>> table = torch.tensor([[0.7, 0.3], [0.1, 0.9]], dtype=torch.float64)
    >>> post = hmm_smoother(initial, T, table.log().T[torch.tensor([[0, 1, 1]])], pairwise=True)
    >>> bool(torch.allclose(post.smoothed[0, -1], post.filtered[0, -1]))  # the last step: nothing after it
    True
    >>> round(post.pairwise.sum().item(), 6)  # one trial, two transitions
    2.0
    """
    action, observed, mask = _prepare(initial, transition, _inputs(obs_loglik, obs_lik), action, observed, mask)
    lik, shift = _likelihoods(obs_loglik, obs_lik, observed)
    action = action.movedim(-1, 0)  # time-major from here on: [L, *P, N, ...]
    log_evidence, alpha, _ = _forward(initial, transition, lik, shift, action,
                                      None if observed is None else observed.movedim(-1, 0), False)
    length, k = lik.shape[0], lik.shape[-1]
    n_actions = transition.shape[-3]
    live = None if mask is None else mask.movedim(-1, 0).unsqueeze(-1).to(lik.dtype)
    smoothed = alpha.clone() if filtered else alpha
    # Rescaled backward messages: β_t(i) = p(o_>t | s_t = i) / Π_{u>t} c_u, so γ_t = α_t β_t.
    # The c_u are the forward normalisers: exp(log evidence − shift), 1 where nothing was observed.
    scale = torch.exp(log_evidence - shift).unsqueeze(-1)
    transposed = transition.transpose(-1, -2)  # β_{t-1} = T[a] (lik_t β_t / c_t): predict with Tᵀ
    beta = torch.ones(lik.shape[1:], dtype=lik.dtype, device=lik.device)
    counts = torch.zeros(*transition.shape[:-3], n_actions * k, k, dtype=lik.dtype, device=lik.device) \
        if pairwise else None
    offsets = torch.arange(k, device=lik.device)
    for t in range(length - 1, 0, -1):
        smoothed[t] = alpha[t] * beta
        w = lik[t] * beta / scale[t]
        if pairwise:
            wc = w if live is None else w * live[t]
            # α_{t-1} placed in its action's block [*P, N, A*K], then one matmul sums over trials.
            placed = torch.zeros(*w.shape[:-1], n_actions * k, dtype=lik.dtype, device=lik.device)
            placed.scatter_(-1, action[t - 1].unsqueeze(-1) * k + offsets, alpha[t - 1])
            counts += placed.transpose(-1, -2) @ wc
        beta = predict(w, transposed, action[t - 1])
    smoothed[0] = alpha[0] * beta
    pair = None if counts is None else counts.unflatten(-2, (n_actions, k)) * transition
    return HMMSmootherResult(log_evidence.sum(0), _batch_major(alpha, 1) if filtered else None,
                             _batch_major(smoothed, 1), pair)


def hmm_viterbi(initial: Tensor, transition: Tensor, obs_loglik: Tensor | None, action: Tensor | None = None, *,
                obs_lik: Tensor | None = None,
                observed: Tensor | None = None, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The most likely state path of every trial (max-product in log-space).

    Args: as :func:`hmm_filter`.

    Returns:
        ``(path [*P, N, L] int64, log_joint [*P, N])``: the path maximising
        ``p(s_0..s_end, o_observed | a)`` (``-1`` on padding) and that maximum's log. Ties go to
        the lower state index.

    >>> initial = torch.tensor([0.5, 0.5], dtype=torch.float64)
    >>> T = torch.tensor([[[0.9, 0.1], [0.2, 0.8]]], dtype=torch.float64)
    >>> table = torch.tensor([[0.7, 0.3], [0.1, 0.9]], dtype=torch.float64)
    >>> path, _ = hmm_viterbi(initial, T, table.log().T[torch.tensor([[0, 1, 1, 0]])],
    ...                       mask=torch.tensor([[True, True, True, False]]))
    >>> path.tolist()
    [[1, 1, 1, -1]]
    """
    action, observed, mask = _prepare(initial, transition, _inputs(obs_loglik, obs_lik), action, observed, mask)
    obs_loglik = torch.log(obs_lik) if obs_loglik is None else obs_loglik
    ll = obs_loglik if observed is None else torch.where(observed.unsqueeze(-1), obs_loglik,
                                                         torch.zeros_like(obs_loglik))
    n, length, k = ll.shape[-3:]
    batch = tuple(initial.shape[:-1])
    log_t = torch.log(transition)  # [*P, A, K, K]
    delta = torch.log(initial).unsqueeze(-2) + ll[..., 0, :]  # [*P, N, K]
    back = torch.empty(*batch, n, length, k, dtype=torch.int64, device=ll.device)
    back[..., 0, :] = 0
    stay = torch.arange(k, device=ll.device).expand(*batch, n, k)
    for t in range(1, length):
        a = action[..., t - 1]
        index = a.unsqueeze(-1).unsqueeze(-1).unsqueeze(-1).expand(*a.shape, 1, k, k)
        step = log_t.unsqueeze(-4).expand(*batch, n, *log_t.shape[-3:]).gather(-3, index).squeeze(-3)
        scores = delta.unsqueeze(-1) + step  # [*P, N, K(from), K(to)]
        best, arg = scores.max(-2)
        new = best + ll[..., t, :]
        if mask is not None:  # past the end: carry the scores, the path stays
            live = mask[..., t].unsqueeze(-1)
            new = torch.where(live, new, delta)
            arg = torch.where(live, arg, stay)
        delta = new
        back[..., t, :] = arg
    log_joint, state = delta.max(-1)
    path = torch.empty(*batch, n, length, dtype=torch.int64, device=ll.device)
    for t in range(length - 1, -1, -1):
        path[..., t] = state
        state = back[..., t, :].gather(-1, state.unsqueeze(-1)).squeeze(-1)
    if mask is not None:
        path = torch.where(mask.expand_as(path), path, torch.full_like(path, -1))
    return path, log_joint
