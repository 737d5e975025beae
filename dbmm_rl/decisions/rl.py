"""``dbmm-rl``: maintenance policies trained with TorchRL's own losses on beliefs.

The agent acts on one of four inputs (``belief=``):

* ``exact`` — the known-model Bayes belief (``ExactBayesFilter(env.model)`` → ``bayes_belief``);
* ``dbmm`` — the learned DBMM belief (``BeliefFilter(dbmm)`` → ``posterior_belief``), the DBMM
  loaded frozen from a ``dbmm-train`` / ``dbmm-fit`` run dir (``dbmm_path=``);
* ``none`` — the current raw observation only (one-hot for categorical observations);
* ``lstm`` — the observations through torchrl's ``LSTMModule`` (model-free recurrent; PPO only).

Algorithms (``rl=``): PPO (``ClipPPOLoss`` + ``GAE``) and DQN (``DQNLoss`` with a replay buffer,
ε-greedy exploration and a soft-updated target network). With ``sim=learned`` the agent is
trained entirely inside :class:`~dbmm_rl.decisions.learned_env.LearnedPOMDPEnv` (the DBMM as a simulator,
rewards from a cost table over learned states) and evaluated in the true env.

Every evaluation runs ``eval_trials`` fresh trials of the env's horizon with the same env seed
(common random numbers) and records the mean discounted return ``Σ_{t<T} γ^t r_t`` and its 95 %
interval. A run dir gets ``metrics.csv``, ``learning_curve.png``, ``policy.pt`` (the last
evaluated policy), ``policy_best.pt`` (the best by the evaluation return in the training env: the true env's
evaluation trials, or with ``sim=learned`` the same number of trials in the learned simulator,
column ``sim_return``) and ``summary.json``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from dbmm_rl.benchmarks.registry import discrete_env
from dbmm_rl.common.app import hydra_app
from dbmm_rl.common.config import ConfigError, validate_schema
from dbmm_rl.common.errors import UserError
from dbmm_rl.common.metrics_csv import write_metrics
from dbmm_rl.training.config import CONF_DIR, CONF_PATH  # noqa: F401  (CONF_DIR: for initialize_config_dir)

__all__ = ["RLConfig", "PPOConfig", "DQNConfig", "make_env", "build_policy", "evaluate_policy", "train", "load_policy",
           "BELIEF_INPUTS"]

BELIEF_INPUTS = ("exact", "dbmm", "none", "lstm")
SIMULATORS = ("true", "learned")
ALGORITHMS = ("ppo", "dqn")
FEATURES = "features"


# ------------------------------------------------------------------------------ schemas
@dataclasses.dataclass
class PPOConfig:
    """``conf/rl/ppo.yaml``."""

    name: str = "ppo"
    lr: float = 3e-3
    epochs: int = 4
    minibatches: int = 4
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.01
    critic_coeff: float = 0.5
    lmbda: float = 0.95
    max_grad_norm: float = 1.0


@dataclasses.dataclass
class DQNConfig:
    """``conf/rl/dqn.yaml``."""

    name: str = "dqn"
    lr: float = 1e-3
    buffer_size: int = 100_000
    batch_size: int = 256
    updates_per_iteration: int = 100
    tau: float = 0.02
    eps_init: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.5
    double_dqn: bool = True
    max_grad_norm: float = 10.0


@dataclasses.dataclass
class LearnedSimConfig:
    """Options of ``sim=learned`` (see :mod:`dbmm_rl.decisions.learned_env`)."""

    # [A][K] reward of taking a in learned state k; null: align the learned states to the true
    # ones on simulated training data and map the env's own reward table through the alignment
    reward_table: Any = None
    align_trials: int = 500


@dataclasses.dataclass
class RLConfig:
    """Schema of ``conf/rl.yaml``."""

    belief: str = "exact"
    sim: str = "true"
    dbmm_path: Any = None
    gamma: float = 0.95
    seed: int = 0
    n_envs: int = 32
    iterations: int = 60
    eval_every: int = 5
    eval_trials: int = 500
    eval_seed: int = 12345
    hidden: int = 64
    reward_scale: float = 0.01
    time_limit: Any = None
    progress: bool = True
    threads: int = 1
    rl: Any = None
    learned: LearnedSimConfig = dataclasses.field(default_factory=LearnedSimConfig)
    # the benchmark group conf/env/<name>.yaml (shared with dbmm-train); only env.name is read
    env: Any = None
    model: Any = None
    loss: Any = None
    optim: Any = None
    loop: Any = None


cs = ConfigStore.instance()
cs.store(name="rl_schema", node=RLConfig)
cs.store(group="rl", name="ppo_schema", node=PPOConfig)
cs.store(group="rl", name="dqn_schema", node=DQNConfig)


def validate(cfg) -> None:
    """Raise :class:`~dbmm_rl.common.config.ConfigError` naming the offending key."""
    validate_schema(RLConfig, cfg)  # unknown keys and wrong types first (the schema walker)
    if cfg.belief not in BELIEF_INPUTS:
        raise ConfigError(f"belief: expected one of {BELIEF_INPUTS}, got {cfg.belief!r}")
    if cfg.sim not in SIMULATORS:
        raise ConfigError(f"sim: expected one of {SIMULATORS}, got {cfg.sim!r}")
    if cfg.rl.name not in ALGORITHMS:
        raise ConfigError(f"rl.name: expected one of {ALGORITHMS}, got {cfg.rl.name!r}")
    if cfg.belief == "lstm" and cfg.rl.name != "ppo":
        raise ConfigError("belief=lstm: supported with rl=ppo only (DQN here has no recurrent replay)")
    if (cfg.belief == "dbmm" or cfg.sim == "learned") and not cfg.dbmm_path:
        raise ConfigError(f"dbmm_path: required for belief={cfg.belief} sim={cfg.sim} "
                          "(a dbmm-train or dbmm-fit run dir)")
    if cfg.sim == "learned" and cfg.belief != "dbmm":
        raise ConfigError(f"sim=learned: the learned simulator has no true state/observation law, so "
                          f"belief must be 'dbmm', got {cfg.belief!r}")
    if not 0 < cfg.gamma < 1:
        raise ConfigError(f"gamma: expected a discount in (0, 1), got {cfg.gamma!r}")
    for key in ("n_envs", "iterations", "eval_every", "eval_trials", "hidden"):
        if not isinstance(cfg[key], int) or cfg[key] < 1:
            raise ConfigError(f"{key}: expected a positive int, got {cfg[key]!r}")


# ------------------------------------------------------------------------------ envs
def belief_key(belief: str) -> str:
    return {"exact": "bayes_belief", "dbmm": "posterior_belief", "none": "observation", "lstm": "observation"}[belief]


def make_env(env, belief: str, dbmm=None, lstm_primer=None):
    """``TransformedEnv(env, <belief transform>)`` for the input ``belief``.

    ``env`` is a true benchmark env or a :class:`~dbmm_rl.decisions.learned_env.LearnedPOMDPEnv`.
    """
    from torchrl.envs import InitTracker, TransformedEnv

    from dbmm_rl.benchmarks.reference_filters import ExactBayesFilter
    from dbmm_rl.model.filter import BeliefFilter

    tenv = TransformedEnv(env)
    if belief == "exact":
        tenv.append_transform(ExactBayesFilter(env.model))
    elif belief == "dbmm":
        if dbmm is None:
            raise ValueError("belief=dbmm: a DBMM is required")
        tenv.append_transform(BeliefFilter(dbmm))
    elif belief == "lstm":
        tenv.append_transform(InitTracker())
        if lstm_primer is not None:
            tenv.append_transform(lstm_primer)
    elif belief != "none":
        raise ValueError(f"belief: expected one of {BELIEF_INPUTS}, got {belief!r}")
    return tenv


class ObservationFeatures(nn.Module):
    """Raw observation → float features: one-hot for int observations, as is for floats."""

    def __init__(self, n_observations: int | None):
        super().__init__()
        self.n_observations = n_observations

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if self.n_observations is not None:
            return nn.functional.one_hot(observation, self.n_observations).to(torch.float32)
        return observation.to(torch.float32)


def _mlp(n_in: int, n_out: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                         nn.Linear(hidden, n_out))


def _feature_module(belief: str, env, hidden: int, prefix: str) -> tuple[TensorDictModule, int, Any]:
    """The module writing ``<prefix>features`` and its width (and the LSTM, if any)."""
    key = belief_key(belief)
    out = f"{prefix}{FEATURES}"
    n_obs = getattr(getattr(env, "model", None), "n_observations", None)
    if belief in ("exact", "dbmm"):
        width = env.observation_spec[key].shape[-1]
        return TensorDictModule(nn.Identity(), in_keys=[key], out_keys=[out]), width, None
    obs_width = n_obs if n_obs is not None else env.observation_spec["observation"].shape[-1]
    embed = TensorDictModule(ObservationFeatures(n_obs), in_keys=["observation"], out_keys=[f"{prefix}obs_float"])
    if belief == "none":
        identity = TensorDictModule(nn.Identity(), [f"{prefix}obs_float"], [out])
        return TensorDictSequential(embed, identity), obs_width, None
    from torchrl.modules import LSTMModule

    lstm = LSTMModule(input_size=obs_width, hidden_size=hidden,
                      in_keys=[f"{prefix}obs_float", f"{prefix}rs_h", f"{prefix}rs_c"],
                      out_keys=[out, ("next", f"{prefix}rs_h"), ("next", f"{prefix}rs_c")])
    return TensorDictSequential(embed, lstm), hidden, lstm


@dataclasses.dataclass
class Policy:
    """What :func:`build_policy` returns: the acting module and what trains it."""

    actor: TensorDictModule       # deterministic-when-asked acting module (writes "action")
    critic: TensorDictModule | None
    collect: TensorDictModule     # the exploring policy used by the collector
    primers: list
    exploration: Any = None


def build_policy(cfg, env) -> Policy:
    """Actor (and critic) for ``cfg.rl.name`` on ``cfg.belief`` features; ``env`` gives the specs."""
    from torch.distributions import Categorical as TorchCategorical
    from torchrl.modules import EGreedyModule, ProbabilisticActor, QValueActor, ValueOperator

    n_actions = env.action_spec.space.n
    feat, width, lstm = _feature_module(cfg.belief, env, cfg.hidden, "")
    primers = [] if lstm is None else [lstm.make_tensordict_primer()]
    if cfg.rl.name == "ppo":
        logits = TensorDictModule(_mlp(width, n_actions, cfg.hidden), in_keys=[FEATURES], out_keys=["logits"])
        actor = ProbabilisticActor(TensorDictSequential(feat, logits), in_keys=["logits"], out_keys=["action"],
                                   distribution_class=TorchCategorical, return_log_prob=True, spec=env.action_spec)
        cfeat, cwidth, clstm = _feature_module(cfg.belief, env, cfg.hidden, "critic_")
        if clstm is not None:
            primers.append(clstm.make_tensordict_primer())
        critic = TensorDictSequential(cfeat, ValueOperator(_mlp(cwidth, 1, cfg.hidden), in_keys=["critic_features"]))
        return Policy(actor=actor, critic=critic, collect=actor, primers=primers)
    qhead = TensorDictModule(_mlp(width, n_actions, cfg.hidden), [FEATURES], ["action_value"])
    qnet = TensorDictSequential(feat, qhead)
    actor = QValueActor(qnet, in_keys=["action_value"], spec=env.action_spec_unbatched, action_space="categorical")
    total = cfg.iterations * cfg.n_envs * env_horizon(env)
    explore = EGreedyModule(env.action_spec_unbatched, eps_init=cfg.rl.eps_init, eps_end=cfg.rl.eps_end,
                            annealing_num_steps=max(1, int(cfg.rl.eps_fraction * total)))
    return Policy(actor=actor, critic=None, collect=TensorDictSequential(actor, explore), primers=primers,
                  exploration=explore)


def env_horizon(env) -> int:
    base = getattr(env, "base_env", env)
    return int(base.horizon)


# ------------------------------------------------------------------------------ evaluation
@torch.no_grad()
def evaluate_policy(policy, env, gamma: float) -> dict[str, float]:
    """Mean discounted return ``Σ_{t<T} γ^t r_t`` of ``policy`` over ``env``'s batch of trials.

    ``env`` is reset (seed it first for common random numbers); the policy acts deterministically
    (greedy / mode). Returns ``{"mean", "ci95", "std", "n", "returns"}`` (``returns``: the
    per-trial discounted returns ``[N]``, for paired comparisons under common random numbers).

    >>> import torch
    >>> from dbmm_rl.decisions.solver import AlphaVectorPolicy
    >>> from envs import BridgeMaintenanceEnv
    >>> env = make_env(BridgeMaintenanceEnv(batch_size=(8,), seed=0), "exact")
    >>> nothing = AlphaVectorPolicy(torch.zeros(1, 5), torch.zeros(1, dtype=torch.long))
    >>> evaluate_policy(nothing, env, 0.95)["mean"] < -10000
    True
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    horizon = env_horizon(env)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(horizon, policy, break_when_any_done=False)
    reward = td["next", "reward"][..., 0].double()  # [N, T]
    discount = gamma ** torch.arange(reward.shape[-1], dtype=torch.float64)
    returns = (reward * discount).sum(-1)
    n = returns.numel()
    std = float(returns.std()) if n > 1 else 0.0
    return {"mean": float(returns.mean()), "ci95": 1.96 * std / math.sqrt(n), "std": std, "n": n,
            "returns": returns}


