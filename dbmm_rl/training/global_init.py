"""Global search for the discrete DBMM's likelihood basin: batched Baum–Welch restarts.

The ELBO of a Bayes-structured categorical DBMM is, at ``g_ψ = 0`` and ``r = 0``, the exact
log-likelihood of an input-output HMM (per-action stochastic matrices ``T[a]``, an emission
table ``κ[s, o]``, an initial belief). That likelihood has wrong local maxima only a few tenths
of a percent below the right one, which gradient steps from a random start do not leave. This
module fits the IO-HMM by expectation–maximisation (Baum–Welch) from many starts at once — the
``R`` restarts are a leading tensor dimension, one forward–backward pass serves all of them —,
keeps the start with the best held-out log-likelihood, and plugs it into the DBMM
(:func:`load_hmm`). :func:`init_search` is the trainer's hook: it runs in a loop's update, before
the gradient steps, and replaces the DBMM's matrices only when the winning fit is more likely on
held-out trials than the DBMM's own ELBO.

Shapes: ``R`` restarts, ``N`` trials, ``L`` steps, ``K`` states, ``A`` actions, ``M`` observation
symbols; ``observation [N, L]`` and ``action [N, L]`` int64 (``action[:, t]`` follows
``observation[:, t]``, the last is unused), ``mask [N, L]`` bool (False on padding at the end).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from dbmm_rl.common.config import ConfigError
from envs import hmm

__all__ = ["HMMParams", "random_hmm", "structured_hmm", "hmm_loglik", "hmm_filter", "baum_welch",
           "expected_counts", "dirichlet_rows", "RewardParams", "reward_loglik", "reward_law", "reward_floor",
           "reward_starts",
           "baum_welch_rewards", "lbfgs_fit",
           "merge_states", "split_state", "split_merge_moves", "split_merge_candidates", "split_merge_search",
           "state_occupancy", "load_hmm", "dbmm_hmm", "basin_search", "SearchRestart", "is_hidden_markov",
           "check_search", "init_search", "polish"]


@dataclass
class HMMParams:
    """An IO-HMM per restart: ``initial [R, K]``, ``transition [R, A, K, K]``
    (``transition[r, a, s, s'] = p(s' | s, a)``), ``emission [R, K, M]``.

    >>> p = random_hmm(2, 3, 2, 4, torch.Generator().manual_seed(0))
    >>> tuple(p.transition.shape), bool(torch.allclose(p.emission.sum(-1), torch.ones(2, 3, dtype=p.emission.dtype)))
    ((2, 2, 3, 3), True)
    """

    initial: Tensor
    transition: Tensor
    emission: Tensor

    @property
    def restarts(self) -> int:
        return self.initial.shape[0]

    def select(self, index: Tensor | int) -> HMMParams:
        """The restarts ``index`` (an int keeps a restart dimension of 1)."""
        if isinstance(index, int):
            index = torch.tensor([index])
        return HMMParams(self.initial[index], self.transition[index], self.emission[index])

    def to(self, dtype: torch.dtype) -> HMMParams:
        """The same restarts with every table in ``dtype``."""
        return HMMParams(self.initial.to(dtype), self.transition.to(dtype), self.emission.to(dtype))

    @staticmethod
    def cat(params: list[HMMParams]) -> HMMParams:
        return HMMParams(torch.cat([p.initial for p in params]), torch.cat([p.transition for p in params]),
                         torch.cat([p.emission for p in params]))


def random_hmm(restarts: int, n_states: int, n_actions: int, n_obs: int, generator: torch.Generator,
               concentration: float = 1.0, dtype: torch.dtype = torch.float64) -> HMMParams:
    """``restarts`` IO-HMMs with every row drawn from a symmetric Dirichlet(``concentration``)."""
    def rows(*shape: int) -> Tensor:
        x = _gamma(torch.full(shape, float(concentration), dtype=dtype), generator)
        return x / x.sum(-1, keepdim=True)

    return HMMParams(rows(restarts, n_states), rows(restarts, n_actions, n_states, n_states),
                     rows(restarts, n_states, n_obs))


def structured_hmm(restarts: int, n_states: int, n_actions: int, n_obs: int, generator: torch.Generator,
                   concentration: float = 5.0, noise: float = 0.5, dtype: torch.dtype = torch.float64) -> HMMParams:
    """Random starts around an ordered deterioration model: every row ~ Dirichlet(``concentration``
    · base + ``noise``), the base being ``matrix_init="deteriorating"`` matrices for every action,
    an ordinal emission table (state k emits mostly level ``k (M − 1) / (K − 1)``) and state 0 at
    the start. ``noise`` > 0 keeps every entry positive, so EM can still move mass anywhere.

    >>> p = structured_hmm(3, 4, 2, 3, torch.Generator().manual_seed(0))
    >>> bool(torch.allclose(p.transition.sum(-1), torch.ones(3, 2, 4, dtype=torch.float64)))
    True
    """
    from dbmm_rl.model.transition import initial_matrix_logits

    trans = torch.softmax(initial_matrix_logits(n_actions, n_states, "deteriorating").to(dtype), -1)
    centre = torch.arange(n_states, dtype=dtype) * (n_obs - 1) / max(n_states - 1, 1)
    emit = torch.softmax(-2.0 * (torch.arange(n_obs, dtype=dtype) - centre.unsqueeze(-1)) ** 2, -1)
    init = torch.full((n_states,), 1e-3, dtype=dtype)
    init[0] = 1.0
    init = init / init.sum()

    def draw(base: Tensor) -> Tensor:
        alpha = (concentration * base + noise).expand(restarts, *base.shape)
        x = _gamma(alpha, generator)
        return x / x.sum(-1, keepdim=True)

    return HMMParams(draw(init), draw(trans), draw(emit))


def _gamma(alpha: Tensor, generator: torch.Generator) -> Tensor:
    """Gamma(alpha, 1) draws from ``generator`` (Marsaglia–Tsang, with the alpha < 1 boost)."""
    boost = alpha < 1
    a = torch.where(boost, alpha + 1, alpha)
    d = a - 1.0 / 3
    c = 1.0 / torch.sqrt(9 * d)
    out = torch.zeros_like(a)
    todo = torch.ones_like(a, dtype=torch.bool)
    while todo.any():
        z = torch.randn(a.shape, generator=generator, dtype=a.dtype)
        u = torch.rand(a.shape, generator=generator, dtype=a.dtype)
        v = (1 + c * z) ** 3
        ok = (v > 0) & (torch.log(u.clamp_min(1e-300)) < 0.5 * z * z + d - d * v + d * torch.log(v.clamp_min(1e-300)))
        take = ok & todo
        out = torch.where(take, d * v, out)
        todo = todo & ~ok
    u = torch.rand(a.shape, generator=generator, dtype=a.dtype)
    return torch.where(boost, out * u.clamp_min(1e-300) ** (1 / alpha), out)


def dirichlet_rows(alpha: Tensor, generator: torch.Generator) -> Tensor:
    """One draw of every row of ``alpha [..., K]`` from ``Dirichlet(alpha_row)`` (normalised Gamma draws).

    >>> rows = dirichlet_rows(torch.tensor([[1.0, 1.0], [50.0, 50.0]]), torch.Generator().manual_seed(0))
    >>> rows.shape, bool(torch.allclose(rows.sum(-1), torch.ones(2)))
    (torch.Size([2, 2]), True)
    """
    x = _gamma(alpha, generator)
    return x / x.sum(-1, keepdim=True)


def _check_data(observation: Tensor, action: Tensor, mask: Tensor | None) -> Tensor:
    if observation.dim() != 2 or observation.shape != action.shape:
        raise ValueError(f"observation/action: expected equal shapes [N, L], got {tuple(observation.shape)} "
                         f"and {tuple(action.shape)}")
    if mask is None:
        return torch.ones(observation.shape, dtype=torch.bool)
    if mask.shape != observation.shape:
        raise ValueError(f"mask: expected shape {tuple(observation.shape)}, got {tuple(mask.shape)}")
    return mask.bool()


def _forward_backward(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor,
                      need_counts: bool = True, return_filter: bool = False, observed: Tensor | None = None,
                      extra_loglik: Tensor | None = None):
    """Forward–backward for all restarts at once (:mod:`envs.hmm`, the restarts its model batch).

    ``mask`` False after a trial's end is padding; a False inside a trial (or ``observed`` False)
    is a missing observation: the state moves, the step adds no likelihood (and no emission count).
    ``extra_loglik [R, N, L, K]``: a second emission's log-likelihood of every step (the logged
    rewards of :func:`baum_welch_rewards`), added whether or not the observation is present.

    Returns ``(loglik [R, N], counts)`` with ``counts = (initial [R, K], transition [R, A, K, K],
    emission [R, K, M])`` expected sufficient statistics (None if ``need_counts`` is False), or
    ``(loglik, filtered [R, N, L, K])`` with ``return_filter``; with ``extra_loglik`` and counts,
    ``(loglik, counts, smoothed [R, N, L, K])``.
    """
    present = mask if observed is None else mask & observed.bool()
    length = observation.shape[1]
    end = torch.where(mask.any(1), length - mask.flip(1).to(torch.int64).argmax(1), 0)  # after the last True
    padding = torch.arange(length) < end.unsqueeze(1)
    obs_lik = params.emission.transpose(1, 2)[:, observation]  # [R, N, L, K]; absent steps are never read
    lik_kwargs = {"obs_lik": obs_lik, "observed": present}
    if extra_loglik is not None:
        own = torch.where(present.unsqueeze(-1), obs_lik.clamp_min(1e-300).log(), torch.zeros_like(obs_lik))
        lik_kwargs = {"obs_loglik": own + extra_loglik, "observed": None}
    if return_filter or not need_counts:
        result = hmm.hmm_filter(params.initial, params.transition, lik_kwargs.pop("obs_loglik", None), action,
                                **lik_kwargs, mask=padding, keep_predicted=False)
        return result.log_likelihood, (result.filtered if return_filter else None)
    post = hmm.hmm_smoother(params.initial, params.transition, lik_kwargs.pop("obs_loglik", None), action,
                            **lik_kwargs, mask=padding, pairwise=True, filtered=False)
    m_count = params.emission.shape[2]
    weights = post.smoothed * present.unsqueeze(-1).to(post.smoothed.dtype)  # [R, N, L, K]
    obs_onehot = torch.nn.functional.one_hot(observation, m_count).to(weights.dtype).reshape(-1, m_count)
    em_counts = weights.flatten(1, 2).transpose(1, 2) @ obs_onehot  # [R, K, M]
    counts = (post.smoothed[:, :, 0].sum(1), post.pairwise, em_counts)
    if extra_loglik is not None:
        return post.log_likelihood, counts, post.smoothed
    return post.log_likelihood, counts


def hmm_loglik(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None = None, *,
               observed: Tensor | None = None) -> Tensor:
    """Log-likelihood ``log p(o_0..o_{L-1} | a)`` of every trial under every restart: ``[R, N]``
    (``observed [N, L]`` False at missing observations, which add no likelihood).

    >>> p = random_hmm(1, 2, 1, 2, torch.Generator().manual_seed(0))
    >>> obs, act = torch.tensor([[0, 1]]), torch.zeros(1, 2, dtype=torch.long)
    >>> brute = sum(p.initial[0, i] * p.emission[0, i, 0] * p.transition[0, 0, i, j] * p.emission[0, j, 1]
    ...             for i in range(2) for j in range(2))
    >>> bool(torch.isclose(hmm_loglik(p, obs, act)[0, 0], brute.log()))
    True
    """
    mask = _check_data(observation, action, mask)
    return _forward_backward(params, observation, action, mask, need_counts=False, observed=observed)[0]


def expected_counts(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None = None, *,
                    observed: Tensor | None = None, extra_loglik: Tensor | None = None
                    ) -> tuple[Tensor, Tensor, Tensor]:
    """EM's expected sufficient statistics of every restart: ``(initial [R, K], transition
    [R, A, K, K], emission [R, K, M])`` under the smoothed posterior (``observed`` False at missing
    observations, which add no emission count; ``extra_loglik [R, N, L, K]`` a second emission,
    e.g. :func:`reward_loglik`, weighing the states as in :func:`baum_welch_rewards`)."""
    mask = _check_data(observation, action, mask)
    out = _forward_backward(params, observation, action, mask, observed=observed, extra_loglik=extra_loglik)
    return out[1]


def hmm_filter(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None = None, *,
               observed: Tensor | None = None) -> Tensor:
    """Filtering beliefs ``p(s_t | o_0..o_t, a_<t)`` of every restart: ``[R, N, L, K]``."""
    mask = _check_data(observation, action, mask)
    return _forward_backward(params, observation, action, mask, return_filter=True, observed=observed)[1]


def _m_step(counts: tuple[Tensor, Tensor, Tensor], pseudo_count: float) -> HMMParams:
    """EM's M-step: every probability row of the expected counts ``counts`` (as returned by
    :func:`_forward_backward`) plus ``pseudo_count``, normalised."""
    return HMMParams(*((c + pseudo_count) / (c + pseudo_count).sum(-1, keepdim=True) for c in counts))


def baum_welch(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None = None, *,
               iterations: int = 100, pseudo_count: float = 1e-3, tol: float = 0.0) -> tuple[HMMParams, Tensor]:
    """EM for every restart at once.

    Args:
        params: the starts (``R`` restarts).
        iterations: EM iterations (all restarts run the same number).
        pseudo_count: Dirichlet pseudo-count added to every expected count (keeps rows positive).
        tol: stop early once no restart's mean per-trial log-likelihood rose by more than ``tol``.

    Returns:
        ``(fitted params, history [iterations + 1, R])``: the mean per-trial log-likelihood of the
        data before every iteration and after the last (non-decreasing up to the pseudo-count's
        effect: EM climbs the likelihood).

    >>> g = torch.Generator().manual_seed(0)
    >>> obs = torch.randint(0, 3, (20, 10), generator=g); act = torch.randint(0, 2, (20, 10), generator=g)
    >>> _, hist = baum_welch(random_hmm(4, 2, 2, 3, g), obs, act, iterations=5, pseudo_count=0.0)
    >>> bool((hist[1:] >= hist[:-1] - 1e-9).all())
    True
    """
    mask = _check_data(observation, action, mask)
    if iterations < 0:
        raise ValueError(f"iterations: expected >= 0, got {iterations}")
    history = []
    for _ in range(iterations):
        loglik, counts = _forward_backward(params, observation, action, mask)
        history.append(loglik.mean(1))
        params = _m_step(counts, pseudo_count)
        if tol > 0 and len(history) > 1 and (history[-1] - history[-2]).max() <= tol:
            break
    history.append(hmm_loglik(params, observation, action, mask).mean(1))
    return params, torch.stack(history)


@dataclass
class RewardParams:
    """A Gaussian reward emission per restart: ``r_t | s_t = k, a_t = a ~ N(mean[r, a, k], sd[r, a, k]²)``
    (``mean``, ``sd`` ``[R, A, K]``), the logged reward of each step's action."""

    mean: Tensor
    sd: Tensor

    def select(self, index: Tensor | int) -> RewardParams:
        if isinstance(index, int):
            index = torch.tensor([index])
        return RewardParams(self.mean[index], self.sd[index])

    @staticmethod
    def cat(params: list[RewardParams]) -> RewardParams:
        return RewardParams(torch.cat([p.mean for p in params]), torch.cat([p.sd for p in params]))


