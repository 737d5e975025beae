"""Simple maintenance rules to compare learned and optimal policies against.

* :class:`ConstantPolicy` — always the same action (``0``: do nothing);
* :class:`PeriodicPolicy` — a repair action every ``period`` steps, otherwise do nothing;
* :class:`ThresholdPolicy` — a repair action whenever the belief's probability of the failed
  state exceeds ``threshold``.

All are TensorDict modules writing int64 ``action`` ``[*batch]``.
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["ConstantPolicy", "PeriodicPolicy", "ThresholdPolicy", "mdp_value", "last_inspection_values",
           "last_two_inspections_values", "periodic_value", "all_rules", "best_heuristics"]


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


# ------------------------------------------------- exact values of rules on a known POMDP
# Each rule below makes the POMDP a Markov chain on (state, rule memory); its discounted value
# is one linear solve, V = (I − γ M)^{-1} r, exact for the infinite horizon. Conventions as in
# :mod:`dbmm_rl.decisions.solver`: reward of (a, s), then s' ~ P_a[s], then o' ~ Z_a[s'];
# the first decision follows o_0 ~ first_observation[s_0].


def _first_joint(arrays) -> np.ndarray:
    """``[S, O]`` joint law of (s_0, o_0)."""
    first = arrays.first_observation
    if first is None:
        raise ValueError("arrays: rules on inspections need the observation emitted at reset "
                         "(first_observation)")
    return arrays.initial_belief[:, None] * first


def mdp_value(arrays, gamma: float, tol: float = 1e-10) -> float:
    """Value at the start of the fully observed MDP (the state seen every step): an upper bound.

    >>> from dbmm_rl.decisions.solver import tiger_pomdp
    >>> round(mdp_value(tiger_pomdp(), 0.95), 6)  # open the right door every step
    200.0
    """
    v = np.zeros(arrays.n_states)
    while True:
        new = (arrays.reward + gamma * arrays.transition @ v).max(0)
        if np.abs(new - v).max() < tol:
            return float(arrays.initial_belief @ new)
        v = new


def last_inspection_values(arrays, gamma: float, rules: np.ndarray) -> np.ndarray:
    """Values ``[R]`` of rules ``[R, O]`` (int: the action after each last observation).

    The chain is (s_t, o_t); a_t = rule[o_t].
    """
    s_n, o_n = arrays.n_states, arrays.n_observations
    t, z, r = arrays.transition, arrays.observation, arrays.reward
    # M[(s, o) -> (s', o')] under action a: P_a[s, s'] Z_a[s', o'] (independent of o)
    step = np.einsum("ast,atp->astp", t, z).reshape(arrays.n_actions, s_n, s_n * o_n)  # [A, S, S'O']
    start = _first_joint(arrays).reshape(-1)  # (s, o) flattened s-major
    out = np.empty(len(rules))
    eye = np.eye(s_n * o_n)
    for i, rule in enumerate(np.asarray(rules)):
        act = np.broadcast_to(rule[None, :], (s_n, o_n)).reshape(-1)  # action per (s, o)
        states = np.repeat(np.arange(s_n), o_n)
        m = step[act, states]  # [SO, S'O']
        reward = r[act, states]
        out[i] = start @ np.linalg.solve(eye - gamma * m, reward)
    return out


def last_two_inspections_values(arrays, gamma: float, rules: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Values ``[R]`` of rules ``[R, O, O]``: a_t = rule[o_{t−1}, o_t] (at t = 0, o_{−1} := o_0).

    The chain is (s_t, o_{t−1}, o_t); the linear systems are solved in batches.
    """
    s_n, o_n, a_n = arrays.n_states, arrays.n_observations, arrays.n_actions
    t, z, r = arrays.transition, arrays.observation, arrays.reward
    n = s_n * o_n * o_n
    states = np.repeat(np.arange(s_n), o_n * o_n)
    prev = np.tile(np.repeat(np.arange(o_n), o_n), s_n)
    cur = np.tile(np.arange(o_n), s_n * o_n)
    start = np.zeros(n)
    joint = _first_joint(arrays)
    for s in range(s_n):
        for o in range(o_n):
            start[s * o_n * o_n + o * o_n + o] = joint[s, o]
    # transition of the chain under action a from index i = (s, p, o) to (s', o, o')
    blocks = np.zeros((a_n, n, n))
    for i in range(n):
        for s2 in range(s_n):
            for o2 in range(o_n):
                j = s2 * o_n * o_n + cur[i] * o_n + o2
                blocks[:, i, j] = t[:, states[i], s2] * z[:, s2, o2]
    rules = np.asarray(rules).reshape(len(rules), o_n * o_n)
    eye = np.eye(n)
    out = np.empty(len(rules))
    for lo in range(0, len(rules), chunk):
        rr = rules[lo:lo + chunk]
        act = rr[:, prev * o_n + cur]  # [B, n]
        m = blocks[act, np.arange(n)[None, :]]  # [B, n, n]
        reward = r[act, states[None, :]]  # [B, n]
        v = np.linalg.solve(eye[None] - gamma * m, reward[..., None])[..., 0]
        out[lo:lo + chunk] = v @ start
    return out


