"""Belief families: how a belief over the latent state is parameterised.

A belief is a tensor of parameters ``[..., param_dim]``; the family knows how to turn it into
network features, compare two beliefs (KL), sample latent states from it and score them.

- :class:`CategoricalBelief` ``(n_states=K)``: parameters are the probabilities ``[..., K]``.
  Latent states are int64 indices ``[...]``.
- :class:`GaussianBelief` ``(dim=D)``: diagonal Gaussian, parameters ``cat(loc, scale)``
  ``[..., 2D]``. Latent states are float ``[..., D]``.

A family owns everything that depends on the parameterisation: the networks' output head
(:meth:`BeliefFamily.head`), the initial prior's raw parameter (:meth:`~BeliefFamily.initial_raw`,
:meth:`~BeliefFamily.from_raw`, :meth:`~BeliefFamily.to_raw`), KL, sampling (and the
Monte-Carlo draws of the ELBO, :meth:`~BeliefFamily.mc_states`), and whether the belief can be
enumerated (``enumerable``: the ELBO and κ's likelihood are then computed for every state).
A new family is one subclass plus one entry in :data:`BELIEF_FAMILIES`
(e.g. :class:`~dbmm_rl.model.belief_mixture.MixtureGaussianBelief`).

>>> fam = GaussianBelief(1)
>>> params, _ = fam.head(torch.zeros(2, fam.raw_dim), min_scale=1e-3)
>>> params.shape, fam.kl(params, params)
(torch.Size([2, 2]), tensor([0., 0.]))
"""
from __future__ import annotations

import abc
import importlib
import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["BELIEF_FAMILIES", "belief_family", "BeliefFamily", "CategoricalBelief", "GaussianBelief", "has_values"]

#: softplus⁻¹(1): the raw scale of a unit standard deviation
_RAW_UNIT_SCALE = 0.5413


def has_values(x: Tensor) -> bool:
    """Whether ``x`` holds data that checks can read (not a ``meta`` tensor, which has only a shape).

    >>> has_values(torch.zeros(2)), has_values(torch.zeros(2, device="meta"))
    (True, False)
    """
    return x.device.type != "meta"


