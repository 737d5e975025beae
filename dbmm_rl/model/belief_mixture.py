"""A mixture of diagonal Gaussians as a belief family (``build_dbmm(belief="mixture")``).

A belief over ``R^D`` with ``C`` components is the parameter vector
``cat(weights [C], loc [C·D], scale [C·D])`` (component-major), i.e. ``param_dim = C (1 + 2D)``:

    b(s) = Σ_c w_c N(s; loc_c, diag(scale_c²))

It can represent the skewed or two-humped posteriors a single Gaussian cannot (e.g. near a
reset, or an observation that fits two regimes). The networks' head maps raw outputs to
``(softmax(·), ·, softplus(·) + min_scale)``.

ELBO: the expectations are taken component by component. :meth:`MixtureGaussianBelief.mc_states`
draws reparameterised samples inside every component and returns the weights, so
``E_b[f(s)] = Σ_c w_c E_{N_c}[f(s)]`` has pathwise gradients for the locations and scales and
exact gradients for the weights (no score function). The KL of two mixtures has no closed form:
the loss estimates it by Monte Carlo with the same draws, ``Σ_c w_c mean_n [log q(s_nc) −
log p(s_nc)]`` (unbiased). :meth:`~MixtureGaussianBelief.kl` is the matched-component upper
bound ``KL(w_q ‖ w_p) + Σ_c w_q,c KL(q_c ‖ p_c)`` (the chain rule of KL for the joint over
component and state), available when a deterministic bound is preferred.

Evaluation code that reads ``(loc, scale)`` through :meth:`~MixtureGaussianBelief.split` gets
the mixture's mean and standard deviation (moment matching).

>>> import torch
>>> fam = MixtureGaussianBelief(1, n_components=2)
>>> b = fam.from_raw(fam.initial_raw())[0]
>>> b.shape, fam.mean(b)
(torch.Size([6]), tensor([0.]))
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from dbmm_rl.model.beliefs import _RAW_UNIT_SCALE, BeliefFamily

__all__ = ["MixtureGaussianBelief"]


class MixtureGaussianBelief(BeliefFamily):
    """Mixture of ``n_components`` diagonal Gaussians over ``R^dim``.

    >>> fam = MixtureGaussianBelief(1, n_components=2)
    >>> b = torch.tensor([0.25, 0.75, -1.0, 1.0, 0.5, 0.5])   # weights, locs, scales
    >>> round(float(fam.mean(b)), 3), round(float(fam.log_prob(b, torch.tensor([1.0]))), 4)
    (0.5, -0.5134)
    """

    has_rsample = False  # the component draw is discrete; see mc_states
    has_analytic_kl = False

    def __init__(self, dim: int, n_components: int = 2):
        if dim < 1:
            raise ValueError(f"dim: expected >= 1, got {dim}")
        if n_components < 1:
            raise ValueError(f"n_components: expected >= 1, got {n_components}")
        self.dim = dim
        self.n_states = dim
        self.n_components = n_components
        self.param_dim = n_components * (1 + 2 * dim)
        self.state_shape = (dim,)

    def __repr__(self) -> str:
        return f"MixtureGaussianBelief(dim={self.dim}, n_components={self.n_components})"

    # ------------------------------------------------------------------ layout
    def components(self, params: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(weights [..., C], loc [..., C, D], scale [..., C, D])``."""
        c, d = self.n_components, self.dim
        lead = params.shape[:-1]
        return (params[..., :c], params[..., c:c + c * d].reshape(*lead, c, d),
                params[..., c + c * d:].reshape(*lead, c, d))

    def join(self, weights: Tensor, loc: Tensor, scale: Tensor) -> Tensor:
        return torch.cat([weights, loc.flatten(-2), scale.flatten(-2)], dim=-1)

    # ---------------------------------------------------------- network head
    def head(self, raw: Tensor, min_scale: float) -> tuple[Tensor, None]:
        w, loc, s = self.components(raw)
        return self.join(torch.softmax(w, -1), loc, F.softplus(s) + min_scale), None

    def initial_raw(self) -> Tensor:
        # components spread over [-1, 1] so that they are not interchangeable from the start
        c, d = self.n_components, self.dim
        locs = torch.linspace(-1.0, 1.0, c) if c > 1 else torch.zeros(1)
        return torch.cat([torch.zeros(c), locs.repeat_interleave(d), torch.full((c * d,), _RAW_UNIT_SCALE)])

    def from_raw(self, raw: Tensor) -> tuple[Tensor, None]:
        w, loc, s = self.components(raw)
        return self.join(torch.softmax(w, -1), loc, F.softplus(s)), None

    def to_raw(self, params: Tensor) -> Tensor:
        w, loc, s = self.components(params)
        return self.join(torch.log(w), loc, torch.log(torch.expm1(s)))

    # ---------------------------------------------------------- probability
    def log_prob(self, params: Tensor, state: Tensor) -> Tensor:
        """``log b(state)`` ``[...]``: ``logsumexp_c(log w_c + log N_c(state))`` for ``state [..., D]``."""
        w, loc, scale = self.components(params)
        z = (state.unsqueeze(-2) - loc) / scale
        comp = (-0.5 * z**2 - torch.log(scale) - 0.5 * math.log(2 * math.pi)).sum(-1)
        return torch.logsumexp(torch.log(w) + comp, -1)

    def kl(self, q: Tensor, p: Tensor) -> Tensor:
        """Matched-component upper bound on ``KL(q ‖ p)`` ``[...]`` (see the module docstring)."""
        wq, mq, sq = self.components(q)
        wp, mp, sp = self.components(p)
        ratio = (sq / sp) ** 2
        comp = 0.5 * (ratio + ((mq - mp) / sp) ** 2 - 1.0 - torch.log(ratio)).sum(-1)
        weights = torch.where(wq > 0, wq * (torch.log(wq) - torch.log(wp)), torch.zeros_like(wq))
        return (weights + wq * comp).sum(-1)

    def mc_states(self, params: Tensor, n: int, generator: torch.Generator | None = None
                  ) -> tuple[Tensor, Tensor]:
        w, loc, scale = self.components(params)
        noise = torch.randn((n, *loc.shape), generator=generator, dtype=loc.dtype, device=loc.device)
        return loc + scale * noise, w

    def sample(self, params: Tensor, generator: torch.Generator | None = None) -> Tensor:
        w, loc, scale = self.components(params.detach())
        flat_w = w.reshape(-1, self.n_components)
        comp = torch.multinomial(flat_w, 1, generator=generator).reshape(w.shape[:-1])
        index = comp[..., None, None].expand(*comp.shape, 1, self.dim)
        mu, sd = loc.gather(-2, index).squeeze(-2), scale.gather(-2, index).squeeze(-2)
        return mu + sd * torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)

    # ---------------------------------------------------------------- moments
    def mean(self, params: Tensor) -> Tensor:
        w, loc, _ = self.components(params)
        return (w.unsqueeze(-1) * loc).sum(-2)

    def split(self, params: Tensor) -> tuple[Tensor, Tensor]:
        """``(mean, std)`` ``[..., D]`` of the mixture (moment matching)."""
        w, loc, scale = self.components(params)
        mean = (w.unsqueeze(-1) * loc).sum(-2)
        second = (w.unsqueeze(-1) * (scale**2 + loc**2)).sum(-2)
        return mean, (second - mean**2).clamp_min(0).sqrt()

    def uniform(self, batch_shape, dtype=torch.float32, device=None) -> Tensor:
        c, d = self.n_components, self.dim
        w = torch.full((*batch_shape, c), 1.0 / c, dtype=dtype, device=device)
        loc = torch.zeros((*batch_shape, c, d), dtype=dtype, device=device)
        return self.join(w, loc, torch.ones_like(loc))

    def point_mass(self, state: Tensor, dtype: torch.dtype | None = None) -> Tensor:
        state = state if dtype is None else state.to(dtype)
        c = self.n_components
        w = torch.zeros((*state.shape[:-1], c), dtype=state.dtype, device=state.device)
        w[..., 0] = 1.0
        loc = state.unsqueeze(-2).expand(*state.shape[:-1], c, self.dim)
        return self.join(w, loc, torch.zeros_like(loc))

    def validate(self, params: Tensor, key: str = "belief") -> None:
        super().validate(params, key)
        if params.device.type == "meta":
            return
        w, _, scale = self.components(params)
        if (w < 0).any() or not torch.allclose(w.sum(-1), torch.ones((), dtype=w.dtype, device=w.device), atol=1e-4):
            raise ValueError(f"{key}: expected mixture weights (the first {self.n_components} entries) summing to 1")
        if (scale < 0).any():
            raise ValueError(f"{key}: expected non-negative component scales")
