"""Belief transition T_ω(b, a) → prior belief (paper eq. t_bdmm).

Four parameterisations, all ``nn.Module`` s wrapped by :func:`make_transition` into a
``TensorDictModule`` (default keys ``(posterior_belief, action) → prior_belief``):

- ``"mlp"``: ``[features(b), a] → hidden → head``.
- ``"gated"``: the authors' gated transition: a learned gate ``g = σ(MLP_g([b, a]))`` mixes a
  linear map and an MLP of ``[b, a]``: ``(1 − g)·Linear([b, a]) + g·MLP_p([b, a])`` → head.
- ``"bayes"`` (categorical beliefs, discrete actions): a learned stochastic matrix per action,
  ``b̃ = softmax(log(b · softmax(W[a])) + r([b, a]))`` with the residual MLP ``r`` zero-initialised,
  so at initialisation T_ω is exactly a Markov-chain prediction step.
- ``"moment"`` (Gaussian beliefs, continuous actions): a learned Gaussian *state* transition
  ``s' | s, a``, pushed through the belief by moment matching (Gauss–Hermite quadrature): the
  predict step of the Gaussian assumed-density filter (:class:`MomentTransition`).

Heads: categorical beliefs get ``log_softmax`` (the networks carry log-probabilities next to the
probabilities so that KL terms and the Bayes-structured networks stay in log-space); Gaussian beliefs
get ``(loc, softplus(·) + min_scale)``.

Every network splits into a time-independent part and a per-step part so that the filter's time
loop only does what depends on the previous belief:

- ``prepare() -> tuple`` weight-only quantities (e.g. the softmax of the Bayes matrices), once per
  filter call,
- ``encode(action [B, L, ...]) -> tuple of [B, L, ·]`` (the action's first-layer contribution),
  once per sequence,
- ``step(belief [B, P], log_belief [B, K] | None, encoded (tuple of [B, ·]), const) ->
  (prior, log_prior)``,
- ``forward(belief, action) -> prior`` = ``step(belief, log(belief), encode(action), prepare())``.

Hot-loop note: weights are stored as ``[in, out]`` so that each layer is a single ``addmm``; the
per-step cost is a handful of kernels (``experiments/bench_grad_step.py`` times it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from dbmm_rl.model.beliefs import BeliefFamily, has_values

__all__ = [
    "TransitionConfig",
    "MLPTransition",
    "GatedTransition",
    "BayesTransition",
    "MomentTransition",
    "DiscreteInput",
    "ContinuousInput",
    "make_transition",
]


@dataclass
class TransitionConfig:
    """Hyper-parameters of the belief transition network.

    >>> TransitionConfig("bayes", hidden=8).matrix_init
    'sticky'
    """

    architecture: str = "gated"  # "mlp" | "gated" | "bayes" | "moment" (Gaussian beliefs)
    hidden: int = 100
    depth: int = 1
    min_scale: float = 1e-3  # Gaussian beliefs: floor of the predicted std
    #: "bayes" only: initial per-action stochastic matrix, "sticky" (0.8 on the diagonal, rest
    #: uniform), "uniform", or "deteriorating" (upper-triangular: stay 0.8, move down the chain).
    matrix_init: str = "sticky"


# ---------------------------------------------------------------------------- input encoders
def _uniform_(tensor: Tensor, fan_in: int) -> Tensor:
    bound = 1.0 / math.sqrt(max(fan_in, 1))
    with torch.no_grad():
        return tensor.uniform_(-bound, bound)


class DiscreteInput(nn.Module):
    """A discrete input (action or observation index) fed to a first layer: a row lookup.

    Projected as the row gather ``W[x]`` by ``index_select``, whose backward is one ``index_add``
    (~0.1 ms for a 50 × 100 batch on CPU, less than ``one_hot(x) @ W``'s two matmuls with an inner
    size of ``n``; advanced indexing's accumulating ``index_put`` backward would cost ~5 ms).

    >>> DiscreteInput(3, "action").project(torch.tensor([2]), torch.eye(3)).tolist()
    [[0.0, 0.0, 1.0]]
    """

    def __init__(self, n: int, key: str):
        super().__init__()
        self.n = n
        self.key = key
        self.width = n

    def validate(self, x: Tensor, key: str | None = None) -> None:
        key = key or self.key
        if not isinstance(x, Tensor) or x.dtype != torch.int64:
            raise ValueError(f"{key}: expected an int64 index tensor in [0, {self.n}), got "
                             f"{getattr(x, 'dtype', type(x))}")
        if x.numel() and has_values(x) and (x.min() < 0 or x.max() >= self.n):
            raise ValueError(f"{key}: expected indices in [0, {self.n}), got range "
                             f"[{int(x.min())}, {int(x.max())}]")

    def project(self, x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
        """``weight[x] (+ bias)``, ``x [...]`` int64, ``weight [n, H]``, ``bias [H]`` → ``[..., H]``."""
        # W[x] + b == (W + b)[x]: folding the bias into the [n, H] table saves a pass over [..., H]
        # and its gradient reduction
        table = weight if bias is None else weight + bias
        return table.index_select(0, x.reshape(-1)).reshape(*x.shape, table.shape[-1])

    def features(self, x: Tensor) -> Tensor:
        return F.one_hot(x, self.n).float()


class ContinuousInput(nn.Module):
    """A continuous input ``[..., dim]`` fed to a first layer; ``bounds = (low, high)`` (optional)
    is the closed interval every value must lie in (e.g. the env's action space).

    >>> ContinuousInput(1, "action", bounds=(0.0, 1.0)).validate(torch.tensor([[2.0]]))
    Traceback (most recent call last):
    ...
    ValueError: action: expected values in [0.0, 1.0], got range [2.0, 2.0]
    """

    def __init__(self, dim: int, key: str, bounds: tuple[float, float] | None = None):
        super().__init__()
        self.dim = dim
        self.key = key
        self.width = dim
        self.bounds = None if bounds is None else (float(bounds[0]), float(bounds[1]))

    def validate(self, x: Tensor, key: str | None = None) -> None:
        key = key or self.key
        if not isinstance(x, Tensor) or not x.is_floating_point():
            raise ValueError(f"{key}: expected a floating tensor [..., {self.dim}], got "
                             f"{getattr(x, 'dtype', type(x))}")
        if x.shape[-1:] != (self.dim,):
            raise ValueError(f"{key}: expected last dimension {self.dim}, got shape {tuple(x.shape)}")
        if not has_values(x):
            return
        if torch.isnan(x).any():
            raise ValueError(f"{key}: contains NaN")
        if torch.isinf(x).any():
            raise ValueError(f"{key}: contains inf; expected finite values")
        if self.bounds is not None and x.numel() and (x.min() < self.bounds[0] or x.max() > self.bounds[1]):
            raise ValueError(f"{key}: expected values in [{self.bounds[0]}, {self.bounds[1]}], got range "
                             f"[{float(x.min())}, {float(x.max())}]")

    def project(self, x: Tensor, weight: Tensor, bias: Tensor | None = None) -> Tensor:
        out = x @ weight
        return out if bias is None else out + bias

    def features(self, x: Tensor) -> Tensor:
        return x


def make_input(n: int | None, dim: int | None, key: str, bounds: tuple[float, float] | None = None) -> nn.Module:
    """A :class:`DiscreteInput` (``n`` categories) or a :class:`ContinuousInput` (``dim``).

    >>> make_input(None, 1, "action", bounds=(0.0, 1.0)).validate(torch.tensor([[0.5]]))
    >>> make_input(3, None, "observation").width
    3
    """
    if (n is None) == (dim is None):
        raise ValueError(f"{key}: give exactly one of a number of categories or a dimension")
    return DiscreteInput(n, key) if n is not None else ContinuousInput(dim, key, bounds)


# ----------------------------------------------------------------------------------- helpers
class _Head(nn.Module):
    """Turns raw outputs ``[..., out_dim]`` into belief parameters (and log-probabilities)."""

    def __init__(self, family: BeliefFamily, min_scale: float):
        super().__init__()
        self.family = family
        self.min_scale = min_scale
        self.out_dim = family.raw_dim

    def forward(self, raw: Tensor) -> tuple[Tensor, Tensor | None]:
        return self.family.head(raw, self.min_scale)


class _Trunk(nn.Module):
    """An MLP whose first layer is split into a belief part (per step) and a context part
    (precomputed): ``h1 = relu(b @ W_b + enc)``, ``enc = context @ W_c + bias``."""

    def __init__(self, belief_dim: int, context_dim: int, hidden: int, depth: int, out_dim: int,
                 zero_out: bool = False):
        super().__init__()
        if depth < 1:
            raise ValueError(f"depth: expected >= 1, got {depth}")
        fan_in = belief_dim + context_dim
        self.w_belief = nn.Parameter(_uniform_(torch.empty(belief_dim, hidden), fan_in))
        # context_dim = 0: the owner supplies its own first-layer context weights
        self.w_context = (nn.Parameter(_uniform_(torch.empty(context_dim, hidden), fan_in))
                          if context_dim > 0 else None)
        self.b_in = nn.Parameter(_uniform_(torch.empty(hidden), fan_in))
        self.hidden_w = nn.ParameterList(
            [nn.Parameter(_uniform_(torch.empty(hidden, hidden), hidden)) for _ in range(depth - 1)])
        self.hidden_b = nn.ParameterList(
            [nn.Parameter(_uniform_(torch.empty(hidden), hidden)) for _ in range(depth - 1)])
        self.w_out = nn.Parameter(_uniform_(torch.empty(hidden, out_dim), hidden))
        self.b_out = nn.Parameter(_uniform_(torch.empty(out_dim), hidden))
        if zero_out:
            with torch.no_grad():
                self.w_out.zero_()
                self.b_out.zero_()

    def step(self, belief_features: Tensor, encoded: Tensor) -> Tensor:
        # in-place relu_: addmm's backward does not need its output
        h = torch.addmm(encoded, belief_features, self.w_belief).relu_()
        for w, b in zip(self.hidden_w, self.hidden_b):
            h = torch.addmm(b, h, w).relu_()
        return torch.addmm(self.b_out, h, self.w_out)


def _flat(x: Tensor | None, lead: int) -> Tensor | None:
    return None if x is None else x.reshape(-1, *x.shape[lead:])


def flat_step(step, const, belief: Tensor, log_belief: Tensor | None, encoded: tuple):
    """Apply a ``[B, ·]`` step function to a belief with arbitrary leading batch dimensions.

    >>> step = lambda b, log_b, enc, const: (b * 2, None)
    >>> flat_step(step, (), torch.ones(2, 3, 4), None, ())[0].shape
    torch.Size([2, 3, 4])
    """
    lead = belief.shape[:-1]
    n = len(lead)
    out = step(_flat(belief, n), _flat(log_belief, n), tuple(_flat(e, n) for e in encoded), const)
    return tuple(None if o is None else o.reshape(*lead, *o.shape[1:]) for o in out)


class _TransitionBase(nn.Module):
    family: BeliefFamily

    def prepare(self) -> tuple:
        return ()

    def encode(self, action: Tensor) -> tuple:
        raise NotImplementedError

    def step(self, belief: Tensor, log_belief: Tensor | None, encoded: tuple, const: tuple):
        raise NotImplementedError

    def forward(self, belief: Tensor, action: Tensor) -> Tensor:
        """``belief [..., P]``, ``action [...]`` (int64) or ``[..., dim]`` → prior ``[..., P]``."""
        self.family.validate(belief, "posterior_belief")
        return self.log_forward(belief, None, action)[0]

    def log_forward(self, belief: Tensor, log_belief: Tensor | None, action: Tensor):
        """``(prior, log_prior)``; ``log_belief`` defaults to ``log(belief)`` for categorical beliefs."""
        self.action_input.validate(action)
        if log_belief is None:
            log_belief = self.family.log_params(belief)
        return flat_step(self.step, self.prepare(), belief, log_belief, self.encode(action))


class MLPTransition(_TransitionBase):
    """``T_ω(b, a) = head(MLP([features(b), a]))``.

    >>> from dbmm_rl.model.beliefs import GaussianBelief
    >>> t = make_transition(GaussianBelief(1), action_dim=1, config=TransitionConfig("mlp", hidden=4))
    >>> t.module(torch.tensor([[0.0, 1.0]]), torch.tensor([[0.5]])).shape
    torch.Size([1, 2])
    """

    def __init__(self, family: BeliefFamily, action_input: nn.Module, config: TransitionConfig):
        super().__init__()
        self.family = family
        self.action_input = action_input
        self.trunk = _Trunk(family.param_dim, action_input.width, config.hidden, config.depth, family.raw_dim)
        self.head = _Head(family, config.min_scale)

    def encode(self, action: Tensor) -> tuple:
        return (self.action_input.project(action, self.trunk.w_context, self.trunk.b_in),)

    def step(self, belief, log_belief, encoded, const):
        return self.head(self.trunk.step(belief, encoded[0]))


class GatedTransition(_TransitionBase):
    """The authors' gated transition (after the DMM's GatedTransition).

    ``x = [features(b), a]``; gate ``g = σ(W_g2 relu(W_g1 x))``; proposal ``p = W_p2 relu(W_p1 x)``;
    linear ``l = W_l x``; output ``(1 − g)·l + g·p`` → head. For Gaussian beliefs the scale is
    ``softplus(W_s relu(p_scale)) + min_scale`` as in the DMM. The three first layers share one
    fused ``[P, 2H + O]`` matrix so a step costs one matmul for all of them.

    >>> from dbmm_rl.model.beliefs import CategoricalBelief
    >>> t = make_transition(CategoricalBelief(3), n_actions=2, config=TransitionConfig("gated", hidden=4))
    >>> round(float(t.module(torch.full((1, 3), 1 / 3), torch.tensor([0])).detach().sum()), 5)
    1.0
    """

    def __init__(self, family: BeliefFamily, action_input: nn.Module, config: TransitionConfig):
        super().__init__()
        if config.depth != 1:
            raise ValueError(f"depth: the gated transition has one hidden layer per branch, got {config.depth}")
        self.family = family
        self.action_input = action_input
        p, c, h = family.param_dim, action_input.width, config.hidden
        # with a separate scale branch the gate mixes the location only
        out = family.raw_dim // 2 if family.gated_scale_branch else family.raw_dim
        self.hidden, self.out = h, out
        fan_in = p + c
        self.w_belief = nn.Parameter(_uniform_(torch.empty(p, 2 * h + out), fan_in))
        self.w_context = nn.Parameter(_uniform_(torch.empty(c, 2 * h + out), fan_in))
        self.b_in = nn.Parameter(_uniform_(torch.empty(2 * h + out), fan_in))
        self.w_gate = nn.Parameter(_uniform_(torch.empty(h, out), h))
        self.b_gate = nn.Parameter(_uniform_(torch.empty(out), h))
        self.w_prop = nn.Parameter(_uniform_(torch.empty(h, out), h))
        self.b_prop = nn.Parameter(_uniform_(torch.empty(out), h))
        if family.gated_scale_branch:
            self.w_scale = nn.Parameter(_uniform_(torch.empty(out, out), out))
            self.b_scale = nn.Parameter(_uniform_(torch.empty(out), out))
        self.min_scale = config.min_scale
        self.head = _Head(family, config.min_scale)

    def prepare(self) -> tuple:
        # The gate and proposal second layers as one block-diagonal [2H, 2·out] matmul, once per
        # sequence: one addmm and one split per step instead of two addmms on four slices (each
        # slice's backward allocates and sums a zero gradient of the full tensor).
        return (torch.block_diag(self.w_gate, self.w_prop), torch.cat([self.b_gate, self.b_prop]))

    def encode(self, action: Tensor) -> tuple:
        return (self.action_input.project(action, self.w_context, self.b_in),)

    def step(self, belief, log_belief, encoded, const):
        w2, b2 = const
        z = torch.addmm(encoded[0], belief, self.w_belief)
        pre, linear = z.split([2 * self.hidden, self.out], dim=1)
        gate_raw, proposal = torch.addmm(b2, torch.relu(pre), w2).split([self.out, self.out], dim=1)
        mixed = torch.lerp(linear, proposal, torch.sigmoid(gate_raw))
        if not self.family.gated_scale_branch:
            return self.head(mixed)
        scale = F.softplus(torch.addmm(self.b_scale, torch.relu(proposal), self.w_scale)) + self.min_scale
        return torch.cat([mixed, scale], dim=-1), None


def initial_matrix_logits(n_actions: int, n_states: int, kind: str) -> Tensor:
    """Logits ``[A, K, K]`` of the initial per-action stochastic matrices (see TransitionConfig).

    >>> torch.softmax(initial_matrix_logits(1, 2, "sticky"), -1)[0]
    tensor([[0.8000, 0.2000],
            [0.2000, 0.8000]])
    """
    k = n_states
    if kind == "uniform":
        m = torch.full((k, k), 1.0 / k)
    elif kind == "sticky":
        m = torch.full((k, k), 0.2 / max(k - 1, 1)) if k > 1 else torch.ones(1, 1)
        m.fill_diagonal_(0.8 if k > 1 else 1.0)
    elif kind == "deteriorating":
        m = torch.full((k, k), 1e-3)
        for s in range(k):
            if s == k - 1:
                m[s, s] = 1.0
            else:
                m[s, s] = 0.8
                m[s, s + 1:] = 0.2 / (k - 1 - s)
        m = m / m.sum(-1, keepdim=True)
    else:
        raise ValueError(f"matrix_init: expected 'uniform', 'sticky' or 'deteriorating', got {kind!r}")
    return torch.log(m).expand(n_actions, k, k).clone()


class BayesTransition(_TransitionBase):
    """Bayes-structured transition: ``b̃ = softmax(log(b · M[a]) + r([b, a]))``.

    ``M = softmax(W, -1)`` ``[A, K, K]`` are learned stochastic matrices (row = current state);
    the residual MLP ``r`` is zero-initialised, so at initialisation (and whenever ``r = 0``) this
    is the exact prediction step of a Markov chain. :meth:`set_matrices` plugs in known matrices.

    >>> from dbmm_rl.model.beliefs import CategoricalBelief
    >>> t = make_transition(CategoricalBelief(2), n_actions=1, config=TransitionConfig("bayes", hidden=4)).module
    >>> t.set_matrices(torch.tensor([[[0.9, 0.1], [0.0, 1.0]]]))
    >>> t(torch.tensor([[1.0, 0.0]]), torch.tensor([0])).detach()       # r = 0: one Markov-chain step
    tensor([[0.9000, 0.1000]])
    """

    def __init__(self, family: BeliefFamily, action_input: nn.Module, config: TransitionConfig):
        super().__init__()
        if not family.enumerable or not isinstance(action_input, DiscreteInput):
            raise ValueError("architecture: 'bayes' transition needs a categorical belief and discrete actions")
        self.family = family
        self.action_input = action_input
        k, a = family.n_states, action_input.n
        self.n_states, self.n_actions = k, a
        self.matrix_logits = nn.Parameter(initial_matrix_logits(a, k, config.matrix_init))
        self.residual = _Trunk(k, a, config.hidden, config.depth, k, zero_out=True)
        self.use_residual = True

    @torch.no_grad()
    def set_matrices(self, transition: Tensor, zero_residual: bool = True) -> None:
        """Set ``M = transition`` ``[A, K, K]`` (zeros become −inf logits) and optionally ``r = 0``."""
        self.matrix_logits.copy_(torch.log(transition))
        if zero_residual:
            self.residual.w_out.zero_()
            self.residual.b_out.zero_()

    def matrices(self) -> Tensor:
        """``[A, K, K]`` stochastic matrices."""
        return torch.softmax(self.matrix_logits, dim=-1)

    def prepare(self) -> tuple:
        # All A matrices side by side, [K, A·K]: a step multiplies the belief by all of them in
        # one matmul and gathers the action's block (cheaper than a per-sample bmm).
        k = self.n_states
        return (self.matrices().transpose(0, 1).reshape(k, self.n_actions * k),)

    def encode(self, action: Tensor) -> tuple:
        k = self.n_states
        index = action.unsqueeze(-1) * k + torch.arange(k, device=action.device)
        enc = self.action_input.project(action, self.residual.w_context, self.residual.b_in)
        return index, enc

    def step(self, belief, log_belief, encoded, const):
        index, enc = encoded
        predicted = torch.gather(belief @ const[0], 1, index)
        logits = torch.log(predicted)
        if self.use_residual:
            logits = logits + self.residual.step(belief, enc)
        log_p = torch.log_softmax(logits, dim=-1)
        return log_p.exp(), log_p


class MomentTransition(_TransitionBase):
    """Gaussian beliefs: a learned Gaussian state transition, propagated by moment matching.

    An MLP of the *state* and the action gives the state transition
    ``s' | s, a ~ N(s + μ_ω(s, a), diag(σ_ω(s, a)²))`` (``σ_ω = softplus(·) + min_scale``); the
    prior is the Gaussian with that law's mean and variance under the belief ``b = N(m, S)``:

        m̃ = E_b[s + μ_ω(s, a)],   S̃ = E_b[σ_ω²] + Var_b[s + μ_ω(s, a)],

    with the expectations over b by the Gauss–Hermite rule (:meth:`GaussianBelief.quadrature`,
    :attr:`n_nodes` per dimension). It is the exact predict step of the Gaussian assumed-density
    filter for a model whose transition is Gaussian given (s, a) — as the continuous benchmark's
    is —, so T_ω only has to learn the state transition, not how beliefs move. A point-mass
    belief (scale 0) gives the transition law of its state.

    >>> from dbmm_rl.model.beliefs import GaussianBelief
    >>> t = make_transition(GaussianBelief(1), action_dim=1, config=TransitionConfig("moment", hidden=4))
    >>> t.module(torch.tensor([[0.0, 1.0]]), torch.tensor([[0.5]])).shape
    torch.Size([1, 2])
    """

    #: Gauss–Hermite nodes per state dimension
    n_nodes = 8

    def __init__(self, family: BeliefFamily, action_input: nn.Module, config: TransitionConfig):
        from dbmm_rl.model.beliefs import GaussianBelief

        super().__init__()
        if not isinstance(family, GaussianBelief):
            raise ValueError("architecture: 'moment' transition needs a gaussian belief")
        if not isinstance(action_input, ContinuousInput):
            raise ValueError("architecture: 'moment' transition needs continuous actions")
        self.family = family
        self.action_input = action_input
        self.min_scale = config.min_scale
        d = family.dim
        self.trunk = _Trunk(d, action_input.width, config.hidden, config.depth, 2 * d)
        family.quadrature(self.n_nodes)  # refuses a dimension the product rule cannot handle

    def prepare(self) -> tuple:
        return self.family.quadrature(self.n_nodes, self.trunk.b_in.dtype, self.trunk.b_in.device)

    def encode(self, action: Tensor) -> tuple:
        return (self.action_input.project(action, self.trunk.w_context, self.trunk.b_in),)

    def state_transition(self, state: Tensor, encoded: Tensor) -> tuple[Tensor, Tensor]:
        """``(mean, std)`` ``[N, D]`` of ``s' | s`` for states ``[N, D]`` and encoded actions ``[N, H]``."""
        d = self.family.dim
        out = self.trunk.step(state, encoded)
        return state + out[:, :d], F.softplus(out[:, d:]) + self.min_scale

    def step(self, belief, log_belief, encoded, const):
        nodes, weights = const
        loc, scale = self.family.split(belief)
        n, g, d = loc.shape[0], nodes.shape[0], self.family.dim
        states = (loc.unsqueeze(1) + scale.unsqueeze(1) * nodes).reshape(n * g, d)
        mean, std = self.state_transition(states, encoded[0].repeat_interleave(g, 0))
        mean, std = mean.reshape(n, g, d), std.reshape(n, g, d)
        w = weights.unsqueeze(-1)
        prior_loc = (w * mean).sum(1)
        prior_var = (w * (std**2 + (mean - prior_loc.unsqueeze(1)) ** 2)).sum(1)
        return self.family.join(prior_loc, prior_var.sqrt()), None


_ARCHITECTURES = {"mlp": MLPTransition, "gated": GatedTransition, "bayes": BayesTransition,
                  "moment": MomentTransition}


def make_transition(family: BeliefFamily, *, n_actions: int | None = None, action_dim: int | None = None,
                    config: TransitionConfig | None = None, belief_key="posterior_belief",
                    action_key="action", out_key="prior_belief",
                    action_bounds: tuple[float, float] | None = None) -> TensorDictModule:
    """Build the belief transition as a ``TensorDictModule`` ``(belief_key, action_key) → out_key``.

    >>> from dbmm_rl.model.beliefs import CategoricalBelief
    >>> t = make_transition(CategoricalBelief(3), n_actions=2, config=TransitionConfig("bayes", hidden=4))
    >>> t.module(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([1])).shape
    torch.Size([1, 3])
    """
    config = config or TransitionConfig()
    if config.architecture not in _ARCHITECTURES:
        raise ValueError(f"architecture: expected one of {sorted(_ARCHITECTURES)}, got {config.architecture!r}")
    action_input = make_input(n_actions, action_dim, str(action_key), action_bounds)
    net = _ARCHITECTURES[config.architecture](family, action_input, config)
    return TensorDictModule(net, in_keys=[belief_key, action_key], out_keys=[out_key])
