"""Configuration of a training run: schemas, validation before any work, builders from a config.

The config groups of ``conf/`` have dataclass schemas (:class:`TrainConfig` and its parts),
registered in Hydra's ``ConfigStore`` by :func:`register_configs`: Hydra refuses an unknown key
or a value of the wrong type while composing. Each field's allowed values come from the
module that implements the choice (env names from :mod:`dbmm_rl.benchmarks.registry`, architectures
from :mod:`dbmm_rl.model.dbmm`, estimators and priors from :mod:`dbmm_rl.model.loss`, ...), and its range
is field metadata.

:func:`validate_config` checks a composed config (or a plain mapping) against the schema, then
the few rules that tie fields together, and finally builds a one-trial env, the behaviour
policy, the DBMM and the loss on the CPU, so that a model that does not fit the benchmark is
refused with the config keys to change. It raises :class:`ConfigError` (a ``ValueError``)
naming the offending key, its value and what is allowed. The ``build_*`` functions turn a
validated config into the objects the trainer runs.

>>> from omegaconf import OmegaConf
>>> OmegaConf.structured(LoopConfig).keys() == {f.name for f in dataclasses.fields(LoopConfig)}
True
>>> _check_schema(CollectorConfig, {"name": "multi", "workers": 0}, "collector")
Traceback (most recent call last):
    ...
dbmm_rl.common.config.ConfigError: config key 'collector.workers' = 0 must be >= 1
"""
from __future__ import annotations

import dataclasses  # noqa: F401  (the module's doctest)
import importlib
import importlib.resources
import inspect
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from dbmm_rl.common.config import CONF_DIR, CONF_PATH, ConfigError, bool_field, check_schema, schema_field

__all__ = [
    "CONF_PATH",
    "CONF_DIR",
    "ConfigError",
    "LOGGERS",
    "OPTIMIZERS",
    "LOSSES",
    "MODELS",
    "ModelConfig",
    "LossConfig",
    "OptimConfig",
    "LoopConfig",
    "LoggerConfig",
    "CollectorConfig",
    "PolicyConfig",
    "EnvConfig",
    "TrainConfig",
    "register_configs",
    "validate_config",
    "build_env",
    "build_policy",
    "build_reference_filters",
    "dbmm_kwargs",
    "build_dbmm_from_config",
    "build_loss",
    "build_optimizer",
    "build_lr_scheduler",
    "build_training",
    "build_logger",
    "kl_weight_at",
]


# ------------------------------------------------------------------------- choice registries
@dataclass(frozen=True)
class LoggerChoice:
    """A torchrl logger class (``"module:Name"``) and the optional package it needs."""

    target: str
    needs: str | None = None  # importable module the logger needs
    extra: str | None = None  # the dbmm-rl extra that installs it


# Choices implemented here (the other choices are read from the modules that implement them).
LOGGERS = {
    "csv": LoggerChoice("torchrl.record.loggers:CSVLogger"),
    "tensorboard": LoggerChoice("torchrl.record.loggers:TensorboardLogger", needs="tensorboard",
                                extra="tensorboard"),
}
OPTIMIZERS = {"adam": "torch.optim:Adam"}
LOSSES = {"elbo": "dbmm_rl.model.loss:DBMMLoss"}
MODELS = {"dbmm": "dbmm_rl.model.dbmm:build_dbmm"}


def _resolve(target: str) -> Any:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def _registry(module: str, name: str) -> Callable[[], tuple[str, ...]]:
    """The keys of ``module.name``, read when a config is checked (modules import lazily)."""
    return lambda: tuple(getattr(importlib.import_module(module), name))


# ----------------------------------------------------------------------------------- schemas
# the schema walker and its fields are shared by every app (dbmm_rl.common.config)
_field, _bool_field, _check_schema = schema_field, bool_field, check_schema


