"""Config validation (before any work) and builders from the composed Hydra config."""
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from dbmm_rl import config as C

CONF_DIR = str((__import__("pathlib").Path(__file__).parents[1] / "conf").resolve())


def _compose(*overrides):
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose("config", overrides=list(overrides))


@pytest.mark.parametrize("env", ["bridge", "continuous", "railway"])
def test_defaults_validate(env):
    cfg = _compose(f"env={env}")
    C.validate_config(cfg)
    assert cfg.env.name == env
    assert cfg.loop.trials == 500 and cfg.loop.evaluations == 20


def test_env_files_retune_groups_and_cli_wins():
    cont = _compose("env=continuous")
    assert cont.loop.buffer == "newest" and cont.optim.lr_decay == 0.999 and cont.loss.estimator == "mc"
    assert cont.env.reference_filters.enkf.members == 1000 and cont.env.reference_filters.pf.particles == 10000
    bridge = _compose()
    assert bridge.loop.buffer == "all" and bridge.env.policy.name == "epsilon_do_nothing"
    assert bridge.env.policy.epsilon == 0.2
    assert _compose("env=continuous", "optim.lr_decay=1.0").optim.lr_decay == 1.0


@pytest.mark.parametrize("key, value, message", [
    ("env.name", "moon", r"'env.name' = 'moon' is not allowed; allowed: bridge, continuous, railway"),
    ("model.name", "lstm", r"'model.name' = 'lstm' is not allowed; allowed: dbmm"),
    ("model.architecture", "rnn", r"'model.architecture' = 'rnn' is not allowed; allowed: mlp, gated, bayes, bayes_kappa"),
    ("loop.batch_size", 501, r"'loop.batch_size' = 501 must be <= 500"),
    ("loss.name", "mse", r"'loss.name' = 'mse' is not allowed; allowed: elbo"),
    ("loss.prior", "future", r"'loss.prior' = 'future' is not allowed; allowed: filtering, open_loop"),
    ("loop.trials", 0, r"'loop.trials' = 0 must be >= 1"),
    ("loop.trials", -5, r"'loop.trials' = -5 must be >= 1"),
    ("loop.evaluations", 0, r"'loop.evaluations' = 0 must be >= 1"),
    ("loop.trials", 2.5, r"'loop.trials' = 2.5 must be an int"),
    ("optim.lr", -1e-3, r"'optim.lr' = -0.001 must be > 0"),
    ("optim.lr", float("nan"), r"'optim.lr' = nan must be a number"),
    ("optim.betas", [0.9, 1.5], r"'optim.betas' = \[0.9, 1.5\] must be two numbers in \[0, 1\)"),
    ("optim.lr_decay", 1.5, r"'optim.lr_decay' = 1.5 must be <= 1.0"),
    ("logger.name", "wandb", r"'logger.name' = 'wandb' is not allowed; allowed: csv, tensorboard"),
    ("collector.name", "async", r"'collector.name' = 'async' is not allowed; allowed: single, multi"),
    ("loop.buffer", "some", r"'loop.buffer' = 'some' is not allowed; allowed: all, newest"),
    ("env.policy.name", "greedy", r"'env.policy.name' = 'greedy' is not allowed"),
    ("seed", -1, r"'seed' = -1 must be >= 0"),
    ("resume", "yes", r"'resume' = 'yes' must be true or false"),
])
def test_bad_values_name_key_value_and_allowed(key, value, message):
    cfg = OmegaConf.to_container(_compose(), resolve=True)
    node = cfg
    *parents, leaf = key.split(".")
    for p in parents:
        node = node[p]
    node[leaf] = value
    with pytest.raises(ValueError, match=message):
        C.validate_config(cfg)


def test_bad_override_through_hydra_compose():
    with pytest.raises(ValueError, match="env.name"):
        C.validate_config(_compose("env.name=moon"))
    with pytest.raises(ValueError, match="loop.trials"):
        C.validate_config(_compose("loop.trials=0"))


def test_reference_filters_must_fit_env():
    cfg = OmegaConf.to_container(_compose("env=continuous"), resolve=True)
    cfg["env"]["reference_filters"] = {"exact": {}}
    with pytest.raises(ValueError, match=r"env.reference_filters.exact' is not allowed for env 'continuous'"):
        C.validate_config(cfg)
    cfg = OmegaConf.to_container(_compose("env=continuous", "loss.estimator=enumerate"), resolve=True)
    with pytest.raises(ValueError, match="loss.estimator"):
        C.validate_config(cfg)


def test_multi_collector_checks():
    with pytest.raises(ValueError, match="loop.trials"):
        C.validate_config(_compose("collector=multi", "loop.trials=7", "loop.batch_size=5"))
    C.validate_config(_compose("collector=multi", "loop.trials=8", "loop.batch_size=5"))


def test_kl_annealing_schedule():
    # env=continuous: the bridge default turns annealing off (its basin search starts from a fit)
    cfg = _compose("env=continuous", "loop.updates=10", "loss.kl_anneal_start=0.2")
    assert cfg.loss.kl_anneal_steps == 10
    assert [C.kl_weight_at(cfg, s) for s in (0, 5, 10, 50)] == pytest.approx([0.2, 0.6, 1.0, 1.0])
    assert C.kl_weight_at(_compose("loss.kl_anneal_steps=0"), 0) == 1.0


def test_builders_env_policy_optimizer():
    cfg = _compose()
    env = C.build_env(cfg, batch_size=4, seed=0)
    assert env.batch_size == torch.Size([4])
    policy = C.build_policy(cfg, env, seed=1)
    assert policy.epsilon == 0.2 and policy.do_nothing == 0
    filters = C.build_reference_filters(cfg, env, seed=0)
    assert [type(f).__name__ for f in filters] == ["ExactBayesFilter"]
    params = [torch.nn.Parameter(torch.zeros(2))]
    opt = C.build_optimizer(_compose("optim.lr=0.5", "optim.betas=[0.8,0.9]"), params)
    assert opt.param_groups[0]["lr"] == 0.5 and opt.param_groups[0]["betas"] == (0.8, 0.9)
    sched = C.build_lr_scheduler(_compose("optim.lr_decay=0.5"), opt)
    opt.step()
    sched.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(0.25)
