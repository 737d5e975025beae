"""Configuration of a training run: validation before any work, and builders from a config.

:func:`validate_config` checks a composed Hydra config (``conf/``) and raises ``ValueError``
naming the offending key, its value and what is allowed. The ``build_*`` functions turn a
validated config into the objects the trainer runs: env, behaviour policy, reference filters,
DBMM, loss, optimiser and lr schedule.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Callable

import torch
from omegaconf import DictConfig, OmegaConf

__all__ = [
    "ENV_NAMES",
    "MODEL_NAMES",
    "validate_config",
    "build_env",
    "build_policy",
    "build_reference_filters",
    "build_dbmm",
    "build_loss",
    "build_optimizer",
    "build_lr_scheduler",
    "kl_weight_at",
]

ENV_NAMES = ("bridge", "continuous", "railway")
MODEL_NAMES = ("dbmm",)
MODEL_ARCHITECTURES = ("mlp", "gated", "bayes", "bayes_kappa")
LOSS_NAMES = ("elbo",)
ESTIMATORS = ("enumerate", "mc")
PRIORS = ("filtering", "open_loop")
OPTIM_NAMES = ("adam",)
LOGGER_NAMES = ("csv", "tensorboard")
COLLECTOR_NAMES = ("single", "multi")
POLICY_NAMES = ("uniform", "epsilon_do_nothing")
BUFFER_REGIMES = ("all", "newest")
STORAGES = ("memory", "memmap")
REFERENCE_FILTERS = {"bridge": ("exact",), "railway": ("exact",), "continuous": ("enkf", "pf")}
DISCRETE_ENVS = ("bridge", "railway")


def _get(cfg: Mapping, dotted: str) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ValueError(f"config key {dotted!r} is missing")
        node = node[part]
    return node


def _choice(cfg: Mapping, key: str, allowed: tuple[str, ...]) -> str:
    value = _get(cfg, key)
    if value not in allowed:
        raise ValueError(f"config key {key!r} = {value!r} is not allowed; allowed: {', '.join(allowed)}")
    return value


def _number(cfg: Mapping, key: str, *, integer: bool = False, low: float | None = None, high: float | None = None,
            low_open: bool = False, high_open: bool = False, nullable: bool = False) -> Any:
    value = _get(cfg, key)
    if value is None and nullable:
        return None
    kind = "an int" if integer else "a number"
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or (not integer and not math.isfinite(value)):
        raise ValueError(f"config key {key!r} = {value!r} must be {kind}{' or null' if nullable else ''}")
    if low is not None and (value <= low if low_open else value < low):
        raise ValueError(f"config key {key!r} = {value!r} must be {'>' if low_open else '>='} {low}")
    if high is not None and (value >= high if high_open else value > high):
        raise ValueError(f"config key {key!r} = {value!r} must be {'<' if high_open else '<='} {high}")
    return value


def _boolean(cfg: Mapping, key: str) -> bool:
    value = _get(cfg, key)
    if not isinstance(value, bool):
        raise ValueError(f"config key {key!r} = {value!r} must be true or false")
    return value


def validate_config(cfg: DictConfig | Mapping) -> None:
    """Check a composed config before any work is done.

    Raises:
        ValueError: naming the first bad key, its value, and the allowed values or range.
    """
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    env = _choice(cfg, "env.name", ENV_NAMES)
    _choice(cfg, "model.name", MODEL_NAMES)
    _choice(cfg, "model.architecture", MODEL_ARCHITECTURES)
    _number(cfg, "model.hidden", integer=True, low=1)
    _number(cfg, "model.depth", integer=True, low=1)
    _number(cfg, "model.min_scale", low=0.0, low_open=True)
    _boolean(cfg, "model.learn_initial_prior")
    _number(cfg, "model.n_latent", integer=True, low=1, nullable=True)
    _number(cfg, "env.horizon", integer=True, low=1, nullable=True)
    _choice(cfg, "loss.name", LOSS_NAMES)
    _choice(cfg, "loss.estimator", ESTIMATORS)
    _choice(cfg, "loss.prior", PRIORS)
    if env == "continuous" and _get(cfg, "loss.estimator") == "enumerate":
        raise ValueError("config key 'loss.estimator' = 'enumerate' is not allowed for env 'continuous' "
                         "(Gaussian beliefs cannot be enumerated); allowed: mc")
    _number(cfg, "loss.kl_anneal_start", low=0.0, high=1.0)
    _number(cfg, "loss.kl_anneal_steps", integer=True, low=0)
    _choice(cfg, "optim.name", OPTIM_NAMES)
    _number(cfg, "optim.lr", low=0.0, low_open=True)
    betas = _get(cfg, "optim.betas")
    if not isinstance(betas, (list, tuple)) or len(betas) != 2 or not all(
            isinstance(b, (int, float)) and not isinstance(b, bool) and 0.0 <= b < 1.0 for b in betas):
        raise ValueError(f"config key 'optim.betas' = {betas!r} must be two numbers in [0, 1)")
    _number(cfg, "optim.weight_decay", low=0.0)
    _number(cfg, "optim.clip_value", low=0.0, low_open=True, nullable=True)
    _number(cfg, "optim.lr_decay", low=0.0, high=1.0, low_open=True)
    _number(cfg, "loop.evaluations", integer=True, low=1)
    _number(cfg, "loop.trials", integer=True, low=1)
    _number(cfg, "loop.updates", integer=True, low=0)
    _number(cfg, "loop.epochs", integer=True, low=0, nullable=True)
    _number(cfg, "loop.batch_size", integer=True, low=1)
    if _number(cfg, "loop.slice_len", integer=True, low=1, nullable=True) is not None:
        if _get(cfg, "env.dbmm").get("autoregressive_obs", False):
            raise ValueError("config key 'loop.slice_len' must be null for an autoregressive observation model "
                             f"(env {env!r}): the loss cannot start a window from o_(t-1)")
        if _get(cfg, "loop.epochs") is not None:
            raise ValueError("config key 'loop.slice_len' needs loop.epochs = null (slices are sampled, "
                             "not enumerated per epoch)")
    trials = _get(cfg, "loop.trials")
    _number(cfg, "loop.simulator_trials", integer=True, low=2, high=trials)
    # Every update samples distinct trials; the buffer holds at least one loop's trials.
    _number(cfg, "loop.batch_size", integer=True, low=1, high=trials)
    _choice(cfg, "loop.buffer", BUFFER_REGIMES)
    _choice(cfg, "loop.storage", STORAGES)
    _boolean(cfg, "loop.progress")
    _boolean(cfg, "loop.figures")
    _choice(cfg, "logger.name", LOGGER_NAMES)
    _choice(cfg, "collector.name", COLLECTOR_NAMES)
    workers = _number(cfg, "collector.workers", integer=True, low=1)
    if _get(cfg, "collector.name") == "multi":
        if workers < 2:
            raise ValueError(f"config key 'collector.workers' = {workers!r} must be >= 2 with collector 'multi'")
        if _get(cfg, "loop.trials") % workers:
            raise ValueError(f"config key 'loop.trials' = {_get(cfg, 'loop.trials')!r} must be divisible by "
                             f"collector.workers = {workers}")
    policy = _choice(cfg, "env.policy.name", POLICY_NAMES)
    if policy == "epsilon_do_nothing":
        _number(cfg, "env.policy.epsilon", low=0.0, high=1.0)
        if env == "continuous":
            _number(cfg, "env.policy.do_nothing", low=0.0, high=1.0)
        else:
            _number(cfg, "env.policy.do_nothing", integer=True, low=0)
    filters = _get(cfg, "env.reference_filters")
    if not isinstance(filters, Mapping):
        raise ValueError(f"config key 'env.reference_filters' = {filters!r} must be a mapping name -> options")
    required = REFERENCE_FILTERS[env]
    for name in filters:
        if name not in required:
            raise ValueError(f"config key 'env.reference_filters.{name}' is not allowed for env {env!r}; "
                             f"allowed: {', '.join(required)}")
    for name in required:
        if name not in filters:
            raise ValueError(f"config key 'env.reference_filters.{name}' is missing: env {env!r} needs "
                             f"{', '.join(required)} for its metrics")
    if env == "continuous":
        _number(cfg, "env.reference_filters.enkf.members", integer=True, low=2)
        _number(cfg, "env.reference_filters.pf.particles", integer=True, low=2)
    if not isinstance(_get(cfg, "env.dbmm"), Mapping):
        raise ValueError(f"config key 'env.dbmm' = {_get(cfg, 'env.dbmm')!r} must be a mapping of build_dbmm kwargs")
    _number(cfg, "seed", integer=True, low=0)
    _number(cfg, "threads", integer=True, low=1, nullable=True)
    _boolean(cfg, "resume")
    device = _get(cfg, "device")
    try:
        torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"config key 'device' = {device!r} is not a torch device: {err}") from None


# ---------------------------------------------------------------------------------- builders
def _env_class(name: str) -> tuple[Callable, type]:
    """(env class, its parameter dataclass)."""
    if name == "bridge":
        from envs.bridge import BridgeMaintenanceEnv, BridgeParams
        return BridgeMaintenanceEnv, BridgeParams
    if name == "continuous":
        from envs.continuous import ContinuousMaintenanceEnv, ContinuousParams
        return ContinuousMaintenanceEnv, ContinuousParams
    from envs.railway import RailwayMaintenanceEnv, RailwayParams
    return RailwayMaintenanceEnv, RailwayParams


def build_env(cfg: DictConfig, batch_size: int, seed: int):
    """The benchmark env of ``cfg.env.name`` with ``batch_size`` parallel trials.

    ``cfg.env.horizon`` (if not null) replaces the benchmark's own horizon (short test runs).
    """
    env_cls, params_cls = _env_class(cfg.env.name)
    kwargs = {}
    if cfg.env.get("horizon") is not None:
        kwargs["params"] = dataclasses.replace(params_cls(), horizon=int(cfg.env.horizon))
    return env_cls(batch_size=(batch_size,), device=cfg.device, seed=seed, **kwargs)


def build_policy(cfg: DictConfig, env, seed: int):
    """The behaviour policy of ``cfg.env.policy``, with its own seeded generator."""
    from dbmm_rl.policies import EpsilonDoNothingPolicy, UniformRandomPolicy

    policy = cfg.env.policy
    if policy.name == "uniform":
        return UniformRandomPolicy(env.action_spec, seed=seed)
    return EpsilonDoNothingPolicy(env.action_spec, epsilon=float(policy.epsilon), do_nothing=policy.do_nothing,
                                  seed=seed)


def build_reference_filters(cfg: DictConfig, env, seed: int) -> list:
    """Known-model filters of ``cfg.env.reference_filters`` (transforms) on ``env.model``."""
    from dbmm_rl import reference_filters as rf

    out = []
    for name, options in cfg.env.reference_filters.items():
        options = dict(options or {})
        if name == "exact":
            out.append(rf.ExactBayesFilter(env.model, **options))
        elif name == "enkf":
            out.append(rf.EnsembleKalmanFilter(env.model, seed=seed, **options))
        elif name == "pf":
            out.append(rf.ParticleFilter(env.model, seed=seed + 1, **options))
    return out


def dbmm_kwargs(cfg: DictConfig, env) -> dict[str, Any]:
    """Keyword arguments of :func:`dbmm_rl.dbmm.build_dbmm`: the env's spaces, ``cfg.env.dbmm``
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