def make_eval_env(cfg, dbmm=None, primers=()):
    """The true env with ``eval_trials`` rows, seeded with ``eval_seed`` (common random numbers)."""
    env = make_env(discrete_env(cfg.env.name, cfg.eval_trials, cfg.eval_seed), cfg.belief, dbmm)
    for primer in primers:
        env.append_transform(primer.clone())
    return env


# ------------------------------------------------------------------------------ training
def _ppo_update(cfg, policy: Policy, loss_module, advantage, optimizer, batch: TensorDictBase) -> float:
    from torchrl.modules import set_recurrent_mode

    recurrent = cfg.belief == "lstm"
    with torch.no_grad(), set_recurrent_mode(recurrent):
        if recurrent:
            # the critic's LSTM runs over each trial; next values are the values one step later
            # (the horizon's last step bootstraps with its own value)
            policy.critic(batch)
            value = batch["state_value"]
            batch["next", "state_value"] = torch.cat([value[:, 1:], value[:, -1:]], 1)
            advantage(batch)
        else:
            advantage(batch)
    n_rows = batch.shape[0]
    per = max(1, n_rows // cfg.rl.minibatches)
    total = 0.0
    for _ in range(cfg.rl.epochs):
        order = torch.randperm(n_rows)
        for start in range(0, n_rows, per):
            mb = batch[order[start:start + per]]
            with set_recurrent_mode(recurrent):
                losses = loss_module(mb)
            loss = losses["loss_objective"] + losses["loss_critic"] + losses.get("loss_entropy", 0.0)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.rl.max_grad_norm)
            optimizer.step()
            total = float(loss.detach())
    return total


