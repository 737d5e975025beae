"""Costs in the user's terms: a cost file turned into the reward table ``R[a, k]`` of a fitted model.

A cost file (YAML, ``dbmm-solve costs=FILE``, ``dbmm-rl sim=learned costs=FILE``) states what each
step costs, in the units of the user (positive numbers are paid; the reward is −cost)::

    step: 4                          # paid every step (e.g. the inspection)
    actions: [0, 5, 25, 1040]        # paid for each action, whatever the state
    states: [0, 0, 0, 300, 2000]     # paid in each learned state, in learned_model.json's order
    # or, instead of states: a cost per observation level, turned into state costs through κ,
    # c(k) = Σ_o κ(o | k) c(o) — e.g. "a 'poor' inspection means 300 of damage"
    # observations: [0, 100, 300]
    action_state: [[...], ...]       # optional: a full [A][K] table added to the rest

``cost(a, k) = step + actions[a] + states[k] + action_state[a][k]`` (absent terms are 0; at
least one term must be given). Every state index is the state order of ``learned_model.json``,
the one the filter's ``b_k`` columns and the policy use.

>>> table = reward_table({"step": 4, "actions": [0, 10], "observations": [0, 100]}, n_actions=2,
...                      n_states=2, observation_table=np.array([[0.9, 0.1], [0.2, 0.8]]))
>>> table.tolist()
[[-14.0, -84.0], [-24.0, -94.0]]
"""
from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dbmm_rl.common.errors import UserError

__all__ = ["COST_KEYS", "load_costs", "reward_table", "reward_table_from_costs", "describe_costs"]

COST_KEYS = ("step", "actions", "states", "observations", "action_state")


def load_costs(path: str | os.PathLike) -> dict[str, Any]:
    """The mapping in the YAML cost file ``path`` (``UserError`` if it is missing or not a mapping)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise UserError(f"costs: no cost file at {path}")
    try:
        costs = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise UserError(f"costs: {path} is not valid YAML ({str(err).splitlines()[0]})") from None
    if not isinstance(costs, Mapping):
        raise UserError(f"costs: {path} must hold a mapping with keys among {', '.join(COST_KEYS)}, "
                        f"got {type(costs).__name__}")
    return dict(costs)


def _number(value, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{where}: '{key}' = {value!r}: expected a finite number")
    return float(value)


def _vector(value, key: str, length: int, what: str, where: str) -> np.ndarray:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != length:
        raise UserError(f"{where}: '{key}' = {value!r}: expected a list of {length} numbers (one per {what})")
    return np.array([_number(v, f"{key}[{i}]", where) for i, v in enumerate(value)])


def reward_table(costs: Mapping[str, Any], n_actions: int, n_states: int,
                 observation_table: np.ndarray | None = None, where: str = "costs") -> np.ndarray:
    """The reward table ``[A, K]`` (= −cost) of the cost mapping ``costs`` (keys: module docstring).

    Args:
        costs: the cost file's mapping.
        n_actions, n_states: the model's sizes.
        observation_table: ``[K, O]`` κ(o | k) in learned_model.json's state order; needed for
            ``observations``.
        where: names the source in error messages (e.g. the file).

    Raises:
        UserError: naming the key, its value and what was expected.
    """
    unknown = [k for k in costs if k not in COST_KEYS]
    if unknown:
        raise UserError(f"{where}: unknown key {unknown[0]!r}; expected keys among {', '.join(COST_KEYS)}")
    if not any(k in costs for k in COST_KEYS):
        raise UserError(f"{where}: no costs given; expected at least one of {', '.join(COST_KEYS)}")
    if "states" in costs and "observations" in costs:
        raise UserError(f"{where}: give 'states' or 'observations', not both (observation-level costs "
                        "become state costs through κ)")
    cost = np.zeros((n_actions, n_states))
    if "step" in costs:
        cost += _number(costs["step"], "step", where)
    if "actions" in costs:
        cost += _vector(costs["actions"], "actions", n_actions, "action", where)[:, None]
    if "states" in costs:
        cost += _vector(costs["states"], "states", n_states, "learned state, in learned_model.json's order",
                        where)[None, :]
    if "observations" in costs:
        if observation_table is None:
            raise UserError(f"{where}: 'observations' needs a model with a categorical observation law κ")
        n_obs = observation_table.shape[1]
        per_obs = _vector(costs["observations"], "observations", n_obs, "observation level", where)
        cost += (observation_table @ per_obs)[None, :]
    if "action_state" in costs:
        rows = costs["action_state"]
        if isinstance(rows, (str, bytes)) or not isinstance(rows, Sequence) or len(rows) != n_actions:
            raise UserError(f"{where}: 'action_state' = {rows!r}: expected {n_actions} rows (one per action) "
                            f"of {n_states} numbers (one per learned state)")
        cost += np.stack([_vector(row, f"action_state[{a}]", n_states, "learned state", where)
                          for a, row in enumerate(rows)])
    return -cost


def describe_costs(path: str | os.PathLike) -> str:
    """One line naming the cost file for ``solution.json``."""
    return f"cost file {Path(path).resolve()}"


def reward_table_from_costs(path: str | os.PathLike, dbmm) -> np.ndarray:
    """The reward table ``[A, K]`` of the cost file ``path`` for the fitted model ``dbmm``, in
    learned_model.json's state order (any categorical-belief model: also those the solver refuses,
    for ``dbmm-rl sim=learned``)."""
    from dbmm_rl.records.fit import learned_model

    if not dbmm.categorical:
        raise UserError(f"costs {path}: per-state costs need a model with discrete (categorical) states")
    n_actions = dbmm.spaces().get("n_actions")
    if n_actions is None:
        raise UserError(f"costs {path}: a cost file needs discrete actions")
    k = dbmm.family.n_states
    order = list((getattr(dbmm, "meta", None) or {}).get("state_order") or range(k))
    observation = learned_model(dbmm, order)["observation"]
    table = (np.asarray(observation["probabilities"], dtype=np.float64)
             if observation.get("kind") == "categorical" and "probabilities" in observation else None)
    return reward_table(load_costs(path), n_actions, k, table, where=f"costs {path}")
