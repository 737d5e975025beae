"""PBVI / FIB solver against an exact, independent value iteration (tiger) and on the bridge."""
import numpy as np
import pytest
import torch

from dbmm_rl.decisions.solver import (AlphaVectorPolicy, FreudenthalGrid, PBVIConfig, POMDPArrays,
                                     fast_informed_bound, grid_upper, load_solution, pomdp_arrays, save_solution,
                                     solve_pomdp, tiger_pomdp)


GRID = np.linspace(0.0, 1.0, 20_001)


def _grid_value_iteration(arrays: POMDPArrays, gamma: float, tol: float = 1e-7) -> np.ndarray:
    """Value iteration for a 2-state POMDP on a fine grid of p = b(state 0), linear interpolation.

    Independent of the solver (no alpha vectors, no belief sampling). Linear interpolation of a
    convex function lies above it and the Bellman operator is monotone, so the fixed point is an
    upper approximation of V*, within (interpolation error) / (1 − γ) of it.
    """
    beliefs = np.stack([GRID, 1 - GRID], -1)  # [G, 2]
    value = np.zeros(len(GRID))
    while True:
        q = []
        for a in range(arrays.n_actions):
            pred = beliefs @ arrays.transition[a]  # [G, 2]
            total = beliefs @ arrays.reward[a]
            for o in range(arrays.n_observations):
                joint = pred * arrays.observation[a, :, o]
                p_o = joint.sum(-1)
                post = joint[:, 0] / np.maximum(p_o, 1e-300)
                total = total + gamma * p_o * np.interp(post, GRID, value)
            q.append(total)
        new = np.max(q, 0)
        if np.abs(new - value).max() < tol:
            return new
        value = new


@pytest.fixture(scope="module")
def tiger_exact():
    return _grid_value_iteration(tiger_pomdp(), 0.95)


@pytest.fixture(scope="module")
def tiger_solution():
    return solve_pomdp(tiger_pomdp(), 0.95, PBVIConfig(max_beliefs=200, expansions=20))


def test_reference_matches_literature(tiger_exact):
    # The tiger problem's optimal value at γ = 0.95 from the uniform belief is 19.37.
    assert np.interp(0.5, GRID, tiger_exact) == pytest.approx(19.37, abs=5e-3)


def test_tiger_bounds_bracket_the_exact_value(tiger_exact, tiger_solution):
    grid = np.linspace(0, 1, 201)
    beliefs = np.stack([grid, 1 - grid], -1)
    exact = np.interp(grid, GRID, tiger_exact)  # ≥ V*, and within ~1e-3 of it
    lower = tiger_solution.lower_value(beliefs)
    upper = tiger_solution.upper_value(beliefs)
    fib = (beliefs @ tiger_solution.fib.T).max(-1)
    assert (lower <= exact + 1e-9).all()
    assert (upper >= exact - 2e-3).all()
    assert (fib >= exact - 2e-3).all()
    v0 = np.interp(0.5, GRID, tiger_exact)
    assert tiger_solution.lower == pytest.approx(v0, abs=2e-3)
    assert tiger_solution.upper == pytest.approx(v0, abs=2e-3)
    # the upper bound is a real improvement on FIB, which is far off
    assert (fib @ [0.5, 0.5] if fib.ndim == 0 else np.interp(0.5, grid, fib)) > v0 + 10


def test_tiger_policy_listens_when_uncertain(tiger_solution):
    beliefs = np.array([[0.5, 0.5], [0.85, 0.15], [0.999, 0.001], [0.001, 0.999]])
    # listen (0) until confident; tiger left (state 0) → open right (2)
    assert tiger_solution.action(beliefs).tolist() == [0, 0, 2, 1]


def test_fib_is_a_fixed_point():
    arrays = tiger_pomdp()
    q = fast_informed_bound(arrays, 0.9)
    inner = np.einsum("ast,ato,bt->asob", arrays.transition, arrays.observation, q)
    assert np.allclose(q, arrays.reward + 0.9 * inner.max(-1).sum(-1), atol=1e-6)


