"""dbmm-solve run=FIT_DIR: the learned model's POMDP, its state order, cost files and reward models."""
import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from dbmm_rl.benchmarks.registry import get
from dbmm_rl.common.errors import UserError
from dbmm_rl.decisions.costs import reward_table
from dbmm_rl.decisions.solver import PBVIConfig, learned_pomdp_arrays, pomdp_arrays, solve_pomdp
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.records.io import save_model

SMALL = ["pbvi.max_beliefs=60", "pbvi.expansions=3", "pbvi.upper_sweeps=50", "pbvi.grid_points=5000",
         "pbvi.trials=0", "heuristics=false"]
PERM = [3, 0, 4, 1, 2]  # internal state i holds the true state PERM[i]


class _Permuted:
    """The noisy bridge's model with its states relabelled: internal i = true PERM[i]."""

    def __init__(self, model):
        p = torch.tensor(PERM)
        self.transition = model.transition[:, p][:, :, p]
        self.initial_belief = model.initial_belief[p]
        self._model = model

    def obs_loglik(self, observation, *args, **kwargs):
        return self._model.obs_loglik(observation)[..., torch.tensor(PERM)]


def _fit_dir(tmp_path, name, permuted=True, order=True, reward=None, env_name="bridge_noisy"):
    env = get(env_name).make_env(1, seed=0)
    dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                      n_observations=3, architecture="bayes_kappa", residual=False)
    dbmm.load_discrete_model(_Permuted(env.model) if permuted else env.model)
    meta = {"source": "test"}
    if order:
        # published state j (learned_model.json) is internal state order[j]: the true state j
        meta["state_order"] = [PERM.index(j) for j in range(5)] if permuted else list(range(5))
    if reward is not None:
        meta["reward_model"] = {"table": reward}
    run = tmp_path / name
    save_model(dbmm, run / "model.pt", meta=meta)
    return run


def _costs_file(tmp_path, arrays):
    """The noisy bridge's rewards as a cost file in the true state order."""
    path = tmp_path / "costs.yaml"
    path.write_text(yaml.safe_dump({"action_state": (-arrays.reward).tolist()}))
    return path


def _solve(tmp_path, overrides, out="solved"):
    from hydra import compose, initialize_config_dir

    from dbmm_rl.decisions.solve import CONF_DIR, solve

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("solve", overrides=[*SMALL, *overrides])
    return solve(cfg, tmp_path / out)


@pytest.fixture(scope="module")
def truth():
    arrays = pomdp_arrays(get("bridge_noisy").make_env(1, seed=0))
    cfg = PBVIConfig(max_beliefs=60, expansions=3, upper_sweeps=50, grid_points=5000, trials=0)
    return arrays, solve_pomdp(arrays, 0.95, cfg)


def test_learned_arrays_of_a_permuted_model_are_the_truth(tmp_path, truth):
    from dbmm_rl.records.io import load_model

    arrays, _ = truth
    dbmm = load_model(_fit_dir(tmp_path, "fit"))
    learned = learned_pomdp_arrays(dbmm, arrays.reward)
    assert np.abs(learned.transition - arrays.transition).max() < 1e-6
    assert np.abs(learned.observation - arrays.observation).max() < 1e-6
    assert np.abs(learned.initial_belief - arrays.initial_belief).max() < 1e-6


def test_solve_run_reproduces_the_benchmark_solution(tmp_path, truth):
    arrays, sol = truth
    costs = _costs_file(tmp_path, arrays)
    out = _solve(tmp_path, [f"run={_fit_dir(tmp_path, 'fit')}", f"costs={costs}"])
    assert out["lower"] == pytest.approx(sol.lower, rel=1e-6)
    assert out["upper"] == pytest.approx(sol.upper, rel=1e-6)
    assert out["model"].endswith("model.pt") and "cost file" in out["costs"]
    payload = torch.load(tmp_path / "solved" / "policy.pt", weights_only=True)
    assert payload["kind"] == "alpha_vectors" and payload["state_order"] == "learned_model.json"
    assert payload["model_path"].endswith("fit/model.pt") and payload["benchmark"] is None
    # the policy acts on beliefs in the published order: the same actions as the true solution's
    beliefs = np.random.default_rng(0).dirichlet(np.ones(5), 300)
    actions = payload["actions"].numpy()[(beliefs @ payload["alphas"].numpy().T).argmax(-1)]
    assert (actions == sol.action(beliefs)).mean() > 0.97