def build_dbmm(cfg: DictConfig, env):
    """The DBMM for ``env`` (its spaces) with the architecture of ``cfg.model``."""
    from dbmm_rl.dbmm import build_dbmm as _build

    return _build(**dbmm_kwargs(cfg, env)).to(cfg.device)


def build_loss(cfg: DictConfig, dbmm):
    """:class:`~dbmm_rl.loss.DBMMLoss` with the estimator and prior of ``cfg.loss``."""
    from dbmm_rl.loss import DBMMLoss

    estimator = cfg.loss.estimator
    return DBMMLoss(dbmm, estimator=estimator, prior=cfg.loss.prior)


def build_optimizer(cfg: DictConfig, parameters) -> torch.optim.Optimizer:
    """Adam with ``cfg.optim`` lr, betas and weight decay (clipping is done by the trainer)."""
    return torch.optim.Adam(parameters, lr=float(cfg.optim.lr), betas=tuple(float(b) for b in cfg.optim.betas),
                            weight_decay=float(cfg.optim.weight_decay))


def build_lr_scheduler(cfg: DictConfig, optimizer: torch.optim.Optimizer):
    """Multiplicative lr decay ``cfg.optim.lr_decay`` per gradient step."""
    return torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=float(cfg.optim.lr_decay))


def kl_weight_at(cfg: DictConfig, step: int) -> float:
    """KL annealing: linear from ``loss.kl_anneal_start`` to 1 over ``loss.kl_anneal_steps`` steps."""
    steps = int(cfg.loss.kl_anneal_steps)
    start = float(cfg.loss.kl_anneal_start)
    if steps <= 0 or step >= steps:
        return 1.0
    return start + (1.0 - start) * step / steps
