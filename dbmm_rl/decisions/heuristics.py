"""Simple maintenance rules to compare learned and optimal policies against.

* :class:`ConstantPolicy` — always the same action (``0``: do nothing);
* :class:`PeriodicPolicy` — a repair action every ``period`` steps, otherwise do nothing;
* :class:`ThresholdPolicy` — a repair action whenever the belief's probability of the failed
  state exceeds ``threshold``.

All are TensorDict modules writing int64 ``action`` ``[*batch]``.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["ConstantPolicy", "PeriodicPolicy", "ThresholdPolicy"]


def _check_action(action: int) -> int:
    if isinstance(action, bool) or int(action) != action or action < 0:
        raise ValueError(f"action: expected a non-negative action index, got {action!r}")
    return int(action)


class ConstantPolicy(TensorDictModuleBase):
    """Always ``action``; reads ``step_count`` only for the batch shape.

    >>> from tensordict import TensorDict
    >>> ConstantPolicy(0)(TensorDict({}, [3]))["action"].tolist()
    [0, 0, 0]
    """

    def __init__(self, action: int = 0, action_key: NestedKey = "action"):
        super().__init__()
        self.action = _check_action(action)
        self.in_keys, self.out_keys = [], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], torch.full(tensordict.batch_size, self.action, dtype=torch.int64))
        return tensordict


class PeriodicPolicy(TensorDictModuleBase):
    """``action`` at steps t with ``(t + 1) % period == 0`` (t = ``step_count``), else ``idle``.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"step_count": torch.arange(6).reshape(6, 1)}, [6])
    >>> PeriodicPolicy(3, action=2)(td)["action"].tolist()
    [0, 0, 2, 0, 0, 2]
    """

    def __init__(self, period: int, action: int, idle: int = 0, step_key: NestedKey = "step_count",
                 action_key: NestedKey = "action"):
        super().__init__()
        if isinstance(period, bool) or not isinstance(period, int) or period < 1:
            raise ValueError(f"period: expected a positive int, got {period!r}")
        self.period, self.action, self.idle = period, _check_action(action), _check_action(idle)
        self.in_keys, self.out_keys = [step_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t = tensordict.get(self.in_keys[0]).reshape(tensordict.batch_size)
        act = torch.where((t + 1) % self.period == 0, self.action, self.idle).to(torch.int64)
        tensordict.set(self.out_keys[0], act)
        return tensordict


class ThresholdPolicy(TensorDictModuleBase):
    """``action`` when ``belief[..., failed_state] > threshold``, else ``idle``.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"bayes_belief": torch.tensor([[0.9, 0.1], [0.4, 0.6]])}, [2])
    >>> ThresholdPolicy(0.5, action=1, failed_state=1)(td)["action"].tolist()
    [0, 1]
    """

    def __init__(self, threshold: float, action: int, failed_state: int = -1, idle: int = 0,
                 belief_key: NestedKey = "bayes_belief", action_key: NestedKey = "action"):
        super().__init__()
        if not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"threshold: expected a probability in [0, 1], got {threshold!r}")
        self.threshold, self.action, self.idle = float(threshold), _check_action(action), _check_action(idle)
        self.failed_state = int(failed_state)
        self.in_keys, self.out_keys = [belief_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        p_failed = tensordict.get(self.in_keys[0])[..., self.failed_state]
        act = torch.where(p_failed > self.threshold, self.action, self.idle).to(torch.int64)
        tensordict.set(self.out_keys[0], act)
        return tensordict
