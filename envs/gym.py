"""Single-trial gymnasium versions of the benchmarks, backed by the same model code.

``gymnasium.make("dbmm/BridgeMaintenance-v0")``, ``"dbmm/ContinuousMaintenance-v0"`` and
``"dbmm/RailwayMaintenance-v0"`` build a :class:`POMDPGymEnv` around the corresponding
batched TorchRL env run with ``batch_size=(1,)``, so the physics, the reward and the exact
belief are the very code of :mod:`envs` (nothing is re-implemented here). Any
:class:`~envs._base.BatchedPOMDPEnv` subclass works, given as a class or an
``"module:Class"`` string (imported lazily, so registration imports no env module).
Each id's ``max_episode_steps`` is the benchmark's horizon.

Registration. Gymnasium 1.x has no plugin loading, so the ids exist once :mod:`envs` has been
imported (``import envs``) — or, with nothing imported, through gymnasium's own module prefix:
``gymnasium.make("envs:dbmm/BridgeMaintenance-v0")``. The package also declares the
``gymnasium.envs`` entry point (:func:`register_envs`) for tools that load that group.

>>> import gymnasium, envs
>>> env = gymnasium.make("dbmm/BridgeMaintenance-v0")
>>> env.spec.max_episode_steps, env.reset(seed=0)[1]
(100, {'step_count': 0})
>>> gymnasium.make("dbmm/BridgeMaintenance-v0", ground_truth=True).reset(seed=0)[1]["state"]
0

Spaces are derived from the specs: ``Categorical(n)`` → ``Discrete(n)``, ``Bounded`` /
``Unbounded`` → ``Box``. ``info`` holds ``step_count``; with ``ground_truth=True`` (opt-in, as for
the TorchRL envs) also the ground truth an agent must not see: the hidden ``state`` and, for
discrete-state envs, ``exact_belief`` (the Bayes posterior after the returned observation).
"""
from __future__ import annotations

import importlib
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

__all__ = ["POMDPGymEnv", "register_envs", "GYM_IDS", "MAX_EPISODE_STEPS"]

#: gymnasium id → ``"module:Class"`` of the batched TorchRL env it wraps.
GYM_IDS = {
    "dbmm/BridgeMaintenance-v0": "envs.bridge:BridgeMaintenanceEnv",
    "dbmm/ContinuousMaintenance-v0": "envs.continuous:ContinuousMaintenanceEnv",
    "dbmm/RailwayMaintenance-v0": "envs.railway:RailwayMaintenanceEnv",
}
#: gymnasium id → the benchmark's horizon (its params' default; a test checks they agree).
#: Written out so that registration imports no env module (torch, torchrl).
MAX_EPISODE_STEPS = {
    "dbmm/BridgeMaintenance-v0": 100,
    "dbmm/ContinuousMaintenance-v0": 100,
    "dbmm/RailwayMaintenance-v0": 50,
}


def _resolve(env_class):
    if isinstance(env_class, str):
        module, _, name = env_class.partition(":")
        if not name:
            raise ValueError(f"env_class must be 'module:Class', got {env_class!r}")
        return getattr(importlib.import_module(module), name)
    return env_class


def _to_space(spec) -> spaces.Space:
    """gymnasium space of an unbatched torchrl leaf spec."""
    from torchrl.data import Bounded, Categorical, Unbounded

    if isinstance(spec, Categorical):
        return spaces.Discrete(spec.space.n)
    dtype = np.dtype(str(spec.dtype).removeprefix("torch."))
    if isinstance(spec, Bounded):
        return spaces.Box(spec.space.low.cpu().numpy(), spec.space.high.cpu().numpy(), dtype=dtype)
    if isinstance(spec, Unbounded):
        return spaces.Box(-np.inf, np.inf, shape=tuple(spec.shape), dtype=dtype)
    raise ValueError(f"no gymnasium space for spec {type(spec).__name__}")