def reward_loglik(rewards: RewardParams, action: Tensor, reward: Tensor, outlier: float = 0.0,
                  width: float = 1.0, gaussian: bool = False) -> Tensor:
    """``log p(r_t | s_t = k, a_t)`` of every step and state, ``[R, N, L, K]``; 0 where ``reward
    [N, L]`` is NaN (no logged reward: a trial's last row, padding).

    The law is ``(1 − outlier) · N(mean[a_t, k], sd[a_t, k]²) + outlier / width``: a small uniform
    part over the rewards' range keeps a reward far from every state's mean possible (a tight sd
    would otherwise make a trial impossible and its likelihood 0). ``gaussian=True``: the log of the
    Gaussian part alone, ``log((1 − outlier) N(...))`` (for the M-step's responsibilities).
    """
    logged = ~torch.isnan(reward)
    r = torch.where(logged, reward, torch.zeros_like(reward)).to(rewards.mean.dtype)
    mean, sd = rewards.mean[:, action], rewards.sd[:, action]  # [R, N, L, K]
    z = (r.unsqueeze(-1) - mean) / sd
    ll = -0.5 * z * z - torch.log(sd) - 0.5 * math.log(2 * math.pi)
    if outlier > 0:
        ll = ll + math.log1p(-outlier)
        if not gaussian:
            ll = torch.logaddexp(ll, torch.full_like(ll, math.log(outlier / width)))
    return torch.where(logged.unsqueeze(-1), ll, torch.zeros_like(ll))


REWARD_OUTLIER = 1e-6  # the uniform part of the reward emission's law (reward_loglik's ``outlier``)


