"""Exact values of inspection rules, periodic policies and the MDP against Monte-Carlo simulation."""
import dataclasses

import numpy as np
import pytest

from dbmm_rl.benchmarks.registry import get
from dbmm_rl.decisions.heuristics import (all_rules, best_heuristics, last_inspection_values,
                                          last_two_inspections_values, mdp_value, periodic_value)
from dbmm_rl.decisions.solver import PBVIConfig, pomdp_arrays, solve_pomdp

GAMMA = 0.95


@pytest.fixture(scope="module")
def noisy():
    return pomdp_arrays(get("bridge_noisy").make_env(1, seed=0))


def _simulate(arrays, choose, trials=20_000, steps=200, seed=0):
    """Discounted returns of ``choose(t, o_prev, o) -> actions`` by direct simulation (NumPy)."""
    rng = np.random.default_rng(seed)

    def draw(p):  # one categorical draw per row of p [N, K]
        return (rng.random((len(p), 1)) > p.cumsum(1)).sum(1).clip(max=p.shape[1] - 1)

    s = draw(np.broadcast_to(arrays.initial_belief, (trials, arrays.n_states)))
    o = draw(arrays.first_observation[s])
    prev = o.copy()
    ret = np.zeros(trials)
    for t in range(steps):
        a = choose(t, prev, o)
        ret += GAMMA ** t * arrays.reward[a, s]
        s = draw(arrays.transition[a, s])
        prev, o = o, draw(arrays.observation[a, s])
    return ret


def _close(exact, returns):
    se = returns.std() / np.sqrt(len(returns))
    assert abs(returns.mean() - exact) < 4 * se, (exact, returns.mean(), se)


def test_last_inspection_rule_matches_simulation(noisy):
    rule = np.array([1, 2, 3])
    exact = last_inspection_values(noisy, GAMMA, rule[None])[0]
    _close(exact, _simulate(noisy, lambda t, p, o: rule[o]))
    # another rule differs by far more than the Monte-Carlo error
    assert abs(last_inspection_values(noisy, GAMMA, np.array([[3, 2, 1]]))[0] - exact) > 100


def test_last_two_inspections_rule_matches_simulation(noisy):
    rule = np.array([[1, 2, 0], [2, 2, 3], [1, 2, 3]])
    exact = last_two_inspections_values(noisy, GAMMA, rule[None])[0]
    _close(exact, _simulate(noisy, lambda t, p, o: rule[p, o]))
    # a rule that ignores the previous inspection is the one-inspection rule
    flat = np.tile(np.array([1, 2, 3])[None], (3, 1))
    assert last_two_inspections_values(noisy, GAMMA, flat[None])[0] == pytest.approx(
        last_inspection_values(noisy, GAMMA, np.array([[1, 2, 3]]))[0], rel=1e-10)


def test_periodic_matches_simulation(noisy):
    exact = periodic_value(noisy, GAMMA, 5, action=3, idle=1)
    _close(exact, _simulate(noisy, lambda t, p, o: np.full(len(o), 3 if (t + 1) % 5 == 0 else 1)))


def test_mdp_value_is_the_pomdp_value_when_states_are_observed(noisy):
    # inspections that reveal the state: the POMDP is the MDP, and the solver's bounds meet it
    eye = np.broadcast_to(np.eye(noisy.n_states), (noisy.n_actions, noisy.n_states, noisy.n_states)).copy()
    observed = dataclasses.replace(noisy, observation=eye, first_observation=np.eye(noisy.n_states))
    sol = solve_pomdp(observed, GAMMA, PBVIConfig(max_beliefs=50, expansions=3, grid_points=2000))
    assert sol.lower == pytest.approx(mdp_value(observed, GAMMA), abs=1e-3)
    assert sol.upper == pytest.approx(mdp_value(observed, GAMMA), abs=1e-3)
    # with noisy inspections the MDP is strictly better than the POMDP's upper bound
    assert mdp_value(noisy, GAMMA) > solve_pomdp(noisy, GAMMA, PBVIConfig(max_beliefs=30, expansions=2,
                                                                         grid_points=2000, trials=0)).upper


def test_best_rules_are_the_best_of_all(noisy):
    h = best_heuristics(noisy, GAMMA, max_period=8, max_rules=0)  # the 4^9 two-inspection rules: too slow here
    rules = all_rules(4, 3)
    assert h["last_inspection"]["value"] == pytest.approx(last_inspection_values(noisy, GAMMA, rules).max())
    assert h["last_inspection"]["rule"] == [1, 2, 3]
    assert "last_two_inspections" not in h
    assert (h["periodic"]["period"], h["periodic"]["action"], h["periodic"]["idle"]) == (5, 3, 1)