def test_state_order_is_honoured(tmp_path, truth):
    arrays, sol = truth
    costs = _costs_file(tmp_path, arrays)
    # without its state order the same model puts the costs on the wrong states
    wrong = _solve(tmp_path, [f"run={_fit_dir(tmp_path, 'fit', order=False)}", f"costs={costs}"], out="w")
    assert abs(wrong["lower"] - sol.lower) > 100


def test_solve_run_reads_the_fitted_reward_model(tmp_path, truth):
    arrays, sol = truth
    out = _solve(tmp_path, [f"run={_fit_dir(tmp_path, 'fit', reward=arrays.reward.tolist())}"])
    assert out["lower"] == pytest.approx(sol.lower, rel=1e-6)
    assert "reward model" in out["costs"]


def test_solve_run_errors(tmp_path):
    with pytest.raises(UserError, match="no reward model .* costs=FILE"):
        _solve(tmp_path, [f"run={_fit_dir(tmp_path, 'fit')}"])
    with pytest.raises(UserError, match="no fitted model"):
        _solve(tmp_path, [f"run={tmp_path / 'nothing'}"])
    gated = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                       n_observations=3, architecture="gated", hidden=8)
    save_model(gated, tmp_path / "gated" / "model.pt", meta={"reward_model": {"table": np.zeros((4, 5)).tolist()}})
    with pytest.raises(UserError, match=r"dbmm-rl sim=learned run=FIT_DIR"):
        _solve(tmp_path, [f"run={tmp_path / 'gated'}"])
    gaussian = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", obs_dim=1,
                          architecture="mlp", hidden=8)
    save_model(gaussian, tmp_path / "gauss" / "model.pt")
    with pytest.raises(UserError, match=r"categorical beliefs.*dbmm-rl sim=learned run=FIT_DIR"):
        _solve(tmp_path, [f"run={tmp_path / 'gauss'}", f"costs={tmp_path / 'c.yaml'}"])


@pytest.mark.parametrize("costs, message", [
    ({"actions": [0, 1]}, r"'actions' = \[0, 1\]: expected a list of 4 numbers \(one per action\)"),
    ({"states": [0, 0, 0, 0, "x"]}, r"'states\[4\]' = 'x': expected a finite number"),
    ({"state": [0] * 5}, r"unknown key 'state'; expected keys among step, actions, states"),
    ({"states": [0] * 5, "observations": [0] * 3}, r"'states' or 'observations', not both"),
    ({}, r"no costs given"),
    ({"step": True}, r"'step' = True: expected a finite number"),
    ({"action_state": [[0] * 5] * 3}, r"'action_state' = .*: expected 4 rows"),
])
def test_cost_file_errors_name_the_key(costs, message):
    with pytest.raises(UserError, match=message):
        reward_table(costs, 4, 5, np.full((5, 3), 1 / 3))


def test_observation_costs_go_through_kappa():
    kappa = np.array([[0.8, 0.2, 0.0], [0.1, 0.6, 0.3], [0.0, 0.0, 1.0]])
    table = reward_table({"step": 4, "actions": [0, 50], "observations": [0, 10, 100]}, 2, 3, kappa)
    state_cost = kappa @ np.array([0, 10, 100])
    assert np.allclose(table, -(4 + np.array([0, 50])[:, None] + state_cost[None]))
    assert json.dumps(table.tolist())