def reward_law(reward: Tensor, outlier: float = REWARD_OUTLIER) -> dict[str, float]:
    """The ``outlier`` and ``width`` (range of the logged rewards, at least 1) of
    :func:`reward_loglik` for ``reward [N, L]`` (NaN where none is logged), as the joint EM uses them."""
    logged = reward[~torch.isnan(reward)]
    width = max(float(logged.max() - logged.min()), 1.0) if logged.numel() else 1.0
    return {"outlier": float(outlier), "width": width}


def reward_floor(action: Tensor, reward: Tensor, n_actions: int, sd_floor: float) -> Tensor:
    """The smallest reward sd per action ``[A]``: ``sd_floor`` times the sd of the rewards logged
    with the action (1 where it has fewer than two), so that a state whose reward is constant keeps
    a finite likelihood."""
    logged = ~torch.isnan(reward)
    out = torch.ones(n_actions, dtype=torch.float64)
    for a in range(n_actions):
        v = reward[logged & (action == a)].double()
        if v.numel() > 1 and float(v.std()) > 0:
            out[a] = float(v.std())
    return sd_floor * out


def reward_starts(restarts: int, n_states: int, action: Tensor, reward: Tensor, n_actions: int,
                  generator: torch.Generator, ordered: bool = False) -> RewardParams:
    """Random starts of the reward emission: every ``mean[r, a, k]`` one of the distinct rewards
    logged with action ``a`` (of 50 quantiles when there are more), every sd that of all of them.
    ``ordered``: the means fall with the state under every action (state 0 the cheapest), to pair
    with :func:`structured_hmm`'s ordered deterioration."""
    logged = ~torch.isnan(reward)
    mean = torch.zeros(restarts, n_actions, n_states, dtype=torch.float64)
    sd = torch.ones(restarts, n_actions, n_states, dtype=torch.float64)
    for a in range(n_actions):
        v = reward[logged & (action == a)].double()
        if v.numel() == 0:
            continue
        levels = torch.unique(v)
        if levels.numel() > 50:
            levels = torch.quantile(v, torch.linspace(0, 1, 50, dtype=torch.float64))
        pick = torch.randint(levels.numel(), (restarts, n_states), generator=generator)
        if ordered:  # levels ascend: the largest reward (smallest cost) for state 0
            pick = pick.sort(-1, descending=True).values
        mean[:, a] = levels[pick]
        sd[:, a] = max(float(v.std()), 1.0) if v.numel() > 1 else 1.0
    return RewardParams(mean, sd)


def _reward_m_step(smoothed: Tensor, action: Tensor, reward: Tensor, old: RewardParams, floor: Tensor,
                   outlier: float, width: float) -> RewardParams:
    """The reward emission's M-step: per (a, k), the mean and sd of the rewards logged with a,
    weighted by the posterior of k and the Gaussian part's responsibility (sd at least
    ``floor[a]``; an (a, k) with no weight keeps its old values)."""
    logged = ~torch.isnan(reward)
    r = torch.where(logged, reward, torch.zeros_like(reward)).to(smoothed.dtype)
    if outlier > 0:
        smoothed = smoothed * torch.exp(reward_loglik(old, action, reward, outlier, width, gaussian=True)
                                        - reward_loglik(old, action, reward, outlier, width))
    onehot = torch.nn.functional.one_hot(action, old.mean.shape[1]).to(smoothed.dtype) * logged.unsqueeze(-1)
    w = torch.einsum("rnlk,nla->rak", smoothed, onehot)
    s1 = torch.einsum("rnlk,nla,nl->rak", smoothed, onehot, r)
    s2 = torch.einsum("rnlk,nla,nl->rak", smoothed, onehot, r * r)
    has = w > 1e-9
    mean = torch.where(has, s1 / w.clamp_min(1e-300), old.mean)
    var = (s2 / w.clamp_min(1e-300) - mean * mean).clamp_min(0.0)
    sd = torch.where(has, torch.maximum(var.sqrt(), floor.view(1, -1, 1).to(var.dtype)), old.sd)
    return RewardParams(mean, sd)


def baum_welch_rewards(params: HMMParams, rewards: RewardParams, observation: Tensor, action: Tensor,
                       mask: Tensor, reward: Tensor, *, observed: Tensor | None = None, iterations: int = 200,
                       pseudo_count: float = 1e-3, sd_floor: float = 1e-3, outlier: float = REWARD_OUTLIER,
                       tol: float = 0.0) -> tuple[HMMParams, RewardParams, Tensor]:
    """EM for every restart of an IO-HMM whose steps emit the observation and the logged reward:
    ``p(o_t, r_t | s_t = k, a_t) = κ(o_t | k) · p(r_t | k, a_t)`` (a missing observation or reward
    adds nothing), the reward's law a Gaussian per (action, state) with a uniform part ``outlier``
    over the range of the logged rewards (:func:`reward_loglik`). The M-step of the reward is the
    weighted mean and sd per (action, state), the sd at least :func:`reward_floor`.

    Args: as :func:`baum_welch`, and ``rewards`` (the starts of the reward emission), ``mask``
    (False on padding only), ``observed [N, L]`` (False at missing observations), ``reward [N, L]``
    (NaN where none is logged).

    Returns:
        ``(params, rewards, history [iterations + 1, R])``: the mean per-trial joint log-likelihood
        before every iteration and after the last (non-decreasing up to the pseudo-count's effect).

    >>> g = torch.Generator().manual_seed(0)
    >>> obs = torch.randint(0, 2, (30, 8), generator=g); act = torch.randint(0, 2, (30, 8), generator=g)
    >>> rew = torch.randn(30, 8, generator=g, dtype=torch.float64)
    >>> ones = torch.ones(30, 8, dtype=torch.bool)
    >>> _, _, hist = baum_welch_rewards(random_hmm(3, 2, 2, 2, g), reward_starts(3, 2, act, rew, 2, g), obs, act,
    ...                                 ones, rew, iterations=5, pseudo_count=0.0)
    >>> bool((hist[1:] >= hist[:-1] - 1e-9).all())
    True
    """
    _check_data(observation, action, mask)
    if reward.shape != observation.shape:
        raise ValueError(f"reward: expected shape {tuple(observation.shape)}, got {tuple(reward.shape)}")
    if iterations < 0:
        raise ValueError(f"iterations: expected >= 0, got {iterations}")
    floor = reward_floor(action, reward, rewards.mean.shape[1], sd_floor)
    law = reward_law(reward, outlier)
    history = []
    for _ in range(iterations):
        loglik, counts, smoothed = _forward_backward(params, observation, action, mask, observed=observed,
                                                     extra_loglik=reward_loglik(rewards, action, reward, **law))
        history.append(loglik.mean(1))
        params = _m_step(counts, pseudo_count)
        rewards = _reward_m_step(smoothed, action, reward, rewards, floor, **law)
        if tol > 0 and len(history) > 1 and (history[-1] - history[-2]).max() <= tol:
            break
    history.append(_forward_backward(params, observation, action, mask, need_counts=False, observed=observed,
                                     extra_loglik=reward_loglik(rewards, action, reward, **law))[0].mean(1))
    return params, rewards, torch.stack(history)


class _BudgetSpent(Exception):
    """Raised inside :func:`lbfgs_fit`'s objective once its forward–backward passes are spent."""


def _sum_zero_basis(k: int, dtype: torch.dtype) -> Tensor:
    """An orthonormal basis ``[k, k − 1]`` of the vectors whose entries sum to zero (the logits of a
    probability row modulo its gauge: adding a constant to every logit changes nothing)."""
    q, _ = torch.linalg.qr(torch.eye(k, dtype=dtype) - 1.0 / k)
    return q[:, : k - 1]


