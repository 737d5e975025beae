"""Model descriptions of the benchmark POMDPs: parameters plus pure functions.

Environments sample from them; reference filters (exact Bayes, EnKF, particle filter) run on
them. Nothing here knows about TorchRL.
"""
from __future__ import annotations

import abc

import torch
from torch import Tensor

__all__ = ["DiscretePOMDP", "ContinuousPOMDP"]


class DiscretePOMDP(abc.ABC):
    """A POMDP with finite states and actions and an arbitrary observation likelihood.

    Attributes:
        transition: ``[A, S, S]``, ``transition[a, s, s'] = p(s' | s, a)``.
        initial_belief: ``[S]`` distribution of the first state.
        autoregressive: True if the observation law depends on the previous observation
            (then the likelihood of o_t right after a missing o_{t-1} is undefined).

    A subclass supplies the tables and the observation law:

    >>> import torch
    >>> class Coin(DiscretePOMDP):
    ...     transition = torch.tensor([[[0.9, 0.1], [0.1, 0.9]]])
    ...     initial_belief = torch.tensor([0.5, 0.5])
    ...     def obs_loglik(self, observation, prev_observation=None, prev_action=None, is_first=None):
    ...         return torch.tensor([[0.8, 0.2], [0.2, 0.8]]).log()[observation]
    ...     def sample_observation(self, state, prev_observation, prev_action, is_first, generator=None):
    ...         return torch.bernoulli(torch.tensor([0.2, 0.8])[state], generator=generator).long()
    >>> Coin().n_states, Coin().n_actions, Coin().sample_initial_state((3,), torch.Generator().manual_seed(0)).shape
    (2, 1, torch.Size([3]))
    """

    transition: Tensor
    initial_belief: Tensor
    autoregressive: bool = False

    @property
    def n_states(self) -> int:
        return self.transition.shape[-1]

    @property
    def n_actions(self) -> int:
        return self.transition.shape[0]

    @abc.abstractmethod
    def obs_loglik(self, observation: Tensor, prev_observation: Tensor | None = None,
                   prev_action: Tensor | None = None, is_first: Tensor | None = None) -> Tensor:
        """``log p(o_t | s_t = s, a_{t-1}, o_{t-1})`` for every state: ``[..., S]``."""

    @abc.abstractmethod
    def sample_observation(self, state: Tensor, prev_observation: Tensor | None,
                           prev_action: Tensor | None, is_first: Tensor | None,
                           generator: torch.Generator | None = None) -> Tensor:
        """Draw o_t given s_t (and the previous observation/action where the law needs them)."""

    def sample_initial_state(self, shape: tuple[int, ...], generator: torch.Generator | None = None) -> Tensor:
        probs = self.initial_belief.expand(*shape, -1).reshape(-1, self.n_states)
        return torch.multinomial(probs, 1, generator=generator).reshape(shape)

    def sample_transition(self, state: Tensor, action: Tensor, generator: torch.Generator | None = None) -> Tensor:
        probs = self.transition[action, state]  # [..., S]
        flat = probs.reshape(-1, self.n_states)
        return torch.multinomial(flat, 1, generator=generator).reshape(state.shape)


class ContinuousPOMDP(abc.ABC):
    """A POMDP with a scalar continuous state, Gaussian transitions and an observation law.

    >>> from envs.continuous import ContinuousMaintenanceModel
    >>> model = ContinuousMaintenanceModel()
    >>> isinstance(model, ContinuousPOMDP), model.sample_initial_state((2,)).shape
    (True, torch.Size([2, 1]))
    """

    @abc.abstractmethod
    def sample_initial_state(self, shape: tuple[int, ...], generator: torch.Generator | None = None) -> Tensor:
        """``[*shape, 1]`` initial states."""

    @abc.abstractmethod
    def transition_mean_std(self, state: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and standard deviation of the (exactly Gaussian) transition p(s' | s, a)."""

    def sample_transition(self, state: Tensor, action: Tensor, generator: torch.Generator | None = None) -> Tensor:
        mean, std = self.transition_mean_std(state, action)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + std * noise

    @abc.abstractmethod
    def obs_std(self, state: Tensor) -> Tensor:
        """Standard deviation of the observation noise at ``state``."""

    @abc.abstractmethod
    def obs_loglik(self, observation: Tensor, state: Tensor) -> Tensor:
        """``log p(o | s)``, broadcasting ``observation`` against ``state``."""

    @abc.abstractmethod
    def sample_observation(self, state: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draw o given s."""