def test_ensemble_values_members_and_robust_policy(tmp_path, truth):
    import shutil

    arrays, sol = truth
    costs = _costs_file(tmp_path, arrays)
    fit = _fit_dir(tmp_path, "fit")
    # two members holding the fit's model (one with other labels), one the plain bridge: inspections
    # far more reliable there, a different world for the fit's policy
    shutil.copytree(fit, fit / "members" / "0")
    _fit_dir(tmp_path, "m1", permuted=False)
    shutil.copytree(tmp_path / "m1", fit / "members" / "1")
    _fit_dir(tmp_path, "m2", permuted=False, env_name="bridge")
    shutil.copytree(tmp_path / "m2", fit / "members" / "2")
    out = _solve(tmp_path, [f"run={fit}", f"costs={costs}", "ensemble.trials=1000", "ensemble.steps=150",
                            "ensemble.robust_seconds=5"], out="ens")
    ens = out["ensemble"]
    assert len(ens["members"]) == 3
    single = ens["single_fit_policy"]
    # members 0 and 1 are the fit's own model: its policy's value there lies between the bounds
    for value, se in zip(single["values"][:2], single["standard_errors"][:2]):
        assert sol.lower - 4 * se <= value <= sol.upper + 4 * se
    # on the plain bridge the same policy earns something else, and at most the member's optimum
    plain = json.loads((tmp_path / "ens" / "members" / "2" / "solution.json").read_text())
    assert abs(single["values"][2] - single["values"][0]) > 4 * (single["standard_errors"][0] + single["standard_errors"][2])
    assert single["values"][2] <= plain["upper"] + 4 * single["standard_errors"][2]
    assert single["worst"] == min(single["values"]) and single["mean"] == pytest.approx(np.mean(single["values"]))
    robust = ens["robust_policy"]
    assert robust["lower"] <= robust["upper"]
    # the upper bound is the tighter of the mixture's own and the members' mean upper bound (knowing
    # the member can only help); it bounds what the robust policy earns on average over the members
    uppers = [json.loads((tmp_path / "ens" / "members" / str(i) / "solution.json").read_text())["upper"]
              for i in range(3)]
    assert robust["members_informed_upper"] == pytest.approx(np.mean(uppers))
    assert robust["members_informed_upper"] < robust["mixture_upper"]  # here the members' bound is the tighter
    assert robust["upper"] == pytest.approx(min(robust["mixture_upper"], np.mean(uppers)))
    assert robust["mean"] <= robust["upper"] + 4 * max(robust["standard_errors"])
    # the robust policy does at least about as well on average as the single fit's
    assert robust["mean"] >= single["mean"] - 4 * max(single["standard_errors"]) - 0.02 * abs(sol.lower)
    for i in range(2):
        member = json.loads((tmp_path / "ens" / "members" / str(i) / "solution.json").read_text())
        assert member["lower"] == pytest.approx(sol.lower, rel=1e-6)
    payload = torch.load(tmp_path / "ens" / "robust" / "policy.pt", weights_only=True)
    assert payload["alphas"].shape[1] == 15
    _robust_policy_acts_on_the_joint_belief(tmp_path / "ens" / "robust", payload,
                                            [arrays, arrays, pomdp_arrays(get("bridge").make_env(1, seed=0))])


def _joint_belief_by_enumeration(worlds, obs, act, seen):
    """p(member, s_t | o_0..o_t, a) by summing over every member and state path (members equally likely)."""
    import itertools

    out = []
    for t in range(len(obs)):
        blocks = []
        for w in worlds:
            b = np.zeros(w.n_states)
            for path in itertools.product(range(w.n_states), repeat=t + 1):
                p = w.initial_belief[path[0]] * (w.first_observation[path[0], obs[0]] if seen[0] else 1.0)
                for u in range(1, t + 1):
                    p *= w.transition[act[u - 1], path[u - 1], path[u]]
                    p *= w.observation[act[u - 1], path[u], obs[u]] if seen[u] else 1.0
                b[path[-1]] += p / len(worlds)
            blocks.append(b)
        joint = np.concatenate(blocks)
        out.append(joint / joint.sum())
    return np.array(out)


def _robust_policy_acts_on_the_joint_belief(robust_dir, payload, worlds):
    import pandas as pd

    from dbmm_rl.decisions.policy import load_policy, recommend

    records = pd.DataFrame({"trial": ["a"] * 4 + ["b"] * 3, "t": [0, 1, 2, 3, 0, 1, 2],
                            "action": [0, 0, 1, None, 0, 3, None],
                            "observation": [0, 2, None, 2, 1, 2, 0]})
    out = recommend(load_policy(robust_dir), records)
    alphas, actions = payload["alphas"].numpy(), payload["actions"].numpy()
    for trial, rows in records.groupby("trial", sort=False):
        seen = rows["observation"].notna().to_numpy()
        obs = rows["observation"].fillna(0).astype(int).to_numpy()
        act = rows["action"].fillna(0).astype(int).to_numpy()
        brute = _joint_belief_by_enumeration(worlds, obs, act, seen)
        got = out[out.trial == trial]
        belief = got[[f"b_{k}" for k in range(15)]].to_numpy()
        assert np.abs(belief - brute).max() < 1e-6, trial
        assert (got["action"].to_numpy() == actions[(brute @ alphas.T).argmax(-1)]).all()
        assert np.allclose(got["value"].to_numpy(), (brute @ alphas.T).max(-1))