@pytest.fixture(scope="module")
def bridge_solution():
    from envs import BridgeMaintenanceEnv

    return solve_pomdp(pomdp_arrays(BridgeMaintenanceEnv(seed=0)), 0.95,
                       PBVIConfig(max_beliefs=60, expansions=4, upper_sweeps=150))


def test_bridge_lower_below_upper_and_tight(bridge_solution):
    sol = bridge_solution
    assert sol.lower <= sol.upper
    assert (sol.upper - sol.lower) / abs(sol.lower) < 5e-3
    beliefs = np.random.default_rng(0).dirichlet(np.ones(5), 200)
    assert (sol.lower_value(beliefs) <= sol.upper_value(beliefs) + 1e-6).all()


def test_bridge_rewards_include_inspection():
    from envs import BridgeMaintenanceEnv

    arrays = pomdp_arrays(BridgeMaintenanceEnv(seed=0))
    assert arrays.reward[0].tolist() == [-4.0, -4.0, -4.0, -304.0, -2004.0]
    assert arrays.first_observation.shape == (5, 3)


def test_policy_acts_in_env_on_exact_belief(bridge_solution, tmp_path):
    from torchrl.envs import TransformedEnv

    from dbmm_rl.benchmarks.reference_filters import ExactBayesFilter
    from envs import BridgeMaintenanceEnv

    save_solution(bridge_solution, tmp_path)
    policy = load_solution(tmp_path)
    env = BridgeMaintenanceEnv(batch_size=(256,), seed=1)
    tenv = TransformedEnv(env, ExactBayesFilter(env.model))
    with torch.no_grad():
        td = tenv.rollout(100, policy, break_when_any_done=False)
    # the policy is greedy in its alpha vectors on the very belief the filter wrote
    expected = torch.from_numpy(bridge_solution.action(td["bayes_belief"].double().reshape(-1, 5).numpy()))
    assert torch.equal(td["action"].reshape(-1), expected)
    # Its value is at least the PBVI lower bound: with costs only, the 100-step return is above
    # the infinite-horizon value, so the Monte-Carlo mean must clear the bound (3 standard errors).
    discount = 0.95 ** torch.arange(100.0)
    ret = (td["next", "reward"][..., 0] * discount).sum(-1).double()
    assert ret.mean() > bridge_solution.lower - 3 * ret.std() / 16
    # and always doing nothing is far worse (the bridge fails and stays failed)
    nothing = tenv.rollout(100, AlphaVectorPolicy(torch.zeros(1, 5), torch.zeros(1, dtype=torch.long)),
                           break_when_any_done=False)
    assert (nothing["next", "reward"][..., 0] * discount).sum(-1).mean() < 2 * bridge_solution.lower


def test_bad_inputs():
    from envs import RailwayMaintenanceEnv

    with pytest.raises(ValueError, match="gamma"):
        solve_pomdp(tiger_pomdp(), 1.0)
    with pytest.raises(ValueError, match="railway"):
        pomdp_arrays(RailwayMaintenanceEnv(seed=0))
    with pytest.raises(ValueError, match="max_beliefs"):
        PBVIConfig(max_beliefs=0)
    with pytest.raises(ValueError, match="alphas"):
        AlphaVectorPolicy(torch.zeros(3, 2), torch.zeros(2, dtype=torch.long))


def test_solve_app_writes_solution(tmp_path):
    import json

    from hydra import compose, initialize_config_dir

    from dbmm_rl.decisions.solve import CONF_DIR, solve

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("solve", overrides=["env=bridge", "gamma=0.9", "pbvi.max_beliefs=30", "pbvi.expansions=3",
                                          "pbvi.upper_sweeps=50", "pbvi.grid_points=2000", "heuristics=false"])
        railway = compose("solve", overrides=["env=railway"])
    summary = solve(cfg, tmp_path)
    saved = json.loads((tmp_path / "solution.json").read_text())
    assert saved["gamma"] == 0.9 and saved["belief"] == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert saved["lower"] <= saved["upper"] and summary["lower"] == saved["lower"]
    assert load_solution(tmp_path).alphas.shape[1] == 5
    with pytest.raises(ValueError, match="railway"):
        solve(railway, tmp_path / "r")


