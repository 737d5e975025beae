"""Known-model inference and simulation: pure functions on a model description.

A benchmark is a model description (:mod:`envs.models`) plus these functions, in the spirit of
dynamax's ``hmm_filter``: the algorithm is written once and every user calls it. The forward
algorithm itself is :mod:`envs.hmm`'s (shared with the basin search and the records' smoothing);
this module turns a model description into its arrays.

* Bayes primitives: :func:`predict`, :func:`log_predict`, :func:`bayes_update` (log-space).
* The exact discrete filter: :func:`exact_filter_step` (one step, online) and
  :func:`exact_filter` (whole sequences, with padding and missing observations); the
  forward-algorithm log-likelihood :func:`forward_loglik` is its evidence. The env's
  ``exact_belief``, :class:`~dbmm_rl.benchmarks.reference_filters.ExactBayesFilter`, the evaluation's
  exact log-likelihood and the experiments all run on these, so they agree to the last bit.
* Simulation: :func:`sample_start` / :func:`sample_step` (one step, used by the envs) and
  :func:`sample_trajectory` (whole trials under a policy or a fixed action sequence). Given
  the same generator state they make the same draws in the same order as an env rollout.

Step order (every benchmark): s_0 ~ b_0, o_0 ~ p(·|s_0); then for t ≥ 0 the action a_t is
chosen after o_t, s_{t+1} ~ p(·|s_t, a_t) and o_{t+1} ~ p(·|s_{t+1}, a_t, o_t).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import torch
from tensordict import TensorDict
from torch import Tensor

from envs import hmm
from envs.models import ContinuousPOMDP, DiscretePOMDP

__all__ = [
    "predict",
    "log_predict",
    "bayes_update",
    "exact_filter_step",
    "exact_filter",
    "ExactFilterResult",
    "forward_loglik",
    "sample_start",
    "sample_step",
    "sample_trajectory",
]


# ---------------------------------------------------------------------------------- primitives
def predict(belief: Tensor, transition: Tensor, action: Tensor) -> Tensor:
    """Belief transition with a known model: ``b̃(s') = Σ_s b(s) P[a, s, s']``.

    Args:
        belief: ``[..., S]`` probabilities.
        transition: ``[A, S, S]`` with ``transition[a, s, s'] = p(s' | s, a)``.
        action: ``[...]`` int64 action indices.

    Returns:
        ``[..., S]`` prior belief.

    >>> P = torch.tensor([[[0.9, 0.1], [0.0, 1.0]]])
    >>> predict(torch.tensor([[1.0, 0.0]]), P, torch.tensor([0]))
    tensor([[0.9000, 0.1000]])
    """
    if belief.shape[:-1] != action.shape:
        matrices = transition[action]  # [..., S, S], broadcasting belief against action
        return (belief.unsqueeze(-2) @ matrices).squeeze(-2)
    # One [.., S] x [S, A*S] matmul for every action at once, then pick each row's action: about
    # 4x faster than gathering a [..., S, S] matrix per row at batch 4096 (measured, CPU time).
    return hmm.predict(belief, transition, action)


def log_predict(log_belief: Tensor, log_transition: Tensor, action: Tensor) -> Tensor:
    """Log-space :func:`predict`: ``log Σ_s exp(log b(s) + log P[a, s, s'])``.

    >>> P = torch.tensor([[[0.9, 0.1], [0.0, 1.0]]])
    >>> log_predict(torch.tensor([[0.0, -float("inf")]]), P.log(), torch.tensor([0])).exp()
    tensor([[0.9000, 0.1000]])
    """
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

    >>> log_post, log_ev = bayes_update(torch.tensor([0.5, 0.5]).log(), torch.tensor([0.8, 0.2]).log())
    >>> log_post.exp(), log_ev.exp()
    (tensor([0.8000, 0.2000]), tensor(0.5000))
    """
    joint = log_prior + obs_loglik
    log_evidence = torch.logsumexp(joint, dim=-1)
    return joint - log_evidence.unsqueeze(-1), log_evidence


# ---------------------------------------------------------------------------------- exact filter
def exact_filter_step(model: DiscretePOMDP, belief: Tensor | None, observation: Tensor,
                      prev_observation: Tensor | None = None, prev_action: Tensor | None = None,
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """One step of the exact Bayes filter of a :class:`~envs.models.DiscretePOMDP`.

    ``belief=None`` is a trial's first step: the prediction is ``model.initial_belief`` and
    o_0 is scored with ``is_first=True``. Otherwise ``b̃_t = predict(b_{t-1}, P, a_{t-1})`` and
    ``b_t ∝ b̃_t · p(o_t | s, a_{t-1}, o_{t-1})``. The prediction is done on probabilities (a
    sum of non-negative terms, no cancellation), the update in log-space.

    Args:
        model: the true model.
        belief: ``[N, S]`` b_{t-1}, or ``None`` at t = 0.
        observation: ``[N, *obs_shape]`` o_t.
        prev_observation: ``[N, *obs_shape]`` o_{t-1} (required after t = 0).
        prev_action: ``[N]`` int64 a_{t-1} (required after t = 0).

    Returns:
        ``(log_evidence [N], filtered [N, S], predicted [N, S])`` with
        ``log_evidence = log p(o_t | o_<t, a_<t)``; probabilities in the model's dtype.

    >>> from envs.bridge import BridgeModel
    >>> model = BridgeModel()
    >>> ev, b0, _ = exact_filter_step(model, None, torch.tensor([0]))
    >>> b0
    tensor([[1., 0., 0., 0., 0.]])
    >>> ev, b1, prior = exact_filter_step(model, b0, torch.tensor([1]), torch.tensor([0]), torch.tensor([0]))
    >>> b1.sum().item() == 1.0 or abs(b1.sum().item() - 1.0) < 1e-6
    True
    """
    n = observation.shape[0]
    if belief is None:
        predicted = model.initial_belief.expand(n, -1)
    else:
        if prev_action is None:
            raise ValueError("exact_filter_step: key 'prev_action' is required after the first step")
        predicted = hmm.predict(belief, model.transition, prev_action)
    loglik = _obs_loglik(model, observation, prev_observation, prev_action, belief is None)
    filtered, log_evidence = hmm.update(predicted, loglik.to(predicted.dtype))
    # Beliefs stay in the model's dtype (an observation of another dtype must not change it).
    return log_evidence, filtered.to(predicted.dtype), predicted


def _obs_loglik(model: DiscretePOMDP, observation: Tensor, prev_observation: Tensor | None,
                prev_action: Tensor | None, first: bool) -> Tensor:
    """``log p(o_t | s, a_{t-1}, o_{t-1})`` ``[N, S]`` of the rows of one step."""
    n = observation.shape[0]
    is_first = torch.full((n,), first, dtype=torch.bool, device=observation.device)
    return model.obs_loglik(observation, None if first else prev_observation, None if first else prev_action,
                            is_first)


class ExactFilterResult(NamedTuple):
    """Output of :func:`exact_filter` (probabilities in the model's dtype).

    Attributes:
        log_evidence: ``[B, L]`` ``log p(o_t | o_<t, a_<t)``; 0 where nothing was observed.
        filtered: ``[B, L, S]`` b_t, the belief after o_t (= ``predicted`` where o_t is missing).
        predicted: ``[B, L, S]`` b̃_t, the belief before o_t (``initial_belief`` at t = 0).
    """

    log_evidence: Tensor
    filtered: Tensor
    predicted: Tensor


def exact_filter(model: DiscretePOMDP, observation: Tensor, action: Tensor, mask: Tensor | None = None,
                 *, observed: Tensor | None = None) -> ExactFilterResult:
    """The exact Bayes filter over whole sequences, with padding and missing observations.

    Args:
        model: a :class:`~envs.models.DiscretePOMDP`.
        observation: ``[B, L, *obs_shape]``; ``observation[:, 0]`` is a trial's first observation.
            Where an observation is missing its value is a placeholder (never evaluated).
        action: ``[B, L]`` int64; ``action[:, t]`` is taken after ``observation[:, t]`` (the last
            one is unused and may be left out: ``[B, L-1]``).
        mask: optional ``[B, L]`` bool, False on padding.
        observed: optional ``[B, L]`` bool, False where o_t is missing: there the belief is only
            predicted (``filtered = predicted``) and the step adds no evidence. Padding is treated
            the same way. For a model whose observation law depends on o_{t-1}
            (``model.autoregressive``) an observation right after a missing one has no defined
            likelihood and raises ``ValueError``.

    Returns:
        :class:`ExactFilterResult` ``(log_evidence [B, L], filtered [B, L, S], predicted [B, L, S])``.

    >>> from envs.bridge import BridgeModel
    >>> obs = torch.tensor([[0, 1, 2, 2]]); act = torch.zeros(1, 4, dtype=torch.int64)
    >>> result = exact_filter(BridgeModel(), obs, act, observed=torch.tensor([[True, False, True, True]]))
    >>> result.log_evidence[0, 1].item(), torch.equal(result.filtered[0, 1], result.predicted[0, 1])
    (0.0, True)
    """
    if not isinstance(model, DiscretePOMDP):
        raise ValueError(f"exact_filter: model must be a DiscretePOMDP, got {type(model).__name__}")
    if (observation.ndim < 2 or action.ndim != 2 or action.shape[0] != observation.shape[0]
            or action.shape[1] not in (observation.shape[1], observation.shape[1] - 1)):
        raise ValueError(f"exact_filter: keys 'observation' {tuple(observation.shape)} and 'action' "
                         f"{tuple(action.shape)} must be [B, L, ...] and [B, L] (or [B, L-1])")
    batch, length = observation.shape[:2]
    present = None
    for name, flags in (("mask", mask), ("observed", observed)):
        if flags is None:
            continue
        if flags.dtype != torch.bool or flags.shape != (batch, length):
            raise ValueError(f"exact_filter: key {name!r} must be a bool tensor of shape {[batch, length]}, "
                             f"got {flags.dtype} {list(flags.shape)}")
        present = flags if present is None else present & flags
    if present is not None and bool(present.all()):
        present = None
    if present is not None and getattr(model, "autoregressive", False):
        after_gap = present[:, 1:] & ~present[:, :-1]
        if bool(after_gap.any()):
            row, t = after_gap.nonzero()[0].tolist()
            raise ValueError(f"exact_filter: observation at batch {row}, step {t + 1} follows a missing one, but "
                             f"{type(model).__name__}'s observation law needs o_(t-1); expected no observed step "
                             "right after a missing one")
    # κ's log-likelihood of every observed step (one call per step: the env's online filter makes
    # the same calls, so both agree to the last bit), then the shared forward algorithm.
    initial = model.initial_belief
    loglik = torch.zeros(batch, length, model.n_states, dtype=initial.dtype, device=initial.device)
    for t in range(length):
        prev_obs = None if t == 0 else observation[:, t - 1]
        prev_act = None if t == 0 else action[:, t - 1]
        if present is None:
            loglik[:, t] = _obs_loglik(model, observation[:, t], prev_obs, prev_act, t == 0)
        elif bool(present[:, t].any()):
            idx = present[:, t].nonzero().squeeze(-1)
            loglik[idx, t] = _obs_loglik(model, observation[idx, t], None if t == 0 else prev_obs[idx],
                                         None if t == 0 else prev_act[idx], t == 0).to(loglik.dtype)
    result = hmm.hmm_filter(initial, model.transition, loglik, action, observed=present)
    return ExactFilterResult(result.log_evidence, result.filtered, result.predicted)


def forward_loglik(model: DiscretePOMDP, observation: Tensor, action: Tensor, mask: Tensor | None = None,
                   *, observed: Tensor | None = None) -> Tensor:
    """Per-step predictive log-likelihood ``log p(o_t | o_<t, a_<t)`` (the forward algorithm).

    The evidence of :func:`exact_filter`; arguments as there. Returns ``[B, L]``, 0 on padding
    and at missing observations.

    >>> from envs.bridge import BridgeModel
    >>> ll = forward_loglik(BridgeModel(), torch.tensor([[0, 0]]), torch.zeros(1, 2, dtype=torch.int64))
    >>> round(ll[0, 0].exp().item(), 4)  # p(o_0 = 0 | s_0 = 0) = 0.8
    0.8
    """
    return exact_filter(model, observation, action, mask, observed=observed).log_evidence


# ---------------------------------------------------------------------------------- simulation
def sample_start(model: DiscretePOMDP | ContinuousPOMDP, n: int,
                 generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """``(s_0, o_0)`` of ``n`` fresh trials: two draws, state then observation.

    Returns ``state`` (int64 ``[n]`` or float ``[n, 1]``) and ``observation`` ``[n, *obs_shape]``.

    >>> from envs.bridge import BridgeModel
    >>> state, obs = sample_start(BridgeModel(), 3, torch.Generator().manual_seed(0))
    >>> state.tolist(), obs.shape
    ([0, 0, 0], torch.Size([3]))
    """
    state = model.sample_initial_state((n,), generator)
    if isinstance(model, DiscretePOMDP):
        first = torch.ones(n, dtype=torch.bool, device=state.device)
        return state, model.sample_observation(state, None, None, first, generator)
    return state, model.sample_observation(state, generator)


def sample_step(model: DiscretePOMDP | ContinuousPOMDP, state: Tensor, observation: Tensor, action: Tensor,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """``(s_{t+1}, o_{t+1})`` after ``action`` a_t in ``state`` s_t having seen ``observation`` o_t.

    >>> from envs.bridge import BridgeModel
    >>> g = torch.Generator().manual_seed(0)
    >>> state, obs = sample_start(BridgeModel(), 2, g)
    >>> next_state, next_obs = sample_step(BridgeModel(), state, obs, torch.tensor([3, 3]), g)
    >>> next_state.shape, next_obs.dtype
    (torch.Size([2]), torch.int64)
    """
    next_state = model.sample_transition(state, action, generator)
    if isinstance(model, DiscretePOMDP):
        later = torch.zeros(state.shape, dtype=torch.bool, device=state.device)
        return next_state, model.sample_observation(next_state, observation, action, later, generator)
    return next_state, model.sample_observation(next_state, generator)


Policy = Callable[[Tensor, int, "torch.Generator | None"], Tensor]


def sample_trajectory(model: DiscretePOMDP | ContinuousPOMDP, policy_or_actions: Tensor | Policy,
                      generator: torch.Generator | None = None, *, n: int | None = None,
                      length: int | None = None) -> TensorDict:
    """Whole trials of the true model, driven by a fixed action sequence or by a policy.

    Draw order from ``generator``: s_0, o_0, then per step (a_t if the policy draws from this
    generator), s_{t+1}, o_{t+1}; the policy is called once more after the last observation so
    that every row has its action. With the generator of a freshly seeded env the draws are the
    env's own (the env and this function share :func:`sample_start` / :func:`sample_step`).

    Args:
        model: the true model.
        policy_or_actions: either actions ``[N, L, *action_shape]`` (``action[:, t]`` follows o_t;
            the last one is unused), or a policy: a callable ``policy(observation [N, ...], t,
            generator) -> action [N, ...]``, or a TensorDict module writing ``"action"`` from
            ``"observation"`` and ``"step_count"`` (e.g. :class:`dbmm_rl.training.policies.UniformRandomPolicy`,
            which draws from its own generator).
        generator: the random source of states and observations.
        n, length: number of trials and steps; required with a policy, implied by the actions.

    Returns:
        TensorDict ``[N, L]`` with ``state``, ``observation`` and ``action``.

    >>> from envs.bridge import BridgeModel
    >>> do_nothing = lambda obs, t, g: torch.zeros(obs.shape[0], dtype=torch.int64)
    >>> traj = sample_trajectory(BridgeModel(), do_nothing, torch.Generator().manual_seed(0), n=4, length=10)
    >>> traj["observation"].shape, traj["state"][:, 0].tolist()
    (torch.Size([4, 10]), [0, 0, 0, 0])
    """
    if isinstance(policy_or_actions, Tensor):
        actions = policy_or_actions
        if actions.ndim < 2:
            raise ValueError(f"sample_trajectory: actions must be [N, L, ...], got shape {tuple(actions.shape)}")
        if (n is not None and n != actions.shape[0]) or (length is not None and length != actions.shape[1]):
            raise ValueError(f"sample_trajectory: n={n}, length={length} disagree with actions of shape "
                             f"{tuple(actions.shape)}")
        n, length = actions.shape[:2]
        policy = None
    else:
        if n is None or length is None or n < 1 or length < 1:
            raise ValueError(f"sample_trajectory: a policy needs positive n and length, got n={n}, length={length}")
        actions, policy = None, _as_policy(policy_or_actions)
    state, observation = sample_start(model, n, generator)
    states, observations, chosen = [state], [observation], []
    for t in range(length):
        action = actions[:, t] if policy is None else policy(observation, t, generator)
        chosen.append(action)
        if t == length - 1:
            break
        state, observation = sample_step(model, state, observation, action, generator)
        states.append(state)
        observations.append(observation)
    return TensorDict({"state": torch.stack(states, 1), "observation": torch.stack(observations, 1),
                       "action": actions if policy is None else torch.stack(chosen, 1)}, batch_size=[n, length])


def _as_policy(policy) -> Policy:
    from tensordict.nn import TensorDictModuleBase

    if isinstance(policy, TensorDictModuleBase):
        def call(observation: Tensor, t: int, generator) -> Tensor:
            n = observation.shape[0]
            step = torch.full((n, 1), t, dtype=torch.int64, device=observation.device)
            td = TensorDict({"observation": observation, "step_count": step}, batch_size=[n])
            return policy(td).get("action")
        return call
    if not callable(policy):
        raise ValueError(f"sample_trajectory: expected actions (a Tensor) or a policy, got {type(policy).__name__}")
    return policy