def periodic_value(arrays, gamma: float, period: int, action: int, idle: int = 0) -> float:
    """Value of :class:`PeriodicPolicy`: ``action`` at steps t with (t + 1) % period == 0, else ``idle``.

    The chain is (s_t, t mod period).
    """
    s_n = arrays.n_states
    n = s_n * period
    m = np.zeros((n, n))
    reward = np.zeros(n)
    for phase in range(period):
        a = action if (phase + 1) % period == 0 else idle
        nxt = (phase + 1) % period
        rows = np.arange(s_n) * period + phase
        m[np.ix_(rows, np.arange(s_n) * period + nxt)] = arrays.transition[a]
        reward[rows] = arrays.reward[a]
    v = np.linalg.solve(np.eye(n) - gamma * m, reward)
    return float(arrays.initial_belief @ v[np.arange(s_n) * period])


def all_rules(n_actions: int, n_inputs: int) -> np.ndarray:
    """Every map of ``n_inputs`` cases to actions: ``[n_actions ** n_inputs, n_inputs]``."""
    grids = np.meshgrid(*[np.arange(n_actions)] * n_inputs, indexing="ij")
    return np.stack([g.reshape(-1) for g in grids], -1)


def best_heuristics(arrays, gamma: float, max_period: int = 60, max_rules: int = 300_000) -> dict:
    """The best rule of each family, by exact evaluation, and the fully observed MDP's value.

    Returns ``{"last_inspection": {"value", "rule" [O]}, "last_two_inspections": {"value",
    "rule" [O][O]} (only when A^(O²) ≤ max_rules), "periodic": {"value", "period", "action", "idle"}
    (``action`` every ``period`` steps, ``idle`` otherwise),
    "mdp": {"value"}}``.

    >>> from dbmm_rl.decisions.solver import tiger_pomdp
    >>> import dataclasses
    >>> tiger = dataclasses.replace(tiger_pomdp(), first_observation=np.full((2, 2), 0.5))
    >>> h = best_heuristics(tiger, 0.95, max_period=3)
    >>> h["last_inspection"]["rule"], round(h["mdp"]["value"], 1)
    ([0, 0], 200.0)
    """
    a_n, o_n = arrays.n_actions, arrays.n_observations
    out: dict = {"mdp": {"value": mdp_value(arrays, gamma)}}
    if arrays.first_observation is not None:
        rules = all_rules(a_n, o_n)
        values = last_inspection_values(arrays, gamma, rules)
        best = int(values.argmax())
        out["last_inspection"] = {"value": float(values[best]), "rule": rules[best].tolist()}
        if a_n ** (o_n * o_n) <= max_rules:
            rules = all_rules(a_n, o_n * o_n)
            values = last_two_inspections_values(arrays, gamma, rules)
            best = int(values.argmax())
            out["last_two_inspections"] = {"value": float(values[best]),
                                           "rule": rules[best].reshape(o_n, o_n).tolist()}
    best_periodic = None
    for period in range(1, max_period + 1):
        for action in range(a_n):
            for idle in range(a_n):
                if idle == action and period > 1:
                    continue  # the same as period 1
                value = periodic_value(arrays, gamma, period, action, idle)
                if best_periodic is None or value > best_periodic["value"]:
                    best_periodic = {"value": value, "period": period, "action": action, "idle": idle}
    if best_periodic is not None:
        out["periodic"] = best_periodic
    return out
