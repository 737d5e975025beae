"""Observation model κ: p_κ(o_t | s_t [, a_{t-1}, o_{t-1}]) (the paper's emitter).

Likelihood families (``family``):

- ``"categorical"``: ``n_observations`` classes, observations int64 ``[...]``;
- ``"gaussian"``: diagonal Gaussian, observations float ``[..., obs_dim]``;
- ``"truncated_normal"`` / ``"truncated_student_t"``: upper-truncated at ``obs_upper_bound``
  (:mod:`envs.distributions`), observations float ``[..., 1]``; the Student-t degrees of
  freedom are a network output (``1 + softplus``).

The network input is the latent state (one-hot for categorical beliefs, the sample ``s`` for
Gaussian beliefs); an *autoregressive* model (railway) also gets ``a_{t-1}`` (one-hot),
``o_{t-1}`` and ``is_first`` (the law of the first observation differs; ``o_{t-1}`` and
``a_{t-1}`` are switched off there). For continuous autoregressive families the location has a
learned linear skip ``β[s, a]·o_{t-1}``: the railway law is linear in ``o_{t-1}`` per (state,
action), which a ReLU MLP only approximates piecewise.

Main entry points:

- :meth:`ObservationModel.enumerated_loglik` ``(observation [B, L, ...], ...) -> [B, L, K]``:
  ``log p(o_t | s)`` for every latent state, computed for all steps at once (κ does not depend
  on beliefs, so this lives outside the filter's time loop).
- :meth:`ObservationModel.loglik` ``(observation, state, ...) -> [...]`` for given states.
- :meth:`ObservationModel.sample` ``(state, ..., generator)`` draws ``o``.

:func:`make_observation` wraps the model in a ``TensorDictModule`` writing ``obs_loglik``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from dbmm_rl.model.beliefs import BeliefFamily, has_values
from dbmm_rl.model.transition import _uniform_, make_input

__all__ = ["ObservationConfig", "ObservationModel", "make_observation", "OBS_FAMILIES", "OBS_MEANS",
           "ObservationFamily", "CategoricalObservation", "GaussianObservation", "TruncatedNormalObservation",
           "TruncatedStudentTObservation"]

OBS_MEANS = ("free", "identity", "identity_residual")


class ObservationFamily:
    """A likelihood family of κ: how raw network outputs become ``p(o | ·)``.

    Subclasses set ``discrete`` (categorical observations: int64 ``[...]``) and implement
    :meth:`n_params`, :meth:`distribution`, :meth:`sample`. Continuous families read a location
    ``loc [..., obs_dim]`` that the observation model computes (MLP output, or the state itself
    for ``obs_mean="identity"``, plus the autoregressive skip) and the remaining raw outputs.

    >>> fam = GaussianObservation(obs_dim=1)
    >>> dist = fam.distribution(torch.zeros(2, 1), torch.zeros(2, fam.n_params(0)))  # N(0, softplus(0)²)
    >>> dist.log_prob(torch.zeros(2, 1)).shape
    torch.Size([2])
    """

    discrete = False
    #: whether the family has an upper bound (kept as a buffer on the model's device)
    bounded = False
    name: str

    def __init__(self, *, n_observations: int | None = None, obs_dim: int = 1,
                 upper_bound: float | None = None, min_scale: float = 1e-3):
        self.n_observations = n_observations
        self.obs_dim = obs_dim
        self.upper_bound = upper_bound
        self.min_scale = min_scale

    def __repr__(self) -> str:
        return f"{type(self).__name__}(obs_dim={self.obs_dim})"

    @property
    def event_shape(self) -> tuple[int, ...]:
        """Shape of one observation: ``()`` for a class index, ``(obs_dim,)`` otherwise."""
        return () if self.discrete else (self.obs_dim,)

    def make_input(self, key: str) -> nn.Module:
        """The network input encoding of an observation (one-hot or the vector itself)."""
        return make_input(self.n_observations if self.discrete else None,
                          None if self.discrete else self.obs_dim, key)

    def n_params(self, location_params: int) -> int:
        """Raw outputs the network produces: ``location_params`` for the location + the rest."""
        raise NotImplementedError

    def distribution(self, loc: Tensor | None, raw: Tensor, bound: Tensor | None = None):
        """The likelihood for location ``loc`` and the raw non-location outputs ``raw``
        (``bound``: the truncation bound as a tensor on the model's device)."""
        raise NotImplementedError

    def sample(self, dist, generator: torch.Generator | None) -> Tensor:
        return dist.sample(generator=generator)

    def enumerated_log_prob(self, dist, observation: Tensor) -> Tensor:
        """``log p(o | s)`` ``[..., K]`` for a distribution whose batch ends in the K states."""
        return dist.dist.log_prob(observation)  # univariate: [..., 1] broadcasts against [..., K]

    def validate(self, observation: Tensor, key: str) -> None:
        """Domain checks beyond dtype and shape (e.g. the truncation bound)."""

    def placeholder(self, batch_shape: tuple[int, ...], dtype: torch.dtype, device) -> Tensor:
        """A valid observation that stands in for padding or a missing value (never read)."""
        return torch.zeros((*batch_shape, self.obs_dim), dtype=dtype, device=device)

    def _scale(self, raw: Tensor) -> Tensor:
        return F.softplus(raw[..., :self.obs_dim]) + self.min_scale


class CategoricalObservation(ObservationFamily):
    """``n_observations`` classes; the raw outputs are the logits.

    >>> fam = CategoricalObservation(n_observations=3)
    >>> fam.event_shape, fam.placeholder((2,), torch.float32, "cpu").tolist()
    ((), [0, 0])
    """

    discrete = True
    name = "categorical"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        if self.n_observations is None:
            raise ValueError("n_observations: required for a categorical observation model")

    def __repr__(self) -> str:
        return f"CategoricalObservation(n_observations={self.n_observations})"

    def n_params(self, location_params: int) -> int:
        return self.n_observations

    def distribution(self, loc, raw, bound=None):
        return torch.distributions.Categorical(logits=raw, validate_args=False)

    def sample(self, dist, generator):
        probs = dist.probs.reshape(-1, dist.probs.shape[-1])
        return torch.multinomial(probs, 1, generator=generator).reshape(dist.probs.shape[:-1])

    def enumerated_log_prob(self, dist, observation):
        return dist.log_prob(observation.unsqueeze(-1))

    def placeholder(self, batch_shape, dtype, device):
        return torch.zeros(batch_shape, dtype=torch.int64, device=device)


class GaussianObservation(ObservationFamily):
    """Diagonal Gaussian ``N(loc, scale²)`` over ``[..., obs_dim]``.

    >>> fam = GaussianObservation(obs_dim=2)
    >>> fam.event_shape, fam.n_params(2)
    ((2,), 4)
    """

    name = "gaussian"

    def n_params(self, location_params: int) -> int:
        return location_params + self.obs_dim

    def distribution(self, loc, raw, bound=None):
        scale = self._scale(raw)
        return torch.distributions.Independent(torch.distributions.Normal(loc.expand_as(scale), scale,
                                                                          validate_args=False), 1)

    def sample(self, dist, generator):
        base = dist.base_dist
        noise = torch.randn(base.loc.shape, generator=generator, dtype=base.loc.dtype, device=base.loc.device)
        return base.loc + base.scale * noise

    def enumerated_log_prob(self, dist, observation):
        return dist.log_prob(observation.unsqueeze(-2))


class _Truncated(ObservationFamily):
    """Univariate families upper-truncated at ``upper_bound`` (:mod:`envs.distributions`)."""

    bounded = True

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        if self.upper_bound is None:
            raise ValueError(f"obs_upper_bound: required for the {self.name} observation model")
        if self.obs_dim != 1:
            raise ValueError(f"obs_dim: truncated families are univariate, got {self.obs_dim}")

    def validate(self, observation, key):
        if has_values(observation) and (observation > self.upper_bound).any():
            raise ValueError(f"{key}: expected values <= obs_upper_bound = {float(self.upper_bound)}")

    def placeholder(self, batch_shape, dtype, device):
        return torch.full((*batch_shape, self.obs_dim), float(self.upper_bound), dtype=dtype, device=device)


class TruncatedNormalObservation(_Truncated):
    name = "truncated_normal"

    def n_params(self, location_params: int) -> int:
        return location_params + self.obs_dim

    def distribution(self, loc, raw, bound=None):
        from envs.distributions import TruncatedNormal
        return _Squeeze(TruncatedNormal(loc[..., 0], self._scale(raw)[..., 0], bound, validate_args=False))


class TruncatedStudentTObservation(_Truncated):
    """The degrees of freedom are a network output, ``1 + softplus``.

    >>> fam = TruncatedNormalObservation(upper_bound=0.0)
    >>> d = fam.distribution(torch.zeros(1, 1), torch.zeros(1, 1), torch.tensor(0.0))
    >>> bool(d.log_prob(torch.tensor([[-0.5]])) > d.log_prob(torch.tensor([[-3.0]])))
    True

    >>> fam = TruncatedStudentTObservation(upper_bound=0.0)
    >>> fam.n_params(1), fam.placeholder((1,), torch.float32, "cpu").tolist()
    (3, [[0.0]])
    """

    name = "truncated_student_t"

    def n_params(self, location_params: int) -> int:
        return location_params + 2 * self.obs_dim

    def distribution(self, loc, raw, bound=None):
        from envs.distributions import TruncatedStudentT
        d = self.obs_dim
        df = 1.0 + F.softplus(raw[..., d:2 * d])
        return _Squeeze(TruncatedStudentT(df[..., 0], loc[..., 0], self._scale(raw)[..., 0], bound,
                                          validate_args=False))


#: observation families by name (``build_dbmm(observation=...)``)
OBS_FAMILIES: dict[str, type[ObservationFamily]] = {
    f.name: f for f in (CategoricalObservation, GaussianObservation, TruncatedNormalObservation,
                        TruncatedStudentTObservation)}


@dataclass
class ObservationConfig:
    """Hyper-parameters of the observation model.

    >>> ObservationConfig("truncated_student_t", obs_upper_bound=0.0).family
    'truncated_student_t'
    """

    family: str = "categorical"
    hidden: int = 100
    depth: int = 1
    min_scale: float = 1e-3
    obs_upper_bound: float | None = None
    autoregressive: bool = False
    obs_mean: str = "free"  # Gaussian κ with a Gaussian belief: "free" | "identity" | "identity_residual"


class ObservationModel(nn.Module):
    """κ as an MLP from (state[, a_{t-1}, o_{t-1}, is_first]) to the likelihood's parameters.

    >>> from dbmm_rl.model.beliefs import CategoricalBelief
    >>> kappa = ObservationModel(CategoricalBelief(3), ObservationConfig("categorical", hidden=4), n_observations=2)
    >>> kappa.enumerated_loglik(torch.tensor([0, 1])).shape           # log p(o | s) for every state
    torch.Size([2, 3])
    """

    def __init__(self, belief: BeliefFamily, config: ObservationConfig, *, n_observations: int | None = None,
                 obs_dim: int = 1, n_actions: int | None = None, action_dim: int | None = None):
        super().__init__()
        if config.family not in OBS_FAMILIES:
            raise ValueError(f"observation: expected one of {sorted(OBS_FAMILIES)}, got {config.family!r}")
        if config.depth < 1:
            raise ValueError(f"depth: expected >= 1, got {config.depth}")
        self.belief = belief
        self.config = config
        self.kind = config.family  # the family's name
        self.family = OBS_FAMILIES[config.family](n_observations=n_observations, obs_dim=obs_dim,
                                                  upper_bound=config.obs_upper_bound, min_scale=config.min_scale)
        self.autoregressive = config.autoregressive
        self.obs_input = self.family.make_input("observation")
        n_params = self.family.n_params(0 if config.obs_mean == "identity" else obs_dim)
        if config.obs_mean not in OBS_MEANS:
            raise ValueError(f"obs_mean: expected one of {OBS_MEANS}, got {config.obs_mean!r}")
        self.obs_mean = config.obs_mean
        if self.obs_mean != "free":
            if self.family.discrete or belief.enumerable or config.autoregressive:
                raise ValueError(f"obs_mean: {self.obs_mean!r} needs a non-autoregressive continuous observation "
                                 f"model with a continuous belief, got observation={self.kind!r}, belief={belief!r}")
            if belief.state_shape != (obs_dim,):
                raise ValueError(f"obs_mean: {self.obs_mean!r} needs n_states == obs_dim, got {belief.state_shape} "
                                 f"and {obs_dim}")
        self.obs_dim = obs_dim
        self.n_params = n_params
        if self.autoregressive and not belief.enumerable:
            raise ValueError("autoregressive_obs: supported with categorical beliefs only")
        self.state_input = make_input(*belief.state_input, "state")
        h = config.hidden
        fan_in = self.state_input.width
        if self.autoregressive:
            self.action_input = make_input(n_actions, action_dim, "prev_action")
            fan_in += self.action_input.width + self.obs_input.width + 1
        self.w_state = nn.Parameter(_uniform_(torch.empty(self.state_input.width, h), fan_in))
        self.b_in = nn.Parameter(_uniform_(torch.empty(h), fan_in))
        if self.autoregressive:
            self.w_prev_obs = nn.Parameter(_uniform_(torch.empty(self.obs_input.width, h), fan_in))
            self.w_prev_action = nn.Parameter(_uniform_(torch.empty(self.action_input.width, h), fan_in))
            self.w_first = nn.Parameter(_uniform_(torch.empty(h), fan_in))
        self.hidden_layers = nn.ModuleList([nn.Linear(h, h) for _ in range(config.depth - 1)])
        self.out = nn.Linear(h, n_params)
        if self.obs_mean == "identity_residual":
            # the residual starts at zero: at initialisation κ is centred on the state
            with torch.no_grad():
                self.out.weight[:obs_dim].zero_()
                self.out.bias[:obs_dim].zero_()
        if self._has_skip:
            n_a = getattr(self.action_input, "n", 1)
            self.ar_coef = nn.Parameter(torch.ones(belief.n_states, n_a))
        if self.family.bounded:
            self.register_buffer("high", torch.tensor(float(config.obs_upper_bound)))
        else:
            self.high = None

    @property
    def _has_skip(self) -> bool:
        # continuous autoregressive families: a learned linear skip β[s, a]·o_{t-1} on the location
        return self.autoregressive and not self.family.discrete

    # ------------------------------------------------------------------------- parameters
    def _context(self, prev_observation, prev_action, is_first) -> Tensor | None:
        if not self.autoregressive:
            return None
        if prev_observation is None or prev_action is None or is_first is None:
            raise ValueError("prev_observation: an autoregressive observation model needs "
                             "prev_observation, prev_action and is_first")
        first = is_first.to(self.b_in.dtype).unsqueeze(-1)
        ctx = (self.obs_input.project(prev_observation, self.w_prev_obs)
               + self.action_input.project(prev_action, self.w_prev_action))
        return (1 - first) * ctx + first * self.w_first

    def _raw(self, state_enc: Tensor, ctx: Tensor | None) -> Tensor:
        h = state_enc + self.b_in
        if ctx is not None:
            h = h + ctx
        h = torch.relu(h)
        for layer in self.hidden_layers:
            h = torch.relu(layer(h))
        return self.out(h)

    def _skip(self, state: Tensor | None, prev_observation, prev_action, is_first) -> Tensor | None:
        """``(1 − first)·β[s, a]·o_{t-1}`` ``[..., K or 1]`` for continuous AR families."""
        if not self._has_skip:
            return None
        a = prev_action if hasattr(self.action_input, "n") else torch.zeros_like(prev_action[..., 0]).long()
        coef = self.ar_coef.T[a]  # [..., K]
        if state is not None:
            coef = coef.gather(-1, state.unsqueeze(-1)).squeeze(-1)
        first = is_first.to(coef.dtype)
        prev = prev_observation[..., 0]
        if state is None:
            first, prev = first.unsqueeze(-1), prev.unsqueeze(-1)
        return (1 - first) * coef * prev

    def distribution(self, raw: Tensor, skip: Tensor | None = None, state: Tensor | None = None):
        """The likelihood for raw parameters ``[..., n_params]`` (batch shape ``[...]``); ``state``
        ``[..., D]`` is the location's base for ``obs_mean`` ``"identity"`` / ``"identity_residual"``."""
        d = self.obs_dim
        if self.family.discrete:
            return self.family.distribution(None, raw, self.high)
        if self.obs_mean != "free" and state is None:
            raise ValueError(f"state: obs_mean={self.obs_mean!r} needs the state [..., {d}]")
        if self.obs_mean == "identity":
            return self.family.distribution(state, raw, self.high)
        loc = raw[..., :d] if self.obs_mean == "free" else state + raw[..., :d]
        if skip is not None:
            loc = loc + skip.unsqueeze(-1)
        return self.family.distribution(loc, raw[..., d:], self.high)

    @torch.no_grad()
    def init_ordinal(self, sharpness: float = 2.0) -> None:
        """Initialise a categorical κ so that latent state k (of K) emits mostly the observation
        class nearest to ``k (n_obs − 1) / (K − 1)``: states ordered like the observations.

        A structural prior for deterioration problems (bridge: condition states and inspection
        outcomes are both ordered), paired with ``matrix_init="deteriorating"``; it breaks the
        label symmetry of a random start in the direction of the true model.
        """
        k, n_obs = self.state_input.width, self.n_params
        centre = torch.arange(k, dtype=torch.float32) * (n_obs - 1) / max(k - 1, 1)
        logits = -sharpness * (torch.arange(n_obs, dtype=torch.float32) - centre.unsqueeze(-1)) ** 2
        self.set_table(torch.log_softmax(logits, -1))

    @torch.no_grad()
    def set_table(self, obs_loglik_table: Tensor, floor: float = -60.0) -> None:
        """Make a non-autoregressive categorical κ equal ``obs_loglik_table`` ``[K, n_obs]``
        (``log p(o | s)``; ``-inf`` entries become ``floor``, i.e. probability e^-60).

        The first K hidden units become the one-hot of the state, and the output layer reads the
        table off them (needs ``hidden >= K``). Used to plug in a known model.
        """
        k = self.state_input.width
        if not self.family.discrete or self.autoregressive or not self.belief.enumerable:
            raise ValueError("set_table: needs a non-autoregressive categorical κ with a categorical belief")
        if tuple(obs_loglik_table.shape) != (k, self.n_params):
            raise ValueError(f"obs_loglik_table: expected shape {(k, self.n_params)}, got {tuple(obs_loglik_table.shape)}")
        if self.config.depth != 1 or self.config.hidden < k:
            raise ValueError("set_table: needs depth 1 and hidden >= n_states")
        self.w_state.zero_()
        self.w_state[:, :k] = torch.eye(k)
        self.b_in.zero_()
        self.out.weight.zero_()
        self.out.weight[:, :k] = obs_loglik_table.clamp_min(floor).T
        self.out.bias.zero_()

    # ------------------------------------------------------------------------------ API
    def validate_observation(self, observation: Tensor, key: str = "observation") -> None:
        self.obs_input.validate(observation, key)
        self.family.validate(observation, key)

    def placeholder(self, batch_shape: tuple[int, ...], dtype: torch.dtype, device) -> Tensor:
        """A valid stand-in observation ``[*batch_shape, ...]`` for padding and missing values."""
        return self.family.placeholder(batch_shape, dtype, device)

    def enumerated_loglik(self, observation: Tensor, prev_observation: Tensor | None = None,
                          prev_action: Tensor | None = None, is_first: Tensor | None = None) -> Tensor:
        """``log p(o | s)`` for every latent state: ``[..., K]`` (categorical beliefs only)."""
        if not self.belief.enumerable:
            raise ValueError("enumerated_loglik: needs a categorical belief")
        ctx = self._context(prev_observation, prev_action, is_first)
        if ctx is None:
            # κ is a table over states: compute it once, then gather.
            raw = self._raw(self.w_state, None)  # [K, n_params]
            if self.family.discrete:
                return torch.log_softmax(raw, -1).T[observation]  # [..., K]
            return self.family.enumerated_log_prob(self.distribution(raw), observation)
        raw = self._raw(self.w_state, ctx.unsqueeze(-2))  # [..., K, n_params]
        dist = self.distribution(raw, self._skip(None, prev_observation, prev_action, is_first))
        return self.family.enumerated_log_prob(dist, observation)

    def noise_scale(self, state: Tensor) -> Tensor:
        """The std ``[..., obs_dim]`` of a Gaussian κ centred on the state (``obs_mean="identity"``)
        at states ``[..., D]``: ``o | s ~ N(s, diag(noise_scale(s)²))``."""
        if self.obs_mean != "identity" or self.family.name != "gaussian":
            raise ValueError(f"noise_scale: needs a gaussian observation model with obs_mean='identity', got "
                             f"{self.kind!r} with obs_mean={self.obs_mean!r}")
        return self.family._scale(self._raw(self.state_input.project(state, self.w_state), None))

    def state_distribution(self, state: Tensor, prev_observation: Tensor | None = None,
                           prev_action: Tensor | None = None, is_first: Tensor | None = None):
        """The likelihood ``p(· | state[, a_{t-1}, o_{t-1}, is_first])`` as a torch distribution
        (batch ``[...]``): its parameters are what ``learned_model.json`` reports per state."""
        return self._dist(state, prev_observation, prev_action, is_first)

    def loglik(self, observation: Tensor, state: Tensor, prev_observation: Tensor | None = None,
               prev_action: Tensor | None = None, is_first: Tensor | None = None) -> Tensor:
        """``log p(o | state)`` ``[...]``; ``state`` int64 ``[...]`` or float ``[..., D]``."""
        return self._dist(state, prev_observation, prev_action, is_first).log_prob(observation)

    def _dist(self, state, prev_observation, prev_action, is_first):
        state_enc = self.state_input.project(state, self.w_state)
        ctx = self._context(prev_observation, prev_action, is_first)
        return self.distribution(self._raw(state_enc, ctx), self._skip(state, prev_observation, prev_action, is_first),
                                 state if self.obs_mean != "free" else None)

    @torch.no_grad()
    def sample(self, state: Tensor, prev_observation: Tensor | None = None, prev_action: Tensor | None = None,
               is_first: Tensor | None = None, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``o ~ p_κ(· | state)``: int64 ``[...]`` or float ``[..., obs_dim]``."""
        return self.family.sample(self._dist(state, prev_observation, prev_action, is_first), generator)

    def forward(self, observation: Tensor, *extra: Tensor) -> Tensor:
        """TensorDict entry: ``(observation[, prev_observation, prev_action, is_first])`` → ``[..., K]``
        for categorical beliefs; ``(observation, state[, ...])`` → ``[...]`` for Gaussian beliefs."""
        self.validate_observation(observation)
        if self.belief.enumerable:
            return self.enumerated_loglik(observation, *extra)
        return self.loglik(observation, *extra)


class _Squeeze:
    """Adapts a univariate distribution over ``[...]`` to observations ``[..., 1]``."""

    def __init__(self, dist):
        self.dist = dist

    def log_prob(self, value: Tensor) -> Tensor:
        return self.dist.log_prob(value[..., 0])

    def sample(self, generator=None) -> Tensor:
        return self.dist.sample(generator=generator).unsqueeze(-1)


def make_observation(belief: BeliefFamily, config: ObservationConfig, *, n_observations: int | None = None,
                     obs_dim: int = 1, n_actions: int | None = None, action_dim: int | None = None,
                     observation_key="observation", prev_observation_key="prev_observation",
                     prev_action_key="prev_action", is_first_key="is_first", state_key="state",
                     out_key="obs_loglik") -> TensorDictModule:
    """Build κ as a ``TensorDictModule`` writing ``obs_loglik``.

    >>> from dbmm_rl.model.beliefs import GaussianBelief
    >>> make_observation(GaussianBelief(1), ObservationConfig("gaussian", hidden=4)).in_keys
    ['observation', 'state']
    """
    net = ObservationModel(belief, config, n_observations=n_observations, obs_dim=obs_dim,
                           n_actions=n_actions, action_dim=action_dim)
    in_keys = [observation_key]
    if not belief.enumerable:
        in_keys.append(state_key)
    if config.autoregressive:
        in_keys += [prev_observation_key, prev_action_key, is_first_key]
    return TensorDictModule(net, in_keys=in_keys, out_keys=[out_key])