@dataclass
class ModelConfig:
    """Group ``model`` (``conf/model/``): the DBMM's networks, see :func:`dbmm_rl.model.dbmm.build_dbmm`."""

    name: str = _field(choices=MODELS)
    architecture: str = _field(choices=_registry("dbmm_rl.model.dbmm", "ARCHITECTURES"))
    hidden: int = _field(low=1)
    depth: int = _field(low=1)
    matrix_init: str = _field()
    min_scale: float = _field(low=0.0, low_open=True)
    learn_initial_prior: Any = _bool_field()
    n_latent: int | None = _field(low=1)
    init_scale: float | None = _field(None, low=0.0, low_open=True)  # T_ω's initial noise std (moment)


@dataclass
class LossConfig:
    """Group ``loss`` (``conf/loss/``): :class:`~dbmm_rl.model.loss.DBMMLoss` and KL annealing."""

    name: str = _field(choices=LOSSES)
    estimator: str = _field(choices=_registry("dbmm_rl.model.loss", "ESTIMATORS"))
    prior: str = _field(choices=_registry("dbmm_rl.model.loss", "PRIORS"))
    kl_anneal_start: float = _field(low=0.0, high=1.0)
    kl_anneal_steps: int = _field(low=0)
    n_samples: int = _field(low=1)  # Monte-Carlo draws per step ("mc" estimator)


@dataclass
class OptimConfig:
    """Group ``optim`` (``conf/optim/``): optimiser, clipping, lr decay per gradient step."""

    name: str = _field(choices=OPTIMIZERS)
    lr: float = _field(low=0.0, low_open=True)
    betas: list[float] = _field(low=0.0, high=1.0, high_open=True, length=2)
    weight_decay: float = _field(low=0.0)
    clip_value: float | None = _field(low=0.0, low_open=True)
    lr_decay: float = _field(low=0.0, high=1.0, low_open=True)
    initial_prior_lr: float | None = _field(low=0.0, low_open=True)  # b̃_0's own lr (null: lr)
    # decay per step of the weight average that collects and evaluates (null: the trained weights)
    ema_decay: float | None = _field(None, low=0.0, high=1.0, low_open=True, high_open=True)


@dataclass
class InitSearchConfig:
    """``loop.init_search``: the global search of the likelihood basin before the listed loops'
    updates (batched Baum-Welch restarts on the replay buffer, :mod:`dbmm_rl.training.global_init`)."""

    loops: list[int] = _field(low=0)
    restarts: int = _field(low=1)
    keep: int = _field(low=1)
    iterations: int = _field(low=1)
    max_trials: int = _field(low=1)
    holdout: float = _field(low=0.0, high=1.0, low_open=True, high_open=True)
    concentration: float = _field(low=0.0)
    noise: float = _field(low=0.0, low_open=True)
    significance: float = _field(low=0.0)
    split_merge_loops: list[int] = _field(low=0)
    split_merge_top: int = _field(low=1)
    split_merge_screen: int = _field(low=1)
    split_merge_trials: int = _field(low=1)
    split_merge_perturb: float = _field(low=0.0, low_open=True)
    split_merge_draws: int = _field(low=1)
    polish_from: int | None = _field(low=0)
    polish_iterations: int = _field(low=1)
    polish_lbfgs_from: int | None = _field(low=0)
    polish_lbfgs_passes: int = _field(low=1)
    reference: str = _field(choices=_registry("dbmm_rl.training.global_init", "SEARCH_REFERENCES"))


@dataclass
class PopulationConfig:
    """``loop.population``: DBMM restarts trained side by side and selected by held-out ELBO
    (:mod:`dbmm_rl.training.population`); ``size: 1`` is off."""

    size: int = _field(low=1)
    select_at: list[int] = _field(low=0)
    keep: list[int] = _field(low=1)


