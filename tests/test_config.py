"""Config validation (before any work) and builders from the composed Hydra config."""
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from dbmm_rl.training import config as C
CONF_DIR = C.CONF_DIR  # the packaged conf/ (dbmm_rl.conf)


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
    assert cont.loop.buffer == "latest" and cont.optim.lr_decay == 1.0 and cont.loss.estimator == "mc"
    assert cont.optim.ema_decay == 0.99 and _compose().optim.ema_decay is None
    assert (cont.loop.population.size, list(cont.loop.population.select_at), list(cont.loop.population.keep)) == \
        (2, [3], [1]) and _compose().loop.population.size == 1
    assert cont.env.reference_filters.enkf.members == 1000 and cont.env.reference_filters.pf.particles == 10000
    bridge = _compose()
    assert bridge.loop.buffer == "all" and bridge.env.policy.name == "epsilon_do_nothing"
    assert bridge.env.policy.epsilon == 0.2
    assert _compose("env=continuous", "optim.lr_decay=0.999").optim.lr_decay == 0.999


@pytest.mark.parametrize("env, preferred", [("bridge", 250), ("railway", 50), ("continuous", 50)])
def test_batch_size_default_follows_a_smaller_run_and_a_set_value_is_checked(env, preferred):
    # dbmm-train loop.evaluations=2 loop.trials=100 must run as written: the default shrinks
    for trials, expected in ((100, min(preferred, 100)), (30, 30), (500, preferred)):
        cfg = _compose(f"env={env}", "loop.evaluations=2", f"loop.trials={trials}")
        C.validate_config(cfg)
        assert cfg.loop.batch_size == expected
    # a batch size the user set is not changed: too large is an error naming it
    with pytest.raises(C.ConfigError, match=r"'loop.batch_size' = 250 must be <= 100 \(loop.trials\)"):
        C.validate_config(_compose(f"env={env}", "loop.trials=100", "loop.batch_size=250"))
    assert _compose(f"env={env}", "loop.trials=100", "loop.batch_size=7").loop.batch_size == 7


