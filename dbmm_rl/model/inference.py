"""Belief inference Q_ψ(prior belief, o_t [, o_{t-1}]) → posterior belief (paper eq. inf_bdmm).

Parameterisations, wrapped by :func:`make_inference` into a ``TensorDictModule`` (default keys
``(prior_belief, observation[, prev_observation, is_first][, obs_loglik]) → posterior_belief``):

- ``"mlp"``: ``head(MLP([features(b̃), o_t[, o_{t-1}, is_first]]))`` (the paper's network).
- ``"bayes"`` (categorical beliefs): ``b = softmax(log b̃ + g_ψ(b̃, o))`` with ``g_ψ``
  zero-initialised; it represents the exact Bayes update when ``g_ψ(b̃, o) = log p(o | s)``.
- ``"bayes_kappa"`` (categorical beliefs): ``b = softmax(log b̃ + log κ(o | s) + g_ψ(b̃, o))``: at
  initialisation this *is* the Bayes update for the learned observation model κ; ``g_ψ`` learns the
  correction. It reads the enumerated ``obs_loglik`` ``[..., K]`` (the DBMM computes it anyway);
  the Bayes step itself is :func:`envs.inference.bayes_update`.
- ``"kalman"`` (Gaussian beliefs, observations of the state's dimension): the Kalman form of the
  Bayes update for an observation centred on the state (κ with ``obs_mean="identity"``), with
  the gain learned: ``k = sigmoid(g_ψ(b̃, o))``, ``loc = m̃ + k (o − m̃)``,
  ``scale = s̃ √(1 − k) + min_scale``. It is exact for ``o ~ N(s, r²)`` when
  ``k = s̃² / (s̃² + r²)``; the network only has to learn the noise level r as a function of the
  belief (and o), not the whole update.
- ``"moment"`` (Gaussian beliefs, κ with ``obs_mean="identity"``): no network; the Bayes update
  with the learned κ itself, projected on the Gaussian family by moment matching
  (:class:`MomentInference`): the Gaussian counterpart of ``bayes_kappa`` without correction.

``bayes_kappa`` is the recommended choice for categorical beliefs (measurements:
docs/EXPERIMENTS.md, "Prior in the KL term").

Like the transition networks, each network splits into ``encode`` (observation-dependent,
time-independent: once per sequence), ``prepare`` (weights only) and ``step`` (the per-step part).
``is_first`` (bool ``[...]``) tells autoregressive models that ``o_{t-1}`` does not exist.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from dbmm_rl.model.beliefs import BeliefFamily, GaussianBelief
from dbmm_rl.model.transition import ContinuousInput, _Head, _Trunk, _uniform_, flat_step, make_input
from envs.inference import bayes_update

__all__ = ["InferenceConfig", "MLPInference", "BayesInference", "KalmanInference", "MomentInference",
           "make_inference"]


@dataclass
class InferenceConfig:
    """Hyper-parameters of the belief inference network.

    >>> InferenceConfig("bayes_kappa").hidden
    100
    """

    architecture: str = "mlp"  # "mlp" | "bayes" | "bayes_kappa" | "kalman" | "moment" (Gaussian beliefs)
    hidden: int = 100
    depth: int = 1
    min_scale: float = 1e-3


class _InferenceBase(nn.Module):
    """Shared observation encoding: ``enc = W_o[o_t] (+ W_p[o_{t-1}] + w_f·is_first) + bias``."""

    uses_obs_loglik = False

    def __init__(self, family: BeliefFamily, obs_input: nn.Module, prev_input: nn.Module | None,
                 config: InferenceConfig, zero_out: bool):
        super().__init__()
        self.family = family
        self.obs_input = obs_input
        self.prev_input = prev_input
        out_dim = family.raw_dim
        context = obs_input.width + (prev_input.width + 1 if prev_input is not None else 0)
        self.trunk = _Trunk(family.param_dim, 0, config.hidden, config.depth, out_dim, zero_out=zero_out)
        fan_in = family.param_dim + context
        self.w_obs = nn.Parameter(_uniform_(torch.empty(obs_input.width, config.hidden), fan_in))
        if prev_input is not None:
            self.w_prev = nn.Parameter(_uniform_(torch.empty(prev_input.width, config.hidden), fan_in))
            self.w_first = nn.Parameter(_uniform_(torch.empty(config.hidden), fan_in))
        self.head = _Head(family, config.min_scale)

    @property
    def autoregressive(self) -> bool:
        return self.prev_input is not None

    def prepare(self) -> tuple:
        return ()

    def _context(self, observation: Tensor, prev_observation: Tensor | None, is_first: Tensor | None) -> Tensor:
        enc = self.obs_input.project(observation, self.w_obs, self.trunk.b_in)
        if self.autoregressive:
            if prev_observation is None or is_first is None:
                raise ValueError("prev_observation: this inference network is autoregressive and needs "
                                 "prev_observation and is_first")
            first = is_first.to(enc.dtype).unsqueeze(-1)
            # o_{t-1} is meaningless at a trial's first step: its contribution is switched off.
            enc = enc + (1 - first) * self.prev_input.project(prev_observation, self.w_prev) + first * self.w_first
        return enc

    def encode(self, observation, prev_observation=None, is_first=None, obs_loglik=None) -> tuple:
        return (self._context(observation, prev_observation, is_first),)

    def forward(self, prior: Tensor, observation: Tensor, *extra: Tensor) -> Tensor:
        """``prior [..., P]``, ``observation [...]``/``[..., dim]`` (+ ``prev_observation``,
        ``is_first`` if autoregressive, + ``obs_loglik [..., K]`` for ``bayes_kappa``) → posterior."""
        return self.log_forward(prior, None, observation, *extra)[0]

    def log_forward(self, prior: Tensor, log_prior: Tensor | None, observation: Tensor, *extra: Tensor):
        self.family.validate(prior, "prior_belief")
        self.obs_input.validate(observation)
        prev_observation = is_first = obs_loglik = None
        extra = list(extra)
        if self.autoregressive:
            if len(extra) < 2:
                raise ValueError("prev_observation: this inference network is autoregressive and needs "
                                 "prev_observation and is_first")
            prev_observation, is_first = extra.pop(0), extra.pop(0)
        if self.uses_obs_loglik:
            if not extra:
                raise ValueError("obs_loglik: the 'bayes_kappa' inference network needs obs_loglik [..., K]")
            obs_loglik = extra.pop(0)
        if log_prior is None:
            log_prior = self.family.log_params(prior)
        encoded = self.encode(observation, prev_observation, is_first, obs_loglik)
        return flat_step(self.step, self.prepare(), prior, log_prior, encoded)


class MLPInference(_InferenceBase):
    """``Q_ψ(b̃, o) = head(MLP([features(b̃), o_t[, o_{t-1}, is_first]]))``.

    >>> from dbmm_rl.model.beliefs import CategoricalBelief
    >>> q = make_inference(CategoricalBelief(3), n_observations=2, config=InferenceConfig("mlp", hidden=4))
    >>> round(float(q.module(torch.full((1, 3), 1 / 3), torch.tensor([1])).detach().sum()), 5)
    1.0
    """

    def __init__(self, family, obs_input, prev_input, config):
        super().__init__(family, obs_input, prev_input, config, zero_out=False)

    def step(self, prior, log_prior, encoded, const):
        return self.head(self.trunk.step(prior, encoded[0]))


class BayesInference(_InferenceBase):
    """``b = softmax(log b̃ [+ log κ(o|s)] + g_ψ(b̃, o))``, ``g_ψ`` zero-initialised.

    >>> from dbmm_rl.model.beliefs import CategoricalBelief
    >>> q = make_inference(CategoricalBelief(2), n_observations=2, config=InferenceConfig("bayes_kappa", hidden=4))
    >>> loglik = torch.log(torch.tensor([[0.9, 0.3]]))            # κ(o | s) for both states
    >>> q.module(torch.tensor([[0.5, 0.5]]), torch.tensor([0]), loglik).detach()   # g_ψ = 0: Bayes' rule
    tensor([[0.7500, 0.2500]])
    """

    def __init__(self, family, obs_input, prev_input, config, use_obs_loglik: bool = False):
        if not family.enumerable:
            raise ValueError("architecture: Bayes-structured inference needs a categorical belief")
        super().__init__(family, obs_input, prev_input, config, zero_out=True)
        self.uses_obs_loglik = use_obs_loglik

    def encode(self, observation, prev_observation=None, is_first=None, obs_loglik=None) -> tuple:
        enc = self._context(observation, prev_observation, is_first)
        if self.uses_obs_loglik:
            if obs_loglik is None:
                raise ValueError("obs_loglik: the 'bayes_kappa' inference network needs obs_loglik [..., K]")
            return enc, obs_loglik
        return (enc,)

    def step(self, prior, log_prior, encoded, const):
        correction = self.trunk.step(prior, encoded[0])
        loglik = correction + encoded[1] if self.uses_obs_loglik else correction
        log_post, _ = bayes_update(log_prior, loglik)
        return log_post.exp(), log_post


class KalmanInference(_InferenceBase):
    """``k = sigmoid(g_ψ(b̃, o))``, ``b = (m̃ + k (o − m̃), s̃ √(1 − k) + min_scale)`` ``[..., 2D]``.

    >>> from dbmm_rl.model.beliefs import GaussianBelief
    >>> q = make_inference(GaussianBelief(1), obs_dim=1, config=InferenceConfig("kalman", hidden=4))
    >>> post = q.module(torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0]]))
    >>> bool(0 < post[0, 0] < 1), bool(post[0, 1] < 1)            # between prior mean and o; narrower
    (True, True)
    """

    def __init__(self, family, obs_input, prev_input, config):
        if not isinstance(family, GaussianBelief):
            raise ValueError("architecture: 'kalman' inference needs a gaussian belief")
        if not isinstance(obs_input, ContinuousInput) or obs_input.width != family.dim:
            raise ValueError(f"architecture: 'kalman' inference needs continuous observations of the belief's "
                             f"dimension {family.dim}, got width {obs_input.width}")
        super().__init__(family, obs_input, prev_input, config, zero_out=False)
        # one gain logit per dimension (not the head's loc/scale pair)
        self.trunk = _Trunk(family.param_dim, 0, config.hidden, config.depth, family.dim)
        self.min_scale = config.min_scale

    def encode(self, observation, prev_observation=None, is_first=None, obs_loglik=None) -> tuple:
        return self._context(observation, prev_observation, is_first), observation

    def step(self, prior, log_prior, encoded, const):
        logit = self.trunk.step(prior, encoded[0])
        loc, scale = self.family.split(prior)
        gain = torch.sigmoid(logit)
        # 1 − sigmoid(x) = sigmoid(−x): no cancellation when the gain is near 1
        post_scale = scale * torch.sigmoid(-logit).sqrt() + self.min_scale
        return self.family.join(loc + gain * (encoded[1] - loc), post_scale), None


class MomentInference(nn.Module):
    """Gaussian beliefs: the Bayes update with the learned κ, projected on the Gaussian family.

    The posterior is the Gaussian with the mean and variance of ``prior(s) · κ(o_t | s)`` (the
    update step of the Gaussian assumed-density filter): no network of its own, only κ, so the
    update is right for whatever κ has learned. The moments are computed by self-normalised
    importance quadrature: Gauss–Hermite nodes (``n_nodes`` per dimension) on the Kalman
    posterior of κ's noise at the prior mean, ``N(m̃ + k (o − m̃), s̃² (1 − k))`` with
    ``k = s̃² / (s̃² + r(m̃)²)``, which is already close to the target, each node weighted by
    ``prior · κ / proposal``. κ must be a Gaussian observation centred on the state
    (``obs_mean="identity"``); it is attached by :func:`~dbmm_rl.model.dbmm.build_dbmm`
    (:meth:`attach_observation`) and not registered as a submodule (its parameters belong to κ).

    >>> from dbmm_rl.model.beliefs import GaussianBelief
    >>> from dbmm_rl.model.observation import ObservationConfig, make_observation
    >>> fam = GaussianBelief(1)
    >>> q = make_inference(fam, obs_dim=1, config=InferenceConfig("moment"))
    >>> q.module.attach_observation(make_observation(fam, ObservationConfig("gaussian", obs_mean="identity")).module)
    >>> post = q.module(torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0]]))
    >>> bool(0 < post[0, 0] < 1), bool(post[0, 1] < 1)            # between prior mean and o; narrower
    (True, True)
    """

    uses_obs_loglik = False
    #: Gauss–Hermite nodes per state dimension
    n_nodes = 8

    def __init__(self, family, obs_input, prev_input, config):
        super().__init__()
        if not isinstance(family, GaussianBelief):
            raise ValueError("architecture: 'moment' inference needs a gaussian belief")
        if prev_input is not None:
            raise ValueError("architecture: 'moment' inference does not support autoregressive observations")
        if not isinstance(obs_input, ContinuousInput) or obs_input.width != family.dim:
            raise ValueError(f"architecture: 'moment' inference needs continuous observations of the belief's "
                             f"dimension {family.dim}, got width {obs_input.width}")
        self.family = family
        self.obs_input = obs_input
        self.prev_input = None
        self.min_scale = config.min_scale
        self._observation: list = []  # [κ]: a plain list, so that κ is not a submodule
        family.quadrature(self.n_nodes)
        self.register_buffer("_probe", torch.zeros(()), persistent=False)  # dtype/device of the nodes

    @property
    def autoregressive(self) -> bool:
        return False

    def attach_observation(self, observation) -> None:
        """Use ``observation`` (an :class:`~dbmm_rl.model.observation.ObservationModel`) as κ."""
        if getattr(observation, "obs_mean", None) != "identity" or observation.family.name != "gaussian":
            raise ValueError("architecture: 'moment' inference needs a gaussian observation model with "
                             "obs_mean='identity'")
        self._observation[:] = [observation]

    @property
    def observation(self):
        if not self._observation:
            raise ValueError("architecture: 'moment' inference has no observation model attached "
                             "(build the model with build_dbmm, or call attach_observation)")
        return self._observation[0]

    def prepare(self) -> tuple:
        nodes, weights = self.family.quadrature(self.n_nodes, self._probe.dtype, self._probe.device)
        return nodes, weights, torch.log(weights) + 0.5 * (nodes**2).sum(-1)

    def encode(self, observation, prev_observation=None, is_first=None, obs_loglik=None) -> tuple:
        return (observation,)

    def step(self, prior, log_prior, encoded, const):
        nodes = const[0]
        (obs,) = encoded
        kappa = self.observation
        loc, scale = self.family.split(prior)
        b, g, d = loc.shape[0], nodes.shape[0], self.family.dim
        # proposal: the Kalman update with κ's noise at the prior mean
        noise = kappa.noise_scale(loc)
        var = scale**2
        gain = var / (var + noise**2)
        q_loc = loc + gain * (obs - loc)
        q_scale = (var * (1 - gain)).sqrt().clamp_min(1e-12)
        states = q_loc.unsqueeze(1) + q_scale.unsqueeze(1) * nodes  # [B, G, D]
        r = kappa.noise_scale(states.reshape(b * g, d)).reshape(b, g, d)
        z_prior = (states - loc.unsqueeze(1)) / scale.unsqueeze(1)
        z_obs = (obs.unsqueeze(1) - states) / r
        # log prior − log proposal (up to constants) + log κ(o | s), Gaussian κ centred on s
        log_w = const[2] - 0.5 * (z_prior**2 + z_obs**2).sum(-1) - torch.log(r).sum(-1)
        w = torch.softmax(log_w, 1).unsqueeze(-1)
        post_loc = (w * states).sum(1)
        post_var = (w * (states - post_loc.unsqueeze(1)) ** 2).sum(1)
        return self.family.join(post_loc, (post_var + self.min_scale**2).sqrt()), None

    def forward(self, prior: Tensor, observation: Tensor) -> Tensor:
        """``prior [..., 2D]``, ``observation [..., D]`` → posterior ``[..., 2D]``."""
        return self.log_forward(prior, None, observation)[0]

    def log_forward(self, prior: Tensor, log_prior: Tensor | None, observation: Tensor, *extra: Tensor):
        self.family.validate(prior, "prior_belief")
        self.obs_input.validate(observation)
        return flat_step(self.step, self.prepare(), prior, None, self.encode(observation))


def make_inference(family: BeliefFamily, *, n_observations: int | None = None, obs_dim: int | None = None,
                   autoregressive: bool = False, config: InferenceConfig | None = None,
                   prior_key="prior_belief", observation_key="observation",
                   prev_observation_key="prev_observation", is_first_key="is_first",
                   obs_loglik_key="obs_loglik", out_key="posterior_belief") -> TensorDictModule:
    """Build the belief inference as a ``TensorDictModule``.

    >>> from dbmm_rl.model.beliefs import CategoricalBelief
    >>> make_inference(CategoricalBelief(3), n_observations=2).in_keys
    ['prior_belief', 'observation']
    """
    config = config or InferenceConfig()
    obs_input = make_input(n_observations, None if n_observations is not None else obs_dim, str(observation_key))
    prev_input = (make_input(n_observations, None if n_observations is not None else obs_dim,
                             str(prev_observation_key)) if autoregressive else None)
    if config.architecture == "mlp":
        net = MLPInference(family, obs_input, prev_input, config)
    elif config.architecture in ("bayes", "bayes_kappa"):
        net = BayesInference(family, obs_input, prev_input, config, use_obs_loglik=config.architecture == "bayes_kappa")
    elif config.architecture == "kalman":
        net = KalmanInference(family, obs_input, prev_input, config)
    elif config.architecture == "moment":
        net = MomentInference(family, obs_input, prev_input, config)
    else:
        raise ValueError(f"architecture: expected 'mlp', 'bayes', 'bayes_kappa', 'kalman' or 'moment', "
                         f"got {config.architecture!r}")
    in_keys = [prior_key, observation_key]
    if autoregressive:
        in_keys += [prev_observation_key, is_first_key]
    if net.uses_obs_loglik:
        in_keys.append(obs_loglik_key)
    return TensorDictModule(net, in_keys=in_keys, out_keys=[out_key])
