"""Belief families: how a belief over the latent state is parameterised.

A belief is a tensor of parameters ``[..., param_dim]``; the family knows how to turn it into
network features, compare two beliefs (KL), sample latent states from it and score them.

- :class:`CategoricalBelief` ``(n_states=K)``: parameters are the probabilities ``[..., K]``.
  Latent states are int64 indices ``[...]``.
- :class:`GaussianBelief` ``(dim=D)``: diagonal Gaussian, parameters ``cat(loc, scale)``
  ``[..., 2D]``. Latent states are float ``[..., D]``.

A mixture or a flow can be added by subclassing :class:`BeliefFamily`.
"""
from __future__ import annotations

import abc
import math

import torch
from torch import Tensor

__all__ = ["BeliefFamily", "CategoricalBelief", "GaussianBelief"]


class BeliefFamily(abc.ABC):
    """The parameterisation of a belief distribution over the latent state."""

    #: size of the last dimension of a belief tensor
    param_dim: int
    #: whether :meth:`rsample` is reparameterised (pathwise gradients)
    has_rsample: bool
    #: shape of one latent state (``()`` for an index, ``(D,)`` for a vector)
    state_shape: tuple[int, ...]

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
    def point_mass(self, state: Tensor) -> Tensor:
        """The belief that puts all its mass on ``state``."""

    def validate(self, params: Tensor, key: str = "belief") -> None:
        """Raise ``ValueError`` naming ``key`` if ``params`` is not a belief of this family."""
        if not isinstance(params, Tensor) or not params.is_floating_point():
            raise ValueError(f"{key}: expected a floating tensor [..., {self.param_dim}], got "
                             f"{getattr(params, 'dtype', type(params))}")
        if params.shape[-1:] != (self.param_dim,):
            raise ValueError(f"{key}: expected last dimension {self.param_dim}, got shape "
                             f"{tuple(params.shape)}")
        if torch.isnan(params).any():
            raise ValueError(f"{key}: contains NaN")


class CategoricalBelief(BeliefFamily):
    """Belief over ``n_states`` discrete states, parameterised by its probabilities ``[..., K]``."""

    has_rsample = False
    state_shape = ()

    def __init__(self, n_states: int):
        if n_states < 1:
            raise ValueError(f"n_states: expected >= 1, got {n_states}")
        self.n_states = n_states
        self.param_dim = n_states

    def __repr__(self) -> str:
        return f"CategoricalBelief(n_states={self.n_states})"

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

    def point_mass(self, state: Tensor) -> Tensor:
        return torch.nn.functional.one_hot(state, self.n_states).float()

    def validate(self, params: Tensor, key: str = "belief") -> None:
        super().validate(params, key)
        if (params < 0).any() or not torch.allclose(params.sum(-1), torch.ones((), dtype=params.dtype), atol=1e-4):
            raise ValueError(f"{key}: expected probabilities summing to 1 over the last dimension")


class GaussianBelief(BeliefFamily):
    """Diagonal Gaussian belief over ``R^dim``; parameters ``cat(loc, scale)`` ``[..., 2·dim]``."""

    has_rsample = True

    def __init__(self, dim: int):
        if dim < 1:
            raise ValueError(f"dim: expected >= 1, got {dim}")
        self.dim = dim
        self.param_dim = 2 * dim
        self.state_shape = (dim,)

    def __repr__(self) -> str:
        return f"GaussianBelief(dim={self.dim})"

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

    def point_mass(self, state: Tensor) -> Tensor:
        return self.join(state, torch.zeros_like(state))

    def validate(self, params: Tensor, key: str = "belief") -> None:
        super().validate(params, key)
        if (self.split(params)[1] < 0).any():
            raise ValueError(f"{key}: expected a non-negative scale in the second half of the last dimension")