@dataclass
class LoopConfig:
    """Group ``loop`` (``conf/loop/``): the evaluation loops of Algorithm 1 and the replay buffer."""

    evaluations: int = _field(low=1)
    trials: int = _field(low=1)
    updates: int = _field(low=0)
    epochs: int | None = _field(low=0)
    batch_size: int = _field(low=1)
    slice_len: int | None = _field(low=1)
    buffer: str = _field(choices=_registry("dbmm_rl.training.data", "_BUFFER_MODES"))
    storage: str = _field(choices=_registry("dbmm_rl.training.data", "_STORAGES"))
    simulator_trials: int = _field(low=2)
    progress: Any = _bool_field()
    figures: Any = _bool_field()
    init_search: InitSearchConfig | None = _field(None)
    population: PopulationConfig | None = _field(None)


@dataclass
class LoggerConfig:
    """Group ``logger`` (``conf/logger/``): the torchrl logger beside ``metrics.csv``."""

    name: str = _field(choices=LOGGERS)


@dataclass
class CollectorConfig:
    """Group ``collector`` (``conf/collector/``): one process, or torchrl's multi-process collector."""

    name: str = _field(choices=_registry("dbmm_rl.training.data", "_COLLECTOR_KINDS"))
    workers: int = _field(low=1)


@dataclass
class PolicyConfig:
    """``env.policy``: the behaviour policy (:data:`dbmm_rl.training.policies.POLICIES`) and its arguments."""

    name: str = _field(choices=_registry("dbmm_rl.training.policies", "POLICIES"))
    epsilon: float | None = _field(None, low=0.0, high=1.0)
    do_nothing: Any = _field(None)  # an action index (discrete actions) or an action value


@dataclass
class EnvConfig:
    """Group ``env`` (``conf/env/``): the benchmark and what it fixes about the DBMM.

    ``reference_filters`` maps each of the benchmark's reference filters to its options;
    ``dbmm`` holds :func:`~dbmm_rl.model.dbmm.build_dbmm` arguments of the benchmark (belief family,
    observation family, ...).
    """

    name: str = _field(choices=_registry("dbmm_rl.benchmarks.registry", "BENCHMARKS"))
    horizon: int | None = _field(low=1)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    reference_filters: dict[str, Any] = _field()
    dbmm: dict[str, Any] = _field()


@dataclass
class CheckpointConfig:
    """``checkpoint``: what ``checkpoint.pt`` holds."""

    buffer: Any = _bool_field()  # the replay buffer too (exact resume)