class POMDPGymEnv(gymnasium.Env):
    """One trial of a :class:`~envs._base.BatchedPOMDPEnv` as a gymnasium env.

    >>> env = POMDPGymEnv("envs.bridge:BridgeMaintenanceEnv", ground_truth=True)
    >>> obs, info = env.reset(seed=0)
    >>> sorted(info), env.step(0)[1]
    (['exact_belief', 'state', 'step_count'], -4.0)
    >>> sorted(POMDPGymEnv("envs.bridge:BridgeMaintenanceEnv").reset(seed=0)[1])
    ['step_count']

    Args:
        env_class: the batched env class, or its ``"module:Class"`` path.
        ground_truth: put the hidden ``state`` (and ``exact_belief``) in ``info``; default off.
        **env_kwargs: passed to ``env_class`` (e.g. ``params=...``); ``batch_size`` is fixed to 1.

    Observations: ``int`` for a ``Categorical`` spec, else a numpy array of the spec's shape
    (e.g. float32 ``(1,)``). Actions: ``int`` / numpy integer for a discrete env, an array of
    shape ``(1,)`` for the continuous env; invalid actions raise ``ValueError``.
    ``reset(seed=s)`` reseeds the env's generator; ``reset()`` continues its stream.
    """

    metadata = {"render_modes": []}

    def __init__(self, env_class, ground_truth: bool = False, **env_kwargs):
        import torch

        if "batch_size" in env_kwargs:
            raise ValueError("batch_size: a gymnasium env runs a single trial; do not pass batch_size")
        if not isinstance(ground_truth, bool):
            raise ValueError(f"ground_truth: expected true or false, got {ground_truth!r}")
        self._torch = torch
        # With ground_truth the env's state (and exact belief) go to ``info`` (env.ground_truth_keys).
        self.env = _resolve(env_class)(batch_size=(1,), ground_truth=ground_truth, **env_kwargs)
        self.model = self.env.model
        self.horizon = self.env.horizon
        self.observation_space = _to_space(self.env.observation_spec["observation"][0])
        self.action_space = _to_space(self.env.action_spec[0])
        self._discrete_obs = isinstance(self.observation_space, spaces.Discrete)
        self._discrete_action = isinstance(self.action_space, spaces.Discrete)

    def _convert_observation(self, td) -> Any:
        obs = td.get("observation")[0]
        return int(obs) if self._discrete_obs else obs.cpu().numpy()

    def _info(self, td) -> dict[str, Any]:
        info: dict[str, Any] = {}
        for key in (*self.env.ground_truth_keys, "step_count"):
            value = td.get(key)[0].cpu()
            info[key] = int(value) if value.ndim == 0 and not value.is_floating_point() else value.numpy()
        info["step_count"] = int(info["step_count"][0])
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        td = self.env.reset()
        return self._convert_observation(td), self._info(td)

    def step(self, action):
        torch = self._torch
        if self._discrete_action:
            if isinstance(action, np.ndarray) and action.shape == ():
                action = action.item()
            if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
                raise ValueError(f"key 'action': expected an int in {self.action_space}, got {action!r}")
            value = torch.tensor([int(action)], dtype=torch.int64, device=self.env.device)
        else:
            array = np.asarray(action)
            if array.shape != self.action_space.shape or not np.issubdtype(array.dtype, np.floating):
                raise ValueError(f"key 'action': expected a float array of shape {self.action_space.shape} "
                                 f"in {self.action_space}, got {action!r}")
            value = torch.as_tensor(array, dtype=torch.float32, device=self.env.device).unsqueeze(0)
        from tensordict import TensorDict

        td = self.env.step(TensorDict({"action": value}, batch_size=self.env.batch_size, device=self.env.device))
        nxt = td.get("next")
        return (self._convert_observation(nxt), float(nxt.get("reward")[0, 0]),
                bool(nxt.get("terminated")[0, 0]), bool(nxt.get("truncated")[0, 0]), self._info(nxt))


def register_envs() -> None:
    """Register the ``dbmm/*-v0`` gymnasium ids (idempotent; imports no env module).

    >>> register_envs()
    >>> gymnasium.spec("dbmm/RailwayMaintenance-v0").max_episode_steps
    50
    """
    for gym_id, env_class in GYM_IDS.items():
        if gym_id in gymnasium.registry:
            continue
        gymnasium.register(id=gym_id, entry_point="envs.gym:POMDPGymEnv", kwargs={"env_class": env_class},
                           max_episode_steps=MAX_EPISODE_STEPS[gym_id])