@pytest.mark.parametrize("key, value, message", [
    ("env.name", "moon", r"'env.name' = 'moon' is not allowed; allowed: bridge, bridge_noisy, continuous, railway"),
    ("model.name", "lstm", r"'model.name' = 'lstm' is not allowed; allowed: dbmm"),
    ("model.architecture", "rnn",
     r"'model.architecture' = 'rnn' is not allowed; allowed: mlp, gated, bayes, bayes_kappa"),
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
    ("loop.buffer", "some", r"'loop.buffer' = 'some' is not allowed; allowed: all, latest"),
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
    cfg = _compose("env=continuous", "loop.updates=10", "loss.kl_anneal_start=0.2")
    assert cfg.loss.kl_anneal_steps == 10  # the loss group's default: over the first update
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


# ------------------------------------------------------------------ schemas and registries
def test_schema_refuses_unknown_keys_and_wrong_types_while_composing():
    from hydra.errors import ConfigCompositionException
    from omegaconf.errors import ValidationError

    with pytest.raises((ConfigCompositionException, ValidationError), match="trials"):
        _compose("loop.trials=many")
    with pytest.raises(ConfigCompositionException, match="trialz"):
        _compose("loop.trialz=3")


def test_packaged_config_module_composes_like_the_directory():
    from hydra import initialize_config_module

    with initialize_config_module(config_module="dbmm_rl.conf", version_base=None):
        packaged = compose("config", overrides=["env=railway"])
    assert OmegaConf.to_container(packaged) == OmegaConf.to_container(_compose("env=railway"))


def test_choices_come_from_the_implementing_modules(monkeypatch):
    from dbmm_rl.model import dbmm, loss

    cfg = OmegaConf.to_container(_compose(), resolve=True)
    cfg["model"]["architecture"] = "rnn"
    with pytest.raises(C.ConfigError, match="allowed: " + ", ".join(dbmm.ARCHITECTURES) + "$"):
        C.validate_config(cfg)
    monkeypatch.setattr(loss, "PRIORS", ("filtering", "open_loop", "smoothing"))
    cfg = OmegaConf.to_container(_compose(), resolve=True)
    cfg["loss"]["prior"] = "future"
    with pytest.raises(C.ConfigError, match="allowed: filtering, open_loop, smoothing"):
        C.validate_config(cfg)


def test_a_new_benchmark_is_one_registry_entry(monkeypatch):
    import dataclasses

    from dbmm_rl.benchmarks import registry as benchmarks
    from dbmm_rl.training.train import metric_columns

    monkeypatch.setitem(benchmarks.BENCHMARKS, "bridge_short",
                        dataclasses.replace(benchmarks.get("bridge"), name="bridge_short"))
    cfg = OmegaConf.to_container(_compose(), resolve=True)
    cfg["env"]["name"] = "bridge_short"
    C.validate_config(cfg)
    assert metric_columns("bridge_short", 5) == metric_columns("bridge", 5)
    with pytest.raises(ValueError, match="registered: bridge, bridge_noisy, continuous, railway, bridge_short"):
        benchmarks.get("moon")


@pytest.mark.parametrize("env", ["bridge", "bridge_noisy", "continuous", "railway"])
def test_registry_builds_what_the_config_names(env):
    from dbmm_rl.benchmarks import registry as benchmarks
    cfg = _compose(f"env={env}", "env.horizon=7")
    built = C.build_env(cfg, batch_size=2, seed=0)
    bench = benchmarks.get(env)
    assert type(built) is bench.env_class and built.horizon == 7
    assert isinstance(built.model, bench.model_kind)
    filters = C.build_reference_filters(cfg, built, seed=0)
    assert [type(f) for f in filters] == [spec.transform for spec in bench.reference_filters.values()]


# ------------------------------------------------------------------ cross-field checks
def _container(*overrides):
    return OmegaConf.to_container(_compose(*overrides), resolve=True)


def test_device_cuda_refused_without_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(C.ConfigError, match=r"'device' = 'cuda'.*CUDA is not available.*device=cpu"):
        C.validate_config(_container("device=cuda"))
    # with a CUDA device present the same config passes (the probe builds run on the CPU)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    C.validate_config(_container("device=cuda"))
    with pytest.raises(C.ConfigError, match=r"'device' = 'cuda:3'.*1 CUDA device"):
        C.validate_config(_container("device=cuda:3"))


def test_tensorboard_logger_needs_its_extra(monkeypatch):
    import sys
    import types

    monkeypatch.setitem(sys.modules, "tensorboard", None)  # import fails
    with pytest.raises(C.ConfigError, match=r"'logger.name' = 'tensorboard'.*\[tensorboard\] extra"):
        C.validate_config(_container("logger=tensorboard"))
    monkeypatch.setitem(sys.modules, "tensorboard", types.ModuleType("tensorboard"))
    C.validate_config(_container("logger=tensorboard"))


def test_model_that_does_not_fit_the_env_names_group_key_and_allowed():
    with pytest.raises(C.ConfigError) as info:
        C.validate_config(_container("env=continuous", "model=bayes"))
    message = str(info.value)
    assert "'model.architecture' = 'bayes'" in message and "config group 'model'" in message
    assert "allowed model.architecture for this env: mlp, gated" in message and "model=mlp" in message
    C.validate_config(_container("env=continuous", "model=mlp"))


def test_n_latent_must_match_discrete_metrics():
    with pytest.raises(C.ConfigError, match=r"'model.n_latent' = 3: .*3 latent states must equal the env's 5"):
        C.validate_config(_container("model.n_latent=3"))
    C.validate_config(_container("model.n_latent=5"))
    C.validate_config(_container("env=continuous", "model.n_latent=1"))


@pytest.mark.parametrize("overrides, message", [
    (["+env.reference_filters.exact.observation_kee=x"],
     r"'env.reference_filters.exact'.*option 'observation_kee' is not allowed; allowed: observation_key"),
    (["env=continuous", "env.reference_filters.pf.particles=1"], r"'env.reference_filters.pf'.*particles must be"),
    (["env=continuous", "env.reference_filters.enkf.trials=0"], r"'env.reference_filters.enkf'.*trials must be a "
                                                                r"positive int or None, got 0"),
    (["+env.dbmm.hidden=3"], r"'env.dbmm.hidden' is not allowed \(set by the model group\)"),
    (["+env.dbmm.colour=red"], r"'env.dbmm.colour' is not allowed \(not a build_dbmm argument\)"),
    (["env.dbmm.observation=poisson"], r"'env.dbmm.observation' = 'poisson' is not allowed; allowed: categorical, "),
    (["env.policy.name=uniform"], r"'env.policy'.*epsilon is not an argument of UniformRandomPolicy"),
    (["env.policy.do_nothing=7"], r"'env.policy'.*do_nothing must be an action index in \[0, 4\)"),
    (["loop.simulator_trials=600"], r"'loop.simulator_trials' = 600 must be <= 500"),
    (["env=railway", "loop.slice_len=5"], r"'loop.slice_len' must be null for an autoregressive"),
])
def test_cross_field_checks(overrides, message):
    with pytest.raises(C.ConfigError, match=message):
        C.validate_config(_container(*overrides))


def test_validation_leaves_the_global_rng_alone():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    C.validate_config(_compose())
    assert torch.equal(torch.rand(3), expected)


# ------------------------------------------------------------------ the command line
def _cli(*args, cwd):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "dbmm_rl.training.train", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=300)


def test_cli_config_error_prints_the_message_alone(tmp_path):
    result = _cli("env=continuous", "model=bayes", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr + result.stdout
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]  # one line
    assert "config error: config key 'model.architecture' = 'bayes'" in result.stderr
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_cli_help_lists_groups_overrides_and_outputs(tmp_path):
    result = _cli("--help", cwd=tmp_path)
    assert result.returncode == 0
    out = result.stdout
    assert "env: bridge, bridge_noisy, continuous, railway" in out and "model: bayes, bayes_kappa, dbmm, mlp" in out
    for text in ("loop.evaluations=20", "seed=0", "metrics.csv", "checkpoint.pt", "outputs/<env>/<date>_<time>/"):
        assert text in out
    assert "powered by Hydra" not in out


def test_optional_sections_are_typed_when_present():
    search = {"loops": [0, 1], "restarts": 16, "iterations": 25, "max_trials": 1500, "holdout": 0.2,
              "concentration": 5.0, "noise": 0.5, "keep": 4, "significance": 2.0, "split_merge_loops": [1],
              "split_merge_top": 4, "split_merge_screen": 10, "split_merge_trials": 1500, "split_merge_perturb": 0.5,
              "split_merge_draws": 3, "polish_from": 5, "polish_iterations": 25, "polish_lbfgs_from": None, "polish_lbfgs_passes": 20,
              "reference": "own_fit"}
    base = _compose()
    cfg = OmegaConf.merge(base, {"loop": {"init_search": search}, "checkpoint": {"buffer": False}})
    C.validate_config(cfg)
    with pytest.raises(Exception, match="restartz"):
        OmegaConf.merge(base, {"loop": {"init_search": {**search, "restartz": 1}}})
    for path, value, message in [(("loop", "init_search", "loops"), [0, 1.5], r"must be a list of ints >= 0"),
                                 (("loop", "init_search", "holdout"), 1.0, r"must be < 1.0"),
                                 (("loop", "init_search", "split_merge_perturb"), 0.0, r"split_merge_perturb.*> 0"),
                                 (("loop", "init_search", "split_merge_top"), 0, r"split_merge_top.*>= 1"),
                                 (("loop", "init_search", "reference"), "elbo", r"reference.*own_fit"),
                                 (("checkpoint", "buffer"), "no", r"'checkpoint.buffer' = 'no' must be true or false")]:
        container = OmegaConf.to_container(cfg, resolve=True)
        node = container
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        with pytest.raises(C.ConfigError, match=message):
            C.validate_config(container)


def test_initial_prior_lr_and_mc_samples_reach_the_optimiser_and_the_loss():
    from dbmm_rl.training.train import build_parts

    parts = build_parts(_compose("env=continuous", "loop.trials=2", "loop.batch_size=2", "optim.initial_prior_lr=0.05",
                                 "loss.n_samples=4", "optim.lr_decay=0.999", "env.reference_filters.pf.particles=10",
                                 "env.reference_filters.enkf.members=10"))
    groups = parts.optimizer.param_groups
    assert [g["lr"] for g in groups] == [1e-3, 0.05]
    assert groups[1]["params"] == [parts.dbmm.initial_prior_raw]
    assert sum(len(g["params"]) for g in groups) == sum(1 for p in parts.dbmm.parameters() if p.requires_grad)
    assert parts.loss_module.n_samples == 4
    parts.optimizer.step()
    parts.scheduler.step()  # the lr decay applies to both groups
    assert [g["lr"] for g in groups] == pytest.approx([1e-3 * 0.999, 0.05 * 0.999])
    default = build_parts(_compose("loop.trials=2", "loop.batch_size=2")).optimizer.param_groups
    assert len(default) == 1
    with pytest.raises(C.ConfigError, match=r"'optim.initial_prior_lr' = 0.0"):
        C.validate_config(_container("optim.initial_prior_lr=0.0"))