def lbfgs_fit(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None = None, *,
              evaluations: int = 40, pseudo_count: float = 1e-3, memory: int = 20) -> tuple[HMMParams, Tensor]:
    """Maximise the same objective as :func:`baum_welch` (log-likelihood plus ``pseudo_count`` ·
    Σ log p, the Dirichlet prior of its M-step) by L-BFGS in EM's metric, every restart in turn.

    Near the top of the IO-HMM likelihood EM crawls along nearly flat, curved ridges: its step is
    the gradient preconditioned by the complete-data information, and the fraction of information
    the hidden states take away is close to 1 along the ridge. This optimiser keeps EM's
    preconditioner and adds curvature. The first pass scores the start, the second the point one
    EM step from it (EM lifts probabilities at a floor, which a quadratic model in the logits
    cannot); from there every probability row is parametrised by its logits, ``x = log p₀ + S z``,
    with ``S = (n (diag p₀ − p₀ p₀ᵀ))^(−1/2)`` on the sum-zero subspace (``p₀`` that point, ``n``
    the row's expected count there), so that in ``z`` the complete-data Hessian is the identity,
    and L-BFGS (``scipy.optimize``, strong-Wolfe line search, ``memory`` correction pairs) runs on
    ``z``. Every pass is one forward–backward pass (the log-likelihood and, by Fisher's identity,
    its gradient ``c − (Σ c) p`` from the expected counts ``c``), the cost of one EM iteration.

    Args:
        params: the starts (``R`` restarts; each is optimised on its own).
        evaluations: forward–backward passes per restart (1: the start is only scored; 2: one EM
            step).
        pseudo_count: as for :func:`baum_welch`.
        memory: L-BFGS correction pairs.

    Returns:
        ``(fitted params, history [2, R])``: the mean per-trial log-likelihood before and after
        (never lower than before: the start is returned if no point was better).

    >>> g = torch.Generator().manual_seed(0)
    >>> obs = torch.randint(0, 3, (30, 12), generator=g); act = torch.randint(0, 2, (30, 12), generator=g)
    >>> start = random_hmm(2, 3, 2, 3, g)
    >>> fit, hist = lbfgs_fit(start, obs, act, evaluations=15)
    >>> bool((hist[1] > hist[0]).all())
    True
    >>> bool(torch.allclose(fit.transition.sum(-1), torch.ones(2, 2, 3, dtype=fit.transition.dtype)))
    True
    """
    mask = _check_data(observation, action, mask)
    if evaluations < 1:
        raise ValueError(f"evaluations: expected >= 1, got {evaluations}")
    fits = [_lbfgs_one(params.select(r).to(torch.float64), observation, action, mask, evaluations, pseudo_count,
                       memory) for r in range(params.restarts)]
    out = HMMParams.cat([fit for fit, _ in fits])
    return out.to(params.initial.dtype), torch.tensor([h for _, h in fits], dtype=torch.float64).T


def _lbfgs_one(start: HMMParams, observation: Tensor, action: Tensor, mask: Tensor, evaluations: int,
               pseudo_count: float, memory: int) -> tuple[HMMParams, list[float]]:
    """:func:`lbfgs_fit` of one restart (float64): ``(fit, [mean log-lik per trial before, after])``."""
    import numpy as np
    from scipy.optimize import minimize

    k, a_count, m_count = start.transition.shape[-1], start.transition.shape[1], start.emission.shape[-1]

    def rows(p: HMMParams) -> list[Tensor]:  # the probability rows of each table: [rows, width]
        return [p.initial.reshape(1, k), p.transition.reshape(a_count * k, k), p.emission.reshape(k, m_count)]

    def tables(r: list[Tensor]) -> HMMParams:
        return HMMParams(r[0].reshape(1, k), r[1].reshape(1, a_count, k, k), r[2].reshape(1, k, m_count))

    def value_of(ll: Tensor, ps: list[Tensor]) -> float:  # the objective: log-likelihood + prior
        return ll.sum().item() + pseudo_count * sum(p.log().sum().item() for p in ps)

    start_rows = [r.clamp_min(1e-300) for r in rows(start)]
    start_rows = [r / r.sum(-1, keepdim=True) for r in start_rows]
    first, counts = _forward_backward(tables(start_rows), observation, action, mask)
    state = {"passes": 1, "value": value_of(first, start_rows), "rows": start_rows, "ll": first.mean().item()}
    if evaluations == 1:
        return tables(start_rows), [first.mean().item(), first.mean().item()]
    # Pass 2 at one EM step from the start: EM lifts entries a gradient step cannot (a probability at
    # the 1e-12 floor that the prior pulls up to ~1e-7 is a move of 11 in its logit), and the metric
    # of the L-BFGS is taken there.
    em_rows = rows(_m_step(counts, pseudo_count))
    ll_em, counts = _forward_backward(tables(em_rows), observation, action, mask)
    state["passes"] = 2
    if value_of(ll_em, em_rows) > state["value"]:
        state.update(value=value_of(ll_em, em_rows), rows=em_rows, ll=ll_em.mean().item())
    scales = []  # S per table: [rows, width, width − 1]
    for c, p in zip(rows(HMMParams(*counts)), em_rows):
        if p.shape[-1] == 1:  # a one-state model: its rows are fixed at 1, nothing to optimise
            scales.append(torch.zeros(p.shape[0], 1, 0, dtype=torch.float64))
            continue
        basis = _sum_zero_basis(p.shape[-1], torch.float64)
        n = (c + pseudo_count).sum(-1)[:, None, None]
        info = n * (torch.diag_embed(p) - p[:, :, None] * p[:, None, :])
        lam, vec = torch.linalg.eigh(basis.T @ info @ basis)
        lam = torch.maximum(lam, 1e-10 * lam.amax(-1, keepdim=True)).clamp_min(1e-300)
        scales.append(basis @ vec / lam.sqrt()[:, None, :])
    logits0 = [p.log() for p in em_rows]
    sizes = [s.shape[0] * s.shape[2] for s in scales]

    def unpack(z: np.ndarray) -> list[Tensor]:
        z_t, out, offset = torch.from_numpy(z), [], 0
        for x0, s, size in zip(logits0, scales, sizes):
            block = z_t[offset: offset + size].reshape(s.shape[0], s.shape[2], 1)
            out.append(torch.softmax(x0 + (s @ block)[..., 0], -1))
            offset += size
        return out

    def gradient(counts, ps: list[Tensor]) -> np.ndarray:  # of the objective in z (Fisher's identity)
        grads = []
        for c, p, s in zip(rows(HMMParams(*counts)), ps, scales):
            gx = c + pseudo_count - (c + pseudo_count).sum(-1, keepdim=True) * p
            grads.append((s.transpose(1, 2) @ gx[..., None]).reshape(-1))
        return torch.cat(grads).numpy()

    cached = (-value_of(ll_em, em_rows), -gradient(counts, em_rows))  # z = 0 is the EM point: no new pass

    def objective(z: np.ndarray) -> tuple[float, np.ndarray]:
        if not z.any():
            return cached
        if state["passes"] >= evaluations:  # scipy checks its own budget only between line searches
            raise _BudgetSpent
        state["passes"] += 1
        ps = unpack(z)
        ll, counts = _forward_backward(tables(ps), observation, action, mask)
        value = value_of(ll, ps)
        if value > state["value"]:
            state.update(value=value, rows=ps, ll=ll.mean().item())
        return -value, -gradient(counts, ps)

    if evaluations > 2:
        try:
            minimize(objective, np.zeros(sum(sizes)), jac=True, method="L-BFGS-B",
                     options={"maxfun": evaluations + 1, "maxiter": evaluations, "maxcor": memory,
                              "ftol": 0.0, "gtol": 0.0})
        except _BudgetSpent:
            pass
    return tables(state["rows"]), [first.mean().item(), state["ll"]]


def merge_states(params: HMMParams, i: int, j: int, weights: Tensor | None = None) -> HMMParams:
    """Merge state ``j`` into state ``i`` of every restart: ``K`` → ``K − 1`` states (``j`` removed,
    the states after it move down by one).

    The merged state receives the summed incoming mass (``T[a][:, i] + T[a][:, j]``, ``π_i + π_j``)
    and leaves and emits by the ``weights``-weighted mean of the two rows (``weights [R, K]``,
    e.g. expected state visits; None: equal). If the two states emit alike and leave alike (every
    action), they are indistinguishable and the merged model has the same likelihood.

    >>> p = random_hmm(1, 3, 2, 2, torch.Generator().manual_seed(0))
    >>> m = merge_states(p, 0, 2)
    >>> tuple(m.transition.shape), bool(torch.allclose(m.transition.sum(-1), torch.ones(1, 2, 2).double()))
    ((1, 2, 2, 2), True)
    """
    k = params.initial.shape[1]
    if i == j or not (0 <= i < k and 0 <= j < k):
        raise ValueError(f"merge_states: expected two different states in [0, {k}), got i = {i}, j = {j}")
    dtype = params.initial.dtype
    w = torch.ones(params.restarts, k, dtype=dtype) if weights is None else weights.to(dtype)
    wi, wj = w[:, i].clamp_min(1e-12), w[:, j].clamp_min(1e-12)
    fi, fj = wi / (wi + wj), wj / (wi + wj)
    initial, transition, emission = params.initial.clone(), params.transition.clone(), params.emission.clone()
    emission[:, i] = fi.unsqueeze(-1) * emission[:, i] + fj.unsqueeze(-1) * emission[:, j]
    transition[:, :, i] = fi.view(-1, 1, 1) * transition[:, :, i] + fj.view(-1, 1, 1) * transition[:, :, j]
    transition[:, :, :, i] = transition[:, :, :, i] + transition[:, :, :, j]
    initial[:, i] = initial[:, i] + initial[:, j]
    keep = torch.tensor([s for s in range(k) if s != j])
    return HMMParams(initial[:, keep], transition[:, :, keep][:, :, :, keep], emission[:, keep])


