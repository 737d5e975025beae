"""Benchmark 2: continuous maintenance, S = R, A = [0, 1], O = R.

Follows the equations of the code behind the paper's figures (docs/benchmarks.md), not
the printed ones: the deterioration shift is 0.1 (the paper prints 1, a typo).

* deterioration mean ``m_d(s) = max(0, s − 0.5·exp(−5s) − 0.1)``,
  std ``σ_d(s) = 0.5·(max(0, s) − max(0, m_d(s))) + 0.02``;
* repair mean 0.96, std 0.02;
* action a mixes them: ``s' ~ N((1−a)·m_d(s) + 0.96·a, sqrt(((1−a)·σ_d(s))² + (0.02·a)²))``;
* observation ``o ~ N(s, (0.05·exp(s))²)``; reset ``s_0 ~ N(1, 1e-5²)`` with o_0 emitted;
* reward ``−1000·(1 − clip(s, 0, 1)) − 500·a²`` of the pre-transition s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from torchrl.data import Bounded, TensorSpec, Unbounded

from envs._base import BatchedPOMDPEnv
from envs.models import ContinuousPOMDP

__all__ = ["ContinuousParams", "ContinuousMaintenanceModel", "ContinuousMaintenanceEnv"]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class ContinuousParams:
    """Parameters of the continuous benchmark (docs/benchmarks.md: the authors' code's version).

    Attributes:
        initial_mean, initial_std: s_0 ~ N(initial_mean, initial_std²).
        decay_amplitude, decay_rate, decay_shift: m_d(s) = max(0, s − A·exp(−r·s) − shift).
        decay_std_factor, decay_std_floor: σ_d(s) = f·(max(0, s) − max(0, m_d(s))) + floor.
        repair_mean, repair_std: the full-repair transition N(repair_mean, repair_std²).
        obs_std_scale, obs_std_rate: observation std = scale·exp(rate·s).
        condition_cost, action_cost: reward = −condition_cost·(1 − clip(s, 0, 1)) − action_cost·a².
        horizon: steps per trial.

    >>> ContinuousParams().decay_shift, ContinuousParams().horizon
    (0.1, 100)
    """

    initial_mean: float = 1.0
    initial_std: float = 1e-5
    decay_amplitude: float = 0.5
    decay_rate: float = 5.0
    decay_shift: float = 0.1
    decay_std_factor: float = 0.5
    decay_std_floor: float = 0.02
    repair_mean: float = 0.96
    repair_std: float = 0.02
    obs_std_scale: float = 0.05
    obs_std_rate: float = 1.0
    condition_cost: float = 1000.0
    action_cost: float = 500.0
    horizon: int = 100


class ContinuousMaintenanceModel(ContinuousPOMDP):
    """Continuous maintenance POMDP description. States, actions, observations are ``[..., 1]``.

    >>> model = ContinuousMaintenanceModel()
    >>> mean, std = model.transition_mean_std(torch.tensor([[1.0]]), torch.tensor([[1.0]]))
    >>> round(mean.item(), 4), round(std.item(), 4)  # full repair: N(0.96, 0.02²)
    (0.96, 0.02)
    """

    def __init__(self, params: ContinuousParams = ContinuousParams(), device: torch.device | str | None = None):
        self.params = params
        self.device = torch.device("cpu") if device is None else torch.device(device)

    def sample_initial_state(self, shape: tuple[int, ...], generator: torch.Generator | None = None) -> Tensor:
        p = self.params
        noise = torch.randn(*shape, 1, generator=generator, device=self.device)
        return p.initial_mean + p.initial_std * noise

    def deterioration_mean_std(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """``m_d(s)`` and ``σ_d(s)`` of the do-nothing transition, shapes of ``state``."""
        p = self.params
        mean = (state - p.decay_amplitude * torch.exp(-p.decay_rate * state) - p.decay_shift).clamp_min(0.0)
        std = p.decay_std_factor * (state.clamp_min(0.0) - mean) + p.decay_std_floor
        return mean, std

    def transition_mean_std(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and std of the Gaussian p(s' | s, a), broadcasting ``state`` and ``action``."""
        p = self.params
        det_mean, det_std = self.deterioration_mean_std(state)
        keep = 1.0 - action
        mean = keep * det_mean + action * p.repair_mean
        std = torch.sqrt((keep * det_std) ** 2 + (action * p.repair_std) ** 2)
        return mean, std

    def obs_std(self, state: Tensor) -> Tensor:
        p = self.params
        return p.obs_std_scale * torch.exp(p.obs_std_rate * state)

    def obs_loglik(self, observation: Tensor, state: Tensor) -> Tensor:
        """Gaussian ``log N(o; s, obs_std(s)²)``, broadcasting ``observation`` against ``state``."""
        std = self.obs_std(state)
        return -0.5 * ((observation - state) / std) ** 2 - torch.log(std) - _HALF_LOG_2PI

    def sample_observation(self, state: Tensor, generator: torch.Generator | None = None) -> Tensor:
        noise = torch.randn(state.shape, generator=generator, dtype=state.dtype, device=state.device)
        return state + self.obs_std(state) * noise

    def reward(self, state: Tensor, action: Tensor) -> Tensor:
        """``−condition_cost·(1 − clip(s, 0, 1)) − action_cost·a²``, broadcasting."""
        p = self.params
        return -p.condition_cost * (1.0 - state.clamp(0.0, 1.0)) - p.action_cost * action ** 2


class ContinuousMaintenanceEnv(BatchedPOMDPEnv):
    """Batched continuous-maintenance POMDP (see :class:`~envs._base.BatchedPOMDPEnv`).

    ``observation``, ``state`` float32 ``[N, 1]``; ``action`` float32 ``[N, 1]`` in [0, 1]
    (``Bounded``); ``reward`` float32 ``[N, 1]``. No ``exact_belief`` (use the reference
    particle filter). Horizon 100.

    >>> env = ContinuousMaintenanceEnv(batch_size=(2,), seed=0)
    >>> env.rollout(4)["next", "reward"].shape
    torch.Size([2, 4, 1])
    """

    def __init__(self, params: ContinuousParams = ContinuousParams(), batch_size: int | tuple[int, ...] = (1,),
                 device: torch.device | str | None = None, seed: int | None = None,
                 ground_truth: bool = False):
        self.params = params
        model = ContinuousMaintenanceModel(params, device=device)
        super().__init__(model, horizon=params.horizon, batch_size=batch_size, device=device, seed=seed,
                         ground_truth=ground_truth)

    def _observation_leaf_spec(self) -> TensorSpec:
        return Unbounded(shape=(1,), dtype=torch.float32, device=self.device)

    def _action_leaf_spec(self) -> TensorSpec:
        return Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32, device=self.device)

    def _reward(self, state: Tensor, action: Tensor) -> Tensor:
        return self.model.reward(state, action)