def test_freudenthal_interpolation_is_exact_and_convex():
    grid = FreudenthalGrid(5, 7)
    assert len(grid.beliefs) == FreudenthalGrid.size(5, 7) == 330
    rng = np.random.default_rng(0)
    beliefs = np.concatenate([rng.dirichlet(np.ones(5), 500), np.eye(5), grid.beliefs[:20]])
    index, weights = grid.interpolate(beliefs)
    assert (weights >= 0).all() and np.allclose(weights.sum(1), 1)
    assert np.allclose(np.einsum("ns,nst->nt", weights, grid.beliefs[index]), beliefs, atol=1e-12)
    # a linear function is reproduced; a convex one is over-estimated
    c = rng.normal(size=5)
    assert np.allclose(grid.value(beliefs, grid.beliefs @ c), beliefs @ c)
    alphas = rng.normal(size=(5, 4))
    convex_at_grid = (grid.beliefs @ alphas).max(-1)
    interpolated = grid.value(beliefs, convex_at_grid)
    assert (interpolated >= (beliefs @ alphas).max(-1) - 1e-12).all()
    assert (interpolated > (beliefs @ alphas).max(-1) + 1e-3).any()


def test_grid_upper_bound_brackets_tiger(tiger_exact):
    arrays = tiger_pomdp()
    grid = FreudenthalGrid(2, 200)
    q = fast_informed_bound(arrays, 0.95)
    values = grid_upper(arrays, 0.95, grid, (grid.beliefs @ q.T).max(-1))
    p = grid.beliefs[:, 0]
    # above the (upper-approximate) fine-grid reference minus its ~1e-3 error, and close to it
    reference = np.interp(p, GRID, tiger_exact)
    assert (values >= reference - 5e-3).all()
    assert np.abs(values - reference).max() < 0.2


GAP_COARSE = 0.02  # resolution 23 and 20 trials; the default (resolution 41) reaches 0.22 %


@pytest.fixture(scope="module")
def noisy_arrays():
    from dbmm_rl.benchmarks.registry import get

    return pomdp_arrays(get("bridge_noisy").make_env(1, seed=0))


def _policy_returns(arrays, solution, trials=4000, steps=300, seed=0):
    """Discounted returns of the alpha-vector policy on the exact belief (NumPy simulation)."""
    rng = np.random.default_rng(seed)

    def draw(p):
        return (rng.random((len(p), 1)) > p.cumsum(1)).sum(1).clip(max=p.shape[1] - 1)

    s = draw(np.broadcast_to(arrays.initial_belief, (trials, arrays.n_states)))
    o = draw(arrays.first_observation[s])
    b = arrays.initial_belief[None] * arrays.first_observation[:, o].T
    b /= b.sum(1, keepdims=True)
    ret = np.zeros(trials)
    for t in range(steps):
        a = solution.action(b)
        ret += 0.95 ** t * arrays.reward[a, s]
        s = draw(arrays.transition[a, s])
        o = draw(arrays.observation[a, s])
        b = np.einsum("ns,nst->nt", b, arrays.transition[a]) * arrays.observation[a, :, o]
        b /= b.sum(1, keepdims=True)
    return ret


def test_noisy_bridge_bounds_bracket_the_policy_value(noisy_arrays):
    # the published figures: lower -9225.8, upper -9199.3; a coarse grid here keeps it quick
    sol = solve_pomdp(noisy_arrays, 0.95, PBVIConfig(max_beliefs=100, expansions=3, grid_points=20_000,
                                                     trials=20, upper_sweeps=50))
    assert sol.stats["grid_resolution"] == 23
    assert sol.lower == pytest.approx(-9225.8, abs=1.0)
    assert sol.lower <= sol.upper
    assert (sol.upper - sol.lower) / abs(sol.lower) < GAP_COARSE
    fib = (sol.belief @ sol.fib.T).max()
    assert sol.upper < fib - 500  # the grid and sawtooth tighten the fast informed bound a lot
    ret = _policy_returns(noisy_arrays, sol)
    se = ret.std() / np.sqrt(len(ret))
    # the policy's value lies between the bounds (it is at most V* ≤ upper, at least lower)
    assert sol.lower - 4 * se <= ret.mean() <= sol.upper + 4 * se