def split_state(params: HMMParams, k: int, generator: torch.Generator, perturb: float = 0.5) -> HMMParams:
    """Split state ``k`` of every restart in two: ``K`` → ``K + 1`` states (the new one last).

    Both halves get half of ``k``'s incoming mass and initial probability; their outgoing rows
    (every action) and emission rows are ``k``'s, multiplied entrywise by ``exp(± perturb · z)``
    (``z`` standard normal, opposite signs for the two halves) and renormalised, so EM can pull
    them apart. ``perturb = 0`` duplicates ``k``: the same likelihood.

    >>> p = random_hmm(1, 2, 2, 2, torch.Generator().manual_seed(0))
    >>> s = split_state(p, 1, torch.Generator().manual_seed(1), perturb=0.0)
    >>> obs, act = torch.tensor([[0, 1, 1]]), torch.tensor([[1, 0, 0]])
    >>> s.initial.shape[1], bool(torch.allclose(hmm_loglik(s, obs, act), hmm_loglik(p, obs, act)))
    (3, True)
    """
    n_states = params.initial.shape[1]
    if not 0 <= k < n_states:
        raise ValueError(f"split_state: expected a state in [0, {n_states}), got k = {k}")
    if perturb < 0:
        raise ValueError(f"split_state: perturb = {perturb!r}, expected >= 0")
    r, a_count = params.transition.shape[:2]
    dtype = params.initial.dtype
    new = n_states
    initial = torch.cat([params.initial, params.initial[:, k:k + 1]], 1)
    initial[:, [k, new]] = 0.5 * params.initial[:, [k]]
    transition = torch.cat([params.transition, params.transition[:, :, :, k:k + 1]], 3)  # [R, A, K, K + 1]
    transition[:, :, :, [k, new]] = 0.5 * params.transition[:, :, :, [k]]
    transition = torch.cat([transition, transition[:, :, k:k + 1]], 2)  # [R, A, K + 1, K + 1]
    emission = torch.cat([params.emission, params.emission[:, k:k + 1]], 1)
    z_t = torch.randn(r, a_count, n_states + 1, generator=generator, dtype=dtype)
    z_e = torch.randn(r, emission.shape[2], generator=generator, dtype=dtype)
    row_t, row_e = transition[:, :, k].clone(), emission[:, k].clone()
    for slot, sign in ((k, 1.0), (new, -1.0)):
        t = row_t * torch.exp(sign * perturb * z_t)
        e = row_e * torch.exp(sign * perturb * z_e)
        transition[:, :, slot] = t / t.sum(-1, keepdim=True)
        emission[:, slot] = e / e.sum(-1, keepdim=True)
    return HMMParams(initial, transition, emission)


def split_merge_moves(n_states: int) -> list[tuple[int, int, int]]:
    """Every split–merge move ``(i, j, k)`` of ``n_states`` states: merge ``j`` into ``i``
    (``i < j``), split ``k`` (neither ``i`` nor ``j``) in two.

    >>> len(split_merge_moves(5)), split_merge_moves(3)
    (30, [(0, 1, 2), (0, 2, 1), (1, 2, 0)])
    """
    return [(i, j, k) for i in range(n_states) for j in range(i + 1, n_states) for k in range(n_states)
            if k not in (i, j)]


def split_merge_candidates(base: HMMParams, generator: torch.Generator, perturb: float = 0.5,
                           occupancy: Tensor | None = None, moves: list[tuple[int, int, int]] | None = None,
                           draws: int = 1) -> tuple[HMMParams, list]:
    """Split–merge candidates (Ueda et al. 2000) of one IO-HMM, as restarts: ``(params [C], moves)``.

    Each candidate merges a pair of states of ``base`` (:func:`merge_states`, weighted by
    ``occupancy [K]``, the expected state visits; None: equal) and splits a third
    (:func:`split_state`) into the freed slot: a basin where two true states share one learned
    state while another true state is covered twice becomes one EM run away from a basin
    that covers them all. ``moves`` defaults to all of :func:`split_merge_moves`; every move is
    drawn ``draws`` times (independent perturbations of the split: how fast EM separates the two
    halves depends on the direction it was pushed in), so ``C = draws · len(moves)``, the returned
    list naming the move of every candidate.

    >>> base = random_hmm(1, 4, 2, 3, torch.Generator().manual_seed(0))
    >>> cand, moves = split_merge_candidates(base, torch.Generator().manual_seed(1))
    >>> cand.restarts == len(moves) == 12, bool(torch.allclose(cand.emission.sum(-1), torch.ones(12, 4).double()))
    (True, True)
    """
    if base.restarts != 1:
        raise ValueError(f"base: expected one restart, got {base.restarts}")
    n_states = base.initial.shape[1]
    moves = split_merge_moves(n_states) if moves is None else list(moves)
    if not moves:
        raise ValueError(f"split_merge_candidates: no moves for {n_states} states (needs at least 3)")
    if draws < 1:
        raise ValueError(f"split_merge_candidates: draws = {draws!r}, expected >= 1")
    weights = None if occupancy is None else occupancy.reshape(1, n_states)
    out = []
    for i, j, k in moves:
        if len({i, j, k}) != 3 or not all(0 <= x < n_states for x in (i, j, k)):
            raise ValueError(f"split_merge_candidates: move {(i, j, k)} needs three different states in "
                             f"[0, {n_states})")
        merged = merge_states(base, i, j, weights)
        # after the merge, the states above j have moved down by one
        out.extend(split_state(merged, k - (k > j), generator, perturb) for _ in range(draws))
    return HMMParams.cat(out), [move for move in moves for _ in range(draws)]


def split_merge_search(base: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None,
                       generator: torch.Generator, *, perturb: float = 0.5, screen_iterations: int = 5,
                       top: int = 4, draws: int = 1) -> tuple[HMMParams, list[tuple[int, int, int]]]:
    """Screen every split–merge candidate of ``base`` (one restart) by a short EM run.

    All candidates (:func:`split_merge_candidates`, ``draws`` per move, merged rows weighted by
    ``base``'s expected state visits on these trials) run ``screen_iterations`` Baum–Welch iterations as the restarts
    of one batched call; the ``top`` with the highest training log-likelihood are returned, best
    first, with their moves (they are to be fitted further and ranked on held-out trials).

    >>> g = torch.Generator().manual_seed(0)
    >>> obs = torch.randint(0, 3, (30, 12), generator=g); act = torch.randint(0, 2, (30, 12), generator=g)
    >>> best, moves = split_merge_search(random_hmm(1, 3, 2, 3, g), obs, act, None, g, top=2)
    >>> best.restarts, len(moves)
    (2, 2)
    """
    mask = _check_data(observation, action, mask)
    occupancy = state_occupancy(base, observation, action, mask)[0]
    candidates, moves = split_merge_candidates(base, generator, perturb, occupancy, draws=draws)
    fitted, history = baum_welch(candidates, observation, action, mask, iterations=screen_iterations)
    order = torch.argsort(history[-1], descending=True)[:top]
    return fitted.select(order), [moves[i] for i in order.tolist()]