@dataclass
class TrainConfig:
    """The ``dbmm-train`` config (``conf/config.yaml``): the groups plus the run-wide keys.

    Every value is ``MISSING`` here: the defaults live in the YAML files of ``conf/``.

    >>> schema = OmegaConf.structured(TrainConfig)
    >>> OmegaConf.is_missing(schema.loop, "trials"), list(schema)[:3]
    (True, ['model', 'loss', 'optim'])
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    seed: int = _field(low=0)
    resume: Any = _bool_field()
    device: str = _field()
    threads: int | None = _field(low=1)


def register_configs() -> None:
    """Store :class:`TrainConfig` in Hydra's ``ConfigStore`` as ``train_schema``, the first
    entry of ``conf/config.yaml``'s defaults list.

    Runs when this module is imported; calling it again replaces the node with itself. Another
    app's primary schema reuses the group dataclasses (``model: ModelConfig = field(...)``)
    and is stored under its own name the same way.

    >>> from hydra.core.config_store import ConfigStore
    >>> "train_schema.yaml" in ConfigStore.instance().repo
    True
    """
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="train_schema", node=TrainConfig)


register_configs()


def _min_resolver(*values: Any) -> Any:
    """``${min:a,b}`` in ``conf/``: the smallest argument, e.g. the default ``loop.batch_size``
    ``${min:250,${loop.trials}}`` shrinks with a smaller run; a number set by the user is checked
    against ``loop.trials`` as it is.

    >>> OmegaConf.create({"trials": 100, "batch": "${min:250,${trials}}"}).batch
    100
    """
    return min(values)


OmegaConf.register_new_resolver("min", _min_resolver, replace=True)


# ---------------------------------------------------------------------------------- checking
def validate_config(cfg: DictConfig | Mapping) -> None:
    """Check a composed ``dbmm-train`` config before any work is done.

    Order: the schema (:class:`TrainConfig`: keys, types, choices, ranges), the device and the
    logger's optional package, the rules between fields, then a one-trial build of env, policy,
    DBMM and loss on the CPU (global RNG state untouched).

    Raises:
        ConfigError: naming the first bad key, its value, and the allowed values or range.

    >>> validate_config({"seed": 0})
    Traceback (most recent call last):
        ...
    dbmm_rl.common.config.ConfigError: config key 'model' is missing
    """
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    _check_schema(TrainConfig, cfg)
    _check_device(cfg["device"])
    _check_logger(cfg["logger"]["name"])
    _check_fields(cfg)
    _check_builds(cfg)


def _check_device(device: str) -> None:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ConfigError(f"config key 'device' = {device!r} is not a torch device: {err}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"config key 'device' = {device!r}: CUDA is not available (this torch build or "
                              "machine has no CUDA device, torch.cuda.is_available() is False); use device=cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"config key 'device' = {device!r}: this machine has {torch.cuda.device_count()} "
                              "CUDA device(s)")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"config key 'device' = {device!r}: MPS is not available on this machine; use device=cpu")


def _check_logger(name: str) -> None:
    choice = LOGGERS[name]
    if choice.needs is None:
        return
    try:
        importlib.import_module(choice.needs)
    except ImportError:
        raise ConfigError(f"config key 'logger.name' = {name!r} needs the {choice.needs!r} package, which is not "
                          f"installed: install the [{choice.extra}] extra "
                          f"(pip install -c constraints.txt \"dbmm-rl[{choice.extra}]\") or use logger=csv") from None


def _check_fields(cfg: Mapping) -> None:
    """The rules that tie two or more fields together."""
    from dbmm_rl.benchmarks.registry import get

    bench = get(cfg["env"]["name"])
    loop = cfg["loop"]
    trials = loop["trials"]
    # Every update samples distinct trials; the buffer holds at least one loop's trials.
    if loop["batch_size"] > trials:
        raise ConfigError(f"config key 'loop.batch_size' = {loop['batch_size']!r} must be <= {trials} (loop.trials)")
    if loop["simulator_trials"] > trials:
        raise ConfigError(f"config key 'loop.simulator_trials' = {loop['simulator_trials']!r} must be <= {trials} "
                          "(loop.trials)")
    if loop["slice_len"] is not None:
        if cfg["env"]["dbmm"].get("autoregressive_obs", False):
            raise ConfigError("config key 'loop.slice_len' must be null for an autoregressive observation model "
                              f"(env {bench.name!r}): the loss cannot start a window from o_(t-1)")
        if loop["epochs"] is not None:
            raise ConfigError("config key 'loop.slice_len' needs loop.epochs = null (slices are sampled, "
                              "not enumerated per epoch)")
    _check_population(loop)
    _check_average(cfg)
    collector = cfg["collector"]
    if collector["name"] == "multi":
        workers = collector["workers"]
        if workers < 2:
            raise ConfigError(f"config key 'collector.workers' = {workers!r} must be >= 2 with collector 'multi'")
        if trials % workers:
            raise ConfigError(f"config key 'loop.trials' = {trials!r} must be divisible by "
                              f"collector.workers = {workers}")
    filters = cfg["env"]["reference_filters"]
    required = bench.reference_filters
    for name in filters:
        if name not in required:
            raise ConfigError(f"config key 'env.reference_filters.{name}' is not allowed for env {bench.name!r}; "
                              f"allowed: {', '.join(required)}")
    for name, spec in required.items():
        if name not in filters:
            raise ConfigError(f"config key 'env.reference_filters.{name}' is missing: env {bench.name!r} needs "
                              f"{', '.join(required)} for its metrics")
        options = filters[name] or {}
        if not isinstance(options, Mapping):
            raise ConfigError(f"config key 'env.reference_filters.{name}' = {options!r} must be a mapping of options")
        try:
            spec.check(options)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"config key 'env.reference_filters.{name}' = {dict(options)!r}: {err}") from None
    _check_dbmm_keys(cfg)


def _check_population(loop: Mapping) -> None:
    """``loop.population``: selections at increasing loops, survivors that never grow back."""
    block = loop.get("population")
    if block is None or block["size"] == 1:
        return
    select_at, keep = list(block["select_at"]), list(block["keep"])
    if len(keep) != len(select_at):
        raise ConfigError(f"config key 'loop.population.keep' = {keep!r} must have one entry per "
                          f"loop.population.select_at loop ({len(select_at)})")
    if any(b <= a for a, b in zip(select_at, select_at[1:])):
        raise ConfigError(f"config key 'loop.population.select_at' = {select_at!r} must be strictly increasing")
    alive = block["size"]
    for k in keep:
        if k > alive:
            raise ConfigError(f"config key 'loop.population.keep' = {keep!r} must be non-increasing and <= "
                              f"loop.population.size = {block['size']}")
        alive = k
    if loop["slice_len"] is not None:
        raise ConfigError(f"config key 'loop.population.size' = {block['size']!r} needs loop.slice_len = null "
                          "(a window starts from the belief that slot 0's filter stored, not the member's own)")
    search = loop.get("init_search")
    if search is not None and search["loops"]:
        raise ConfigError(f"config key 'loop.population.size' = {block['size']!r} must be 1 while "
                          f"loop.init_search.loops = {list(search['loops'])!r} is set (the basin search "
                          "refits only the trainer's own DBMM); set one of them off")


def _check_average(cfg: Mapping) -> None:
    """``optim.ema_decay``: the weight average follows the gradient steps only (with
    ``loop.population`` every member has its own, moved with the member)."""
    decay = cfg["optim"].get("ema_decay")
    if decay is None:
        return
    loop = cfg["loop"]
    search = loop.get("init_search")
    if search is not None and (search["loops"] or search["polish_from"] is not None):
        raise ConfigError(f"config key 'optim.ema_decay' = {decay!r} must be null while loop.init_search.loops "
                          f"= {list(search['loops'])!r} / polish_from = {search['polish_from']!r} are "
                          "set (they replace the DBMM's weights outside the gradient steps); set them off "
                          "([] / null) or ema_decay null")


def _check_dbmm_keys(cfg: Mapping) -> None:
    """``env.dbmm``: ``build_dbmm`` arguments the env or the ``model`` group do not set."""
    from dbmm_rl.model import beliefs, observation
    from dbmm_rl.model.dbmm import build_dbmm as _build

    from_env = ("n_states", "n_actions", "action_dim", "n_observations", "obs_dim")
    from_model = tuple(k for k in cfg["model"] if k not in ("name", "n_latent"))
    allowed = [k for k in inspect.signature(_build).parameters if k not in from_env + from_model]
    choices = {"belief": tuple(beliefs.BELIEF_FAMILIES), "observation": observation.OBS_FAMILIES,
               "obs_mean": observation.OBS_MEANS}
    for key, value in cfg["env"]["dbmm"].items():
        if key not in allowed:
            where = "set by the model group" if key in from_model else "not a build_dbmm argument"
            raise ConfigError(f"config key 'env.dbmm.{key}' is not allowed ({where}); allowed: {', '.join(allowed)}")
        if key in choices and value not in choices[key]:
            raise ConfigError(f"config key 'env.dbmm.{key}' = {value!r} is not allowed; "
                              f"allowed: {', '.join(choices[key])}")


def _model_group_options(architectures: Iterable[str]) -> list[str]:
    """``model=<option>`` choices of ``conf/model/`` whose architecture is one of ``architectures``."""
    try:
        from importlib.resources import files

        directory = files("dbmm_rl.conf") / "model"
        options = sorted(p.name[:-5] for p in directory.iterdir() if p.name.endswith(".yaml"))
    except (ModuleNotFoundError, FileNotFoundError, NotADirectoryError):
        return []
    wanted = set(architectures)
    out = []
    for option in options:
        node = OmegaConf.create((directory / f"{option}.yaml").read_text())
        arch = node.get("architecture")
        if arch is None and "dbmm" in node.get("defaults", []):
            arch = OmegaConf.create((directory / "dbmm.yaml").read_text()).get("architecture")
        if arch in wanted:
            out.append(option)
    return out


def _check_builds(cfg: Mapping) -> None:
    """Build a one-trial env, the policy, the DBMM and the loss on the CPU; turn a builder's
    refusal into a message naming the config keys to change."""
    from dbmm_rl.benchmarks.registry import get
    from dbmm_rl.model.dbmm import ARCHITECTURES

    bench = get(cfg["env"]["name"])
    probe = OmegaConf.create({**cfg, "device": "cpu"})
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        env = build_env(probe, batch_size=1, seed=0)
        try:
            build_policy(probe, env, seed=0)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"config key 'env.policy' = {dict(cfg['env']['policy'])!r} does not fit env "
                              f"{bench.name!r}: {err}") from None
        try:
            dbmm = build_dbmm_from_config(probe, env)
        except ValueError as err:
            arch = cfg["model"]["architecture"]
            fits = []
            for other in ARCHITECTURES:
                trial = OmegaConf.create({**cfg, "device": "cpu"})
                trial.model.architecture = other
                try:
                    build_dbmm_from_config(trial, env)
                    fits.append(other)
                except ValueError:
                    pass
            if not fits:
                raise ConfigError(f"config keys 'env.dbmm' = {dict(cfg['env']['dbmm'])!r} do not build a DBMM for "
                                  f"env {bench.name!r}: {err}") from None
            options = _model_group_options(fits)
            hint = f" (config group 'model': {', '.join(f'model={o}' for o in options)})" if options else ""
            raise ConfigError(f"config key 'model.architecture' = {arch!r} (config group 'model') does not fit env "
                              f"{bench.name!r}: {err}; allowed model.architecture for this env: "
                              f"{', '.join(fits)}{hint}") from None
        try:
            bench.metrics.check_model(dbmm, env.model)
        except ValueError as err:
            raise ConfigError(f"config key 'model.n_latent' = {cfg['model']['n_latent']!r}: {err}") from None
        try:
            build_loss(probe, dbmm)
        except ValueError as err:
            raise ConfigError(f"config key 'loss.estimator' = {cfg['loss']['estimator']!r} / 'loss.prior' = "
                              f"{cfg['loss']['prior']!r} does not fit env {bench.name!r}: {err}") from None


# ---------------------------------------------------------------------------------- builders
def build_env(cfg: DictConfig, batch_size: int, seed: int, ground_truth: bool = False):
    """The benchmark env of ``cfg.env.name`` with ``batch_size`` parallel trials.

    ``cfg.env.horizon`` (if not null) replaces the benchmark's own horizon (short test runs);
    ``ground_truth=True`` makes the env emit ``state`` (and ``exact_belief``) for evaluation.

    >>> from hydra import compose, initialize_config_module
    >>> with initialize_config_module("dbmm_rl.conf", version_base=None):
    ...     cfg = compose("config", overrides=["env.horizon=5"])
    >>> env = build_env(cfg, batch_size=2, seed=0)
    >>> env.batch_size, env.horizon
    (torch.Size([2]), 5)
    """
    from dbmm_rl.benchmarks.registry import get

    return get(cfg.env.name).make_env(batch_size, seed=seed, device=cfg.device, horizon=cfg.env.get("horizon"),
                                    ground_truth=ground_truth)


def build_policy(cfg: DictConfig, env, seed: int):
    """The behaviour policy of ``cfg.env.policy``, with its own seeded generator.

    Arguments left null in the config take the policy's own defaults.

    >>> from hydra import compose, initialize_config_module
    >>> with initialize_config_module("dbmm_rl.conf", version_base=None):
    ...     cfg = compose("config")
    >>> policy = build_policy(cfg, build_env(cfg, batch_size=3, seed=0), seed=1)
    >>> type(policy).__name__, policy.epsilon
    ('EpsilonDoNothingPolicy', 0.2)
    """
    from dbmm_rl.training.policies import POLICIES

    policy = OmegaConf.to_container(cfg.env.policy, resolve=True)
    cls = POLICIES[policy.pop("name")]
    kwargs = {k: v for k, v in policy.items() if v is not None}
    accepted = inspect.signature(cls).parameters
    for key in kwargs:
        if key not in accepted:
            raise ValueError(f"env.policy.{key} is not an argument of {cls.__name__}")
    return cls(env.action_spec, seed=seed, **kwargs)


def build_reference_filters(cfg: DictConfig, env, seed: int) -> list:
    """Known-model filters of ``cfg.env.reference_filters`` (transforms) on ``env.model``.

    >>> from hydra import compose, initialize_config_module
    >>> with initialize_config_module("dbmm_rl.conf", version_base=None):
    ...     cfg = compose("config")
    >>> [type(f).__name__ for f in build_reference_filters(cfg, build_env(cfg, 2, seed=0), seed=0)]
    ['ExactBayesFilter']
    """
    from dbmm_rl.benchmarks.registry import get

    specs = get(cfg.env.name).reference_filters
    return [specs[name].build(env.model, seed, dict(options or {}))
            for name, options in cfg.env.reference_filters.items()]


def dbmm_kwargs(cfg: DictConfig, env) -> dict[str, Any]:
    """Keyword arguments of :func:`dbmm_rl.model.dbmm.build_dbmm`: the env's spaces, ``cfg.env.dbmm``
    (belief family, observation likelihood of the benchmark) and ``cfg.model`` (architecture)."""
    kwargs = dict(OmegaConf.to_container(cfg.env.dbmm, resolve=True))
    model = OmegaConf.to_container(cfg.model, resolve=True)
    model.pop("name")
    n_latent = model.pop("n_latent")
    kwargs.update(model)
    if getattr(env, "is_discrete", False):
        kwargs["n_states"] = env.n_states if n_latent is None else n_latent
        kwargs["n_actions"] = env.n_actions
    else:
        kwargs["n_states"] = 1 if n_latent is None else n_latent
        kwargs["action_dim"] = env.action_spec.shape[-1]
        space = getattr(env.action_spec, "space", None)
        if getattr(space, "low", None) is not None:  # bounded actions: the DBMM refuses others
            kwargs["action_bounds"] = [float(space.low.min()), float(space.high.max())]
    if kwargs["observation"] == "categorical":
        kwargs["n_observations"] = env.model.n_observations
    else:
        kwargs["obs_dim"] = env.observation_spec["observation"].shape[-1]
    return kwargs


def build_dbmm_from_config(cfg: DictConfig, env):
    """The DBMM for ``env`` (its spaces) with the architecture of ``cfg.model``, on ``cfg.device``.

    (Distinct from :func:`dbmm_rl.build_dbmm`, which takes the architecture's keyword arguments.)

    >>> from hydra import compose, initialize_config_module
    >>> with initialize_config_module("dbmm_rl.conf", version_base=None):
    ...     cfg = compose("config", overrides=["model.hidden=8"])
    >>> dbmm = build_dbmm_from_config(cfg, build_env(cfg, batch_size=1, seed=0))
    >>> loss = build_loss(cfg, dbmm)
    >>> optimizer = build_optimizer(cfg, loss.parameters())
    >>> type(dbmm.family).__name__, loss.estimator, optimizer.param_groups[0]["lr"]
    ('CategoricalBelief', 'enumerate', 0.01)
    """
    return _resolve(MODELS[cfg.model.name])(**dbmm_kwargs(cfg, env)).to(cfg.device)


def build_loss(cfg: DictConfig, dbmm):
    """:class:`~dbmm_rl.model.loss.DBMMLoss` with the estimator and prior of ``cfg.loss``."""
    return _resolve(LOSSES[cfg.loss.name])(dbmm, estimator=cfg.loss.estimator, prior=cfg.loss.prior,
                                           n_samples=int(cfg.loss.n_samples))


def build_optimizer(cfg: DictConfig, parameters, initial_prior=None) -> torch.optim.Optimizer:
    """Adam with ``cfg.optim`` lr, betas and weight decay (clipping is done by the trainer).

    With ``optim.initial_prior_lr`` set, the parameter ``initial_prior`` (the DBMM's b̃_0, one of
    ``parameters``) is a second parameter group with that lr (the lr decay applies to both).
    """
    parameters = list(parameters)
    if cfg.optim.get("initial_prior_lr", None) is not None:
        if initial_prior is None or not any(p is initial_prior for p in parameters):
            raise ConfigError("config key 'optim.initial_prior_lr' is set but the model's initial prior is not "
                              "trained (learn_initial_prior=false?)")
        parameters = [{"params": [p for p in parameters if p is not initial_prior]},
                      {"params": [initial_prior], "lr": float(cfg.optim.initial_prior_lr)}]
    return _resolve(OPTIMIZERS[cfg.optim.name])(parameters, lr=float(cfg.optim.lr),
                                                betas=tuple(float(b) for b in cfg.optim.betas),
                                                weight_decay=float(cfg.optim.weight_decay))


def build_lr_scheduler(cfg: DictConfig, optimizer: torch.optim.Optimizer):
    """Multiplicative lr decay ``cfg.optim.lr_decay`` per gradient step."""
    return torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=float(cfg.optim.lr_decay))


def build_training(cfg: DictConfig, dbmm):
    """``(loss_module, optimizer, scheduler)`` that train ``dbmm`` under ``cfg``: the trainer's own
    DBMM and every member of a DBMM population are set up by this one function (b̃_0 gets its own
    parameter group with ``optim.initial_prior_lr``, :func:`build_optimizer`).

    >>> from hydra import compose, initialize_config_module
    >>> with initialize_config_module("dbmm_rl.conf", version_base=None):
    ...     cfg = compose("config", overrides=["model.hidden=8", "optim.initial_prior_lr=0.1"])
    >>> dbmm = build_dbmm_from_config(cfg, build_env(cfg, batch_size=1, seed=0))
    >>> loss, optimizer, scheduler = build_training(cfg, dbmm)
    >>> [group["lr"] for group in optimizer.param_groups]
    [0.01, 0.1]
    """
    loss_module = build_loss(cfg, dbmm)
    optimizer = build_optimizer(cfg, [p for p in loss_module.parameters() if p.requires_grad],
                                initial_prior=dbmm.initial_prior_raw)
    return loss_module, optimizer, build_lr_scheduler(cfg, optimizer)


def build_logger(cfg: DictConfig, log_dir: str):
    """The torchrl logger of ``cfg.logger.name`` writing under ``log_dir``."""
    return _resolve(LOGGERS[cfg.logger.name].target)(exp_name="dbmm", log_dir=str(log_dir))


def kl_weight_at(cfg: DictConfig, step: int) -> float:
    """KL annealing: linear from ``loss.kl_anneal_start`` to 1 over ``loss.kl_anneal_steps`` steps.

    >>> cfg = OmegaConf.create({"loss": {"kl_anneal_start": 0.0, "kl_anneal_steps": 10}})
    >>> [kl_weight_at(cfg, s) for s in (0, 5, 10)]
    [0.0, 0.5, 1.0]
    """
    steps = int(cfg.loss.kl_anneal_steps)
    start = float(cfg.loss.kl_anneal_start)
    if steps <= 0 or step >= steps:
        return 1.0
    return start + (1.0 - start) * step / steps
