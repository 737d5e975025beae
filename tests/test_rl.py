"""dbmm-rl end to end: training learns (PPO on the exact belief), every input and algorithm runs."""
import json

import pytest
import torch
from omegaconf import OmegaConf

from dbmm_rl.decisions.rl import PPOConfig, DQNConfig, RLConfig, load_policy, train


def _cfg(**over):
    cfg = OmegaConf.structured(RLConfig)
    cfg.env = {"name": "bridge"}
    cfg.rl = OmegaConf.structured(PPOConfig)
    cfg.update({"n_envs": 16, "iterations": 3, "eval_every": 3, "eval_trials": 200, "progress": False})
    for key, value in over.items():
        OmegaConf.update(cfg, key, value, force_add=True)
    return cfg


def test_ppo_on_exact_belief_learns(tmp_path):
    summary = train(_cfg(), tmp_path)
    rows = (tmp_path / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    first = dict(zip(header, rows[1].split(",")))
    last = dict(zip(header, rows[-1].split(",")))
    initial, final = float(first["eval_return"]), float(last["eval_return"])
    # the random initial policy lets the bridge fail (≈ −24 000); after 3 iterations it maintains
    # it (the optimum is ≈ −4 600 at γ = 0.95)
    assert initial < -15000
    assert final > -6000
    assert summary["env_steps"] == 3 * 16 * 100
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    policy, cfg = load_policy(tmp_path)
    assert cfg.belief == "exact"


@pytest.mark.parametrize("belief,algo", [("none", "ppo"), ("lstm", "ppo"), ("exact", "dqn")])
def test_every_input_runs(tmp_path, belief, algo):
    cfg = _cfg(iterations=1, eval_every=1, eval_trials=20, n_envs=4, belief=belief)
    if algo == "dqn":
        cfg.rl = OmegaConf.structured(DQNConfig)
        cfg.rl.updates_per_iteration = 5
    summary = train(cfg, tmp_path)
    assert summary["env_steps"] == 400
    assert json.loads((tmp_path / "summary.json").read_text())["env_steps"] == 400


def test_dbmm_input_and_learned_simulator(tmp_path):
    from dbmm_rl.model.dbmm import build_dbmm
    from dbmm_rl.records.io import save_model
    from envs import BridgeMaintenanceEnv

    dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                      n_observations=3, architecture="bayes_kappa", residual=False)
    dbmm.load_discrete_model(BridgeMaintenanceEnv(seed=0).model)
    save_model(dbmm, tmp_path / "model")
    for sim in ("true", "learned"):
        cfg = _cfg(belief="dbmm", sim=sim, dbmm_path=str(tmp_path / "model"), iterations=2, eval_every=2,
                   eval_trials=100, n_envs=16)
        if sim == "learned":
            # the benchmark's true states and its evaluation, each asked for by name
            cfg.learned.align_to, cfg.eval_env = "bridge", "bridge"
        cfg.learned.align_trials = 100
        summary = train(cfg, tmp_path / sim)
        # a DBMM holding the true model: both learn to maintain the bridge, evaluated in the true env
        assert summary["best_eval_return"] > -8000, sim


def test_bad_config():
    with pytest.raises(ValueError, match="belief"):
        train(_cfg(belief="oracle"), "/tmp/unused")
    with pytest.raises(ValueError, match="dbmm_path"):
        train(_cfg(belief="dbmm"), "/tmp/unused")
    with pytest.raises(ValueError, match="lstm"):
        cfg = _cfg(belief="lstm")
        cfg.rl = OmegaConf.structured(DQNConfig)
        train(cfg, "/tmp/unused")


def test_seeded_runs_reproduce_metrics(tmp_path):
    import csv

    def run(name):
        train(_cfg(iterations=2, eval_every=1, eval_trials=20, n_envs=4), tmp_path / name)
        with (tmp_path / name / "metrics.csv").open() as f:
            return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(f)]

    assert run("a") == run("b")


