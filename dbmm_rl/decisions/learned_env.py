"""`LearnedPOMDPEnv`: a trained DBMM as a simulator, for training policies without the true env.

A categorical DBMM is a generative POMDP model over K learned states: b̃_0 (initial prior),
T_ω (belief transition, applied to a point mass it gives p(k' | k, a)) and κ (observation law
p(o | k[, a_{t-1}, o_{t-1}])). The env samples exactly as :meth:`DBMM.generate` does in its
``"state"`` mode: k_0 ~ b̃_0, o_0 ~ κ(k_0); at each step the reward of (a_t, k_t), then
k_{t+1} ~ T_ω(δ(k_t), a_t), o_{t+1} ~ κ(k_{t+1}, a_t, o_t). Same step order as the benchmark envs.

Rewards come from a reward table over the *learned* states ``[A, K]``, in the state order of
the fit's ``learned_model.json`` (the order ``dbmm-filter`` and ``dbmm-decide`` report beliefs
in; a fitted model records it as ``meta["state_order"]``), and the env's ``state`` key uses the
same order. A learned state is only defined up to a permutation (and may mix true states), so
the table has to be expressed in the learned states: the fit's reward model, a cost file, the
user's table, or — a benchmark device, asked for by name — :func:`aligned_reward_table`, which
fits it to a benchmark's true reward table ``[A, S]`` on simulated trials of that benchmark
(least squares of the true reward on the DBMM's filtered belief, so the belief-expected reward
matches the true one).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dbmm_rl.benchmarks.registry import discrete_env

__all__ = ["LearnedPOMDPEnv", "aligned_reward_table", "reward_table_for", "json_state_order"]


def json_state_order(dbmm) -> list[int] | None:
    """``learned_model.json``'s state order of a fitted DBMM: its state j is the DBMM's internal
    state ``order[j]`` (``None``: the two orders are the same)."""
    order = (getattr(dbmm, "meta", None) or {}).get("state_order")
    if order is None or list(order) == list(range(len(order))):
        return None
    n = int(dbmm.family.n_states)
    if sorted(int(k) for k in order) != list(range(n)):
        raise ValueError(f"model meta 'state_order' = {list(order)!r}: expected a permutation of 0..{n - 1}")
    return [int(k) for k in order]


class LearnedPOMDPEnv(EnvBase):
    """``N`` parallel trials sampled from a categorical DBMM.

    Args:
        dbmm: a trained :class:`~dbmm_rl.model.dbmm.DBMM` with a categorical belief and discrete actions
            (used frozen, under ``no_grad``).
        reward_table: ``[A, K]`` reward of taking a in learned state k, k in the state order of
            ``learned_model.json`` (``dbmm.meta["state_order"]``; the DBMM's own order without it).
        horizon: steps per trial (flagged ``truncated`` at the end, like the benchmark envs).
        batch_size: ``(N,)``.
        seed: seed of the env's generator.

    Keys: ``observation`` (the DBMM's observation type), ``action`` int64 ``[N]``, ``reward``
    ``[N, 1]``, ``state`` int64 ``[N]`` (the learned state, in ``learned_model.json``'s order),
    ``step_count``, ``done`` / ``terminated`` / ``truncated``.

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> dbmm = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
    ...                   n_observations=4)
    >>> env = LearnedPOMDPEnv(dbmm, torch.zeros(2, 3), horizon=5, batch_size=(2,), seed=0)
    >>> env.rollout(5).shape
    torch.Size([2, 5])
    """

    batch_locked = True

    def __init__(self, dbmm, reward_table, *, horizon: int, batch_size: int | tuple[int, ...] = (1,),
                 seed: int | None = None):
        if isinstance(batch_size, int):
            batch_size = (batch_size,)
        if not getattr(dbmm, "categorical", False):
            raise ValueError("dbmm: LearnedPOMDPEnv needs a categorical-belief DBMM (finite learned states)")
        action_input = dbmm.transition.module.action_input
        if not hasattr(action_input, "n"):
            raise ValueError("dbmm: LearnedPOMDPEnv needs discrete actions")
        self.n_actions, self.n_states = int(action_input.n), int(dbmm.family.n_states)
        table = torch.as_tensor(reward_table, dtype=torch.float32)
        if table.shape != (self.n_actions, self.n_states) or not torch.isfinite(table).all():
            raise ValueError(f"reward_table: expected finite [A={self.n_actions}, K={self.n_states}], "
                             f"got shape {tuple(table.shape)}")
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: expected a positive int, got {horizon!r}")
        super().__init__(device=torch.device("cpu"), batch_size=torch.Size(batch_size))
        self.dbmm = dbmm
        self.horizon = horizon
        self.reward_table = table
        # internal state i is learned_model.json's state rank[i]
        order = json_state_order(dbmm)
        self._rank = torch.arange(self.n_states) if order is None else torch.argsort(torch.tensor(order))
        self._internal_table = table[:, self._rank]
        self._kappa = dbmm.observation.module
        self._generator = torch.Generator()
        n = self.batch_size[0]
        if self._kappa.kind == "categorical":
            obs_spec = Categorical(self._kappa.n_params, shape=(n,), dtype=torch.int64)
        else:
            obs_spec = Unbounded(shape=(n, self._kappa.obs_dim), dtype=torch.float32)
        self.observation_spec = Composite(
            observation=obs_spec, state=Categorical(self.n_states, shape=(n,), dtype=torch.int64),
            step_count=Unbounded(shape=(n, 1), dtype=torch.int64), shape=(n,))
        self.action_spec = Categorical(self.n_actions, shape=(n,), dtype=torch.int64)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite({k: Categorical(2, shape=(n, 1), dtype=torch.bool)
                                    for k in ("done", "terminated", "truncated")}, shape=(n,))
        self._state = self._observation = self._step_count = None
        self.set_seed(int(torch.randint(0, 2**62, ()).item()) if seed is None else seed)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed))

    def _out(self, state, observation, step_count, reward=None) -> TensorDictBase:
        truncated = step_count >= self.horizon
        out = {"observation": observation, "state": self._rank[state], "step_count": step_count,
               "done": truncated.clone(), "terminated": torch.zeros_like(truncated), "truncated": truncated}
        if reward is not None:
            out["reward"] = reward
        return TensorDict(out, batch_size=self.batch_size)

    @torch.no_grad()
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        n, dbmm, g = self.batch_size[0], self.dbmm, self._generator
        state = dbmm.family.sample(dbmm.initial_prior((n,)), g)
        first = torch.ones(n, dtype=torch.bool)
        obs = self._kappa.sample(
            state, dbmm.placeholder_observation((n,)), dbmm.placeholder_action((n,)), first, generator=g
        )
        step_count = torch.zeros(n, 1, dtype=torch.int64)
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is not None and self._state is not None and not bool(reset.all()):
            rows = reset.reshape(n)
            state = torch.where(rows, state, self._state)
            obs = torch.where(rows.reshape(n, *([1] * (obs.ndim - 1))), obs, self._observation)
            step_count = torch.where(rows.unsqueeze(-1), step_count, self._step_count)
        self._state, self._observation, self._step_count = state, obs, step_count
        return self._out(state, obs, step_count)

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = tensordict.get("action")
        if action.dtype != torch.int64 or action.shape != self.batch_size or \
                not (int(action.min()) >= 0 and int(action.max()) < self.n_actions):
            raise ValueError(f"key 'action': expected int64 {tuple(self.batch_size)} in 0..{self.n_actions - 1}")
        dbmm, g, state = self.dbmm, self._generator, self._state
        reward = self._internal_table[action, state].unsqueeze(-1)
        prior = dbmm.transition.module.log_forward(dbmm.family.point_mass(state), None, action)[0]
        next_state = dbmm.family.sample(prior, g)
        first = torch.zeros(self.batch_size[0], dtype=torch.bool)
        obs = self._kappa.sample(next_state, self._observation, action, first, generator=g)
        self._state, self._observation = next_state, obs
        self._step_count = self._step_count + 1
        return self._out(next_state, obs, self._step_count, reward)


@torch.no_grad()
def aligned_reward_table(dbmm, env, true_reward: Tensor, trials: int = 500, seed: int = 0,
                         epsilon: float = 0.2) -> Tensor:
    """Reward table over learned states fitted to the true rewards: ``[A, K]``.

    For each action a, ``R(a, ·)`` is the least-squares solution of
    ``b^DBMM_{n,t} · R(a, ·) ≈ R_true(a, s_{n,t})`` over ``trials`` trials of ``env`` (a true env
    with ``batch_size=(trials,)``) run by the ε-do-nothing behaviour policy that collects the
    training data, with the DBMM filtering and the true states read from the env's ground
    truth. So the reward the agent expects under its learned belief matches the true expected
    reward; for a DBMM equal to the true model (up to a relabelling of the states) the
    solution is the true table (relabelled). Returned in ``learned_model.json``'s state order
    (see :func:`json_state_order`), the order :class:`LearnedPOMDPEnv` expects. Each entry is
    bounded to the range of the true rewards of its action: a learned state that mixes true
    ones cannot receive a reward outside the true range (which an agent in the simulator would
    exploit).
    """
    from torchrl.envs import TransformedEnv

    from dbmm_rl.model.filter import BeliefFilter
    from dbmm_rl.training.policies import EpsilonDoNothingPolicy

    if "state" not in getattr(env, "ground_truth_keys", ()):
        raise ValueError("env: aligning the reward table needs the true states: build the env with ground_truth=True")
    env.set_seed(seed)
    tenv = TransformedEnv(env, BeliefFilter(dbmm))
    policy = EpsilonDoNothingPolicy(env.action_spec, epsilon=epsilon, seed=seed)
    td = tenv.rollout(env.horizon, policy, break_when_any_done=False)
    belief = td["posterior_belief"].reshape(-1, dbmm.family.n_states).double()  # [M, K]
    state = td["state"].reshape(-1)
    target = true_reward.double()[:, state].T  # [M, A]
    from scipy.optimize import lsq_linear

    rows = []
    for a in range(target.shape[1]):
        low, high = float(true_reward[a].min()), float(true_reward[a].max())
        bounds = (low, high) if low < high else (-float("inf"), float("inf"))
        fit = lsq_linear(belief.numpy(), target[:, a].numpy(), bounds=bounds)
        rows.append(torch.from_numpy(fit.x))
    table = torch.stack(rows).float()  # [A, K], internal order
    order = json_state_order(dbmm)
    return table if order is None else table[:, order]


def reward_table_for(dbmm, align_to: str | None, table, trials: int, seed: int) -> Tensor:
    """The ``[A, K]`` table of ``sim=learned``: the user's (learned_model.json's state order), or
    fitted to the true rewards of the benchmark ``align_to`` through its true states."""
    if table is not None:
        return torch.as_tensor([list(row) for row in table], dtype=torch.float32)
    if align_to is None:
        raise ValueError("learned.align_to: name the benchmark whose true states the reward table is fitted to")
    env = discrete_env(align_to, trials, seed, ground_truth=True)
    return aligned_reward_table(dbmm, env, env.reward_table(), trials=trials, seed=seed)


def fitted_reward_table(dbmm, model_path=None) -> Tensor | None:
    """The reward model ``R[a, k]`` stored with a fit (learned_model.json's state order), or ``None``.

    Read from the model's ``meta["reward_model"]``, else from the ``reward_model`` entry of the
    ``learned_model.json`` beside the model file.
    """
    import json
    from pathlib import Path

    table = (getattr(dbmm, "meta", None) or {}).get("reward_model")
    if table is None and model_path is not None:
        path = Path(model_path)
        learned = (path if path.is_dir() else path.parent) / "learned_model.json"
        if learned.is_file():
            table = json.loads(learned.read_text()).get("reward_model")
    if isinstance(table, dict):
        table = table.get("table", table.get("reward"))
    return None if table is None else torch.as_tensor(table, dtype=torch.float32)


def cost_file_table(path, dbmm) -> Tensor:
    """The ``[A, K]`` reward table of a cost file (the format of ``dbmm-solve costs=``)."""
    try:
        from dbmm_rl.decisions.costs import reward_table_from_costs
    except ImportError:
        raise ValueError("costs: cost files are not supported by this installation") from None
    return torch.as_tensor(reward_table_from_costs(path, dbmm), dtype=torch.float32)