def _dqn_update(cfg, loss_module, updater, optimizer, buffer, batch: TensorDictBase) -> float:
    buffer.extend(batch.reshape(-1).exclude("collector"))
    loss = torch.zeros(())
    for _ in range(cfg.rl.updates_per_iteration):
        sample = buffer.sample()
        loss = loss_module(sample)["loss"]
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.rl.max_grad_norm)
        optimizer.step()
        updater.step()
    return float(loss.detach())


def load_frozen_dbmm(path):
    """The DBMM of a run dir, frozen (no gradients, eval mode)."""
    from dbmm_rl.records.io import load_model

    dbmm = load_model(path)
    dbmm.requires_grad_(False)
    dbmm.eval()
    return dbmm


def train(cfg, run_dir: str | os.PathLike) -> dict:
    """Train a policy as configured; write the run dir; returns the summary.

    The seeded run is reproducible: the collector env, the policy initialisation, exploration
    and minibatch orders all derive from ``cfg.seed``.
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.objectives import ClipPPOLoss, DQNLoss, SoftUpdate
    from torchrl.objectives.value import GAE
    from tqdm import tqdm

    validate(cfg)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(cfg.seed)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    dbmm = load_frozen_dbmm(cfg.dbmm_path) if cfg.dbmm_path and cfg.belief == "dbmm" else None
    table = None
    if cfg.sim == "learned":
        from dbmm_rl.decisions.learned_env import LearnedPOMDPEnv, reward_table_for

        table = reward_table_for(dbmm, cfg.env.name, cfg.learned.reward_table, cfg.learned.align_trials, cfg.seed)
        train_base = LearnedPOMDPEnv(dbmm, table, horizon=discrete_env(cfg.env.name, 1, 0).horizon,
                                     batch_size=(cfg.n_envs,), seed=cfg.seed)
    else:
        train_base = discrete_env(cfg.env.name, cfg.n_envs, cfg.seed)
    probe = make_env(train_base, cfg.belief, dbmm)
    policy = build_policy(cfg, probe)
    train_env = probe
    for primer in policy.primers:
        train_env.append_transform(primer)
    eval_env = make_eval_env(cfg, dbmm, policy.primers)
    sim_eval_env = None
    if cfg.sim == "learned":
        # model selection inside the simulator only: the true env is for the final evaluation
        sim_eval_env = make_env(LearnedPOMDPEnv(dbmm, table, horizon=train_base.horizon,
                                                batch_size=(cfg.eval_trials,), seed=cfg.eval_seed), "dbmm", dbmm)
    horizon = env_horizon(train_env)
    frames = cfg.n_envs * horizon
    if cfg.rl.name == "ppo":
        loss_module = ClipPPOLoss(policy.actor, policy.critic, clip_epsilon=cfg.rl.clip_epsilon,
                                  entropy_coeff=cfg.rl.entropy_coeff, critic_coeff=cfg.rl.critic_coeff,
                                  normalize_advantage=True)
        advantage = GAE(gamma=cfg.gamma, lmbda=cfg.rl.lmbda,
                        value_network=None if cfg.belief == "lstm" else policy.critic, average_gae=False)
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.rl.lr)
    else:
        loss_module = DQNLoss(policy.actor, action_space="categorical", delay_value=True,
                              double_dqn=cfg.rl.double_dqn)
        loss_module.make_value_estimator(gamma=cfg.gamma)
        updater = SoftUpdate(loss_module, tau=cfg.rl.tau)
        optimizer = torch.optim.Adam(loss_module.parameters(), lr=cfg.rl.lr)
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.rl.buffer_size), batch_size=cfg.rl.batch_size)
    collector = Collector(train_env, policy.collect, frames_per_batch=frames, total_frames=frames * cfg.iterations,
                          reset_at_each_iter=True, auto_register_policy_transforms=False)
    rows: list[dict] = []
    start = time.perf_counter()
    env_steps = 0
    best = -math.inf
    bar = tqdm(total=cfg.iterations, disable=not cfg.progress, desc=f"dbmm-rl {cfg.rl.name}/{cfg.belief}")

    def record(iteration: int, loss: float) -> None:
        nonlocal best
        eval_env.set_seed(cfg.eval_seed)
        stats = evaluate_policy(policy.actor, eval_env, cfg.gamma)
        row = {"iteration": iteration, "env_steps": env_steps, "seconds": round(time.perf_counter() - start, 3),
               "eval_return": stats["mean"], "eval_ci95": stats["ci95"], "loss": loss}
        score = stats["mean"]
        if sim_eval_env is not None:
            sim_eval_env.set_seed(cfg.eval_seed)
            score = row["sim_return"] = evaluate_policy(policy.actor, sim_eval_env, cfg.gamma)["mean"]
        rows.append(row)
        _write_metrics(run_dir / "metrics.csv", rows)
        # policy.pt: the last evaluated policy; policy_best.pt: the best by the selection score,
        # the return on the evaluation trials of the training env (the true env, or the learned
        # simulator for sim=learned, so that no true-env interaction enters the selection)
        _save_policy(run_dir / "policy.pt", cfg, policy, row)
        if score > best:
            best = score
            _save_policy(run_dir / "policy_best.pt", cfg, policy, row)
        bar.set_postfix(ret=f"{stats['mean']:.1f}")

    record(0, float("nan"))
    for iteration, batch in enumerate(collector, start=1):
        env_steps += batch.numel()
        batch = batch.clone()
        batch["next", "reward"] = batch["next", "reward"] * cfg.reward_scale
        if cfg.rl.name == "ppo":
            loss = _ppo_update(cfg, policy, loss_module, advantage, optimizer, batch)
        else:
            policy.exploration.step(batch.numel())
            loss = _dqn_update(cfg, loss_module, updater, optimizer, buffer, batch)
        collector.update_policy_weights_()
        timed_out = cfg.time_limit is not None and time.perf_counter() - start > float(cfg.time_limit)
        if iteration % cfg.eval_every == 0 or iteration == cfg.iterations or timed_out:
            record(iteration, loss)
        bar.update(1)
        if timed_out:
            break
    bar.close()
    collector.shutdown()
    summary = {"best_score": best, "best_eval_return": max(r["eval_return"] for r in rows),
               "final_eval_return": rows[-1]["eval_return"],
               "env_steps": env_steps, "seconds": time.perf_counter() - start,
               "config": OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg}
    from dbmm_rl.common.checkpoint import atomic_write_text

    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2, default=str))
    _plot(rows, run_dir / "learning_curve.png", f"{cfg.rl.name} on {cfg.belief} ({cfg.env.name}, sim={cfg.sim})")
    return summary


def _write_metrics(path: Path, rows: list[dict]) -> None:
    write_metrics(path, rows)


def _save_policy(path: Path, cfg, policy: Policy, row: dict) -> None:
    container = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    payload = {"format": "dbmm-rl/policy", "version": 1, "config": container,
               "actor": policy.actor.state_dict(), "eval": row}
    from dbmm_rl.common.checkpoint import atomic_torch_save

    atomic_torch_save(path, payload)


def load_policy(path: str | os.PathLike, env=None):
    """``(policy, config)`` from a ``dbmm-rl`` run dir (its ``policy.pt``) or a policy file.

    ``env`` (a :func:`make_env` env for the policy's input) gives the specs; by default one is
    built from the saved config (bridge/railway, one trial).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "policy.pt"
    if not path.exists():
        raise UserError(f"path: no policy at {path}")
    payload = torch.load(path, weights_only=False)
    if payload.get("format") != "dbmm-rl/policy":
        raise UserError(f"path: {path} is not a dbmm-rl policy (format {payload.get('format')!r})")
    cfg = OmegaConf.create(payload["config"])
    if env is None:
        dbmm = load_frozen_dbmm(cfg.dbmm_path) if cfg.belief == "dbmm" else None
        env = make_env(discrete_env(cfg.env.name, 1, 0), cfg.belief, dbmm)
    policy = build_policy(cfg, env)
    policy.actor.load_state_dict(payload["actor"])
    return policy, cfg


def _plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["env_steps"] for r in rows]
    mean = [r["eval_return"] for r in rows]
    ci = [r["eval_ci95"] for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, mean, marker="o")
    ax.fill_between(steps, [m - c for m, c in zip(mean, ci)], [m + c for m, c in zip(mean, ci)], alpha=0.3)
    ax.set_xlabel("env steps")
    ax.set_ylabel("discounted return (eval)")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@hydra_app("rl", "dbmm-rl")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-rl``, ``python -m dbmm_rl.decisions.rl``)."""
    from hydra.core.hydra_config import HydraConfig

    summary = train(cfg, HydraConfig.get().runtime.output_dir)
    print(json.dumps({k: summary[k] for k in ("best_eval_return", "final_eval_return", "env_steps", "seconds")}))


if __name__ == "__main__":
    main()
