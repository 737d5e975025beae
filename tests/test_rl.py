"""dbmm-rl end to end: training learns (PPO on the exact belief), every input and algorithm runs."""
import json

import pytest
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