def state_occupancy(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
    """Expected number of visits of every state under every restart's posterior: ``[R, K]``.

    >>> p = random_hmm(2, 3, 2, 2, torch.Generator().manual_seed(0))
    >>> obs, act = torch.tensor([[0, 1, 1], [1, 0, 0]]), torch.zeros(2, 3, dtype=torch.long)
    >>> state_occupancy(p, obs, act).sum(-1)  # every restart: 2 trials x 3 steps
    tensor([6., 6.], dtype=torch.float64)
    """
    mask = _check_data(observation, action, mask)
    _, (_, _, em_counts) = _forward_backward(params, observation, action, mask)
    return em_counts.sum(-1)


# ----------------------------------------------------------------------------- basin search on records
@dataclass
class SearchRestart:
    """Where one restart of :func:`basin_search` started and how far it was fitted."""

    origin: str                # "random", "structured" or "split-merge (i, j, k) of restart r"
    em_iterations: int         # Baum–Welch iterations (screening included)
    lbfgs_passes: int          # forward–backward passes of the L-BFGS polish (0: not polished)
    train_loglik: float        # mean per-trial log-likelihood of the fitted trials at its end


def basin_search(observation: Tensor, action: Tensor, mask: Tensor | None, n_states: int, n_actions: int,
                 n_obs: int, generator: torch.Generator, *, random: int = 8, structured: int = 4,
                 concentration: float = 1.0, em_iterations: int = 60, keep: int = 3, lbfgs_passes: int = 150,
                 split_merge_rounds: int = 2, split_merge_top: int = 3, split_merge_screen: int = 10,
                 perturb: float = 0.5, tol: float = 1e-6) -> tuple[HMMParams, list[SearchRestart]]:
    """Maximum-likelihood IO-HMMs of the trials ``[N, L]`` from diverse starts: ``(fits [C], restarts)``.

    1. ``random`` starts with every row ~ Dirichlet(``concentration``) (:func:`random_hmm`) and
       ``structured`` starts around an ordered deterioration model (:func:`structured_hmm`) run
       ``em_iterations`` Baum–Welch iterations as one batch;
    2. the ``keep`` most likely on these trials are polished by :func:`lbfgs_fit`
       (``lbfgs_passes`` passes each: EM crawls near the top, L-BFGS in EM's metric does not);
    3. ``split_merge_rounds`` times (``n_states`` >= 3): the most likely fit so far gives every
       split–merge candidate (:func:`split_merge_search`, screened by ``split_merge_screen``
       EM iterations); the ``split_merge_top`` best are polished by L-BFGS and join the restarts;
       the rounds stop once no candidate is more likely than its base by ``tol`` per trial.

    Every restart is returned (float64), in that order, with :class:`SearchRestart` records; the
    choice between them belongs to the caller (on held-out data). Only the fitted trials are read.

    >>> g = torch.Generator().manual_seed(0)
    >>> truth = random_hmm(1, 2, 1, 3, g, concentration=0.3)
    >>> obs = torch.randint(0, 3, (40, 15), generator=g); act = torch.zeros(40, 15, dtype=torch.long)
    >>> fits, info = basin_search(obs, act, None, 2, 1, 3, g, random=3, structured=1, lbfgs_passes=20)
    >>> fits.restarts == len(info) == 4, info[0].origin, info[-1].origin
    (True, 'random', 'structured')
    """
    mask = _check_data(observation, action, mask)
    if random < 0 or structured < 0 or random + structured < 1:
        raise ValueError(f"basin_search: random = {random!r}, structured = {structured!r}: expected >= 0, "
                         "at least one start")
    dtype = torch.float64
    starts = [random_hmm(random, n_states, n_actions, n_obs, generator, concentration, dtype=dtype)] if random else []
    if structured:
        starts.append(structured_hmm(structured, n_states, n_actions, n_obs, generator, dtype=dtype))
    fits, history = baum_welch(HMMParams.cat(starts), observation, action, mask, iterations=em_iterations)
    restarts = [SearchRestart(origin, history.shape[0] - 1, 0, float(history[-1, r]))
                for r, origin in enumerate(["random"] * random + ["structured"] * structured)]
    top = torch.argsort(history[-1], descending=True)[:max(0, keep)]
    if top.numel() and lbfgs_passes > 0:
        polished, hist = lbfgs_fit(fits.select(top), observation, action, mask, evaluations=lbfgs_passes)
        for slot, r in enumerate(top.tolist()):
            fits.initial[r], fits.transition[r], fits.emission[r] = (polished.initial[slot], polished.transition[slot],
                                                                     polished.emission[slot])
            restarts[r].lbfgs_passes, restarts[r].train_loglik = lbfgs_passes, float(hist[1, slot])
    all_fits = [fits]
    for _ in range(split_merge_rounds if n_states >= 3 else 0):
        base = max(range(len(restarts)), key=lambda r: restarts[r].train_loglik)
        base_fit = HMMParams.cat(all_fits).select(base)
        candidates, moves = split_merge_search(base_fit, observation, action, mask, generator, perturb=perturb,
                                               screen_iterations=split_merge_screen, top=split_merge_top)
        if lbfgs_passes > 0:
            candidates, hist = lbfgs_fit(candidates, observation, action, mask, evaluations=lbfgs_passes)
            final = hist[1]
        else:
            final = hmm_loglik(candidates, observation, action, mask).mean(1)
        all_fits.append(candidates)
        restarts += [SearchRestart(f"split-merge {move} of restart {base}", split_merge_screen, max(lbfgs_passes, 0),
                                   float(final[c])) for c, move in enumerate(moves)]
        if float(final.max()) <= restarts[base].train_loglik + tol:
            break
    return HMMParams.cat(all_fits), restarts


def is_hidden_markov(dbmm) -> bool:
    """True if the DBMM is an exact IO-HMM filter once :func:`load_hmm` has loaded one: categorical
    beliefs, a Bayes-structured ``T_ω`` without residual network and a non-autoregressive
    categorical κ (then :func:`basin_search` fits it, and its ELBO is the exact log-likelihood)."""
    if not _categorical_kappa(dbmm):
        return False
    residual = (getattr(dbmm, "build_kwargs", None) or {}).get("residual", True)
    return residual is False


# ----------------------------------------------------------------------------- the DBMM side
def _categorical_kappa(dbmm) -> bool:
    kappa = dbmm.observation.module
    return (dbmm.categorical and kappa.kind == "categorical" and not kappa.autoregressive
            and hasattr(dbmm.transition.module, "set_matrices"))


def dbmm_hmm(dbmm) -> HMMParams:
    """The IO-HMM inside a Bayes-structured categorical DBMM (its matrices, κ's table, b̃_0),
    ignoring the residual r and the correction g_ψ: a restart of dimension 1, float64."""
    if not _categorical_kappa(dbmm):
        raise ValueError("dbmm: needs a Bayes-structured DBMM with a non-autoregressive categorical κ")
    with torch.no_grad():
        kappa = dbmm.observation.module
        m = kappa.n_params
        table = kappa.enumerated_loglik(torch.arange(m)).T.exp()  # [K, M]
        return HMMParams(dbmm.initial_prior(()).double().unsqueeze(0),
                         dbmm.transition.module.matrices().double().unsqueeze(0),
                         table.double().unsqueeze(0))


@torch.no_grad()
def load_hmm(dbmm, params: HMMParams, floor: float = 1e-12) -> None:
    """Make the Bayes-structured categorical DBMM the exact Bayes filter of ``params`` (one
    restart): ``T_ω``'s matrices (residual zeroed), κ's table, b̃_0, and ``Q_ψ``'s correction
    ``g_ψ`` = 0 (``bayes_kappa``) or ``g_ψ(b̃, o) = log κ(o | ·)`` (``bayes``, whose ``Q_ψ`` does
    not read κ: the first ``M`` hidden units become the one-hot of ``o``).

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> d = build_dbmm(belief="categorical", n_states=2, n_actions=1, observation="categorical",
    ...                n_observations=2, architecture="bayes")
    >>> p = random_hmm(1, 2, 1, 2, torch.Generator().manual_seed(0)); load_hmm(d, p)
    >>> bool(torch.allclose(dbmm_hmm(d).transition.float(), p.transition.float(), atol=1e-6))
    True
    """
    if params.restarts != 1:
        raise ValueError(f"params: expected one restart, got {params.restarts}")
    if not _categorical_kappa(dbmm):
        raise ValueError("dbmm: needs a Bayes-structured DBMM with a non-autoregressive categorical κ")
    dtype = dbmm.initial_prior_raw.dtype
    clamp = lambda x: x.clamp_min(floor) / x.clamp_min(floor).sum(-1, keepdim=True)  # noqa: E731
    transition, emission, initial = (clamp(params.transition[0]).to(dtype), clamp(params.emission[0]).to(dtype),
                                     clamp(params.initial[0]).to(dtype))
    dbmm.transition.module.set_matrices(transition)
    log_table = torch.log(emission)  # [K, M]
    dbmm.observation.module.set_table(log_table)
    if (getattr(dbmm, "build_kwargs", None) or {}).get("initial", "learned") == "learned":
        # a b̃_0 given as initial="fixed" or "stationary" is the model's own, not the HMM's
        dbmm.initial_prior_raw.copy_(torch.log(initial))
    q = dbmm.inference.module
    trunk = q.trunk
    trunk.w_out.zero_()
    trunk.b_out.zero_()
    if not q.uses_obs_loglik:
        k, m = log_table.shape
        if q.autoregressive or len(trunk.hidden_w) or trunk.w_out.shape[0] < m:
            raise ValueError("load_hmm: the 'bayes' Q_ψ needs depth 1, hidden >= n_observations and no "
                             "autoregressive input")
        # hidden unit j < M: relu(W_obs[o, j]) = [o == j]; g_ψ reads log κ(o | ·) off them.
        trunk.w_belief[:, :m] = 0.0
        trunk.b_in[:m] = 0.0
        q.w_obs[:, :m] = torch.eye(m, dtype=dtype)
        trunk.w_out[:m] = log_table.T


# ----------------------------------------------------------------------------- trainer hook
SEARCH_KEYS = {"loops": list, "restarts": int, "keep": int, "iterations": int, "max_trials": int,
               "holdout": float, "concentration": float, "noise": float, "significance": float,
               "split_merge_loops": list, "split_merge_top": int, "split_merge_screen": int,
               "split_merge_trials": int, "split_merge_perturb": float, "split_merge_draws": int,
               "polish_from": int, "polish_iterations": int, "polish_lbfgs_from": int,
               "polish_lbfgs_passes": int, "reference": str}
SEARCH_REFERENCES = ("own_fit", "dbmm_elbo")  # the yardsticks of a switch (see init_search)


def _check_search_config(cfg) -> dict:
    """The ``loop.init_search`` block as a dict, validated (ValueError naming the key)."""
    block = dict(cfg)
    unknown = sorted(set(block) - set(SEARCH_KEYS))
    if unknown:
        raise ConfigError(f"config key 'loop.init_search.{unknown[0]}' is unknown; expected keys {sorted(SEARCH_KEYS)}")
    missing = sorted(set(SEARCH_KEYS) - set(block))
    if missing:
        raise ConfigError(f"config key 'loop.init_search.{missing[0]}' is missing")
    for key in ("loops", "split_merge_loops"):
        loops = list(block[key])
        if not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in loops):
            raise ConfigError(f"config key 'loop.init_search.{key}' = {loops!r}: expected a list of loop indices >= 0")
        block[key] = loops
    stray = sorted(set(block["split_merge_loops"]) - set(block["loops"]))
    if stray:
        raise ConfigError(f"config key 'loop.init_search.split_merge_loops' = {block['split_merge_loops']!r}: loop "
                          f"{stray[0]} is not a search loop (loop.init_search.loops = {block['loops']!r})")
    for key in ("polish_from", "polish_lbfgs_from"):
        value = block[key]
        if value is not None and (not isinstance(value, int) or isinstance(value, bool) or value < 0):
            raise ConfigError(f"config key 'loop.init_search.{key}' = {value!r}: expected a loop index >= 0 or null")
    first, lbfgs = block["polish_from"], block["polish_lbfgs_from"]
    if lbfgs is not None and (first is None or lbfgs < first):
        raise ConfigError(f"config key 'loop.init_search.polish_lbfgs_from' = {lbfgs!r}: the L-BFGS polish starts "
                          f"in a polish loop, expected >= loop.init_search.polish_from = {first!r} (null: no polish)")
    for key in ("restarts", "keep", "iterations", "max_trials", "split_merge_top", "split_merge_screen",
                "split_merge_trials", "split_merge_draws", "polish_iterations", "polish_lbfgs_passes"):
        value = block[key]
        if not isinstance(value, int) or isinstance(value, bool) or value < (0 if key == "iterations" else 1):
            raise ConfigError(f"config key 'loop.init_search.{key}' = {value!r}: expected a positive integer")
    if not 0.0 < float(block["holdout"]) < 1.0:
        raise ConfigError(f"config key 'loop.init_search.holdout' = {block['holdout']!r}: "
                          "expected a fraction in (0, 1)")
    for key in ("concentration", "noise"):
        if float(block[key]) < 0 or (key == "noise" and float(block[key]) == 0):
            raise ConfigError(f"config key 'loop.init_search.{key}' = {block[key]!r}: expected > 0")
    if not float(block["split_merge_perturb"]) > 0:
        raise ConfigError(f"config key 'loop.init_search.split_merge_perturb' = {block['split_merge_perturb']!r}: "
                          "expected > 0")
    if block["reference"] not in SEARCH_REFERENCES:
        raise ConfigError(f"config key 'loop.init_search.reference' = {block['reference']!r}: expected one of "
                          f"{list(SEARCH_REFERENCES)}")
    if float(block["significance"]) < 0:
        raise ConfigError(f"config key 'loop.init_search.significance' = {block['significance']!r}: expected >= 0")
    return block