def _small_model(tmp_path, reward_model=None):
    """A fitted-model dir whose spaces differ from every benchmark: K=3, A=2, O=4."""
    from dbmm_rl.model.dbmm import build_dbmm
    from dbmm_rl.records.io import save_model

    torch.manual_seed(0)
    dbmm = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
                      n_observations=4, architecture="bayes_kappa", residual=False)
    meta = {"source": "dbmm-fit", "state_order": [2, 0, 1]}
    if reward_model is not None:
        meta["reward_model"] = reward_model
    save_model(dbmm, tmp_path / "model.pt", meta=meta)
    return tmp_path


def test_learned_simulator_of_a_fit_dir(tmp_path):
    fit = _small_model(tmp_path / "fit", reward_model=[[0.0, -1.0, -5.0], [-2.0, -2.0, -2.0]])
    cfg = _cfg(sim="learned", run=str(fit), horizon=12, iterations=1, eval_every=1, eval_trials=50, n_envs=4)
    summary = train(cfg, tmp_path / "run")
    header = (tmp_path / "run" / "metrics.csv").read_text().splitlines()[0].split(",")
    # evaluated in the learned simulator only: no benchmark was named
    assert "sim_return" in header and "eval_return" not in header
    assert "best_eval_return" not in summary and summary["env_steps"] == 4 * 12
    assert summary["config"]["belief"] == "dbmm" and summary["config"]["dbmm_path"] == str(fit)
    # the sim return is a discounted sum of the table's entries: between 12 steps of the worst
    # and of the best entry
    disc = sum(0.95 ** t for t in range(12))
    assert -5.0 * disc <= summary["final_score"] <= 0.0
    policy, saved = load_policy(tmp_path / "run")
    assert saved.sim == "learned"
    # dbmm-decide on records in the model's own spaces (4 observation levels, 2 actions)
    import pandas as pd

    import dbmm_rl

    records = pd.DataFrame({"trial": [0, 0, 0], "t": [0, 1, 2], "action": [1, 0, None], "observation": [3, None, 2]})
    out = dbmm_rl.recommend(dbmm_rl.load_policy(tmp_path / "run"), records)
    assert len(out) == 3 and set(out["action"]) <= {0, 1} and {"b_0", "b_1", "b_2"} <= set(out.columns)


def test_learned_simulator_needs_a_reward_model_and_a_horizon(tmp_path):
    from dbmm_rl.common.errors import UserError

    fit = _small_model(tmp_path / "fit")
    with pytest.raises(UserError, match="no reward model.*costs=FILE.*align_to"):
        train(_cfg(sim="learned", run=str(fit), horizon=5), tmp_path / "a")
    with pytest.raises(UserError, match="horizon: required"):
        train(_cfg(sim="learned", run=str(fit)), tmp_path / "b")
    with pytest.raises(UserError, match="run: .*sim=learned"):
        train(_cfg(run=str(fit)), tmp_path / "c")
    with pytest.raises(UserError, match="horizon: used with sim=learned only"):
        train(_cfg(horizon=5), tmp_path / "d")
    with pytest.raises(UserError, match="give one"):
        train(_cfg(sim="learned", run=str(fit), horizon=5, **{"learned.reward_table": [[0, 0, 0], [0, 0, 0]],
                                                               "learned.align_to": "bridge"}), tmp_path / "e")


def _true_dbmm_dir(tmp_path, env_name):
    from dbmm_rl.benchmarks.registry import discrete_env
    from dbmm_rl.model.dbmm import build_dbmm
    from dbmm_rl.records.io import save_model

    env = discrete_env(env_name, 1, 0)
    dbmm = build_dbmm(belief="categorical", n_states=env.n_states, n_actions=env.n_actions,
                      observation="categorical", n_observations=env.model.n_observations,
                      architecture="bayes_kappa", residual=False)
    dbmm.load_discrete_model(env.model)
    save_model(dbmm, tmp_path / "model.pt")
    return tmp_path / "model.pt"


