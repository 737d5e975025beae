"""Known-model reference filters as TorchRL transforms: the yardsticks for learned beliefs.

Each filter runs on a *model description* (:mod:`envs.models`), not on one environment, in the
spirit of dynamax: the model is parameters plus pure functions, the filter is an inference
algorithm over it.

- :class:`ExactBayesFilter` — the exact discrete Bayes filter for any
  :class:`~envs.models.DiscretePOMDP` (bridge, railway). Writes ``bayes_belief`` ``[*batch, S]``.
- :class:`EnsembleKalmanFilter` — stochastic EnKF with perturbed observations for a scalar
  :class:`~envs.models.ContinuousPOMDP` (the paper's baseline, 1000 members). Writes
  ``enkf_belief`` = (mean, std) ``[*batch, 2]``.
- :class:`ParticleFilter` — bootstrap particle filter, log-space weights, systematic resampling
  (the near-exact gold standard, 100 000 particles). Writes ``pf_belief`` = (mean, std)
  ``[*batch, 2]``.

Time convention (docs/ARCHITECTURE.md): at reset the filter writes b_0 from o_0; at a step whose
input holds ``observation`` o_{t-1} and ``action`` a_{t-1} and whose output holds
``("next", "observation")`` o_t, it writes b_t into ``next``.

State: the exact filter keeps its running belief *in the tensordict* (it reads b_{t-1} from the
step's input), so it is stateless and correct under batched envs, partial resets and
``ParallelEnv``. The ensemble and particle filters cannot: their ensembles (``[n_envs, members, 1]``)
are far too big to travel in rollouts, so they are per-transform buffers. Consequences: a
transform instance follows exactly one env batch (don't share it between envs), the ensemble is
re-initialised only for the rows being reset, and a step without a preceding full reset is an error.
Each has its own seeded ``torch.Generator``: when one filter per ``ParallelEnv`` worker is built,
give each worker a different ``seed`` or their Monte Carlo noise streams coincide.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from envs.inference import exact_filter_step
from envs.models import ContinuousPOMDP, DiscretePOMDP

__all__ = [
    "ExactBayesFilter",
    "EnsembleKalmanFilter",
    "EnsembleKalmanFilterConfig",
    "ParticleFilter",
    "ParticleFilterConfig",
    "systematic_resample",
]


def _reset_mask(tensordict: TensorDictBase | None, batch_shape: torch.Size) -> Tensor | None:
    """Rows being reset, ``[prod(batch)]`` bool, or ``None`` when the whole batch is reset."""
    reset = None if tensordict is None else tensordict.get("_reset", None)
    if reset is None:
        return None
    reset = reset.reshape(batch_shape.numel(), -1).any(-1)
    return None if bool(reset.all()) else reset


def _key_name(key: NestedKey) -> str:
    return repr(key if isinstance(key, str) else tuple(key))


def _get(tensordict: TensorDictBase, key: NestedKey, who: str, hint: str = "") -> Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise ValueError(f"{who}: the tensordict has no key {_key_name(key)}{hint}.")
    return value


class ExactBayesFilter(Transform):
    """Exact Bayes filter of a :class:`~envs.models.DiscretePOMDP`, as a TorchRL transform.

    At reset: ``b_0(s) ∝ initial_belief(s) · p(o_0 | s)`` (``is_first=True``). At each step:
    ``b_t(s') ∝ p(o_t | s', a_{t-1}, o_{t-1}) · Σ_s b_{t-1}(s) P[a_{t-1}, s, s']`` with b_{t-1}
    read from the step's input tensordict (``out_key``), a_{t-1} = ``action_key`` of the input,
    o_{t-1} = ``observation_key`` of the input and o_t = ``("next", observation_key)``. Both
    are :func:`envs.inference.exact_filter_step`, the recursion the env's ``exact_belief`` and
    :func:`envs.inference.exact_filter` run; stored as float32 probabilities.

    Computed once per rollout: when the env below already emits ``exact_belief`` (an env built
    with ``ground_truth=True`` whose ``model`` is this filter's model, read through the
    default ``observation`` key), that tensor is written to ``out_key`` instead of being
    recomputed — the same numbers, since both come from the same function.

    Args:
        model: the true model (``transition [A, S, S]``, ``initial_belief [S]``, ``obs_loglik``).
        observation_key, action_key: keys read. ``action`` must be int64 indices ``[*batch]``.
        out_key: where the belief ``[*batch, S]`` float32 is written (added to the observation spec).

    Raises:
        ValueError: an observation impossible under every state (the posterior would be NaN), a
            missing belief at step (env not reset through this transform), a non-integer or
            out-of-range action.

    >>> from torchrl.envs import TransformedEnv
    >>> from envs.bridge import BridgeMaintenanceEnv
    >>> base = BridgeMaintenanceEnv(batch_size=(2,), seed=0)
    >>> env = TransformedEnv(base, ExactBayesFilter(base.model))
    >>> env.rollout(4)["next", "bayes_belief"].shape
    torch.Size([2, 4, 5])
    """

    _ENV_KEY = "exact_belief"

    def __init__(self, model: DiscretePOMDP, *, observation_key: NestedKey = "observation",
                 action_key: NestedKey = "action", out_key: NestedKey = "bayes_belief"):
        if not isinstance(model, DiscretePOMDP):
            raise ValueError(f"ExactBayesFilter: model must be a DiscretePOMDP, got {type(model).__name__}.")
        super().__init__(in_keys=[observation_key, action_key], out_keys=[out_key])
        self.observation_key, self.action_key, self.out_key = self.in_keys[0], self.in_keys[1], self.out_keys[0]
        self.model = model

    @property
    def n_states(self) -> int:
        return self.model.n_states

    def _env_belief(self, tensordict: TensorDictBase) -> Tensor | None:
        """The env's own ``exact_belief`` in ``tensordict`` if it is this filter's quantity, else None."""
        if self.observation_key != "observation":
            return None
        try:
            base = self.parent.base_env if self.parent is not None else None
        except AttributeError:  # not attached to an env (used stand-alone)
            base = None
        if getattr(base, "model", None) is not self.model:
            return None
        return tensordict.get(self._ENV_KEY, None)

    def _check_evidence(self, log_evidence: Tensor, observation: Tensor, predicted: Tensor) -> None:
        bad = ~torch.isfinite(log_evidence)
        if bool(bad.any()):
            idx = bad.nonzero()[0].tolist()
            if bool((predicted == 0).all(-1)[bad].any()):
                raise ValueError(
                    f"ExactBayesFilter: the belief {_key_name(self.out_key)} at batch index {idx} is all "
                    f"zeros; was the env reset through this transform?")
            raise ValueError(
                f"ExactBayesFilter: observation {_key_name(self.observation_key)} = "
                f"{observation.reshape(log_evidence.shape + observation.shape[log_evidence.ndim:])[tuple(idx)].tolist()} "
                f"at batch index {idx} is impossible under every state of the model "
                f"(log evidence {log_evidence[tuple(idx)].item()}); expected an observation with positive likelihood.")

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict_reset.batch_size
        env_belief = self._env_belief(tensordict_reset)
        if env_belief is not None:
            tensordict_reset.set(self.out_key, env_belief)
            return tensordict_reset
        n = batch_shape.numel()
        observation = _get(tensordict_reset, self.observation_key, "ExactBayesFilter")
        obs_shape = observation.shape[len(batch_shape):]
        flat_obs = observation.reshape(n, *obs_shape)
        mask = _reset_mask(tensordict, batch_shape)
        # Only reset rows are filtered: the other rows may hold anything (their belief is carried
        # over from the input by TorchRL's reset merge), so they must not raise.
        obs_rows = flat_obs if mask is None else flat_obs[mask]
        log_evidence, filtered, predicted = exact_filter_step(self.model, None, obs_rows)
        self._check_evidence(log_evidence, obs_rows, predicted)
        if mask is None:
            belief = filtered
        else:
            belief = self.model.initial_belief.expand(n, -1).clone()
            belief[mask] = filtered.to(belief.dtype)
        tensordict_reset.set(self.out_key, belief.to(torch.float32).reshape(*batch_shape, self.n_states))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        who = "ExactBayesFilter"
        env_belief = self._env_belief(next_tensordict)
        if env_belief is not None:
            next_tensordict.set(self.out_key, env_belief)
            return next_tensordict
        belief = _get(tensordict, self.out_key, who, " (the previous belief); reset the env through the "
                      "TransformedEnv that holds this transform before stepping")
        action = _get(tensordict, self.action_key, who)
        prev_obs = _get(tensordict, self.observation_key, who)
        observation = _get(next_tensordict, self.observation_key, who)
        batch_shape = next_tensordict.batch_size
        if action.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
            raise ValueError(f"{who}: action {_key_name(self.action_key)} must be integer indices "
                             f"(int64, shape {list(batch_shape)}), got dtype {action.dtype}.")
        if action.shape != batch_shape:
            raise ValueError(f"{who}: action {_key_name(self.action_key)} must have shape {list(batch_shape)} "
                             f"(one index per env), got {list(action.shape)}.")
        n_actions = self.model.n_actions
        if bool((action < 0).any() | (action >= n_actions).any()):
            raise ValueError(f"{who}: action {_key_name(self.action_key)} must lie in [0, {n_actions - 1}], "
                             f"got values in [{action.min().item()}, {action.max().item()}].")
        n = batch_shape.numel()
        obs_shape = observation.shape[len(batch_shape):]
        log_evidence, filtered, predicted = exact_filter_step(
            self.model, belief.reshape(n, self.n_states).to(self.model.transition.dtype),
            observation.reshape(n, *obs_shape), prev_obs.reshape(n, *obs_shape), action.reshape(n).long())
        self._check_evidence(log_evidence, observation.reshape(n, *obs_shape), predicted)
        next_tensordict.set(self.out_key, filtered.to(torch.float32).reshape(*batch_shape, self.n_states))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        # Unbounded like the env's exact_belief: exp(log-posterior) may exceed 1 by an ulp.
        observation_spec[self.out_key] = Unbounded(
            shape=(*observation_spec.shape, self.n_states), dtype=torch.float32, device=observation_spec.device)
        return observation_spec


# ----------------------------------------------------------------------------------------------
# Ensemble filters for a scalar continuous state


@dataclass
class EnsembleKalmanFilterConfig:
    """Parameters of :class:`EnsembleKalmanFilter`.

    Attributes:
        members: ensemble size (the paper's baseline: 1000).
        seed: seed of the filter's own ``torch.Generator`` (independent of the env's).
        max_chunk_elements: env rows are processed in chunks of at most this many ensemble
            members in total (at least one row): bounds memory, and 2^16 keeps the chain of
            elementwise temporaries in cache (measured 1.3x faster than 2^21 at 500 × 1000).
        trials: filter only the first ``trials`` env rows (an evaluation subset: the filter's
            cost is proportional to its rows); the other rows' beliefs are NaN. ``None``: all rows.
            The rows are those of the batch the transform follows (with ``collector=multi``
            each worker's batch, so the subset has up to ``workers × trials`` trials).

    >>> EnsembleKalmanFilterConfig(members=50).members
    50
    """

    members: int = 1000
    seed: int = 0
    max_chunk_elements: int = 2 ** 16
    trials: int | None = None

    def __post_init__(self):
        if not isinstance(self.members, int) or self.members < 2:
            raise ValueError(f"EnsembleKalmanFilterConfig.members must be an int >= 2, got {self.members!r}.")
        _check_trials(self.trials, "EnsembleKalmanFilterConfig")
        if not isinstance(self.max_chunk_elements, int) or self.max_chunk_elements < 1:
            raise ValueError(f"EnsembleKalmanFilterConfig.max_chunk_elements must be a positive int, "
                             f"got {self.max_chunk_elements!r}.")


@dataclass
class ParticleFilterConfig:
    """Parameters of :class:`ParticleFilter`.

    Attributes:
        particles: number of particles per env (gold standard: 100 000; 10 000 is ample for MSE
            over 500 trials, see docs/benchmarks.md).
        resample: ``"always"`` (every step) or ``"ess"`` (a row is resampled when its effective
            sample size drops below ``ess_threshold * particles``).
        ess_threshold: in (0, 1], used with ``resample="ess"``.
        seed: seed of the filter's own ``torch.Generator``.
        max_chunk_elements: env rows are processed in chunks of at most this many particles in
            total (at least one row), bounding memory (500 envs × 10⁵ particles would otherwise
            need GBs of temporaries); 2^16 keeps temporaries in cache (measured 1.5x faster than
            2^21 at 500 × 10⁴).
        trials: filter only the first ``trials`` env rows (see :class:`EnsembleKalmanFilterConfig`).

    >>> ParticleFilterConfig(particles=1000, resample="always").ess_threshold
    0.5
    """

    particles: int = 100_000
    resample: Literal["always", "ess"] = "ess"
    ess_threshold: float = 0.5
    seed: int = 0
    max_chunk_elements: int = 2 ** 16
    trials: int | None = None

    def __post_init__(self):
        if not isinstance(self.particles, int) or self.particles < 2:
            raise ValueError(f"ParticleFilterConfig.particles must be an int >= 2, got {self.particles!r}.")
        _check_trials(self.trials, "ParticleFilterConfig")
        if self.resample not in ("always", "ess"):
            raise ValueError(f"ParticleFilterConfig.resample must be 'always' or 'ess', got {self.resample!r}.")
        if not 0.0 < float(self.ess_threshold) <= 1.0:
            raise ValueError(f"ParticleFilterConfig.ess_threshold must lie in (0, 1], got {self.ess_threshold!r}.")
        if not isinstance(self.max_chunk_elements, int) or self.max_chunk_elements < 1:
            raise ValueError(f"ParticleFilterConfig.max_chunk_elements must be a positive int, "
                             f"got {self.max_chunk_elements!r}.")


def _check_trials(trials, who: str) -> None:
    if trials is not None and (isinstance(trials, bool) or not isinstance(trials, int) or trials < 1):
        raise ValueError(f"{who}.trials must be a positive int or None, got {trials!r}.")


def _make_config(cls, config, overrides):
    config = cls() if config is None else config
    if not isinstance(config, cls):
        raise ValueError(f"config must be a {cls.__name__}, got {type(config).__name__}.")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {sorted(unknown)}; expected some of {sorted(names)}.")
    return dataclasses.replace(config, **overrides)


def systematic_resample(log_weights: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Systematic resampling, vectorised over rows.

    One uniform ``u ~ U[0, 1)`` per row; the N points ``(u + k) / N`` are pushed through the
    inverse CDF of the weights, so particle ``j`` gets ``floor`` or ``ceil`` of ``N w_j`` copies
    and a zero-weight particle none.

    Args:
        log_weights: ``[rows, N]`` (unnormalised) log weights; ``-inf`` allowed.
        generator: random source.

    Returns:
        ``[rows, N]`` int64 ancestor indices, sorted within each row.

    >>> weights = torch.tensor([[0.5, 0.25, 0.25, 0.0]]).log()
    >>> systematic_resample(weights, torch.Generator().manual_seed(0)).tolist()  # 2, 1, 1, 0 copies
    [[0, 0, 1, 2]]
    """
    rows, n = log_weights.shape
    device = log_weights.device
    # float64: a float32 cumulative sum over 10^5 weights drifts by ~1e-3 of a particle's share.
    cdf = torch.softmax(log_weights.to(torch.float64), dim=-1).cumsum(-1)
    cdf[:, -1] = 1.0
    offsets = torch.rand(rows, 1, generator=generator, dtype=torch.float64, device=device)
    # The points (u + k)/N are sorted, so instead of a binary search per point (searchsorted,
    # cache-missing at N = 1e5; this is linear and measured 1.3x faster at 20 × 1e5) count the
    # points below each cdf value in closed form, #{k : (u + k)/N < c} = clamp(ceil(N c - u), 0, N),
    # and repeat each index that many times.
    below = torch.ceil(cdf * n - offsets).clamp_(0, n).to(torch.int64)
    counts = torch.diff(below, dim=-1, prepend=torch.zeros(rows, 1, dtype=torch.int64, device=device))
    flat = torch.repeat_interleave(torch.arange(rows * n, device=device), counts.reshape(-1), output_size=rows * n)
    return (flat % n).reshape(rows, n)


class _ScalarEnsembleFilter(Transform):
    """Plumbing shared by the EnKF and the particle filter: an ensemble buffer per env row.

    The ensemble ``[n_envs, members, 1]`` (``n_envs`` = the flattened batch) is a non-persistent
    buffer of the transform; subclasses implement the analysis step ``_assimilate``, which also
    writes the per-row (mean, std) ``moments [n_envs, 2]`` that go to ``out_key`` as float32
    ``[*batch, 2]``.
    """

    _who = "ensemble filter"

    def __init__(self, model: ContinuousPOMDP, members: int, seed: int, max_chunk_elements: int,
                 observation_key: NestedKey, action_key: NestedKey, out_key: NestedKey, trials: int | None = None):
        if not isinstance(model, ContinuousPOMDP):
            raise ValueError(f"{self._who}: model must be a ContinuousPOMDP, got {type(model).__name__}.")
        super().__init__(in_keys=[observation_key, action_key], out_keys=[out_key])
        self.observation_key, self.action_key, self.out_key = self.in_keys[0], self.in_keys[1], self.out_keys[0]
        self.model = model
        self.members = members
        self.seed = seed
        self._chunk_rows = max(1, max_chunk_elements // members)
        self.generator = torch.Generator().manual_seed(seed)
        #: rows filtered: the first ``trials`` of the batch (None: all)
        self.trials = trials
        self._n_envs = 0  # rows of the env batch the ensemble follows
        self.register_buffer("ensemble", torch.empty(0, members, 1), persistent=False)
        self.register_buffer("moments", torch.empty(0, 2), persistent=False)

    def set_seed(self, seed: int) -> None:
        """Re-seed the filter's generator (the ensemble is not touched)."""
        self.seed = seed
        self.generator.manual_seed(seed)

    # subclass hooks ------------------------------------------------------------------------
    def _init_rows(self, rows: int) -> None:
        """Allocate per-row auxiliary buffers for ``rows`` envs."""

    def _assimilate(self, idx, states: Tensor, observation: Tensor, first: bool) -> None:
        """Analysis step for rows ``idx``: ``states [r, M, 1]`` forecast, ``observation [r, 1, 1]``.

        Must write ``self.ensemble[idx]`` and ``self.moments[idx]``.
        """
        raise NotImplementedError

    # ---------------------------------------------------------------------------------------
    def _scalar(self, value: Tensor, key: NestedKey, batch_shape: torch.Size) -> Tensor:
        n = batch_shape.numel()
        if value.shape != (*batch_shape, 1) and value.shape != batch_shape:
            raise ValueError(f"{self._who}: {_key_name(key)} must have shape {[*batch_shape, 1]}, "
                             f"got {list(value.shape)}.")
        if not value.is_floating_point():
            raise ValueError(f"{self._who}: {_key_name(key)} must be floating point, got {value.dtype}.")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{self._who}: {_key_name(key)} contains NaN or inf; expected finite values.")
        return value.reshape(n, 1, 1).to(self.ensemble.dtype)

    def _active(self, n: int) -> int:
        """Rows filtered in a batch of ``n``: the first ``trials`` (all when ``trials`` is None)."""
        return n if self.trials is None else min(n, self.trials)

    def _chunks(self, mask: Tensor | None, n: int):
        if mask is None:
            for start in range(0, n, self._chunk_rows):
                yield slice(start, min(n, start + self._chunk_rows))
        else:
            rows = mask.nonzero().squeeze(-1)
            if rows.numel():
                yield from rows.split(self._chunk_rows)

    def _output(self, batch_shape: torch.Size) -> Tensor:
        out = torch.full((batch_shape.numel(), 2), float("nan"), dtype=torch.float32, device=self.moments.device)
        out[: self.moments.shape[0]] = self.moments.to(torch.float32)
        return out.reshape(*batch_shape, 2)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict_reset.batch_size
        n = batch_shape.numel()
        mask = _reset_mask(tensordict, batch_shape)
        # Validate before touching the buffers so that a rejected reset leaves no half state.
        observation = self._scalar(_get(tensordict_reset, self.observation_key, self._who),
                                   self.observation_key, batch_shape)
        active = self._active(n)
        if self._n_envs != n:
            if mask is not None:
                raise ValueError(f"{self._who}: partial reset (key '_reset') of a batch of {n} envs, but the "
                                 f"ensemble follows {self._n_envs} rows; reset the whole batch first.")
            self.ensemble = torch.empty(active, self.members, 1, device=self.ensemble.device)
            self.moments = torch.zeros(active, 2, device=self.ensemble.device)
            self._init_rows(active)
            self._n_envs = n
        for idx in self._chunks(None if mask is None else mask[:active], active):
            rows = observation[idx].shape[0]
            states = self.model.sample_initial_state((rows, self.members), generator=self.generator)
            self._assimilate(idx, states.to(self.ensemble.dtype), observation[idx], first=True)
        tensordict_reset.set(self.out_key, self._output(batch_shape))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = next_tensordict.batch_size
        n = batch_shape.numel()
        if self._n_envs != n:
            raise ValueError(f"{self._who}: step on a batch of {n} envs but the ensemble follows "
                             f"{self._n_envs} rows; reset the env through this transform first.")
        action = self._scalar(_get(tensordict, self.action_key, self._who), self.action_key, batch_shape)
        observation = self._scalar(_get(next_tensordict, self.observation_key, self._who),
                                   self.observation_key, batch_shape)
        for idx in self._chunks(None, self._active(n)):
            states = self.model.sample_transition(self.ensemble[idx], action[idx], generator=self.generator)
            self._assimilate(idx, states, observation[idx], first=False)
        next_tensordict.set(self.out_key, self._output(batch_shape))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_key] = Unbounded(
            shape=(*observation_spec.shape, 2), dtype=torch.float32, device=observation_spec.device)
        return observation_spec


class EnsembleKalmanFilter(_ScalarEnsembleFilter):
    """Stochastic ensemble Kalman filter with perturbed observations, as a TorchRL transform.

    Members are drawn from ``model.sample_initial_state`` at reset and propagated through
    ``model.sample_transition`` at each step. Analysis with o_t: each member draws a perturbed
    predicted observation ``y_i ~ model.sample_observation(x_i)`` — so state-dependent observation
    noise (the continuous env's ``0.05·exp(s)``) enters member by member — and moves by
    ``x_i += K (o_t − y_i)`` with the ensemble gain ``K = Cov(x, y) / Var(y)``.

    Writes ``out_key`` = (ensemble mean, ensemble std) ``[*batch, 2]`` float32.

    The ensemble ``[n_envs, members, 1]`` is per-transform state (a non-persistent buffer, see
    the module docstring): one transform instance per env batch; rows are re-initialised only
    when reset. Seeded by ``config.seed`` (own generator, :meth:`set_seed`).

    Args:
        model: a scalar :class:`~envs.models.ContinuousPOMDP`.
        config: :class:`EnsembleKalmanFilterConfig`; keyword overrides (``members=...``) allowed.
        observation_key, action_key, out_key: keys (observation and action float ``[*batch, 1]``).

    >>> from torchrl.envs import TransformedEnv
    >>> from envs.continuous import ContinuousMaintenanceEnv
    >>> base = ContinuousMaintenanceEnv(batch_size=(2,), seed=0)
    >>> env = TransformedEnv(base, EnsembleKalmanFilter(base.model, members=100))
    >>> env.rollout(3)["next", "enkf_belief"].shape  # (mean, std)
    torch.Size([2, 3, 2])
    """

    _who = "EnsembleKalmanFilter"

    def __init__(self, model: ContinuousPOMDP, config: EnsembleKalmanFilterConfig | None = None, *,
                 observation_key: NestedKey = "observation", action_key: NestedKey = "action",
                 out_key: NestedKey = "enkf_belief", **overrides):
        self.config = _make_config(EnsembleKalmanFilterConfig, config, overrides)
        super().__init__(model, self.config.members, self.config.seed, self.config.max_chunk_elements,
                         observation_key, action_key, out_key, self.config.trials)

    def _assimilate(self, idx, states: Tensor, observation: Tensor, first: bool) -> None:
        predicted = self.model.sample_observation(states, generator=self.generator)  # [r, M, 1]
        dx = states - states.mean(1, keepdim=True)
        dy = predicted - predicted.mean(1, keepdim=True)
        gain = (dx * dy).sum(1, keepdim=True) / (dy * dy).sum(1, keepdim=True)
        analysis = states + gain * (observation - predicted)
        self.ensemble[idx] = analysis
        self.moments[idx] = torch.cat([analysis.mean(1), analysis.std(1)], dim=-1)


class ParticleFilter(_ScalarEnsembleFilter):
    """Bootstrap particle filter (log-space weights, systematic resampling), as a TorchRL transform.

    Particles are drawn from ``model.sample_initial_state`` at reset and propagated through
    ``model.sample_transition``; weights are multiplied by ``exp(model.obs_loglik(o_t, x))`` in
    log-space. The belief (weighted mean, weighted std) is read out *before* resampling; a row is
    then resampled (:func:`systematic_resample`) every step or when its effective sample size
    ``1 / Σ w²`` drops below ``ess_threshold · particles``.

    Writes ``out_key`` = (mean, std) ``[*batch, 2]`` float32. The particles ``[n_envs, N, 1]`` and
    normalised log weights ``[n_envs, N]`` are per-transform state, like the EnKF's ensemble.

    Raises:
        ValueError: an observation with zero likelihood under every particle, NaN/inf input.

    >>> from torchrl.envs import TransformedEnv
    >>> from envs.continuous import ContinuousMaintenanceEnv
    >>> base = ContinuousMaintenanceEnv(batch_size=(2,), seed=0)
    >>> env = TransformedEnv(base, ParticleFilter(base.model, particles=500))
    >>> mean_std = env.reset()["pf_belief"]  # b_0 from o_0: s_0 is 1 up to 1e-5
    >>> torch.allclose(mean_std[:, 0], torch.ones(2), atol=1e-3)
    True
    """

    _who = "ParticleFilter"

    def __init__(self, model: ContinuousPOMDP, config: ParticleFilterConfig | None = None, *,
                 observation_key: NestedKey = "observation", action_key: NestedKey = "action",
                 out_key: NestedKey = "pf_belief", **overrides):
        self.config = _make_config(ParticleFilterConfig, config, overrides)
        super().__init__(model, self.config.particles, self.config.seed, self.config.max_chunk_elements,
                         observation_key, action_key, out_key, self.config.trials)
        self.register_buffer("log_weights", torch.empty(0, self.config.particles), persistent=False)

    def _init_rows(self, rows: int) -> None:
        self.log_weights = torch.full((rows, self.members), -math.log(self.members), device=self.ensemble.device)

    def _assimilate(self, idx, states: Tensor, observation: Tensor, first: bool) -> None:
        loglik = self.model.obs_loglik(observation, states).squeeze(-1)  # [r, N]
        log_weights = loglik if first else self.log_weights[idx] + loglik
        log_norm = torch.logsumexp(log_weights, dim=-1, keepdim=True)
        if not bool(torch.isfinite(log_norm).all()):
            raise ValueError(f"ParticleFilter: observation {_key_name(self.observation_key)} has zero (or NaN) "
                             f"likelihood under every particle of some env: "
                             f"{observation[~torch.isfinite(log_norm).squeeze(-1)].flatten().tolist()[:5]}.")
        log_weights = log_weights - log_norm
        weights = log_weights.exp()
        x = states.squeeze(-1)
        mean = (weights * x).sum(-1, keepdim=True)
        std = ((weights * (x - mean) ** 2).sum(-1, keepdim=True)).sqrt()
        self.moments[idx] = torch.cat([mean, std], dim=-1)
        if self.config.resample == "always":
            resample = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        else:
            ess = 1.0 / (weights * weights).sum(-1)
            resample = ess < self.config.ess_threshold * self.members
        if bool(resample.any()):
            rows = resample.nonzero().squeeze(-1)
            ancestors = systematic_resample(log_weights[rows], self.generator)
            states[rows] = torch.gather(states[rows], 1, ancestors.unsqueeze(-1))
            log_weights[rows] = -math.log(self.members)
        self.ensemble[idx] = states
        self.log_weights[idx] = log_weights