def check_search(cfg, dbmm) -> None:
    """Raise ValueError (naming the key) if the ``loop.init_search`` block ``cfg`` is malformed or
    lists loops for a DBMM the search cannot fit (the trainer calls this before any work)."""
    block = _check_search_config(cfg)
    for key, off in (("loops", "[]"), ("polish_from", "null")):
        if block[key] not in ([], None) and not _categorical_kappa(dbmm):
            raise ConfigError(f"config key 'loop.init_search.{key}' = {block[key]!r}: the basin search needs "
                              "model.architecture 'bayes' or 'bayes_kappa' with a non-autoregressive categorical "
                              f"observation model; set loop.init_search.{key}={off} for this model")


def polish_method(cfg, loop: int) -> str | None:
    """How :func:`polish` fits after the gradient steps of ``loop``: ``"lbfgs"`` from loop
    ``polish_lbfgs_from`` on, ``"em"`` from loop ``polish_from`` on, ``None`` before (or with
    ``polish_from`` null)."""
    first, lbfgs = cfg["polish_from"], cfg["polish_lbfgs_from"]
    if lbfgs is not None and loop >= lbfgs:
        return "lbfgs"
    return "em" if first is not None and loop >= first else None


def init_search(dbmm, loss_module, sequences, cfg, seed: int, population: HMMParams | None = None,
                loop: int | None = None) -> tuple[dict, HMMParams]:
    """One step of the global search of the likelihood basin on the replay buffer (the trainer's hook).

    A population of ``restarts`` IO-HMMs lives across the loops of a run: it starts around an
    ordered deterioration model (:func:`structured_hmm`); every search adds the DBMM's own IO-HMM
    (:func:`dbmm_hmm`), runs ``iterations`` Baum–Welch iterations on all of them at once (on at
    most ``max_trials`` trials of the fitting part of the buffer), scores them on the held-out
    trials (every ``round(1 / holdout)``-th trial in storage order, and the fitting part's trials
    beyond the ``max_trials`` subsample: every trial EM did not see) and keeps the best
    ``keep``. The winner replaces the DBMM's matrices, κ's table and b̃_0 (:func:`load_hmm`) only
    if its held-out log-likelihood beats a yardstick *significantly*: the mean per-trial
    difference must exceed ``significance`` standard errors of that paired difference (basins a
    few hundredths of a percent apart are not told apart by a few hundred trials, and switching
    on noise throws away a good basin). Otherwise the DBMM is left untouched. The yardsticks: the
    DBMM's held-out ELBO; and with ``reference = "own_fit"`` also, for a winner other than
    restart 0, restart 0 itself — the DBMM's IO-HMM after the same EM on the same trials, the
    DBMM's basin on equal footing (the ELBO has the edge of having been trained on every buffer
    trial, the held-out ones included, so another basin rarely beats it significantly).

    In the loops listed in ``split_merge_loops`` the starts are diversified by split–merge moves
    of the DBMM's own IO-HMM (:func:`split_merge_search`: every merge of two states with a split
    of a third, ``split_merge_draws`` perturbations each, screened by ``split_merge_screen`` EM
    iterations on ``split_merge_trials`` of the fitting trials); the best ``split_merge_top`` join
    the batched fit and the ranking. A basin that merges two true states and duplicates another
    is a fixed point of EM, which no restart near it leaves; the moves step over the barrier. The
    population keeps the best of all, so a candidate not yet significantly better goes on
    climbing in later searches.

    Args:
        dbmm: a Bayes-structured categorical DBMM with a non-autoregressive categorical κ.
        loss_module: its :class:`~dbmm_rl.model.loss.DBMMLoss` (scores the DBMM on the held-out trials).
        sequences: ``[N, L]`` trials with ``observation``, ``action`` and ``mask``, in storage order.
        cfg: the ``loop.init_search`` block (see ``conf/loop/default.yaml``).
        seed: seeds the subsample and the first population.
        population: the population returned by the previous search (None: a new one).
        loop: the trainer's loop index (split–merge moves run if it is in ``split_merge_loops``).

    Returns:
        ``(info, population)``; ``info = {"loaded", "dbmm_elbo", "best_loglik", "own_fit_loglik", "z",
        "z_own", "best_restart", "best_move", "seconds"}``: the figures per step on the held-out
        trials, ``z`` / ``z_own`` the paired difference of the winner to the DBMM's ELBO / to
        restart 0 (the DBMM's own IO-HMM) in standard errors, ``best_move`` the split–merge
        move ``(i, j, k)`` the winner came from (None if it did not come from one).
    """
    import time

    block = _check_search_config(cfg)
    if not _categorical_kappa(dbmm):
        raise ValueError("loop.init_search: needs architecture 'bayes' or 'bayes_kappa' with a "
                         "non-autoregressive categorical observation model (set loop.init_search.loops: [])")
    start_time = time.perf_counter()
    g = torch.Generator().manual_seed(int(seed))
    obs, act, mask, fit, hold = _split_buffer(sequences, block, g)
    k, a_count, m = dbmm.family.n_states, dbmm.transition.module.n_actions, dbmm.observation.module.n_params
    dtype = torch.float32
    if population is None:
        population = structured_hmm(block["restarts"], k, a_count, m, g, float(block["concentration"]),
                                    float(block["noise"]), dtype=dtype)
    own = dbmm_hmm(dbmm).to(dtype)
    starts, moves = [own, population], []
    if loop is not None and loop in block["split_merge_loops"] and k >= 3:
        screen = fit[: block["split_merge_trials"]]
        candidates, moves = split_merge_search(own, obs[screen], act[screen], mask[screen], g,
                                               perturb=float(block["split_merge_perturb"]),
                                               screen_iterations=block["split_merge_screen"],
                                               top=block["split_merge_top"], draws=block["split_merge_draws"])
        starts.append(candidates)
    starts = HMMParams.cat(starts)
    fitted, _ = baum_welch(starts, obs[fit], act[fit], mask[fit], iterations=block["iterations"])
    held_steps = mask[hold].sum().clamp_min(1).item()
    held_trial = hmm_loglik(fitted, obs[hold], act[hold], mask[hold]).double()  # [R + 1, N_hold]
    held_ll = held_trial.sum(1) / held_steps
    ranking = torch.argsort(held_ll, descending=True)
    best = int(ranking[0])
    dbmm_trial = _dbmm_elbo_per_trial(dbmm, loss_module, obs[hold], act[hold], mask[hold])
    # Two yardsticks. The DBMM's held-out ELBO (as the DBMM stands); and, for another basin,
    # restart 0 — the DBMM's own IO-HMM after the same EM on the same trials, its basin on equal
    # footing ("own_fit"): the DBMM's ELBO has the edge of having been trained on every buffer
    # trial, the held-out ones included, and on more trials than the EM subsample.
    sig = float(block["significance"])
    z = _paired_z(held_trial[best] - dbmm_trial)
    z_own = _paired_z(held_trial[best] - held_trial[0]) if best != 0 else 0.0
    loaded = z > sig or (block["reference"] == "own_fit" and best != 0 and z_own > sig)
    if loaded:
        load_hmm(dbmm, fitted.select(best))
    info = {"loaded": loaded, "dbmm_elbo": dbmm_trial.sum().item() / held_steps, "best_loglik": held_ll[best].item(),
            "own_fit_loglik": held_ll[0].item(), "z": z, "z_own": z_own,
            "best_restart": best, "seconds": time.perf_counter() - start_time,
            "best_move": moves[best - 1 - population.restarts] if best > population.restarts else None}
    return info, fitted.select(ranking[: block["keep"]])