def test_cost_file_for_a_model_the_solver_refuses(tmp_path):
    from dbmm_rl.decisions.costs import reward_table_from_costs

    gated = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                       n_observations=3, architecture="gated", hidden=8)
    gated.meta = {"state_order": [4, 3, 2, 1, 0]}
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"step": 1, "states": [0, 10, 20, 30, 40]}))
    table = reward_table_from_costs(path, gated)
    assert np.allclose(table, -(1 + np.array([0, 10, 20, 30, 40]))[None].repeat(4, 0))


def test_posterior_ensemble_robust_policy_is_pbvi_on_the_posterior_mean_model(tmp_path, truth):
    import shutil

    from dbmm_rl import load_policy, recommend

    arrays, sol = truth
    costs = _costs_file(tmp_path, arrays)
    fit = _fit_dir(tmp_path, "fit", permuted=False)
    # members: the noisy bridge and the plain bridge (the same states); the posterior mean: the plain one
    shutil.copytree(fit, fit / "members" / "0")
    _fit_dir(tmp_path, "plain", permuted=False, env_name="bridge")
    shutil.copytree(tmp_path / "plain", fit / "members" / "1")
    shutil.copytree(tmp_path / "plain", fit / "posterior_mean")
    args = [f"run={fit}", f"costs={costs}", "ensemble.trials=500", "ensemble.steps=150", "ensemble.robust_seconds=2"]
    # a posterior_mean/ left beside bootstrap members (ensemble.json says which) is not theirs
    (fit / "ensemble.json").write_text(json.dumps({"n_members": 2, "members": []}))
    assert _solve(tmp_path, args, out="boot")["ensemble"]["robust_policy"]["method"] == "PBVI over the members' mixture"
    (fit / "ensemble.json").write_text(json.dumps({"n_members": 2, "kind": "posterior", "members": []}))
    out = _solve(tmp_path, args, out="ens")
    robust = out["ensemble"]["robust_policy"]
    assert robust["method"] == "PBVI on the posterior-mean model"
    # its bounds are those of the plain bridge's model with the noisy bridge's costs, solved alone
    plain = pomdp_arrays(get("bridge").make_env(1, seed=0))
    alone = solve_pomdp(dataclasses.replace(plain, reward=arrays.reward), 0.95,
                        PBVIConfig(max_beliefs=60, expansions=3, upper_sweeps=50, grid_points=5000, trials=0))
    # (the model file holds float32 probabilities)
    assert robust["lower"] == pytest.approx(alone.lower, rel=1e-6)
    assert robust["upper"] == pytest.approx(alone.upper, rel=1e-6)
    assert abs(alone.lower - sol.lower) > 0.01 * abs(sol.lower)  # not the fit's own model
    # it acts on the posterior-mean model's own belief (5 states), through load_policy/recommend
    policy = load_policy(tmp_path / "ens" / "robust")
    assert policy.n_states == 5
    records = pd.DataFrame({"trial": [0, 0, 0], "t": [0, 1, 2], "observation": [0, 2, 2], "action": [0, 0, None]})
    rec = recommend(policy, records)
    b = rec[[f"b_{k}" for k in range(5)]].to_numpy()
    want = plain.initial_belief * plain.first_observation[:, 0]
    want /= want.sum()
    np.testing.assert_allclose(b[0], want, atol=1e-6)
    assert list(rec["action"]) == list(alone.actions[(b @ alone.alphas.T).argmax(-1)])
    # 'agree': how many members' own policies (solve dir members/<i>/) choose the same action
    own = [recommend(load_policy(tmp_path / "ens" / "members" / str(i)), records)["action"] for i in range(2)]
    assert list(rec["agree"]) == [int(sum(a[j] == rec["action"][j] for a in own)) for j in range(3)]
