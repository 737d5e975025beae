"""The paper's three benchmark POMDPs as batched TorchRL environments, with their known-model
inference (:mod:`envs.inference`) and truncated laws (:mod:`envs.distributions`).

This package is the lower layer: it never imports :mod:`dbmm_rl`. Exports are lazy (PEP 562)
so that importing a model description does not import every env. Importing this package
registers the single-trial gymnasium versions (``gymnasium.make("dbmm/BridgeMaintenance-v0")``
etc.).

>>> import envs
>>> env = envs.BridgeMaintenanceEnv(batch_size=(2,), seed=0)
>>> env.rollout(3)["next", "observation"].shape
torch.Size([2, 3])
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "DiscretePOMDP": "envs.models",
    "ContinuousPOMDP": "envs.models",
    "BatchedPOMDPEnv": "envs._base",
    "BridgeParams": "envs.bridge",
    "BridgeModel": "envs.bridge",
    "BridgeMaintenanceEnv": "envs.bridge",
    "BridgeNoisyParams": "envs.bridge",
    "BridgeNoisyMaintenanceEnv": "envs.bridge",
    "ContinuousParams": "envs.continuous",
    "ContinuousMaintenanceModel": "envs.continuous",
    "ContinuousMaintenanceEnv": "envs.continuous",
    "RailwayParams": "envs.railway",
    "RailwayModel": "envs.railway",
    "RailwayMaintenanceEnv": "envs.railway",
    "register_envs": "envs.gym",
    "exact_filter": "envs.inference",
    "exact_filter_step": "envs.inference",
    "ExactFilterResult": "envs.inference",
    "forward_loglik": "envs.inference",
    "hmm_filter": "envs.hmm",
    "hmm_smoother": "envs.hmm",
    "hmm_viterbi": "envs.hmm",
    "sample_trajectory": "envs.inference",
    "TruncatedNormal": "envs.distributions",
    "TruncatedStudentT": "envs.distributions",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'envs' has no attribute {name!r}") from None
    return getattr(importlib.import_module(module), name)


def __dir__():
    return sorted(set(globals()) | set(__all__))


def _register_gym() -> None:
    from envs.gym import register_envs

    register_envs()


_register_gym()
