"""Behaviour policies used to collect the paper's data, as TensorDict modules.

* :class:`UniformRandomPolicy`: a uniformly random action (``Categorical``: uniform index;
  ``Bounded``: uniform on ``[low, high]``).
* :class:`EpsilonDoNothingPolicy`: the authors' ε-mixture — with probability ε a uniform
  random action, otherwise the do-nothing action. This (ε = 0.2) produced the paper's bridge
  numbers (docs/benchmarks.md).

Both read nothing, write ``action`` (key configurable), draw from their own
``torch.Generator`` (seeded) and can be passed to ``env.rollout`` or a torchrl ``Collector``.

Shapes: the action shape is ``tensordict.batch_size + event_shape``. With a ``Composite``
action spec (e.g. ``env.full_action_spec``) the event shape is the leaf's shape past the
composite's batch dims. With a leaf spec (e.g. ``env.action_spec``), if the tensordict's batch
size is a prefix of the spec's shape the spec is taken as batched (event shape = the rest);
otherwise the whole spec shape is the event shape (an unbatched spec).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, TensorSpec

__all__ = ["UniformRandomPolicy", "EpsilonDoNothingPolicy"]


def _leaf_and_event_shape(action_spec: TensorSpec, action_key: NestedKey) -> tuple[TensorSpec, torch.Size | None]:
    if isinstance(action_spec, Composite):
        if action_key not in action_spec.keys(True, True):
            raise ValueError(f"action_spec has no key {action_key!r}; keys: {list(action_spec.keys(True, True))}")
        leaf = action_spec[action_key]
        return leaf, leaf.shape[action_spec.ndim:]
    return action_spec, None


class UniformRandomPolicy(TensorDictModuleBase):
    """Uniformly random actions for a ``Categorical`` or ``Bounded`` action spec.

    Args:
        action_spec: ``Categorical`` (int actions ``0..n-1``), ``Bounded`` (uniform on
            ``[low, high]``) or a ``Composite`` holding one of them under ``action_key``.
        generator: the ``torch.Generator`` to draw from (on the spec's device).
        seed: seed of a fresh generator when ``generator`` is None; if both are None the seed
            is drawn from torch's global RNG.
        action_key: key written.

    Writes ``action`` of shape ``[*batch, *event_shape]`` (see the module docstring).

    >>> from envs.bridge import BridgeMaintenanceEnv
    >>> env = BridgeMaintenanceEnv(batch_size=(3,), seed=0)
    >>> policy = UniformRandomPolicy(env.action_spec, seed=0)
    >>> env.rollout(5, policy)["action"].shape
    torch.Size([3, 5])
    """

    def __init__(self, action_spec: TensorSpec, generator: torch.Generator | None = None,
                 seed: int | None = None, action_key: NestedKey = "action"):
        super().__init__()
        self.in_keys = []
        self.out_keys = [action_key]
        self.action_key = action_key
        leaf, self._event_shape = _leaf_and_event_shape(action_spec, action_key)
        if not isinstance(leaf, (Categorical, Bounded)):
            raise ValueError(f"action_spec must be Categorical or Bounded, got {type(leaf).__name__}")
        self.action_spec = leaf
        self.device = leaf.device if leaf.device is not None else torch.device("cpu")
        if generator is None:
            generator = torch.Generator(device=self.device)
            generator.manual_seed(int(torch.randint(0, 2**62, ()).item()) if seed is None else int(seed))
        self.generator = generator
        self._discrete = isinstance(leaf, Categorical)
        if self._discrete:
            self._n = leaf.space.n
        else:
            self._low, self._high = leaf.space.low, leaf.space.high

    def _action_shape(self, batch_size: torch.Size) -> torch.Size:
        if self._event_shape is not None:
            return batch_size + self._event_shape
        spec_shape = self.action_spec.shape
        if spec_shape[: len(batch_size)] == batch_size:
            return spec_shape
        return batch_size + spec_shape

    def _bounds(self, shape: torch.Size) -> tuple[Tensor, Tensor]:
        # low/high have the spec's shape: equal to the action shape, or its trailing dims.
        return self._low.expand(shape), self._high.expand(shape)

    def sample(self, shape: torch.Size) -> Tensor:
        """Uniform random actions of the given full shape."""
        if self._discrete:
            return torch.randint(0, self._n, shape, generator=self.generator, device=self.device,
                                 dtype=self.action_spec.dtype)
        low, high = self._bounds(shape)
        u = torch.rand(shape, generator=self.generator, device=self.device, dtype=self.action_spec.dtype)
        return low + (high - low) * u

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = self._action_shape(tensordict.batch_size)
        tensordict.set(self.action_key, self.sample(shape))
        return tensordict


class EpsilonDoNothingPolicy(UniformRandomPolicy):
    """With probability ``epsilon`` a uniform random action, otherwise ``do_nothing``.

    The coin is tossed once per batch element (per trial row), and for a ``Bounded`` spec the
    do-nothing action fills the whole event shape.

    Args:
        action_spec, generator, seed, action_key: as :class:`UniformRandomPolicy`.
        epsilon: probability of the random action, in [0, 1] (the authors' 0.2).
        do_nothing: the do-nothing action value (index 0 for the benchmarks); must be in the spec.

    >>> from envs.bridge import BridgeMaintenanceEnv
    >>> env = BridgeMaintenanceEnv(batch_size=(1000,), seed=0)
    >>> policy = EpsilonDoNothingPolicy(env.action_spec, epsilon=0.2, seed=0)
    >>> from tensordict import TensorDict
    >>> action = policy(TensorDict({}, batch_size=[1000]))["action"]
    >>> 0.8 < (action == 0).float().mean().item() < 0.9  # 0.8 + 0.2 / 4 = 0.85
    True
    """

    def __init__(self, action_spec: TensorSpec, epsilon: float = 0.2, do_nothing: int | float = 0,
                 generator: torch.Generator | None = None, seed: int | None = None,
                 action_key: NestedKey = "action"):
        super().__init__(action_spec, generator=generator, seed=seed, action_key=action_key)
        if not 0.0 <= float(epsilon) <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
        self.epsilon = float(epsilon)
        if self._discrete:
            if isinstance(do_nothing, bool) or int(do_nothing) != do_nothing or not 0 <= do_nothing < self._n:
                raise ValueError(f"do_nothing must be an action index in [0, {self._n}), got {do_nothing!r}")
        elif not bool(((self._low <= do_nothing) & (do_nothing <= self._high)).all()):
            raise ValueError(f"do_nothing must lie in the action bounds "
                             f"[{self._low.min().item()}, {self._high.max().item()}], got {do_nothing!r}")
        self.do_nothing = do_nothing

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_size = tensordict.batch_size
        shape = self._action_shape(batch_size)
        random_action = self.sample(shape)
        explore = torch.rand(batch_size, generator=self.generator, device=self.device) < self.epsilon
        explore = explore.reshape(batch_size + (1,) * (len(shape) - len(batch_size)))
        action = torch.where(explore, random_action,
                             torch.full((), self.do_nothing, dtype=random_action.dtype, device=self.device))
        tensordict.set(self.action_key, action)
        return tensordict


POLICIES = {"uniform": UniformRandomPolicy, "epsilon_do_nothing": EpsilonDoNothingPolicy}  # by config name
