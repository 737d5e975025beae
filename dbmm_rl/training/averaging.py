"""An exponential moving average of a DBMM's weights (the trainer's ``optim.ema_decay``).

Adam's last steps leave the weights wherever the last minibatches pushed them: with a Gaussian
belief the calibration of the beliefs (PIT, the posterior's spread) moves from loop to loop
with that parameter noise even when the model has stopped improving on average. The trainer
therefore keeps, beside the trained weights θ_n, their bias-corrected exponential moving
average over the gradient steps,

    θ̄_n = Σ_{k=1..n} (1 − d) d^(n−k) θ_k / (1 − d^n),

and collects and evaluates with θ̄ (the gradient steps still move θ). ``1 / (1 − d)`` is the
average's memory in steps; the bias correction makes θ̄_1 = θ_1 instead of pulling θ̄ towards
zero (or towards the initial weights) in the first steps. Before any step θ̄ = θ.

Only trainable parameters are averaged; buffers and frozen parameters are the model's own.
"""
from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["WeightAverage", "averaged_state_dict"]


class WeightAverage:
    """Bias-corrected exponential moving average of the trainable parameters of ``module``.

    Args:
        module: the model whose parameters are averaged (the names of ``named_parameters``).
        decay: ``d`` in ``(0, 1)``: the weight of the old average in every :meth:`update`.

    Examples:
        >>> net = nn.Linear(1, 1, bias=False)
        >>> avg = WeightAverage(net, decay=0.5)
        >>> for w in (1.0, 3.0):
        ...     _ = net.weight.data.fill_(w)
        ...     avg.update(net)
        >>> round(avg.averaged()["weight"].item(), 4)        # (0.5·1 + 1·3) / 1.5
        2.3333
        >>> with avg.applied(net):
        ...     round(net.weight.item(), 4)
        2.3333
        >>> net.weight.item()                               # the trained weight is back
        3.0
    """

    def __init__(self, module: nn.Module, decay: float):
        decay = float(decay)
        if not 0.0 < decay < 1.0:
            raise ValueError(f"decay: expected a number in (0, 1), got {decay!r}")
        self.decay = decay
        self.steps = 0
        self._sum = {name: torch.zeros_like(p, memory_format=torch.preserve_format).detach()
                     for name, p in module.named_parameters() if p.requires_grad}
        if not self._sum:
            raise ValueError("module: has no trainable parameters to average")

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        """Fold the current parameters of ``module`` into the average (once per gradient step)."""
        params = dict(module.named_parameters())
        for name, acc in self._sum.items():
            acc.mul_(self.decay).add_(params[name].detach(), alpha=1.0 - self.decay)
        self.steps += 1

    def averaged(self) -> dict[str, Tensor]:
        """The bias-corrected average ``{name: tensor}`` (empty before the first update)."""
        if self.steps == 0:
            return {}
        norm = 1.0 - self.decay**self.steps
        return {name: acc / norm for name, acc in self._sum.items()}

    @contextmanager
    def applied(self, module: nn.Module) -> Iterator[None]:
        """Within the block ``module`` holds the averaged weights; the trained ones after it
        (also when the block raises). Before the first update the block sees the weights as they are."""
        averaged = self.averaged()
        params = dict(module.named_parameters())
        saved = {name: params[name].detach().clone() for name in averaged}
        with torch.no_grad():
            for name, value in averaged.items():
                params[name].copy_(value)
        try:
            yield
        finally:
            with torch.no_grad():
                for name, value in saved.items():
                    params[name].copy_(value)

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint needs to continue the average exactly."""
        return {"decay": self.decay, "steps": self.steps, "sum": {k: v.clone() for k, v in self._sum.items()}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`; the decay and the parameter names must match."""
        if float(state["decay"]) != self.decay:
            raise ValueError(f"weight average: the state has decay {state['decay']!r}, this average {self.decay!r}")
        if set(state["sum"]) != set(self._sum):
            raise ValueError(f"weight average: the state averages {sorted(state['sum'])}, the model has "
                             f"{sorted(self._sum)}")
        with torch.no_grad():
            for name, acc in self._sum.items():
                acc.copy_(state["sum"][name])
        self.steps = int(state["steps"])


def averaged_state_dict(model_state: Mapping[str, Tensor], average_state: Mapping[str, Any] | None) -> dict:
    """``model_state`` with the averaged parameters of a :meth:`WeightAverage.state_dict` put in
    (the weights a trainer that averages collected and evaluated with); ``average_state=None``
    or no step yet: ``model_state`` unchanged.

    >>> net = nn.Linear(1, 1)
    >>> avg = WeightAverage(net, decay=0.9)
    >>> avg.update(net)
    >>> state = averaged_state_dict(net.state_dict(), avg.state_dict())
    >>> torch.allclose(state["weight"], net.weight)                 # one step: the average is θ_1
    True
    """
    out = dict(model_state)
    if average_state is None or int(average_state["steps"]) == 0:
        return out
    norm = 1.0 - float(average_state["decay"]) ** int(average_state["steps"])
    for name, acc in average_state["sum"].items():
        if name not in out:
            raise ValueError(f"weight average: parameter {name!r} is not in the model's state")
        out[name] = acc / norm
    return out