def _paired_z(diff: Tensor) -> float:
    """Mean of the per-trial differences ``diff [N]`` in standard errors (0 if undefined)."""
    if diff.numel() < 2:
        return 0.0
    return (diff.mean() / (diff.std() / diff.numel() ** 0.5).clamp_min(1e-12)).item()


def _split_buffer(sequences, block: dict, generator: torch.Generator):
    """``(observation, action, mask, fit, hold)``: ``fit`` a seeded subsample of ``max_trials`` of
    the trials that are not every ``round(1 / holdout)``-th in storage order, ``hold`` every trial
    EM does not fit (those every ``round(1 / holdout)``-th and the rest of the subsample's pool:
    scoring is cheap, and more held-out trials tell closer basins apart)."""
    n = sequences.batch_size[0]
    every = max(2, int(round(1.0 / float(block["holdout"]))))
    index = torch.arange(n)
    hold = index[index % every == 0]
    rest = index[index % every != 0]
    if rest.numel():
        order = torch.randperm(rest.numel(), generator=generator)
        fit = rest[order[: block["max_trials"]]]
        hold = torch.sort(torch.cat([hold, rest[order[block["max_trials"]:]]])).values
    else:
        fit = hold
    return (*_sequence_arrays(sequences), fit, hold)


def _sequence_arrays(sequences) -> tuple[Tensor, Tensor, Tensor]:
    """``(observation, action, mask)`` of ``[N, L]`` trials (mask all True if they have none)."""
    obs, act = sequences["observation"], sequences["action"]
    mask = sequences["mask"] if "mask" in sequences.keys() else torch.ones(obs.shape, dtype=torch.bool)
    return obs, act, mask


def polish(dbmm, sequences, cfg, loop: int | None = None) -> dict:
    """The DBMM's own IO-HMM fitted over the whole buffer, loaded into the DBMM (the trainer's hook
    after the gradient steps of every loop from ``polish_from`` on).

    Adam at a constant step size leaves the Bayes-structured matrices jittering around the top of
    the likelihood, the residual r and the correction g_ψ making up part of the difference on the
    training trials; a fit from the DBMM's own IO-HMM (:func:`dbmm_hmm`) climbs towards the top of
    its basin — ``polish_iterations`` Baum–Welch iterations, or from loop ``polish_lbfgs_from`` on
    :func:`lbfgs_fit` with ``polish_lbfgs_passes`` passes — and replaces the DBMM's
    matrices, κ's table and b̃_0 (:func:`load_hmm`; r and g_ψ zeroed). The fit is loaded
    unconditionally: on the training trials the DBMM's ELBO is usually the higher (its residual
    networks fit those trials), on fresh trials the fit's log-likelihood (measured:
    docs/EXPERIMENTS.md, "Split–merge moves in the basin search"). Near the top, EM crawls along
    nearly flat ridges of the likelihood, which L-BFGS in EM's metric follows many times faster
    (docs/EXPERIMENTS.md, "The likelihood ridge of the bridge" and "The polish by L-BFGS").

    Args:
        dbmm, sequences, cfg: as for :func:`init_search`.
        loop: the trainer's loop (L-BFGS from ``polish_lbfgs_from`` on, :func:`polish_method`; None: EM).

    Returns:
        ``{"method", "own_loglik", "polished_loglik", "seconds"}``: ``"em"`` or ``"lbfgs"``; per
        step on the buffer, the DBMM's own IO-HMM's log-likelihood before and after the fit.
    """
    import time

    block = _check_search_config(cfg)
    if not _categorical_kappa(dbmm):
        raise ValueError("loop.init_search.polish_from: needs architecture 'bayes' or 'bayes_kappa' with a "
                         "non-autoregressive categorical observation model")
    start_time = time.perf_counter()
    obs, act, mask = _sequence_arrays(sequences)
    method = "lbfgs" if loop is not None and polish_method(block, loop) == "lbfgs" else "em"
    if method == "lbfgs":
        fitted, history = lbfgs_fit(dbmm_hmm(dbmm), obs, act, mask, evaluations=block["polish_lbfgs_passes"])
    else:
        fitted, history = baum_welch(dbmm_hmm(dbmm).to(torch.float32), obs, act, mask,
                                     iterations=block["polish_iterations"])
    per_step = obs.shape[0] / mask.sum().clamp_min(1).item()
    load_hmm(dbmm, fitted)
    return {"method": method, "own_loglik": history[0, 0].item() * per_step,
            "polished_loglik": history[-1, 0].item() * per_step, "seconds": time.perf_counter() - start_time}


@torch.no_grad()
def _dbmm_elbo_per_trial(dbmm, loss_module, observation: Tensor, action: Tensor, mask: Tensor) -> Tensor:
    """The DBMM's enumerated ELBO of every trial (summed over its steps) ``[N]``, float64."""
    from dbmm_rl.model.loss import elbo_terms

    was_training = dbmm.training
    dbmm.eval()
    filtered = dbmm.filter(observation, action, mask=mask)
    exp_ll, kl = elbo_terms(filtered, getattr(loss_module, "prior", "filtering"))
    dbmm.train(was_training)
    return ((exp_ll - kl).double() * mask.double()).sum(1)
