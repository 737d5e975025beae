"""Batched TorchRL environment base class for the benchmark POMDPs.

:class:`BatchedPOMDPEnv` runs ``N`` independent trials of a POMDP described by a model from
:mod:`envs.models`, vectorised in torch over ``batch_size=(N,)``. It owns everything that is
the same for every benchmark: seeding, the horizon (truncation), ``step_count``, partial
resets, action validation, and — on request (``ground_truth=True``) — the ground truth: the
true ``state`` and, for discrete-state models, the exact Bayes posterior ``exact_belief``
computed with :func:`envs.inference.exact_filter_step` on the model description.

How to subclass
---------------
A subclass supplies only the model, the reward and the spec details::

    class MyEnv(BatchedPOMDPEnv):
        def __init__(self, params=MyParams(), batch_size=(1,), device=None, seed=None,
                     ground_truth=False):
            model = MyModel(params, device=device)      # tensors on ``device``
            super().__init__(model, horizon=params.horizon, batch_size=batch_size,
                             device=device, seed=seed, ground_truth=ground_truth)

        def _observation_leaf_spec(self):               # unbatched spec of "observation"
            return Unbounded(shape=(1,), dtype=torch.float32, device=self.device)

        def _reward(self, state, action):               # flat [N] rows -> float32 [N, 1]
            return self._reward_table[action, state].unsqueeze(-1)

Optional hooks: :meth:`_action_leaf_spec` (default ``Categorical(n_actions)`` int64 scalar for
discrete-state models; continuous models must override) and :meth:`_state_leaf_spec`
(default ``Categorical(n_states)`` int64 scalar, or ``Unbounded([1])`` float32 for a
:class:`~envs.models.ContinuousPOMDP`). Everything else comes from the model:

* discrete state (:class:`~envs.models.DiscretePOMDP`): ``sample_initial_state((N,), g)``,
  ``sample_transition(state [N], action [N], g)``,
  ``sample_observation(state [N], prev_observation, prev_action [N], is_first [N], g)`` and
  ``obs_loglik(observation, prev_observation, prev_action, is_first) -> [N, S]``. At reset
  ``prev_observation``/``prev_action`` are ``None`` and ``is_first`` is all True; at a step
  they are o_t and a_t and ``is_first`` is all False. So an observation law depending on the
  previous observation and action (railway's autoregressive one) needs no extra code.
* continuous state (:class:`~envs.models.ContinuousPOMDP`): ``sample_initial_state((N,), g)``
  ``-> [N, 1]``, ``sample_transition(state, action, g)``, ``sample_observation(state, g)``.

Step order (every benchmark): reward of (a_t, s_t) before the transition, s_{t+1} ~ p(·|s_t,
a_t), o_{t+1} ~ p(·|s_{t+1}, …) (both by :func:`envs.inference.sample_step`, so
:func:`envs.inference.sample_trajectory` reproduces a rollout's draws), then, with ground
truth on, the Bayes update of ``exact_belief``. The env is stateful: the current state,
observation, belief and step count live on the env, and ``_reset`` with a ``"_reset"`` mask
redraws only the masked rows. Returned tensors are never modified in place by the env, so
rollouts can keep references to them.

Batch shapes: any ``batch_size`` TorchRL allows, including unbatched ``()``; internally the
trials are one flat row dimension ``[N]`` (``N = batch_size.numel()``), reshaped at the
boundary, so subclass hooks and models always see ``[N]`` rows.

Ground truth: by default an env emits only what an agent may read (``observation``,
``step_count``, reward and done flags). ``ground_truth=True`` adds ``state`` and
``exact_belief`` to the observation spec for evaluation; they are listed in
``env.ground_truth_keys`` (empty otherwise).

Reproducibility: the env draws only from its own generator (``set_seed``); pass a seeded policy
(:mod:`dbmm_rl.training.policies`) to ``rollout``, since TorchRL's default random actions use the global
RNG. Speed: the per-step tensors are tiny, so ``torch.set_num_threads(1)`` is fastest (see
``experiments/bench_env.py``).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase

from envs.inference import exact_filter_step, sample_start, sample_step
from envs.models import ContinuousPOMDP, DiscretePOMDP

__all__ = ["BatchedPOMDPEnv"]


class BatchedPOMDPEnv(EnvBase):
    """``N`` parallel trials of a POMDP; see the module docstring for how to subclass.

    Keys (``*B`` = ``batch_size``): ``observation`` (subclass spec), ``action`` (int64 ``[*B]``
    or float32 ``[*B, 1]``), ``reward`` float32 ``[*B, 1]``, ``done``/``terminated``/``truncated``
    bool ``[*B, 1]`` (``terminated`` is always False: the horizon truncates), ``step_count``
    int64 ``[*B, 1]``; with ``ground_truth=True`` also ``state`` (int64 ``[*B]`` or float32
    ``[*B, 1]``) and, for discrete-state models, ``exact_belief`` float32 ``[*B, S]`` = the Bayes
    posterior after o_t.

    Args:
        model: the model description the env samples from and filters with.
        horizon: steps per trial; step ``horizon`` is flagged ``truncated``.
        batch_size: any torch batch shape, ``()`` for one unbatched trial (an int ``N`` means
            ``(N,)``).
        device: torch device of every tensor (default CPU). The model's tensors must already
            live there.
        seed: seed of the env's ``torch.Generator``; ``None`` draws one from torch's global RNG
            so that ``torch.manual_seed`` makes construction reproducible.
        ground_truth: emit ``state`` (and ``exact_belief``) for evaluation.

    >>> from envs.bridge import BridgeMaintenanceEnv
    >>> env = BridgeMaintenanceEnv(batch_size=(2,), seed=0)
    >>> sorted(env.observation_spec.keys()), env.ground_truth_keys
    (['observation', 'step_count'], ())
    >>> env = BridgeMaintenanceEnv(batch_size=(), seed=0, ground_truth=True)
    >>> td = env.rollout(3)
    >>> td.batch_size, td["next", "exact_belief"].shape
    (torch.Size([3]), torch.Size([3, 5]))
    """

    batch_locked = True

    def __init__(self, model: DiscretePOMDP | ContinuousPOMDP, *, horizon: int,
                 batch_size: int | tuple[int, ...] = (1,), device: torch.device | str | None = None,
                 seed: int | None = None, ground_truth: bool = False):
        if isinstance(batch_size, int) and not isinstance(batch_size, bool):
            batch_size = (batch_size,)
        try:
            batch_size = torch.Size(batch_size)
        except TypeError:
            raise ValueError(f"batch_size must be a tuple of positive ints, got {batch_size!r}") from None
        if any(b < 1 for b in batch_size):
            raise ValueError(f"batch_size must be a tuple of positive ints, got {tuple(batch_size)}")
        if not isinstance(ground_truth, bool):
            raise ValueError(f"ground_truth must be True or False, got {ground_truth!r}")
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}")
        if not isinstance(model, (DiscretePOMDP, ContinuousPOMDP)):
            raise ValueError(f"model must be a DiscretePOMDP or ContinuousPOMDP, got {type(model).__name__}")
        super().__init__(device=torch.device("cpu") if device is None else device, batch_size=batch_size)
        self.model = model
        self.horizon = horizon
        self.is_discrete = isinstance(model, DiscretePOMDP)
        self.ground_truth = ground_truth
        if self.is_discrete:
            self.n_states = model.n_states
            self.n_actions = model.n_actions
            if model.transition.device != self.device:
                raise ValueError(f"model.transition is on {model.transition.device}, env device is {self.device}")
        if not ground_truth:
            self.ground_truth_keys: tuple[str, ...] = ()
        else:
            self.ground_truth_keys = ("state", "exact_belief") if self.is_discrete else ("state",)
        self._n = batch_size.numel()
        self._generator = torch.Generator(device=self.device)
        self._make_specs()
        self._state: Tensor | None = None
        self._observation: Tensor | None = None
        self._belief: Tensor | None = None
        self._step_count: Tensor | None = None
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()).item())
        self.set_seed(seed)

    # ------------------------------------------------------------------ subclass hooks
    def _observation_leaf_spec(self) -> TensorSpec:
        """Unbatched spec of ``observation`` (e.g. ``Categorical(3)`` or ``Unbounded((1,))``)."""
        raise NotImplementedError

    def _action_leaf_spec(self) -> TensorSpec:
        """Unbatched spec of ``action``; discrete models default to ``Categorical(n_actions)``."""
        if not self.is_discrete:
            raise NotImplementedError("continuous models must define _action_leaf_spec")
        return Categorical(self.n_actions, shape=(), dtype=torch.int64, device=self.device)

    def _state_leaf_spec(self) -> TensorSpec:
        """Unbatched spec of the ground-truth ``state``."""
        if self.is_discrete:
            return Categorical(self.n_states, shape=(), dtype=torch.int64, device=self.device)
        return Unbounded(shape=(1,), dtype=torch.float32, device=self.device)

    def _reward(self, state: Tensor, action: Tensor) -> Tensor:
        """Reward of taking ``action`` in ``state`` (before the transition): float32 ``[N, 1]``."""
        raise NotImplementedError

    def reward_table(self) -> Tensor:
        """``[A, S]``: the reward of every (action, state) pair of a discrete env, exactly as
        :meth:`_reward` pays it (the per-step inspection cost included)."""
        states = torch.arange(self.n_states, device=self.device).repeat(self.n_actions)
        actions = torch.arange(self.n_actions, device=self.device).repeat_interleave(self.n_states)
        return self._reward(states, actions).reshape(self.n_actions, self.n_states)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        batch = tuple(self.batch_size)
        dev = self.device

        def batched(spec: TensorSpec) -> TensorSpec:
            return spec.expand(*batch, *spec.shape)

        obs = {
            "observation": batched(self._observation_leaf_spec()),
            "step_count": Unbounded(shape=(*batch, 1), dtype=torch.int64, device=dev),
        }
        if self.ground_truth:
            obs["state"] = batched(self._state_leaf_spec())
            if self.is_discrete:
                # Probabilities; Unbounded because exp(log-posterior) may exceed 1 by an ulp.
                obs["exact_belief"] = Unbounded(shape=(*batch, self.n_states), dtype=torch.float32, device=dev)
        self.observation_spec = Composite(obs, shape=batch, device=dev)
        self.action_spec = batched(self._action_leaf_spec())
        self.reward_spec = Unbounded(shape=(*batch, 1), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            {key: Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=dev)
             for key in ("done", "terminated", "truncated")},
            shape=batch, device=dev,
        )
        # Cached for the cheap action check on the hot path.
        spec = self.action_spec
        self._action_shape = spec.shape
        self._action_event_shape = self._action_leaf_spec().shape
        self._action_dtype = spec.dtype
        if isinstance(spec, Categorical):
            self._action_low, self._action_high = 0, spec.space.n - 1
        elif isinstance(spec, Bounded):
            low, high = spec.space.low, spec.space.high
            if not (bool((low == low.flatten()[0]).all()) and bool((high == high.flatten()[0]).all())):
                raise ValueError("action spec bounds must be the same for every element")
            self._action_low, self._action_high = float(low.flatten()[0]), float(high.flatten()[0])
        else:
            raise ValueError(f"action spec must be Categorical or Bounded, got {type(spec).__name__}")

    def _validate_action(self, action: Tensor | None) -> None:
        if action is None:
            raise ValueError(f"key 'action' is missing; expected {self._action_spec_text()}")
        if action.dtype != self._action_dtype or action.shape != self._action_shape:
            raise ValueError(
                f"key 'action' has dtype {action.dtype} and shape {tuple(action.shape)}; "
                f"expected {self._action_spec_text()}"
            )
        lo, hi = torch.aminmax(action)
        # "not (a <= b)" rather than "a > b" so that NaN actions are rejected too.
        if not (lo.item() >= self._action_low and hi.item() <= self._action_high):
            raise ValueError(
                f"key 'action' has values in [{lo.item()}, {hi.item()}]; expected {self._action_spec_text()}"
            )

    def _action_spec_text(self) -> str:
        return (f"{type(self.action_spec).__name__} spec, dtype {self._action_dtype}, shape "
                f"{tuple(self._action_shape)}, values in [{self._action_low}, {self._action_high}]")

    # ------------------------------------------------------------------ EnvBase API
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))

    def _initial(self) -> tuple[Tensor, Tensor, Tensor | None]:
        """Fresh (state, observation, belief) for every row, flat ``[N, ...]``."""
        state, observation = sample_start(self.model, self._n, self._generator)
        belief = None
        if self.ground_truth and self.is_discrete:
            _, belief, _ = exact_filter_step(self.model, None, observation)
        return state, observation, belief

    def _batched(self, value: Tensor) -> Tensor:
        """Flat ``[N, ...]`` → ``[*batch_size, ...]`` (a view)."""
        return value.reshape(self.batch_size + value.shape[1:])

    def _output(self, observation: Tensor, state: Tensor, belief: Tensor | None, step_count: Tensor) -> dict:
        truncated = self._batched(step_count >= self.horizon)
        out = {
            "observation": self._batched(observation),
            "step_count": self._batched(step_count),
            # Separate tensors: TorchRL may write done entries in place.
            "done": truncated.clone(),
            "terminated": torch.zeros_like(truncated),
            "truncated": truncated,
        }
        if self.ground_truth:
            out["state"] = self._batched(state)
            if belief is not None:
                out["exact_belief"] = self._batched(belief)
        return out

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        state, observation, belief = self._initial()
        step_count = torch.zeros(self._n, 1, dtype=torch.int64, device=self.device)
        if reset is not None and self._state is not None:
            rows = reset.reshape(self._n)
            if not bool(rows.all()):
                state = _where_rows(rows, state, self._state)
                observation = _where_rows(rows, observation, self._observation)
                step_count = _where_rows(rows, step_count, self._step_count)
                if belief is not None:
                    belief = _where_rows(rows, belief, self._belief)
        self._state, self._observation, self._belief, self._step_count = state, observation, belief, step_count
        return TensorDict(self._output(observation, state, belief, step_count), batch_size=self.batch_size,
                          device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        partial = tensordict.get("_step", None)
        if partial is not None and not bool(partial.all()):
            raise ValueError("key '_step': partial steps are not supported; step all rows")
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = tensordict.get("action", None)
        self._validate_action(action)
        action = action.reshape(self._n, *self._action_event_shape)
        state, prev_observation = self._state, self._observation
        reward = self._reward(state, action)
        next_state, observation = sample_step(self.model, state, prev_observation, action, self._generator)
        if self._belief is not None:
            _, self._belief, _ = exact_filter_step(self.model, self._belief, observation, prev_observation, action)
        step_count = self._step_count + 1
        self._state, self._observation, self._step_count = next_state, observation, step_count
        out = self._output(observation, next_state, self._belief, step_count)
        out["reward"] = self._batched(reward)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)


def _where_rows(rows: Tensor, new: Tensor, old: Tensor) -> Tensor:
    """``new`` on the rows where ``rows`` ``[N]`` is True, ``old`` elsewhere."""
    return torch.where(rows.reshape(rows.shape + (1,) * (new.ndim - 1)), new, old)
