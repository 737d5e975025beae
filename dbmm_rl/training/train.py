"""The online training loop: the paper's Algorithm 1, Hydra-configured (``conf/``).

Per evaluation loop ``i = 0 .. loop.evaluations-1``:

1. collect ``loop.trials`` trials with the behaviour policy on
   ``TransformedEnv(env, BeliefFilter(dbmm), reference filters)`` — the current DBMM filters
   online, the known-model filters write the yardstick beliefs;
2. evaluate on exactly those trials (one ``metrics.csv`` row: belief quality against the truth
   and the reference filters, the DBMM's ELBO per step against the true model's predictive
   log-likelihood, and the learned model as a simulator against the env);
3. add the trials to the replay buffer (all data so far, or the newest loop only);
4. update the DBMM (Adam, element-wise gradient clipping, lr decay, KL annealing); with
   ``loop.population`` first score every member on the loop's trials (held out: not trained
   on yet), move the best into the trainer's slot, drop losers at a selection loop, then update
   every live member (:mod:`dbmm_rl.training.population`);
5. write ``metrics.csv``, then an atomic checkpoint, then the figures.

The optional features are hooks (:mod:`dbmm_rl.training.hooks`): with ``optim.ema_decay`` steps
1–2 use an exponential moving average of the weights over the gradient steps
(:mod:`dbmm_rl.training.averaging`) and step 4 moves the trained weights; in a population every
member has its own average and is scored with it; ``loop.init_search`` searches the likelihood
basin before the gradient steps and polishes after them. :func:`run` itself reads as the
algorithm: set-up, resume, then per loop collect → evaluate → update → record.

The pieces are public: :func:`build_parts` (DBMM, filtered env, policy, loss, optimiser),
:func:`collect` (step 1) and :func:`update` (step 4). SIGINT/SIGTERM stop the run between two
loops with the outputs of the loops done written (:class:`TrainingInterrupted`).

Every random stream of loop ``i`` (env, policy, reference filters, minibatch sampling, Monte-Carlo
draws, simulator) is seeded from ``(seed, i, stream)``, and the checkpoint holds the model,
optimiser, lr schedule, population members, weight average (``optim.ema_decay``), replay buffer
(unless ``checkpoint.buffer=false``),
RNG states and the rows so far: a run killed at any point and resumed with ``resume=true`` reproduces the
uninterrupted run's ``metrics.csv``.

Entry points: ``dbmm-train`` / ``python -m dbmm_rl.training.train`` (Hydra CLI, e.g.
``dbmm-train env=<benchmark> seed=1 loop.evaluations=5 hydra.run.dir=runs/r1``), or
:func:`run` with a composed config and a run directory.
"""
from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import Tensor
from tqdm.auto import tqdm

