"""Benchmark 1: bridge maintenance, |S| = 5, |A| = 4, |O| = 3 (paper appendix A.1).

States 0..4 go from intact to failed (4, absorbing except under action 3). Actions: 0 do
nothing, 1 minor repair, 2 major repair, 3 replacement. Observations: the visual-inspection
outcome 0..2, made every step. Reset: state 0 with certainty, belief [1, 0, 0, 0, 0], and an
observation o_0 ~ O[s_0] emitted at reset. Step: reward of (a, s), s' ~ P[a][s],
o' ~ O[s'], exact Bayes update b'(s') ∝ O[s', o'] Σ_s P[a][s, s'] b(s).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor
from torchrl.data import Categorical, TensorSpec

from envs._base import BatchedPOMDPEnv
from envs.models import DiscretePOMDP

__all__ = ["BridgeParams", "BridgeNoisyParams", "BridgeModel", "BridgeMaintenanceEnv", "BridgeNoisyMaintenanceEnv",
           "mix_toward_uniform", "add_action_cost"]

Matrix = tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class BridgeParams:
    """Parameters of the bridge benchmark (paper appendix A.1; docs/benchmarks.md).

    Attributes:
        transition: ``[A][S][S']``, ``transition[a][s][s'] = p(s' | s, a)`` (paper's P_{a+1}).
        observation: ``[S][O]``, ``observation[s][o] = p(o | s)`` (visual inspection).
        initial_belief: ``[S]`` distribution of s_0.
        action_state_reward: ``[A][S]`` reward (= −cost) of taking a in s.
        inspection_reward: reward (= −cost) of the inspection made every step.
        horizon: steps per trial.

    >>> BridgeParams().horizon, BridgeParams(horizon=10).observation[4]
    (100, (0.0, 0.0, 1.0))
    """

    transition: tuple[Matrix, ...] = (
        ((0.80, 0.13, 0.02, 0.00, 0.05),
         (0.00, 0.70, 0.17, 0.05, 0.08),
         (0.00, 0.00, 0.75, 0.15, 0.10),
         (0.00, 0.00, 0.00, 0.60, 0.40),
         (0.00, 0.00, 0.00, 0.00, 1.00)),
        ((0.80, 0.13, 0.02, 0.00, 0.05),
         (0.00, 0.80, 0.10, 0.02, 0.08),
         (0.00, 0.00, 0.80, 0.10, 0.10),
         (0.00, 0.00, 0.00, 0.60, 0.40),
         (0.00, 0.00, 0.00, 0.00, 1.00)),
        ((0.80, 0.13, 0.02, 0.00, 0.05),
         (0.19, 0.65, 0.08, 0.02, 0.06),
         (0.10, 0.20, 0.56, 0.08, 0.06),
         (0.00, 0.10, 0.25, 0.55, 0.10),
         (0.00, 0.00, 0.00, 0.00, 1.00)),
        ((0.80, 0.13, 0.02, 0.00, 0.05),) * 5,
    )
    observation: Matrix = (
        (0.80, 0.20, 0.00),
        (0.20, 0.60, 0.20),
        (0.05, 0.70, 0.25),
        (0.00, 0.30, 0.70),
        (0.00, 0.00, 1.00),
    )
    initial_belief: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 0.0)
    action_state_reward: Matrix = field(default=(
        (0.0, 0.0, 0.0, -300.0, -2000.0),
        (-5.0, -8.0, -15.0, -320.0, -2050.0),
        (-25.0, -80.0, -100.0, -450.0, -2500.0),
        (-40.0, -120.0, -550.0, -800.0, -4000.0),
    ))
    inspection_reward: float = -4.0
    horizon: int = 100


def mix_toward_uniform(observation: Matrix, weight: float) -> Matrix:
    """``(1 − weight) · O + weight / n_observations``: inspections made less informative.

    >>> mix_toward_uniform(((1.0, 0.0), (0.0, 1.0)), 0.5)
    ((0.75, 0.25), (0.25, 0.75))
    """
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"weight: expected a mixing weight in [0, 1], got {weight!r}")
    return tuple(tuple((1.0 - weight) * p + weight / len(row) for p in row) for row in observation)


def add_action_cost(action_state_reward: Matrix, action: int, cost: float) -> Matrix:
    """The reward table with ``cost`` more to pay for ``action`` in every state.

    >>> add_action_cost(((0.0, -1.0), (-2.0, -3.0)), 1, 10.0)
    ((0.0, -1.0), (-12.0, -13.0))
    """
    return tuple(tuple(r - cost if a == action else r for r in row) for a, row in enumerate(action_state_reward))


@dataclass(frozen=True)
class BridgeNoisyParams(BridgeParams):
    """The bridge with noisy inspections and dear replacement: a benchmark where the belief matters.

    The bridge's transitions, start state, inspection cost and horizon; inspections mixed toward
    uniform, ``O' = 0.6 · O + 0.4 / 3``, and replacement (action 3) costing 1 000 more in every
    state. On the plain bridge a rule on the last inspection is nearly optimal; here it is not
    (docs/decisions.md, "The noisy bridge").

    >>> p = BridgeNoisyParams()
    >>> [round(x, 4) for x in p.observation[4]], p.action_state_reward[3][0]
    ([0.1333, 0.1333, 0.7333], -1040.0)
    """

    observation: Matrix = mix_toward_uniform(BridgeParams.observation, 0.4)
    action_state_reward: Matrix = add_action_cost(BridgeParams.action_state_reward, 3, 1000.0)


def _check_stochastic(name: str, matrix: Tensor) -> None:
    if (matrix < 0).any() or not torch.allclose(matrix.sum(-1), torch.ones((), dtype=matrix.dtype), atol=1e-6):
        raise ValueError(f"{name} rows must be probability distributions, got {matrix.tolist()}")


def _cdf_columns(probs: Tensor) -> Tensor:
    """Inverse-CDF table of the categorical rows of ``probs`` ``[R, K]``: ``[K-1, R]``.

    Column r holds the CDF of row r without its last entry (always 1). Entries after which
    no probability mass remains are set to +inf, so float rounding of the cumulative sum can
    never select a zero-probability outcome. Transposed because reducing over the leading
    (strided) dim is several times faster than over a contiguous dim of size K.
    """
    probs64 = probs.double()
    cdf = probs64.cumsum(-1)[..., :-1]
    remaining = probs64.flip(-1).cumsum(-1).flip(-1)[..., 1:]  # mass strictly after entry k
    cdf = torch.where(remaining > 0, cdf, torch.full_like(cdf, float("inf")))
    return cdf.to(probs.dtype).T.contiguous()


def _inverse_cdf(cdf_columns: Tensor, rows: Tensor, generator: torch.Generator | None) -> Tensor:
    """One draw from each categorical row ``rows`` (int64, any shape) of a :func:`_cdf_columns`
    table: the number of CDF entries ``<= u`` with ``u ~ U[0, 1)``."""
    flat = rows.reshape(-1)
    u = torch.rand(flat.shape, generator=generator, device=cdf_columns.device, dtype=cdf_columns.dtype)
    return (cdf_columns.index_select(1, flat) <= u).sum(0).reshape(rows.shape)


class BridgeModel(DiscretePOMDP):
    """Bridge POMDP description: ``transition [4, 5, 5]``, ``observation_matrix [5, 3]``.

    Sampling is by inverse CDF on precomputed cumulative tables (one ``torch.rand`` per draw),
    several times faster than ``torch.multinomial`` for these tiny categorical rows.

    >>> model = BridgeModel()
    >>> model.n_states, model.n_actions, model.n_observations
    (5, 4, 3)
    >>> model.obs_loglik(torch.tensor([2])).exp()  # p(o = 2 | s) for every s
    tensor([[0.0000, 0.2000, 0.2500, 0.7000, 1.0000]])
    """

    def __init__(self, params: BridgeParams = BridgeParams(), device: torch.device | str | None = None):
        self.params = params
        dev = torch.device("cpu") if device is None else torch.device(device)
        self.transition = torch.tensor(params.transition, dtype=torch.float32, device=dev)
        self.observation_matrix = torch.tensor(params.observation, dtype=torch.float32, device=dev)
        self.initial_belief = torch.tensor(params.initial_belief, dtype=torch.float32, device=dev)
        _check_stochastic("transition", self.transition)
        _check_stochastic("observation", self.observation_matrix)
        _check_stochastic("initial_belief", self.initial_belief)
        if self.observation_matrix.shape[0] != self.n_states:
            raise ValueError(f"observation must have {self.n_states} rows, got {self.observation_matrix.shape[0]}")
        self.n_observations = self.observation_matrix.shape[1]
        # [O, S]: row o is log p(o | s) for all s, so obs_loglik is one gather.
        self._log_obs_by_obs = torch.log(self.observation_matrix).T.contiguous()
        self._transition_cdf = _cdf_columns(self.transition.reshape(-1, self.n_states))  # [S-1, A*S]
        self._observation_cdf = _cdf_columns(self.observation_matrix)  # [O-1, S]
        self._initial_cdf = _cdf_columns(self.initial_belief.unsqueeze(0))  # [S-1, 1]

    def obs_loglik(self, observation: Tensor, prev_observation: Tensor | None = None,
                   prev_action: Tensor | None = None, is_first: Tensor | None = None) -> Tensor:
        """``log O[s, o]`` for every s: ``[..., S]`` from int64 ``observation [...]``."""
        return self._log_obs_by_obs[observation]

    def sample_observation(self, state: Tensor, prev_observation: Tensor | None = None,
                           prev_action: Tensor | None = None, is_first: Tensor | None = None,
                           generator: torch.Generator | None = None) -> Tensor:
        """o ~ O[s]: int64 with the shape of ``state``."""
        return _inverse_cdf(self._observation_cdf, state, generator)

    def sample_initial_state(self, shape: tuple[int, ...], generator: torch.Generator | None = None) -> Tensor:
        rows = torch.zeros(shape, dtype=torch.int64, device=self._initial_cdf.device)
        return _inverse_cdf(self._initial_cdf, rows, generator)

    def sample_transition(self, state: Tensor, action: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """s' ~ P[a][s]: int64 with the shape of ``state``."""
        return _inverse_cdf(self._transition_cdf, action * self.n_states + state, generator)