class BeliefFamily(abc.ABC):
    """The parameterisation of a belief distribution over the latent state.

    >>> issubclass(CategoricalBelief, BeliefFamily), CategoricalBelief.enumerable
    (True, True)
    """

    #: size of the last dimension of a belief tensor
    param_dim: int
    #: whether :meth:`rsample` is reparameterised (pathwise gradients)
    has_rsample: bool
    #: shape of one latent state (``()`` for an index, ``(D,)`` for a vector)
    state_shape: tuple[int, ...]
    #: whether the belief is over finitely many states that the ELBO can enumerate
    enumerable: bool = False
    #: whether :meth:`kl` is exact (False: a bound; the loss then estimates KL by Monte Carlo)
    has_analytic_kl: bool = True
    #: the gated transition's Gaussian branch: a separate scale from the proposal (the DMM's)
    gated_scale_branch: bool = False

    @property
    def raw_dim(self) -> int:
        """Width of the unconstrained network output that :meth:`head` maps to a belief."""
        return self.param_dim

    @property
    def state_input(self) -> tuple[int | None, int | None]:
        """``(n_states, None)`` for index states, ``(None, dim)`` for vector states (κ's input)."""
        return (None, self.state_shape[0])

    @abc.abstractmethod
    def head(self, raw: Tensor, min_scale: float) -> tuple[Tensor, Tensor | None]:
        """Network output ``[..., raw_dim]`` → ``(belief [..., param_dim], log-probabilities or None)``."""

    def log_params(self, params: Tensor) -> Tensor | None:
        """The log-probabilities the networks carry next to an enumerable belief (else None)."""
        return None

    @abc.abstractmethod
    def initial_raw(self) -> Tensor:
        """The raw parameter ``[raw_dim]`` of the default initial prior b̃_0."""

    @abc.abstractmethod
    def from_raw(self, raw: Tensor) -> tuple[Tensor, Tensor | None]:
        """Raw initial-prior parameter → ``(belief, log-probabilities or None)``."""

    @abc.abstractmethod
    def to_raw(self, params: Tensor) -> Tensor:
        """Inverse of :meth:`from_raw` (for setting b̃_0 to a given belief)."""

    def mc_states(self, params: Tensor, n: int, generator: torch.Generator | None = None
                  ) -> tuple[Tensor, Tensor]:
        """Draws for the Monte-Carlo ELBO: ``(states [n, ..., C, *state_shape], weights [..., C])``.

        ``E_b[f(s)] ≈ Σ_c weights_c · mean_n f(states[n, ..., c])``. A single reparameterised
        family has C = 1 and weight 1; a mixture enumerates its components (C of them) and
        reparameterises within each, so no score-function gradient is needed.
        """
        expanded = params.unsqueeze(0).expand(n, *params.shape)
        states = self.rsample(expanded, generator).unsqueeze(-1 - len(self.state_shape))
        return states, torch.ones_like(params[..., :1])

    def features(self, params: Tensor) -> Tensor:
        """Network input for a belief ``[..., param_dim]`` (probabilities or ``(loc, scale)``)."""
        return params

    @abc.abstractmethod
    def kl(self, q: Tensor, p: Tensor) -> Tensor:
        """``KL(q ‖ p)`` ``[...]`` for two beliefs ``[..., param_dim]``."""

    @abc.abstractmethod
    def sample(self, params: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draw one latent state per belief (no gradient)."""

    def rsample(self, params: Tensor, generator: torch.Generator | None = None) -> Tensor:
        raise NotImplementedError(f"{type(self).__name__} has no reparameterised sampler")

    @abc.abstractmethod
    def log_prob(self, params: Tensor, state: Tensor) -> Tensor:
        """``log b(state)`` ``[...]``."""

    @abc.abstractmethod
    def mean(self, params: Tensor) -> Tensor:
        """Mean of the latent state (for a categorical belief: the probabilities themselves)."""

    @abc.abstractmethod
    def uniform(self, batch_shape: tuple[int, ...], dtype=torch.float32, device=None) -> Tensor:
        """An uninformative belief ``[*batch_shape, param_dim]``."""

    @abc.abstractmethod
    def point_mass(self, state: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        """The belief that puts all its mass on ``state``."""

    def validate(self, params: Tensor, key: str = "belief") -> None:
        """Raise ``ValueError`` naming ``key`` if ``params`` is not a belief of this family."""
        if not isinstance(params, Tensor) or not params.is_floating_point():
            raise ValueError(f"{key}: expected a floating tensor [..., {self.param_dim}], got "
                             f"{getattr(params, 'dtype', type(params))}")
        if params.shape[-1:] != (self.param_dim,):
            raise ValueError(f"{key}: expected last dimension {self.param_dim}, got shape "
                             f"{tuple(params.shape)}")
        if has_values(params) and torch.isnan(params).any():
            raise ValueError(f"{key}: contains NaN")


class CategoricalBelief(BeliefFamily):
    """Belief over ``n_states`` discrete states, parameterised by its probabilities ``[..., K]``.

    >>> fam = CategoricalBelief(3)
    >>> b = torch.tensor([0.2, 0.3, 0.5])
    >>> round(float(fam.kl(b, fam.uniform(()))), 4), fam.point_mass(torch.tensor(2)).tolist()
    (0.069, [0.0, 0.0, 1.0])
    """

    has_rsample = False
    state_shape = ()
    enumerable = True

    def __init__(self, n_states: int):
        if n_states < 1:
            raise ValueError(f"n_states: expected >= 1, got {n_states}")
        self.n_states = n_states
        self.param_dim = n_states

    def __repr__(self) -> str:
        return f"CategoricalBelief(n_states={self.n_states})"

    @property
    def state_input(self) -> tuple[int | None, int | None]:
        return (self.n_states, None)

    def head(self, raw: Tensor, min_scale: float) -> tuple[Tensor, Tensor]:
        log_p = torch.log_softmax(raw, dim=-1)
        return log_p.exp(), log_p

    def log_params(self, params: Tensor) -> Tensor:
        return torch.log(params)

    def initial_raw(self) -> Tensor:
        return torch.zeros(self.n_states)  # logits: uniform b̃_0

    def from_raw(self, raw: Tensor) -> tuple[Tensor, Tensor]:
        log_p = torch.log_softmax(raw, -1)
        return log_p.exp(), log_p

    def to_raw(self, params: Tensor) -> Tensor:
        return torch.log(params)

    @staticmethod
    def kl_log(log_q: Tensor, log_p: Tensor) -> Tensor:
        """``KL(q ‖ p)`` from log-probabilities; states with ``q = 0`` contribute 0."""
        q = log_q.exp()
        # where() keeps 0·(−inf − ·) = 0 for impossible states; the finite stand-in keeps the
        # backward pass NaN-free there.
        diff = torch.where(q > 0, log_q - log_p, torch.zeros_like(log_q))
        return (q * diff).sum(-1)

    def kl(self, q: Tensor, p: Tensor) -> Tensor:
        return self.kl_log(torch.log(q), torch.log(p))

    def sample(self, params: Tensor, generator: torch.Generator | None = None) -> Tensor:
        flat = params.detach().reshape(-1, self.n_states)
        return torch.multinomial(flat, 1, generator=generator).reshape(params.shape[:-1])

    def log_prob(self, params: Tensor, state: Tensor) -> Tensor:
        return torch.log(params).gather(-1, state.unsqueeze(-1)).squeeze(-1)

    def mean(self, params: Tensor) -> Tensor:
        return params

    def uniform(self, batch_shape, dtype=torch.float32, device=None) -> Tensor:
        return torch.full((*batch_shape, self.n_states), 1.0 / self.n_states, dtype=dtype, device=device)

    def point_mass(self, state: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        return torch.nn.functional.one_hot(state, self.n_states).to(dtype or torch.get_default_dtype())

    def validate(self, params: Tensor, key: str = "belief") -> None:
        super().validate(params, key)
        if not has_values(params):
            return
        if (params < 0).any() or not torch.allclose(params.sum(-1), torch.ones((), dtype=params.dtype, device=params.device), atol=1e-4):
            raise ValueError(f"{key}: expected probabilities summing to 1 over the last dimension")


class GaussianBelief(BeliefFamily):
    """Diagonal Gaussian belief over ``R^dim``; parameters ``cat(loc, scale)`` ``[..., 2·dim]``.

    >>> fam = GaussianBelief(1)
    >>> b = torch.tensor([0.5, 2.0])                 # loc, scale
    >>> fam.split(b), round(float(fam.log_prob(b, torch.tensor([0.5]))), 4)
    ((tensor([0.5000]), tensor([2.])), -1.6121)
    """

    has_rsample = True
    gated_scale_branch = True

    def __init__(self, dim: int):
        if dim < 1:
            raise ValueError(f"dim: expected >= 1, got {dim}")
        self.dim = dim
        self.param_dim = 2 * dim
        self.state_shape = (dim,)

    def __repr__(self) -> str:
        return f"GaussianBelief(dim={self.dim})"

    @property
    def n_states(self) -> int:
        return self.dim

    def head(self, raw: Tensor, min_scale: float) -> tuple[Tensor, None]:
        d = self.dim
        loc, raw_scale = raw[..., :d], raw[..., d:]
        return torch.cat([loc, F.softplus(raw_scale) + min_scale], dim=-1), None

    def initial_raw(self) -> Tensor:
        return torch.cat([torch.zeros(self.dim), torch.full((self.dim,), _RAW_UNIT_SCALE)])  # N(0, 1)

    def from_raw(self, raw: Tensor) -> tuple[Tensor, None]:
        d = self.dim
        return torch.cat([raw[:d], F.softplus(raw[d:])]), None

    def to_raw(self, params: Tensor) -> Tensor:
        d = self.dim
        return torch.cat([params[:d], torch.log(torch.expm1(params[d:]))])

    def split(self, params: Tensor) -> tuple[Tensor, Tensor]:
        """``(loc, scale)``, each ``[..., D]``."""
        return params[..., : self.dim], params[..., self.dim:]

    def join(self, loc: Tensor, scale: Tensor) -> Tensor:
        return torch.cat([loc, scale], dim=-1)

    def kl(self, q: Tensor, p: Tensor) -> Tensor:
        mq, sq = self.split(q)
        mp, sp = self.split(p)
        ratio = (sq / sp) ** 2
        return 0.5 * (ratio + ((mq - mp) / sp) ** 2 - 1.0 - torch.log(ratio)).sum(-1)

    def rsample(self, params: Tensor, generator: torch.Generator | None = None) -> Tensor:
        loc, scale = self.split(params)
        noise = torch.randn(loc.shape, generator=generator, dtype=loc.dtype, device=loc.device)
        return loc + scale * noise

    def sample(self, params: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return self.rsample(params.detach(), generator)

    def log_prob(self, params: Tensor, state: Tensor) -> Tensor:
        loc, scale = self.split(params)
        z = (state - loc) / scale
        return (-0.5 * z**2 - torch.log(scale) - 0.5 * math.log(2 * math.pi)).sum(-1)

    def mean(self, params: Tensor) -> Tensor:
        return self.split(params)[0]

    def uniform(self, batch_shape, dtype=torch.float32, device=None) -> Tensor:
        loc = torch.zeros((*batch_shape, self.dim), dtype=dtype, device=device)
        return self.join(loc, torch.ones_like(loc))

    def point_mass(self, state: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        state = state if dtype is None else state.to(dtype)
        return self.join(state, torch.zeros_like(state))

    def quadrature(self, n_nodes: int, dtype=torch.float32, device=None) -> tuple[Tensor, Tensor]:
        """Gauss–Hermite rule for expectations under ``N(0, I_D)``: ``(nodes [G, D], weights [G])``.

        ``E[f(z)] ≈ Σ_g weights_g f(nodes_g)``, exact for polynomials of degree < 2·``n_nodes`` in
        each coordinate; the product rule has ``G = n_nodes^D`` nodes. A belief ``(loc, scale)``
        maps them to states ``loc + scale · nodes``.

        >>> nodes, weights = GaussianBelief(1).quadrature(5)
        >>> round(float((weights * nodes[:, 0] ** 4).sum()), 5)    # E[z^4] = 3
        3.0
        """
        if n_nodes < 1 or n_nodes ** self.dim > 4096:
            raise ValueError(f"n_nodes: expected >= 1 with n_nodes^dim <= 4096 (the product rule), got "
                             f"{n_nodes} for dim {self.dim}")
        from numpy.polynomial.hermite_e import hermegauss

        z, w = hermegauss(n_nodes)
        z1 = torch.as_tensor(z, dtype=torch.float64)
        w1 = torch.as_tensor(w / w.sum(), dtype=torch.float64)
        grids = torch.meshgrid(*([torch.arange(n_nodes)] * self.dim), indexing="ij")
        index = torch.stack([g.reshape(-1) for g in grids], -1)  # [G, D]
        return (z1[index].to(dtype=dtype, device=device),
                w1[index].prod(-1).to(dtype=dtype, device=device))

    def validate(self, params: Tensor, key: str = "belief") -> None:
        super().validate(params, key)
        if has_values(params) and (self.split(params)[1] < 0).any():
            raise ValueError(f"{key}: expected a non-negative scale in the second half of the last dimension")


#: belief families by name (``build_dbmm(belief=...)``): ``"module:Class"``, imported on first use
#: so that a family's module may import this one; constructor ``(n_states, **options)``
BELIEF_FAMILIES: dict[str, str] = {
    "categorical": "dbmm_rl.model.beliefs:CategoricalBelief",
    "gaussian": "dbmm_rl.model.beliefs:GaussianBelief",
    "mixture": "dbmm_rl.model.belief_mixture:MixtureGaussianBelief",
}


def belief_family(name: str) -> type[BeliefFamily]:
    """The class registered under ``name`` in :data:`BELIEF_FAMILIES`.

    >>> belief_family("gaussian")(2)
    GaussianBelief(dim=2)
    """
    if name not in BELIEF_FAMILIES:
        raise ValueError(f"belief: expected one of {sorted(BELIEF_FAMILIES)}, got {name!r}")
    module, cls = BELIEF_FAMILIES[name].split(":")
    return getattr(importlib.import_module(module), cls)