from dbmm_rl.common.app import hydra_app
from dbmm_rl.common.checkpoint import (
    CheckpointError,
    atomic_write_text,
    capture_rng_state,
    fault_point,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from dbmm_rl.common.errors import UserError
from dbmm_rl.common.metrics_csv import write_metrics
from dbmm_rl.training import config as C

__all__ = ["main", "run", "build_parts", "TrainingParts", "collect", "update", "evaluate", "metric_columns", "TIMING_COLUMNS",
           "simulate_observations", "TrainingInterrupted"]

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.csv"
SUMMARY = "summary.json"
FIGURES = "figures"
# Columns that measure time: the only ones allowed to differ between two runs with one seed.
TIMING_COLUMNS = ("collect_seconds", "eval_seconds", "train_seconds")
# Config keys that may change on resume (they do not change what is computed).
_RESUME_FREE_KEYS = ("resume", "loop.evaluations", "loop.progress", "loop.figures", "logger", "threads",
                     "checkpoint.buffer")
# Ground truth (state, exact_belief) is for evaluation only: not stored, so not in checkpoints.
_NOT_BUFFERED = ("bayes_belief", "enkf_belief", "pf_belief", "done", "terminated", "truncated", "step_count",
                 "state", "exact_belief")
_STREAMS = {"env": 1, "policy": 2, "reference": 3, "sample": 4, "torch": 5, "simulator": 6, "floor": 7, "eval": 8,
            "search": 9, "population": 10}  # 10: population.member_seed (members' initialisation)


def _derive_seed(seed: int, loop: int, stream: str) -> int:
    """Independent 62-bit seed for one random stream of one loop."""
    state = np.random.SeedSequence([int(seed), int(loop), _STREAMS[stream]]).generate_state(1, np.uint64)[0]
    return int(state) % (2**62)


def metric_columns(env_name: str, n_states: int | None = None, population: bool = False) -> list[str]:
    """Columns of ``metrics.csv`` for a benchmark, in file order: the ELBO, the benchmark's metric
    suite (:mod:`dbmm_rl.benchmarks.registry`), then the loop's bookkeeping (with ``population``: the
    population's, :data:`dbmm_rl.training.population.POPULATION_COLUMNS`) and timing columns.

    >>> from dbmm_rl.benchmarks.registry import BENCHMARKS
    >>> {tuple(metric_columns(name, n_states=4)[:4]) for name in BENCHMARKS}
    {('loop', 'elbo', 'nll', 'kl')}
    """
    from dbmm_rl.benchmarks.registry import get as get_benchmark  # imports the envs: not needed for --help

    suite = list(get_benchmark(env_name).metrics.columns(n_states))
    if "loglik_exact" in suite:  # the ELBO's gap to the true model's log-likelihood, in % (evaluate)
        suite.insert(suite.index("loglik_exact") + 1, "elbo_gap_pct")
    from dbmm_rl.training.population import POPULATION_COLUMNS

    return ["loop", "elbo", "nll", "kl", *suite, "buffer_trials", "update_steps", "train_loss", "lr", "kl_weight",
            *(POPULATION_COLUMNS if population else ()), *TIMING_COLUMNS]


# ----------------------------------------------------------------------------- simulation
def simulate_observations(model, action: Tensor, generator: torch.Generator) -> Tensor:
    """Observations o_0..o_{L-1} of fresh env trials driven by a fixed action sequence.

    Args:
        model: the env's model description (``DiscretePOMDP`` or ``ContinuousPOMDP``).
        action: ``[N, L]`` int64 or ``[N, L, 1]`` float; ``action[:, t]`` follows o_t (the last unused).

    Returns:
        ``[N, L, *obs_shape]`` observations (the noise-floor sample of the simulator metric):
        those of :func:`envs.inference.sample_trajectory`.

    >>> from envs.bridge import BridgeModel
    >>> action = torch.zeros(4, 10, dtype=torch.int64)
    >>> simulate_observations(BridgeModel(), action, torch.Generator().manual_seed(0)).shape
    torch.Size([4, 10])
    """
    from envs.inference import sample_trajectory

    return sample_trajectory(model, action, generator)["observation"]


# ----------------------------------------------------------------------------- collection
def _make_filtered_env(cfg_container: dict, model_state: dict | None, n_trials: int, dbmm=None):
    """``TransformedEnv(env, Compose(BeliefFilter(dbmm), *reference filters))``.

    With ``dbmm=None`` (a ``collector=multi`` worker) a DBMM is built and loaded from
    ``model_state``: workers filter with a copy, rebuilt every loop.
    """
    from torchrl.envs import Compose, TransformedEnv

    from dbmm_rl.model.filter import BeliefFilter

    cfg = OmegaConf.create(cfg_container)
    # Ground truth (state, exact belief) for the evaluation; the env's exact belief is reused by
    # the ExactBayesFilter, so it is computed once.
    env = C.build_env(cfg, batch_size=n_trials, seed=0, ground_truth=True)
    if dbmm is None:
        dbmm = C.build_dbmm_from_config(cfg, env)
        dbmm.load_state_dict(model_state)
    transforms = [BeliefFilter(dbmm), *C.build_reference_filters(cfg, env, seed=0)]
    return TransformedEnv(env, Compose(*transforms))


def _make_policy(cfg_container: dict, n_trials: int, seed: int):
    cfg = OmegaConf.create(cfg_container)
    env = C.build_env(cfg, batch_size=n_trials, seed=0)
    return C.build_policy(cfg, env, seed=seed)


def _seed_transforms(tenv, seed: int) -> None:
    for i, transform in enumerate(tenv.transform):
        if hasattr(transform, "set_seed"):
            transform.set_seed(seed + i)


@dataclass
class TrainingParts:
    """The objects one training run works with, built from its config by :func:`build_parts`.

    Attributes:
        dbmm: the DBMM being trained.
        env: ``TransformedEnv(env, Compose(BeliefFilter(dbmm), *reference filters))`` with
            ``loop.trials`` batched envs (``None`` for ``collector=multi``: the workers build
            their own).
        policy: the behaviour policy on ``env`` (``None`` for ``collector=multi``).
        model: the env's known model (for the exact log-likelihood and the simulator metric).
        horizon: steps per trial T.
        loss_module, optimizer, scheduler: the ELBO loss, its Adam optimiser and lr schedule.

    Examples:
        >>> from hydra import compose, initialize_config_dir
        >>> with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        ...     cfg = compose("config", overrides=["loop.trials=2", "loop.batch_size=2"])
        >>> parts = build_parts(cfg)
        >>> parts.horizon, type(parts.dbmm).__name__
        (100, 'DBMM')
    """

    dbmm: Any
    env: Any
    policy: Any
    model: Any
    horizon: int
    loss_module: Any
    optimizer: torch.optim.Optimizer
    scheduler: Any


def build_parts(cfg: DictConfig, validated: bool = False) -> TrainingParts:
    """The DBMM, filtered env, policy, loss, optimiser and lr schedule of ``cfg``, validated first
    unless the caller has done so (``validated=True``).

    Examples:
        >>> from hydra import compose, initialize_config_dir
        >>> with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        ...     cfg = compose("config", overrides=["loop.trials=4", "env.horizon=5",
        ...                                        "loop.batch_size=2", "loop.updates=3"])
        >>> parts = build_parts(cfg)
        >>> rollout = collect(cfg, parts.env, parts.policy, parts.dbmm, loop=0, horizon=parts.horizon)
        >>> rollout.batch_size
        torch.Size([4, 5])
    """
    if not validated:
        C.validate_config(cfg)
    container = OmegaConf.to_container(cfg, resolve=True)
    probe_env = C.build_env(cfg, batch_size=1, seed=0)
    dbmm = C.build_dbmm_from_config(cfg, probe_env)
    n_trials = int(cfg.loop.trials)
    env = _make_filtered_env(container, None, n_trials, dbmm=dbmm) if cfg.collector.name == "single" else None
    policy = C.build_policy(cfg, env.base_env, seed=0) if env is not None else None
    loss_module, optimizer, scheduler = C.build_training(cfg, dbmm)
    return TrainingParts(dbmm=dbmm, env=env, policy=policy, model=probe_env.model, horizon=probe_env.horizon,
                         loss_module=loss_module, optimizer=optimizer, scheduler=scheduler)


def collect(cfg: DictConfig, env, policy, dbmm, loop: int, horizon: int) -> TensorDictBase:
    """One loop's trials ``[loop.trials, T]`` with the current DBMM filtering online.

    Every random stream (env, policy, reference filters) is seeded from ``(cfg.seed, loop)``, so
    a loop's data depend only on the seed, the loop index and the DBMM's parameters.
    ``collector=single`` runs ``env``/``policy`` (see :class:`TrainingParts`);
    ``collector=multi`` starts ``collector.workers`` processes that build their own env and a
    copy of ``dbmm``, and stops them when the trials are in.

    Examples:
        >>> from hydra import compose, initialize_config_dir
        >>> with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        ...     cfg = compose("config", overrides=["loop.trials=2", "env.horizon=3", "loop.batch_size=2"])
        >>> parts = build_parts(cfg)
        >>> collect(cfg, parts.env, parts.policy, parts.dbmm, loop=0, horizon=3)["next", "posterior_belief"].shape
        torch.Size([2, 3, 5])
    """
    from dbmm_rl.training.data import make_collector

    n = int(cfg.loop.trials)
    env_seed = _derive_seed(cfg.seed, loop, "env")
    policy_seed = _derive_seed(cfg.seed, loop, "policy")
    if cfg.collector.name == "single":
        _seed_transforms(env, _derive_seed(cfg.seed, loop, "reference"))
        policy.generator.manual_seed(policy_seed)
        collector = make_collector(env, policy, frames_per_batch=n * horizon, total_frames=n * horizon,
                                   kind="single", seed=env_seed, horizon=horizon)
    else:
        container = OmegaConf.to_container(cfg, resolve=True)
        workers = int(cfg.collector.workers)
        state = {k: v.detach().clone() for k, v in dbmm.state_dict().items()}
        collector = make_collector(partial(_make_filtered_env, container, state, n // workers), None,
                                   frames_per_batch=n * horizon, total_frames=n * horizon, kind="multi",
                                   num_workers=workers, seed=env_seed % (2**31),
                                   policy_factory=partial(_make_policy, container, n // workers), horizon=horizon)
    try:
        rollout = next(iter(collector))
    finally:
        collector.shutdown()
    if rollout.batch_size != torch.Size([n, horizon]):
        raise RuntimeError(f"collector returned a batch of {tuple(rollout.batch_size)}, expected {(n, horizon)}")
    return rollout.clone()


# ----------------------------------------------------------------------------- evaluation
@torch.no_grad()
def evaluate(cfg: DictConfig, rollout: TensorDictBase, sequences: TensorDictBase, dbmm, loss_module,
             model, loop: int) -> tuple[dict[str, float], dict[str, Any]]:
    """Metrics of one loop on its freshly collected trials, and the diagnostics for figures.

    The ELBO (the full KL whatever the annealing weight, Monte-Carlo draws seeded from ``(seed, loop)``) over the whole
    sequences o_0..o_T per step; then the benchmark's metric suite: belief quality over
    b_1..b_T (``("next", ...)``) and the DBMM as a simulator driven by the trials' actions,
    against a fresh sample of the true env (the noise floor).

    Args:
        rollout: ``[N, T]`` collected trials with the online DBMM and reference beliefs.
        sequences: the same trials as ``[N, T + 1]`` sequences (``trajectories_to_sequences``).
        dbmm, loss_module: the model being trained and its :class:`~dbmm_rl.model.loss.DBMMLoss`.
        model: the env's model description (``env.model``).

    Returns:
        ``(row, diagnostics)``: the loop's metric columns (all but the trainer's bookkeeping) and
        the last loop's figure data.
    """
    from dbmm_rl.benchmarks.registry import get as get_benchmark

    suite = get_benchmark(cfg.env.name).metrics
    row: dict[str, float] = {}
    torch.manual_seed(_derive_seed(cfg.seed, loop, "eval"))  # Monte-Carlo ELBO draws
    out = loss_module(sequences)  # its "elbo" = -(nll + kl): the KL weight scales only the loss
    row.update(elbo=out["elbo"].item(), nll=out["nll"].item(), kl=out["kl"].item())
    beliefs, diagnostics = suite.score_beliefs(rollout, sequences, dbmm, model)
    row.update(beliefs)
    if "loglik_exact" in row:
        # how far the ELBO per step sits below the true model's log-likelihood, in % (ELBO ≤ log-lik)
        row["elbo_gap_pct"] = 100.0 * (row["loglik_exact"] - row["elbo"]) / abs(row["loglik_exact"])
    # The learned model as a simulator: same actions as the evaluation trials.
    n_sim = int(cfg.loop.simulator_trials)
    action = sequences["action"][:n_sim]
    env_obs = sequences["observation"][:n_sim]
    generated = dbmm.generate(action, torch.Generator().manual_seed(_derive_seed(cfg.seed, loop, "simulator")))
    floor_obs = simulate_observations(model, action,
                                      torch.Generator().manual_seed(_derive_seed(cfg.seed, loop, "floor")))
    row.update(suite.simulator(generated["observation"], floor_obs, env_obs, model))
    return row, diagnostics


# ----------------------------------------------------------------------------- update
def _slice_batch(buffer, dbmm, batch_size: int, slice_len: int) -> TensorDictBase:
    """Windows ``[b, slice_len]`` with ``initial_prior`` = the belief the online filter stored at
    their start; windows at a trial start use the model's own (trainable) b̃_0 instead."""
    from tensordict import TensorDict

    sliced = buffer.sample_slices(batch_size, slice_len)
    seq = sliced.sequences
    first = sliced.is_first.unsqueeze(-1)
    initial = torch.where(first, dbmm.initial_prior((batch_size,)), sliced.initial_prior)
    # Batch [b]: the loss reads [b, L] sequences and the [b, P] starting belief side by side.
    batch = {"observation": seq["observation"], "action": seq["action"], "mask": seq["mask"],
             "initial_prior": initial}
    if "observed" in seq.keys():
        batch["observed"] = seq["observed"]
    return TensorDict(batch, batch_size=[batch_size])


def update(cfg: DictConfig, loss_module, optimizer, scheduler, buffer, global_step: int, loop: int,
           average=None) -> tuple[int, float, int]:
    """One loop's gradient steps on minibatches of ``buffer``; returns (global step, mean training
    loss, steps taken).

    ``loop.epochs`` set: that many passes over the buffer; else ``loop.updates`` steps on whole
    trials (``loop.slice_len`` null) or on windows. The KL weight follows its annealing schedule
    by ``global_step``; gradients are clipped element-wise at ``optim.clip_value``. ``average``
    (a :class:`~dbmm_rl.training.averaging.WeightAverage` of ``loss_module.dbmm``) takes in the weights
    after every step.

    Examples:
        >>> from hydra import compose, initialize_config_dir
        >>> from dbmm_rl.training.data import make_replay_buffer, trajectories_to_sequences
        >>> with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        ...     cfg = compose("config", overrides=["loop.trials=4", "env.horizon=5",
        ...                                        "loop.batch_size=2", "loop.updates=3"])
        >>> parts = build_parts(cfg)
        >>> buffer = make_replay_buffer(4)
        >>> _ = buffer.extend(trajectories_to_sequences(
        ...     collect(cfg, parts.env, parts.policy, parts.dbmm, loop=0, horizon=parts.horizon)))
        >>> step, loss, steps = update(cfg, parts.loss_module, parts.optimizer, parts.scheduler, buffer,
        ...                            global_step=0, loop=0)
        >>> step, steps
        (3, 3)
    """
    batch_size = int(cfg.loop.batch_size)
    if cfg.loop.epochs is not None:
        per_epoch = math.ceil(len(buffer) / batch_size)
        n_steps = int(cfg.loop.epochs) * per_epoch
        batches = (mb for _ in range(int(cfg.loop.epochs)) for mb in buffer.epoch(batch_size))
    elif cfg.loop.slice_len is not None:
        n_steps = int(cfg.loop.updates)
        batches = (_slice_batch(buffer, loss_module.dbmm, batch_size, int(cfg.loop.slice_len))
                   for _ in range(n_steps))
    else:
        n_steps = int(cfg.loop.updates)
        batches = (buffer.sample(batch_size) for _ in range(n_steps))
    params = [p for p in loss_module.parameters() if p.requires_grad]
    clip = cfg.optim.clip_value
    total, count = 0.0, 0
    bar = tqdm(batches, total=n_steps, desc=f"update {loop}", leave=False, disable=not cfg.loop.progress)
    for batch in bar:
        loss_module.kl_weight = C.kl_weight_at(cfg, global_step)
        out = loss_module(batch)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loop {loop}, gradient step {global_step}: the loss is {loss.item()} "
                                     f"(elbo {out['elbo'].item()})")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if clip is not None:
            torch.nn.utils.clip_grad_value_(params, float(clip))
        optimizer.step()
        scheduler.step()
        if average is not None:
            average.update(loss_module.dbmm)
        global_step += 1
        total += loss.item()
        count += 1
        if count % 20 == 0:
            bar.set_postfix(elbo=f"{out['elbo'].item():.4f}")
    return global_step, (total / count if count else float("nan")), count


# ----------------------------------------------------------------------------- outputs
def _write_metrics(path: Path, rows: list[dict], columns: list[str]) -> None:
    """``metrics.csv`` from all rows so far, atomically (rewritten whole every loop)."""
    write_metrics(path, rows, columns)


def _make_logger(cfg: DictConfig, run_dir: Path):
    return C.build_logger(cfg, run_dir / "logs")


def _check_resume_config(saved: Mapping, current: Mapping, path: Path) -> None:
    def flat(d: Mapping, prefix: str = "") -> dict[str, Any]:
        out = {}
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, Mapping):
                out.update(flat(v, key + "."))
            else:
                out[key] = v
        return out

    a, b = flat(saved), flat(current)
    # a checkpoint written before loop.population existed ran without one (size 1)
    if not any(k.startswith("loop.population.") for k in a) and b.get("loop.population.size", 1) == 1:
        b = {k: v for k, v in b.items() if not k.startswith("loop.population.")}
    free = lambda key: any(key == f or key.startswith(f + ".") for f in _RESUME_FREE_KEYS)  # noqa: E731
    diff = sorted(k for k in set(a) | set(b) if not free(k) and a.get(k) != b.get(k))
    if diff:
        details = ", ".join(f"{k}: checkpoint {a.get(k)!r} vs now {b.get(k)!r}" for k in diff[:8])
        raise UserError(f"resume=true: the config differs from the one in {str(path)!r} ({details}); "
                        "resume with the same config or start a new run directory")


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, Tensor):
        return obj.tolist()
    if isinstance(obj, Mapping):
        return {k: _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    return obj


# ----------------------------------------------------------------------------- interruption
class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM stopped :func:`run` between two loops; the outputs of the loops done are
    written. ``str(err)`` is the one line saying how to resume; ``err.loops_done`` counts them.

    Examples:
        >>> err = TrainingInterrupted("SIGINT: stopped after 2 of 20 loops", loops_done=2, signal_name="SIGINT")
        >>> isinstance(err, KeyboardInterrupt), err.loops_done
        (True, 2)
    """

    def __init__(self, message: str, loops_done: int, signal_name: str):
        super().__init__(message)
        self.loops_done, self.signal_name = loops_done, signal_name


class _Interrupted(BaseException):
    """Raised by the signal handler inside a loop: that loop's work is dropped. A
    ``BaseException``, like ``KeyboardInterrupt``, so that no ``except Exception`` swallows it."""


class _SignalGuard:
    """SIGINT/SIGTERM → :class:`_Interrupted`, except inside :meth:`deferred` blocks (the
    metrics/checkpoint writes), which finish first."""

    def __init__(self):
        self.received: int | None = None
        self._deferring = False

    def _handle(self, signum, frame):
        if self.received is None:
            self.received = signum
        if not self._deferring:
            raise _Interrupted()

    @contextmanager
    def installed(self) -> Iterator[None]:
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread():  # handlers need the main thread
            yield
            return
        previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    @contextmanager
    def deferred(self) -> Iterator[None]:
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False
        if self.received is not None:
            raise _Interrupted()

    def hold(self) -> None:
        """Defer every later signal (while the final outputs are written)."""
        self._deferring = True


# ----------------------------------------------------------------------------- the loop
def _write_figures(rows: list[dict], diagnostics: Mapping, cfg: DictConfig, run_dir: Path) -> None:
    from dbmm_rl.benchmarks.registry import get as get_benchmark
    from dbmm_rl.training.plots import plot_run

    plot_run(rows, diagnostics, run_dir / FIGURES, discrete=get_benchmark(cfg.env.name).metrics.kind == "discrete",
             title=f"{cfg.env.name}, seed {cfg.seed}")


def _resume_command(run_dir: Path) -> str:
    """The command that continues the run in ``run_dir``: ``dbmm-train``, the run's own overrides
    (Hydra's task overrides, without ``resume``), ``resume=true`` and ``hydra.run.dir``, each
    quoted for a POSIX shell. Outside a Hydra app (``run`` called from Python) there is no
    command line: the sentence says what to call.

    >>> command = _resume_command(Path("runs/r1"))  # in dbmm-train: "dbmm-train <overrides> resume=true ..."
    >>> command.endswith("resume=true hydra.run.dir=runs/r1") or command == "run(cfg, 'runs/r1') again with resume=true in cfg"
    True
    """
    import shlex

    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return f"run(cfg, {str(run_dir)!r}) again with resume=true in cfg"
    overrides = [o for o in HydraConfig.get().overrides.task if o.split("=", 1)[0].lstrip("+~") != "resume"]
    return shlex.join(["dbmm-train", *overrides, "resume=true", f"hydra.run.dir={run_dir}"])


def _seed_update(cfg: DictConfig, loop: int, buffer) -> None:
    """Seed loop ``loop``'s update streams: Monte-Carlo draws (torch) and minibatch sampling."""
    torch.manual_seed(_derive_seed(cfg.seed, loop, "torch"))
    buffer.seed(_derive_seed(cfg.seed, loop, "sample"))


def _checkpoint_buffer(cfg: DictConfig) -> bool:
    section = cfg.get("checkpoint", None)
    value = True if section is None else section.get("buffer", True)
    if not isinstance(value, bool):
        raise UserError(f"checkpoint.buffer={value!r}: expected true (exact resume) or false (smaller "
                        "checkpoints without the replay buffer)")
    return value


@dataclass
class _Progress:
    """What the loop has done so far: the checkpoint's ``loop``, ``global_step``, ``rows``, ``diagnostics``."""

    loop: int = 0
    global_step: int = 0
    rows: list = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)


def _prepare_run_dir(cfg: DictConfig, run_dir: Path) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / CHECKPOINT
    for stale in run_dir.glob(f".{CHECKPOINT}.*.tmp"):  # left by a kill during a checkpoint write
        stale.unlink()
    if ckpt_path.exists() and not cfg.resume:
        raise UserError(f"{str(ckpt_path)!r} exists: pass resume=true to continue that run, or choose a new "
                        "hydra.run.dir")
    if cfg.loop.storage == "memmap":
        # The checkpoint holds the trials; stale memmap files of a killed run must not be reused.
        import shutil

        shutil.rmtree(run_dir / "buffer", ignore_errors=True)
    return ckpt_path


def _make_buffer(cfg: DictConfig, run_dir: Path):
    """The replay buffer (every trial so far, or the newest loop's) and its capacity in trials."""
    from dbmm_rl.training.data import make_replay_buffer

    capacity = int(cfg.loop.trials) * (int(cfg.loop.evaluations) if cfg.loop.buffer == "all" else 1)
    buffer = make_replay_buffer(capacity, storage=cfg.loop.storage, scratch_dir=run_dir / "buffer",
                                buffer_mode="all" if cfg.loop.buffer == "all" else "latest",
                                seed=_derive_seed(cfg.seed, 0, "sample"))
    return buffer, capacity


def _generators(parts: TrainingParts) -> dict[str, torch.Generator]:
    generators = {"policy": parts.policy.generator} if parts.policy is not None else {}
    if parts.env is not None and isinstance(getattr(parts.env.base_env, "_generator", None), torch.Generator):
        generators["env"] = parts.env.base_env._generator
    return generators


def _log_derived(cfg: DictConfig) -> None:
    """Log the values the config derives from others (``loop.batch_size``'s ``${min:...}`` default)."""
    raw = OmegaConf.to_container(cfg.loop, resolve=False).get("batch_size")
    if isinstance(raw, str):
        log.info("loop.batch_size = %d (the default %s with loop.trials = %d)", cfg.loop.batch_size, raw,
                 cfg.loop.trials)


def _resume(ckpt_path: Path, cfg: DictConfig, container: dict, parts: TrainingParts, buffer, capacity: int,
            generators: dict, hooks: list) -> _Progress:
    """The state of the run checkpointed at ``ckpt_path``, loaded into ``parts``, ``buffer``,
    the RNGs and every hook; the loops done so far."""
    state = load_checkpoint(ckpt_path)
    for key in ("config", "loop", "global_step", "model", "optimizer", "scheduler", "buffer", "rows", "rng"):
        if key not in state:
            raise CheckpointError(f"checkpoint {str(ckpt_path)!r} has no {key!r} entry")
    _check_resume_config(state["config"], container, ckpt_path)
    if len(state["rows"]) != state["loop"]:
        raise CheckpointError(f"checkpoint {str(ckpt_path)!r}: {len(state['rows'])} metrics rows for "
                              f"{state['loop']} finished loops")
    if state["buffer"] is None and state["loop"] < int(cfg.loop.evaluations):
        raise UserError(f"resume=true: {str(ckpt_path)!r} was written with checkpoint.buffer=false and holds "
                        "no replay buffer, so the run cannot continue as it would have; start a new "
                        "hydra.run.dir (the model weights in the checkpoint can still be loaded)")
    parts.dbmm.load_state_dict(state["model"])
    parts.optimizer.load_state_dict(state["optimizer"])
    parts.scheduler.load_state_dict(state["scheduler"])
    if state["buffer"] is not None:
        if capacity < int(state["buffer"]["n_trials"]):
            raise UserError(f"resume=true: loop.evaluations = {cfg.loop.evaluations} leaves a buffer of "
                            f"{capacity} trials, the checkpoint holds {state['buffer']['n_trials']}")
        buffer.load_state_dict(state["buffer"])
    restore_rng_state(state["rng"], generators)
    for hook in hooks:
        try:
            hook.load_state_dict(state.get(hook.key))
        except KeyError:
            raise CheckpointError(f"checkpoint {str(ckpt_path)!r} has no {hook.key!r} entry") from None
    log.info("resumed %s at loop %d (%d trials in the buffer)", ckpt_path, state["loop"], len(buffer))
    return _Progress(int(state["loop"]), int(state["global_step"]), list(state["rows"]), state.get("diagnostics", {}))


def _checkpoint(cfg: DictConfig, container: dict, parts: TrainingParts, buffer, generators: dict, hooks: list,
                done: _Progress) -> dict:
    entries = {key: None for key in _HOOK_KEYS}
    entries.update({hook.key: hook.state_dict() for hook in hooks})
    return {"format": 1, "config": container, "loop": done.loop, "global_step": done.global_step,
            "model": parts.dbmm.state_dict(), "optimizer": parts.optimizer.state_dict(),
            "scheduler": parts.scheduler.state_dict(),
            "buffer": buffer.state_dict() if _checkpoint_buffer(cfg) else None,
            "rows": done.rows, "diagnostics": done.diagnostics, "rng": capture_rng_state(generators), **entries}


# Checkpoint entries of the hooks (dbmm_rl.training.hooks), None when a hook is off.
_HOOK_KEYS = ("search", "population", "average")


def run(cfg: DictConfig, run_dir: str | os.PathLike) -> list[dict[str, float]]:
    """Run (or resume) the training loop of ``cfg`` in ``run_dir``; returns the metrics rows.

    After every loop ``metrics.csv`` and then ``checkpoint.pt`` are written atomically (a kill
    leaves ``metrics.csv`` at most one loop ahead of the checkpoint, never behind), then the
    figures. SIGINT/SIGTERM inside a loop drops that loop's work; during the writes it waits
    for them to finish. Either way ``metrics.csv``, ``summary.json`` and the figures of the
    loops done are written and :class:`TrainingInterrupted` is raised (``dbmm-train`` prints
    its message, the command that resumes the run, and exits with status 130).

    Raises:
        UserError: a bad config (before any work), ``resume=false`` with a checkpoint already
            in ``run_dir``, ``resume=true`` with a different config or with a checkpoint that
            holds no replay buffer (``checkpoint.buffer=false``).
        CheckpointError: ``resume=true`` and the checkpoint is truncated or corrupt.
        TrainingInterrupted: SIGINT or SIGTERM.

    Examples:
        >>> import tempfile
        >>> from hydra import compose, initialize_config_dir
        >>> with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        ...     cfg = compose("config", overrides=["loop.evaluations=1", "loop.trials=4", "env.horizon=5",
        ...                                        "loop.batch_size=2", "loop.updates=2", "loop.progress=false",
        ...                                        "loop.figures=false"])
        >>> rows = run(cfg, tempfile.mkdtemp())
        >>> len(rows), rows[0]["update_steps"]
        (1, 2)
    """
    from dbmm_rl.benchmarks.registry import get as get_benchmark
    from dbmm_rl.training.data import trajectories_to_sequences
    from dbmm_rl.training.hooks import build_hooks

    # ---- set-up: the config checked once, the parts, the hooks, the replay buffer
    C.validate_config(cfg)
    _checkpoint_buffer(cfg)
    run_dir = Path(run_dir)
    ckpt_path = _prepare_run_dir(cfg, run_dir)
    container = OmegaConf.to_container(cfg, resolve=True)
    start, cpu_start = time.perf_counter(), time.process_time()
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    _log_derived(cfg)
    torch.manual_seed(_derive_seed(cfg.seed, 0, "torch"))  # network initialisation
    parts = build_parts(cfg, validated=True)
    dbmm, loss_module, optimizer = parts.dbmm, parts.loss_module, parts.optimizer
    hooks = build_hooks(cfg, parts, derive_seed=_derive_seed)
    average = next((h.average for h in hooks if h.key == "average"), None)  # fed by every gradient step
    buffer, capacity = _make_buffer(cfg, run_dir)
    generators = _generators(parts)  # the RNGs a checkpoint saves beside torch's and NumPy's
    # ---- resume
    done = _Progress()
    if cfg.resume and ckpt_path.exists():
        done = _resume(ckpt_path, cfg, container, parts, buffer, capacity, generators, hooks)
    elif cfg.resume:
        log.info("resume=true but no checkpoint in %s: starting a new run", run_dir)
    benchmark = get_benchmark(cfg.env.name)
    columns = metric_columns(cfg.env.name, getattr(parts.model, "n_states", None),
                             population=any(h.key == "population" for h in hooks))
    logger = _make_logger(cfg, run_dir)
    guard = _SignalGuard()
    interrupted: str | None = None
    with guard.installed():
        try:
            loops = tqdm(range(done.loop, int(cfg.loop.evaluations)), desc="loops", initial=done.loop,
                         total=int(cfg.loop.evaluations), disable=not cfg.loop.progress)
            for loop in loops:
                # ---- collect, then evaluate on exactly those trials
                t0 = time.perf_counter()
                dbmm.eval()
                with ExitStack() as weights:
                    for hook in hooks:
                        weights.enter_context(hook.collecting())
                    rollout = collect(cfg, parts.env, parts.policy, dbmm, loop, parts.horizon)
                    t1 = time.perf_counter()
                    sequences = trajectories_to_sequences(rollout)
                    row, loop_diagnostics = evaluate(cfg, rollout, sequences, dbmm, loss_module, parts.model, loop)
                t2 = time.perf_counter()
                # ---- update: the trials join the buffer (ground truth and reference beliefs left out)
                buffer.new_loop()
                buffer.extend(sequences.exclude(*_NOT_BUFFERED))
                dbmm.train()
                for hook in hooks:
                    row.update(hook.before_update(loop, sequences, buffer))
                _seed_update(cfg, loop, buffer)
                fault_point("update")
                step_before = done.global_step
                trainable = next((t for t in (hook.trainable() for hook in hooks) if t is not None), None)
                if trainable is None:
                    global_step, train_loss, steps = update(cfg, loss_module, optimizer, parts.scheduler, buffer,
                                                            step_before, loop, average=average)
                else:  # e.g. every live population member, stepping together
                    global_step, train_loss, steps = update(cfg, trainable.loss_module, trainable.optimizer,
                                                            trainable.scheduler, buffer, step_before, loop,
                                                            average=trainable.average)
                for hook in hooks:
                    hook.after_update(loop, buffer, step_before)
                t3 = time.perf_counter()
                # ---- record: metrics.csv, then the checkpoint (atomic, signals deferred), logs, figures
                row.update(loop=loop, buffer_trials=len(buffer), update_steps=steps, train_loss=train_loss,
                           lr=optimizer.param_groups[0]["lr"], kl_weight=float(loss_module.kl_weight),
                           collect_seconds=t1 - t0, eval_seconds=t2 - t1, train_seconds=t3 - t2)
                after = _Progress(loop + 1, global_step, [*done.rows, {c: row[c] for c in columns}], loop_diagnostics)
                with guard.deferred():
                    # metrics.csv first: after a kill in between it is one loop ahead of the checkpoint
                    # (the resumed run rewrites that row identically), never behind.
                    _write_metrics(run_dir / METRICS, after.rows, columns)
                    save_checkpoint(ckpt_path, _checkpoint(cfg, container, parts, buffer, generators, hooks, after))
                    done = after
                fault_point("after_checkpoint")
                _report_loop(cfg, row, done, logger, loops, benchmark, run_dir)
        except _Interrupted:
            import signal

            interrupted = signal.Signals(guard.received).name
        guard.hold()  # a second Ctrl-C must not cut the final outputs short
        _finish(cfg, done, columns, container, run_dir, interrupted, start, cpu_start, benchmark)
    if interrupted:
        raise TrainingInterrupted(
            f"{interrupted}: stopped after {len(done.rows)} of {cfg.loop.evaluations} loops (outputs written to "
            f"{run_dir}); resume with: {_resume_command(run_dir)}", len(done.rows), interrupted)
    return done.rows


def _report_loop(cfg: DictConfig, row: dict, done: _Progress, logger, loops, benchmark, run_dir: Path) -> None:
    """A finished loop's scalars to the logger, its figures, its headline in the bar and the log."""
    for key, value in row.items():
        logger.log_scalar(key, float(value), step=row["loop"])
    if cfg.loop.figures:
        _write_figures(done.rows, done.diagnostics, cfg, run_dir)
    shown = _headline(row, benchmark.metrics.headline)
    loops.set_postfix(shown)
    log.info("loop %d: %s", row["loop"], ", ".join(f"{k}={v}" for k, v in shown.items()))


def _finish(cfg: DictConfig, done: _Progress, columns: list[str], container: dict, run_dir: Path,
            interrupted: str | None, start: float, cpu_start: float, benchmark) -> None:
    """``metrics.csv``, ``summary.json`` and the figures of the loops done (also after an interrupt)."""
    rows = done.rows
    if rows:
        _write_metrics(run_dir / METRICS, rows, columns)
    summary = {"final": rows[-1] if rows else None, "loops": len(rows),
               "loops_planned": int(cfg.loop.evaluations), "interrupted": interrupted,
               "elbo_gap_pct": rows[-1].get("elbo_gap_pct") if rows else None,
               "last_loops": late_loop_quality(rows),
               "wall_seconds_this_process": time.perf_counter() - start,
               # CPU time: with threads=1 it is what the wall time would be on an idle machine.
               "cpu_seconds_this_process": time.process_time() - cpu_start,
               "train_seconds_total": sum(r["train_seconds"] for r in rows),
               "config": container}
    atomic_write_text(run_dir / SUMMARY, json.dumps(_to_jsonable(summary), indent=2))
    if rows:
        shown = _headline(rows[-1], benchmark.metrics.headline)
        log.info("summary after %d loops (%s): %s", len(rows), run_dir / SUMMARY,
                 ", ".join(f"{k}={v}" for k, v in shown.items()))
    if rows and cfg.loop.figures and (interrupted or not (run_dir / FIGURES).exists()):
        _write_figures(rows, done.diagnostics, cfg, run_dir)


def late_loop_quality(rows: list[dict], last: int = 5) -> list[dict[str, float]]:
    """The quality figures of the last ``last`` loops, one dict per loop (``summary.json``'s
    ``last_loops``): the ELBO gap to the true log-likelihood in %, the proper cross-entropy as a
    multiple of the exact belief's, the smallest per-class accuracy ratio over the classes the
    exact belief gets right at least 30 % of the time (discrete benchmarks); the MSE as a multiple
    of the particle filter's, the KL and PIT-KS (continuous).

    >>> late_loop_quality([{"loop": 3, "elbo_gap_pct": 0.2, "ce_dbmm": 0.33, "ce_exact": 0.3,
    ...                     "mca_dbmm_0": 0.9, "mca_exact_0": 1.0, "mca_dbmm_1": 0.0, "mca_exact_1": 0.1}])
    [{'loop': 3, 'elbo_gap_pct': 0.2, 'ce_ratio': 1.1, 'mca_ratio_min': 0.9}]
    """
    out = []
    for row in rows[-last:]:
        entry: dict[str, float] = {"loop": row["loop"]}
        if "elbo_gap_pct" in row:
            entry["elbo_gap_pct"] = row["elbo_gap_pct"]
        if "ce_exact" in row:
            entry["ce_ratio"] = round(row["ce_dbmm"] / row["ce_exact"], 12)
            ratios = [row[f"mca_dbmm_{k}"] / row[f"mca_exact_{k}"] for k in range(len(row))
                      if f"mca_exact_{k}" in row and row[f"mca_exact_{k}"] >= 0.3]
            entry["mca_ratio_min"] = min(ratios) if ratios else math.nan
        for key in ("mse_ratio_pf", "kl_dbmm", "pit_ks_dbmm"):
            if key in row:
                entry[key] = row[key]
        out.append(entry)
    return out


def _headline(row: dict, headline: tuple[str, ...]) -> dict[str, str]:
    """The figures of a loop shown in the progress bar and the log line: the ELBO, its gap to the
    true log-likelihood in percent (benchmarks with a known model; three decimals tell 0.05 %
    from 0.2 %), the benchmark's headline metrics.

    >>> _headline({"elbo": -0.41234, "elbo_gap_pct": 0.0612, "ce_dbmm": 0.3412}, ("ce_dbmm",))
    {'elbo': '-0.4123', 'elbo_gap_pct': '0.061%', 'ce_dbmm': '0.3412'}
    """
    shown = {"elbo": f"{row['elbo']:.4f}"}
    if "elbo_gap_pct" in row:
        shown["elbo_gap_pct"] = f"{row['elbo_gap_pct']:.3f}%"
    shown.update({k: f"{row[k]:.4f}" for k in headline})
    return shown


# conf/ ships inside the package (pyproject.toml maps it to dbmm_rl.conf): found the same way
# from a checkout's editable install and from an installed wheel.
CONF_DIR = C.CONF_DIR


@hydra_app("config", "dbmm-train")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-train``, ``python -m dbmm_rl.training.train``; ``--help`` lists the groups).

    A user error (a bad config key, an existing checkpoint, a resume that does not match) is
    printed as one line, without a traceback, and exits with status 2.
    """
    from hydra.core.hydra_config import HydraConfig

    try:
        run(cfg, HydraConfig.get().runtime.output_dir)  # validates the config once, before any work
    except TrainingInterrupted as stop:
        print(stop, file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