class BridgeMaintenanceEnv(BatchedPOMDPEnv):
    """Batched bridge-maintenance POMDP (see :class:`~envs._base.BatchedPOMDPEnv` for the keys).

    ``observation`` int64 ``[N]`` in 0..2, ``action`` int64 ``[N]`` in 0..3, ``reward`` float32
    ``[N, 1]`` = ``action_state_reward[a, s] + inspection_reward`` for the pre-transition s,
    ``state`` int64 ``[N]``, ``exact_belief`` float32 ``[N, 5]`` (with ``ground_truth=True``).
    Horizon 100.

    >>> env = BridgeMaintenanceEnv(batch_size=(3,), seed=0, ground_truth=True)
    >>> td = env.reset()
    >>> td["state"].tolist(), td["exact_belief"][0].tolist()
    ([0, 0, 0], [1.0, 0.0, 0.0, 0.0, 0.0])
    """

    def __init__(self, params: BridgeParams = BridgeParams(), batch_size: int | tuple[int, ...] = (1,),
                 device: torch.device | str | None = None, seed: int | None = None,
                 ground_truth: bool = False):
        self.params = params
        model = BridgeModel(params, device=device)
        super().__init__(model, horizon=params.horizon, batch_size=batch_size, device=device, seed=seed,
                         ground_truth=ground_truth)
        self._reward_table = (torch.tensor(params.action_state_reward, dtype=torch.float32, device=self.device)
                              + params.inspection_reward).reshape(-1)  # [A*S]

    def _observation_leaf_spec(self) -> TensorSpec:
        return Categorical(self.model.n_observations, shape=(), dtype=torch.int64, device=self.device)

    def _reward(self, state: Tensor, action: Tensor) -> Tensor:
        return self._reward_table[action * self.n_states + state].unsqueeze(-1)


class BridgeNoisyMaintenanceEnv(BridgeMaintenanceEnv):
    """The bridge env with :class:`BridgeNoisyParams` by default (same keys and specs).

    >>> env = BridgeNoisyMaintenanceEnv(batch_size=(2,), seed=0)
    >>> round(float(env.model.observation_matrix[0, 2]), 4)
    0.1333
    """

    def __init__(self, params: BridgeParams = BridgeNoisyParams(), batch_size: int | tuple[int, ...] = (1,),
                 device: torch.device | str | None = None, seed: int | None = None,
                 ground_truth: bool = False):
        super().__init__(params, batch_size=batch_size, device=device, seed=seed, ground_truth=ground_truth)