def test_the_policy_input_is_the_posterior_belief(tmp_path):
    """The actor's features are td["posterior_belief"] (after o_t), not the prior or zeros."""
    from dbmm_rl.benchmarks.registry import discrete_env
    from dbmm_rl.decisions.rl import build_policy, load_frozen_dbmm, make_env

    cfg = _cfg(belief="dbmm", dbmm_path=str(_true_dbmm_dir(tmp_path, "bridge_noisy")))
    dbmm = load_frozen_dbmm(cfg.dbmm_path)
    env = make_env(discrete_env("bridge_noisy", 64, 0), "dbmm", dbmm)
    policy = build_policy(cfg, env)
    with torch.no_grad():
        td = env.rollout(20, policy.actor, break_when_any_done=False)
    post, prior = td["posterior_belief"], td["prior_belief"]
    assert torch.equal(td["features"], post)
    # the test can tell them apart: the posterior moves away from the prior and from zero
    assert (post - prior).abs().max() > 0.2 and post.abs().min() >= 0 and post.sum(-1).allclose(torch.ones(()))
    # the critic reads it too
    with torch.no_grad():
        policy.critic(td)
    assert torch.equal(td["critic_features"], post)


def test_ppo_on_the_dbmm_belief_beats_every_fixed_action(tmp_path):
    """Learning test on bridge_noisy (where no fixed action maintains the bridge): PPO on the
    DBMM belief, 3 iterations of 16 trials, against the best "always a" on the same evaluation
    trials (common random numbers), by a paired margin."""
    from dbmm_rl.benchmarks.registry import discrete_env
    from dbmm_rl.decisions.heuristics import ConstantPolicy
    from dbmm_rl.decisions.rl import evaluate_policy, load_frozen_dbmm, make_env

    cfg = _cfg(belief="dbmm", dbmm_path=str(_true_dbmm_dir(tmp_path, "bridge_noisy")), iterations=3,
               eval_every=3, eval_trials=200)
    cfg.env = {"name": "bridge_noisy"}
    train(cfg, tmp_path / "run")
    policy, _ = load_policy(tmp_path / "run" / "policy.pt")
    dbmm = load_frozen_dbmm(cfg.dbmm_path)

    def returns(actor):
        env = make_env(discrete_env("bridge_noisy", 200, cfg.eval_seed), "dbmm", dbmm)
        env.set_seed(cfg.eval_seed)
        return evaluate_policy(actor, env, cfg.gamma)["returns"]

    learned = returns(policy.actor)
    fixed = [returns(ConstantPolicy(a)) for a in range(4)]
    best = max(fixed, key=lambda r: float(r.mean()))
    diff = learned - best
    assert float(diff.mean()) > 3 * float(diff.std()) / len(diff) ** 0.5
    assert float(diff.mean()) > 0.3 * abs(float(best.mean()))


def test_learned_simulator_with_a_cost_file(tmp_path):
    """costs=FILE: the same reward table as dbmm-solve's (decisions/costs.py), in
    learned_model.json's state order; the fit's stored reward model is not used then."""
    import numpy as np

    from dbmm_rl.decisions.costs import reward_table_from_costs
    from dbmm_rl.decisions.learned_env import cost_file_table
    from dbmm_rl.decisions.rl import learned_reward_table, resolve
    from dbmm_rl.records.io import load_model

    fit = _small_model(tmp_path / "fit", reward_model=[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    costs = tmp_path / "costs.yaml"
    costs.write_text("step: 4\nactions: [0, 50]\nstates: [0, 10, 300]\n")
    dbmm = load_model(fit)
    expected = -(4 + np.array([[0, 50]]).T + np.array([[0, 10, 300]]))
    np.testing.assert_allclose(cost_file_table(costs, dbmm).numpy(), expected)
    np.testing.assert_allclose(reward_table_from_costs(costs, dbmm), expected)
    cfg = resolve(_cfg(sim="learned", run=str(fit), horizon=5, costs=str(costs)))
    np.testing.assert_allclose(learned_reward_table(cfg, dbmm).numpy(), expected)
    # without costs=, the fit's stored reward model
    cfg = resolve(_cfg(sim="learned", run=str(fit), horizon=5))
    assert float(learned_reward_table(cfg, dbmm).abs().max()) == 0.0
