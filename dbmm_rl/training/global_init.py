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

from dataclasses import dataclass

import torch
from torch import Tensor

from dbmm_rl.common.config import ConfigError

__all__ = ["HMMParams", "random_hmm", "structured_hmm", "hmm_loglik", "hmm_filter", "baum_welch", "lbfgs_fit",
           "merge_states", "split_state", "split_merge_moves", "split_merge_candidates", "split_merge_search",
           "state_occupancy", "load_hmm", "dbmm_hmm",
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
                      need_counts: bool = True, return_filter: bool = False):
    """Scaled forward–backward for all restarts at once.

    Returns ``(loglik [R, N], counts)`` with ``counts = (initial [R, K], transition [R, A, K, K],
    emission [R, K, M])`` expected sufficient statistics (None if ``need_counts`` is False).
    """
    r, k = params.initial.shape
    n, length = observation.shape
    a_count, m_count = params.transition.shape[1], params.emission.shape[2]
    dtype = params.initial.dtype
    maskf = mask.to(dtype)
    emission_t = params.emission.transpose(1, 2)  # [R, M, K]
    one = torch.ones((), dtype=dtype)

    def lik(t: int) -> Tensor:  # p(o_t | s) [R, N, K]; 1 on padding (no evidence there)
        return torch.where(mask[:, t].view(1, n, 1), emission_t[:, observation[:, t]], one)

    # All actions' matrices side by side: [R, K, A*K]; a step multiplies once, then gathers.
    stacked = params.transition.permute(0, 2, 1, 3).reshape(r, k, a_count * k)
    gather_index = (action.unsqueeze(-1) * k + torch.arange(k)).unsqueeze(0).expand(r, n, length, k)
    alpha = torch.empty(r, n, length, k, dtype=dtype)
    log_c = torch.empty(r, n, length, dtype=dtype)
    a = params.initial.unsqueeze(1) * lik(0)
    for t in range(length):
        if t > 0:
            a = torch.gather(torch.bmm(alpha[:, :, t - 1], stacked), 2, gather_index[:, :, t - 1]) * lik(t)
        c = a.sum(-1, keepdim=True).clamp_min(1e-300)
        a = a / c
        alpha[:, :, t] = a
        log_c[:, :, t] = torch.log(c.squeeze(-1))
    loglik = log_c.sum(-1)
    if return_filter:
        return loglik, alpha
    if not need_counts:
        return loglik, None
    transposed = params.transition.transpose(2, 3).permute(0, 2, 1, 3).reshape(r, k, a_count * k)
    obs_onehot = torch.nn.functional.one_hot(observation, m_count).to(dtype) * maskf.unsqueeze(-1)
    beta = torch.ones(r, n, k, dtype=dtype)
    xi_outer = torch.zeros(r, a_count, k, k, dtype=dtype)
    em_counts = torch.zeros(r, k, m_count, dtype=dtype)
    for t in range(length - 1, -1, -1):
        gamma = alpha[:, :, t] * beta  # ∝ p(s_t | all), already normalised by construction
        em_counts += torch.bmm(gamma.transpose(1, 2), obs_onehot[:, t].expand(r, n, m_count))
        if t == 0:
            init_counts = gamma.sum(1)
            break
        # w_t(j) = p(o_t | j) β_t(j) / c_t: ξ_{t-1}(i, j) = α_{t-1}(i) T[a](i, j) w_t(j)
        w_full = lik(t) * beta / torch.exp(log_c[:, :, t]).unsqueeze(-1)
        w = w_full * maskf[:, t].view(1, n, 1)
        # α_{t-1} placed in its action's block [R, N, A·K], then one bmm sums over the trials
        placed = torch.zeros(r, n, a_count * k, dtype=dtype).scatter_(2, gather_index[:, :, t - 1], alpha[:, :, t - 1])
        xi_outer += torch.bmm(placed.transpose(1, 2), w).view(r, a_count, k, k)
        # β_{t-1}(i) = Σ_j T[a](i, j) w_t(j) (padding: w = 1/c·β with lik 1, T rows sum to 1)
        beta = torch.gather(torch.bmm(w_full, transposed), 2, gather_index[:, :, t - 1])
    return loglik, (init_counts, xi_outer * params.transition, em_counts)


def hmm_loglik(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
    """Log-likelihood ``log p(o_0..o_{L-1} | a)`` of every trial under every restart: ``[R, N]``.

    >>> p = random_hmm(1, 2, 1, 2, torch.Generator().manual_seed(0))
    >>> obs, act = torch.tensor([[0, 1]]), torch.zeros(1, 2, dtype=torch.long)
    >>> brute = sum(p.initial[0, i] * p.emission[0, i, 0] * p.transition[0, 0, i, j] * p.emission[0, j, 1]
    ...             for i in range(2) for j in range(2))
    >>> bool(torch.isclose(hmm_loglik(p, obs, act)[0, 0], brute.log()))
    True
    """
    mask = _check_data(observation, action, mask)
    return _forward_backward(params, observation, action, mask, need_counts=False)[0]


def hmm_filter(params: HMMParams, observation: Tensor, action: Tensor, mask: Tensor | None = None) -> Tensor:
    """Filtering beliefs ``p(s_t | o_0..o_t, a_<t)`` of every restart: ``[R, N, L, K]``."""
    mask = _check_data(observation, action, mask)
    return _forward_backward(params, observation, action, mask, return_filter=True)[1]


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
