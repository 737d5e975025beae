"""The online training loop: the paper's Algorithm 1, Hydra-configured (``conf/``).

Per evaluation loop ``i = 0 .. loop.evaluations-1``:

1. collect ``loop.trials`` trials with the behaviour policy on
   ``TransformedEnv(env, BeliefFilter(dbmm), reference filters)`` — the current DBMM filters
   online, the known-model filters write the yardstick beliefs;
2. evaluate on exactly those trials (one ``metrics.csv`` row: belief quality against the truth
   and the reference filters, the DBMM's ELBO per step against the true model's predictive
   log-likelihood, and the learned model as a simulator against the env);
3. add the trials to the replay buffer (all data so far, or the newest loop only);
4. update the DBMM (Adam, element-wise gradient clipping, lr decay, KL annealing);
5. write an atomic checkpoint, then ``metrics.csv``.

Every random stream of loop ``i`` (env, policy, reference filters, minibatch sampling, Monte-Carlo
draws, simulator) is seeded from ``(seed, i, stream)``, and the checkpoint holds the model,
optimiser, lr schedule, replay buffer, RNG states and the rows so far: a run killed at any
point and resumed with ``resume=true`` reproduces the uninterrupted run's ``metrics.csv``.

Entry points: ``dbmm-train`` / ``python -m dbmm_rl.train`` (Hydra CLI, e.g.
``dbmm-train env=continuous seed=1 loop.evaluations=5 hydra.run.dir=runs/c1``), or
:func:`run` with a composed config and a run directory.
"""
from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import Tensor
from tqdm.auto import tqdm

from dbmm_rl import config as C
from dbmm_rl import metrics as M
from dbmm_rl.checkpoint import CheckpointError, capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint

__all__ = ["main", "run", "metric_columns", "TIMING_COLUMNS", "simulate_observations"]

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.csv"
SUMMARY = "summary.json"
FIGURES = "figures"
# Columns that measure time: the only ones allowed to differ between two runs with one seed.
TIMING_COLUMNS = ("collect_seconds", "eval_seconds", "train_seconds")
# Config keys that may change on resume (they do not change what is computed).
_RESUME_FREE_KEYS = ("resume", "loop.evaluations", "loop.progress", "loop.figures", "logger", "threads")
_NOT_BUFFERED = ("bayes_belief", "enkf_belief", "pf_belief", "done", "terminated", "truncated", "step_count")
_STREAMS = {"env": 1, "policy": 2, "reference": 3, "sample": 4, "torch": 5, "simulator": 6, "floor": 7, "eval": 8, "search": 9}


def _derive_seed(seed: int, loop: int, stream: str) -> int:
    """Independent 62-bit seed for one random stream of one loop."""
    state = np.random.SeedSequence([int(seed), int(loop), _STREAMS[stream]]).generate_state(1, np.uint64)[0]
    return int(state) % (2**62)


def metric_columns(env_name: str, n_states: int | None = None) -> list[str]:
    """Columns of ``metrics.csv`` for an env kind, in file order."""
    cols = ["loop", "elbo", "nll", "kl"]
    if env_name in C.DISCRETE_ENVS:
        cols += ["loglik_exact", "elbo_gap_pct", "ce_dbmm", "ce_exact", "paper_ce_dbmm", "paper_ce_exact", "kl_exact_dbmm"]
        cols += [f"mca_dbmm_{k}" for k in range(n_states)] + [f"mca_exact_{k}" for k in range(n_states)]
        cols += ["accuracy_dbmm", "accuracy_exact"]
    else:
        cols += ["mse_obs", "mse_dbmm", "mse_enkf", "mse_pf", "kl_dbmm", "kl_enkf", "pit_ks_dbmm", "pit_ks_enkf"]
    if env_name == "bridge":
        cols += ["gen_tv", "gen_tv_floor"]
    else:
        cols += ["gen_w1", "gen_w1_floor"]
    cols += ["buffer_trials", "update_steps", "train_loss", "lr", "kl_weight", *TIMING_COLUMNS]
    return cols


# ----------------------------------------------------------------------------- simulation
def simulate_observations(model, action: Tensor, generator: torch.Generator) -> Tensor:
    """Observations o_0..o_{L-1} of fresh env trials driven by a fixed action sequence.

    Args:
        model: the env's model description (``DiscretePOMDP`` or ``ContinuousPOMDP``).
        action: ``[N, L]`` int64 or ``[N, L, 1]`` float; ``action[:, t]`` follows o_t (the last unused).

    Returns:
        ``[N, L, *obs_shape]`` observations (the noise-floor sample of the simulator metric).
    """
    from envs.models import DiscretePOMDP

    n, length = action.shape[:2]
    discrete = isinstance(model, DiscretePOMDP)
    state = model.sample_initial_state((n,), generator)
    if discrete:
        first = torch.ones(n, dtype=torch.bool)
        obs = model.sample_observation(state, None, None, first, generator)
    else:
        obs = model.sample_observation(state, generator)
    out = [obs]
    not_first = torch.zeros(n, dtype=torch.bool)
    for t in range(1, length):
        a = action[:, t - 1]
        state = model.sample_transition(state, a, generator)
        if discrete:
            obs = model.sample_observation(state, obs, a, not_first, generator)
        else:
            obs = model.sample_observation(state, generator)
        out.append(obs)
    return torch.stack(out, 1)


# ----------------------------------------------------------------------------- collection
def _make_filtered_env(cfg_container: dict, model_state: dict | None, n_trials: int, dbmm=None):
    """``TransformedEnv(env, Compose(BeliefFilter(dbmm), *reference filters))``.

    With ``dbmm=None`` (a ``collector=multi`` worker) a DBMM is built and loaded from
    ``model_state``: workers filter with a copy, rebuilt every loop.
    """
    from torchrl.envs import Compose, TransformedEnv

    from dbmm_rl.filter import BeliefFilter

    cfg = OmegaConf.create(cfg_container)
    env = C.build_env(cfg, batch_size=n_trials, seed=0)
    if dbmm is None:
        dbmm = C.build_dbmm(cfg, env)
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


def _collect(cfg: DictConfig, tenv, policy, dbmm, loop: int, horizon: int) -> TensorDictBase:
    """One loop's trials ``[loop.trials, T]`` with the current DBMM filtering online."""
    from dbmm_rl.data import make_collector

    n = int(cfg.loop.trials)
    env_seed = _derive_seed(cfg.seed, loop, "env")
    policy_seed = _derive_seed(cfg.seed, loop, "policy")
    if cfg.collector.name == "single":
        _seed_transforms(tenv, _derive_seed(cfg.seed, loop, "reference"))
        policy.generator.manual_seed(policy_seed)
        collector = make_collector(tenv, policy, frames_per_batch=n * horizon, total_frames=n * horizon,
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
def _evaluate(cfg: DictConfig, rollout: TensorDictBase, sequences: TensorDictBase, dbmm, loss_module,
              model, loop: int) -> tuple[dict[str, float], dict[str, Any]]:
    """Metrics of one loop on its freshly collected trials, and the diagnostics for figures.

    Beliefs are scored over b_1..b_T (``("next", ...)``); the ELBO and the exact log-likelihood
    over the whole sequences o_0..o_T, both per step.
    """
    from dbmm_rl.bayes import forward_loglik

    row: dict[str, float] = {}
    diagnostics: dict[str, Any] = {}
    kl_weight = loss_module.kl_weight
    loss_module.kl_weight = 1.0
    torch.manual_seed(_derive_seed(cfg.seed, loop, "eval"))  # Monte-Carlo ELBO draws
    out = loss_module(sequences)
    loss_module.kl_weight = kl_weight
    row.update(elbo=out["elbo"].item(), nll=out["nll"].item(), kl=out["kl"].item())
    nxt = rollout["next"]
    if cfg.env.name in C.DISCRETE_ENVS:
        n_states = model.n_states
        state = nxt["state"]
        exact = nxt["bayes_belief"]
        learned = nxt["posterior_belief"]
        if learned.shape[-1] != n_states:
            raise ValueError(f"model.n_latent = {learned.shape[-1]} must equal the env's {n_states} states "
                             "for the aligned discrete metrics")
        row["loglik_exact"] = forward_loglik(model, sequences["observation"], sequences["action"]).mean().item()
        # how far the ELBO per step sits below the true model's log-likelihood, in % (ELBO ≤ log-lik)
        row["elbo_gap_pct"] = 100.0 * (row["loglik_exact"] - row["elbo"]) / abs(row["loglik_exact"])
        perm = M.align_states(state, learned.argmax(-1), n_states)
        aligned = M.permute_belief(learned, perm)
        row["ce_dbmm"] = M.proper_ce(aligned, state).item()
        row["ce_exact"] = M.proper_ce(exact, state).item()
        row["paper_ce_dbmm"] = M.paper_ce(aligned, state).item()
        row["paper_ce_exact"] = M.paper_ce(exact, state).item()
        row["kl_exact_dbmm"] = M.kl_categorical(exact, aligned).item()
        pred_dbmm, pred_exact = aligned.argmax(-1), exact.argmax(-1)
        mca_dbmm = M.multiclass_accuracy(state, pred_dbmm, n_states)
        mca_exact = M.multiclass_accuracy(state, pred_exact, n_states)
        for k in range(n_states):
            row[f"mca_dbmm_{k}"] = mca_dbmm[k].item()
            row[f"mca_exact_{k}"] = mca_exact[k].item()
        row["accuracy_dbmm"] = (pred_dbmm == state).double().mean().item()
        row["accuracy_exact"] = (pred_exact == state).double().mean().item()
        diagnostics["confusion"] = {"exact": M.confusion_matrix(state, pred_exact, n_states).tolist(),
                                    "DBMM (aligned)": M.confusion_matrix(state, pred_dbmm, n_states).tolist()}
        conf_d, freq_d, _ = M.reliability_bins(aligned, state)
        conf_e, freq_e, _ = M.reliability_bins(exact, state)
        diagnostics["bin_confidence"] = {"DBMM": conf_d.tolist(), "exact": conf_e.tolist()}
        diagnostics["bin_frequency"] = {"DBMM": freq_d.tolist(), "exact": freq_e.tolist()}
        diagnostics["permutation"] = perm.tolist()
    else:
        state = nxt["state"]
        obs = nxt["observation"]
        loc, scale = dbmm.family.split(nxt["posterior_belief"])
        enkf, pf = nxt["enkf_belief"], nxt["pf_belief"]
        row["mse_obs"] = M.mse(obs, state).item()
        row["mse_dbmm"] = M.mse(loc, state).item()
        row["mse_enkf"] = M.mse(enkf[..., :1], state).item()
        row["mse_pf"] = M.mse(pf[..., :1], state).item()
        pf_std = pf[..., 1:].clamp_min(1e-6)
        row["kl_dbmm"] = M.kl_gaussian(pf[..., :1], pf_std, loc, scale).mean().item()
        row["kl_enkf"] = M.kl_gaussian(pf[..., :1], pf_std, enkf[..., :1], enkf[..., 1:].clamp_min(1e-6)).mean().item()
        pit_dbmm = M.gaussian_pit(state, loc, scale)
        pit_enkf = M.gaussian_pit(state, enkf[..., :1], enkf[..., 1:].clamp_min(1e-6))
        row["pit_ks_dbmm"] = M.pit_ks(pit_dbmm).item()
        row["pit_ks_enkf"] = M.pit_ks(pit_enkf).item()
        diagnostics["pit"] = {"DBMM": pit_dbmm.flatten().float(), "EnKF": pit_enkf.flatten().float()}
    # The learned model as a simulator: same actions as the evaluation trials.
    n_sim = int(cfg.loop.simulator_trials)
    action = sequences["action"][:n_sim]
    env_obs = sequences["observation"][:n_sim]
    generated = dbmm.generate(action, torch.Generator().manual_seed(_derive_seed(cfg.seed, loop, "simulator")))
    floor_obs = simulate_observations(model, action, torch.Generator().manual_seed(_derive_seed(cfg.seed, loop, "floor")))
    gen_obs = generated["observation"]
    if cfg.env.name == "bridge":
        n_obs = model.n_observations
        row["gen_tv"] = M.gen_tv(gen_obs, env_obs, n_obs).item()
        row["gen_tv_floor"] = M.gen_tv(floor_obs, env_obs, n_obs).item()
    else:
        row["gen_w1"] = M.gen_w1(gen_obs, env_obs).item()
        row["gen_w1_floor"] = M.gen_w1(floor_obs, env_obs).item()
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
    return TensorDict({"observation": seq["observation"], "action": seq["action"], "mask": seq["mask"],
                       "initial_prior": initial}, batch_size=[batch_size])


def _update(cfg: DictConfig, loss_module, optimizer, scheduler, buffer, global_step: int, loop: int) -> tuple[int, float, int]:
    """Gradient steps of one loop; returns (global step, mean training loss, steps taken)."""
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
        global_step += 1
        total += loss.item()
        count += 1
        if count % 20 == 0:
            bar.set_postfix(elbo=f"{out['elbo'].item():.4f}")
    return global_step, (total / count if count else float("nan")), count


# ----------------------------------------------------------------------------- outputs
def _format(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _write_metrics(path: Path, rows: list[dict], columns: list[str]) -> None:
    """``metrics.csv`` from all rows so far, atomically (rewritten whole every loop)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_format(row[c]) for c in columns])
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _make_logger(cfg: DictConfig, run_dir: Path):
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    log_dir = str(run_dir / "logs")
    if cfg.logger.name == "csv":
        return CSVLogger(exp_name="dbmm", log_dir=log_dir)
    return TensorboardLogger(exp_name="dbmm", log_dir=log_dir)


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
    free = lambda key: any(key == f or key.startswith(f + ".") for f in _RESUME_FREE_KEYS)  # noqa: E731
    diff = sorted(k for k in set(a) | set(b) if not free(k) and a.get(k) != b.get(k))
    if diff:
        details = ", ".join(f"{k}: checkpoint {a.get(k)!r} vs now {b.get(k)!r}" for k in diff[:8])
        raise ValueError(f"resume=true: the config differs from the one in {str(path)!r} ({details}); "
                         "resume with the same config or start a new run directory")


def _to_jsonable(obj: Any) -> Any:
    if isinstance(obj, Tensor):
        return obj.tolist()
    if isinstance(obj, Mapping):
        return {k: _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_jsonable(v) for v in obj]
    return obj


# ----------------------------------------------------------------------------- the loop
def run(cfg: DictConfig, run_dir: str | os.PathLike) -> list[dict[str, float]]:
    """Run (or resume) the training loop of ``cfg`` in ``run_dir``; returns the metrics rows.

    Raises:
        ValueError: a bad config (before any work), ``resume=false`` with a checkpoint already
            in ``run_dir``, or ``resume=true`` with a different config.
        CheckpointError: ``resume=true`` and the checkpoint is truncated or corrupt.
    """
    C.validate_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / CHECKPOINT
    container = OmegaConf.to_container(cfg, resolve=True)
    for stale in run_dir.glob(f".{CHECKPOINT}.*.tmp"):  # left by a kill during a checkpoint write
        stale.unlink()
    if ckpt_path.exists() and not cfg.resume:
        raise ValueError(f"{str(ckpt_path)!r} exists: pass resume=true to continue that run, or choose a new "
                         "hydra.run.dir")
    start, cpu_start = time.perf_counter(), time.process_time()
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(_derive_seed(cfg.seed, 0, "torch"))  # network initialisation

    n_trials = int(cfg.loop.trials)
    probe_env = C.build_env(cfg, batch_size=1, seed=0)
    dbmm = C.build_dbmm(cfg, probe_env)
    tenv = _make_filtered_env(container, None, n_trials, dbmm=dbmm) if cfg.collector.name == "single" else None
    policy = C.build_policy(cfg, tenv.base_env, seed=0) if tenv is not None else None
    model = probe_env.model
    if cfg.loop.get("init_search") is not None:
        from dbmm_rl.global_init import check_search

        check_search(cfg.loop.init_search, dbmm)
    loss_module = C.build_loss(cfg, dbmm)
    optimizer = C.build_optimizer(cfg, [p for p in loss_module.parameters() if p.requires_grad])
    scheduler = C.build_lr_scheduler(cfg, optimizer)
    capacity = n_trials * (int(cfg.loop.evaluations) if cfg.loop.buffer == "all" else 1)
    from dbmm_rl.data import make_replay_buffer

    if cfg.loop.storage == "memmap":
        # The checkpoint holds the trials; stale memmap files of a killed run must not be reused.
        import shutil

        shutil.rmtree(run_dir / "buffer", ignore_errors=True)
    buffer = make_replay_buffer(capacity, storage=cfg.loop.storage, scratch_dir=run_dir / "buffer",
                                buffer_mode="all" if cfg.loop.buffer == "all" else "latest",
                                seed=_derive_seed(cfg.seed, 0, "sample"))
    rows: list[dict[str, float]] = []
    diagnostics: dict[str, Any] = {}
    first_loop, global_step = 0, 0
    population = None  # the basin search's IO-HMM population (loop.init_search)
    generators = {"policy": policy.generator} if policy is not None else {}
    if tenv is not None and isinstance(getattr(tenv.base_env, "_generator", None), torch.Generator):
        generators["env"] = tenv.base_env._generator

    if cfg.resume and ckpt_path.exists():
        state = load_checkpoint(ckpt_path)
        for key in ("config", "loop", "global_step", "model", "optimizer", "scheduler", "buffer", "rows", "rng"):
            if key not in state:
                raise CheckpointError(f"checkpoint {str(ckpt_path)!r} has no {key!r} entry")
        _check_resume_config(state["config"], container, ckpt_path)
        if len(state["rows"]) != state["loop"]:
            raise CheckpointError(f"checkpoint {str(ckpt_path)!r}: {len(state['rows'])} metrics rows for "
                                  f"{state['loop']} finished loops")
        dbmm.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        if capacity < int(state["buffer"]["n_trials"]):
            raise ValueError(f"resume=true: loop.evaluations = {cfg.loop.evaluations} leaves a buffer of "
                             f"{capacity} trials, the checkpoint holds {state['buffer']['n_trials']}")
        buffer.load_state_dict(state["buffer"])
        restore_rng_state(state["rng"], generators)
        rows = list(state["rows"])
        diagnostics = state.get("diagnostics", {})
        first_loop, global_step = int(state["loop"]), int(state["global_step"])
        if state.get("search") is not None:
            from dbmm_rl.global_init import HMMParams

            population = HMMParams(**state["search"])
        log.info("resumed %s at loop %d (%d trials in the buffer)", ckpt_path, first_loop, len(buffer))
    elif cfg.resume:
        log.info("resume=true but no checkpoint in %s: starting a new run", run_dir)

    columns = metric_columns(cfg.env.name, getattr(model, "n_states", None))
    logger = _make_logger(cfg, run_dir)
    loops = tqdm(range(first_loop, int(cfg.loop.evaluations)), desc="loops", initial=first_loop,
                 total=int(cfg.loop.evaluations), disable=not cfg.loop.progress)
    for loop in loops:
        t0 = time.perf_counter()
        dbmm.eval()
        rollout = _collect(cfg, tenv, policy, dbmm, loop, probe_env.horizon)
        t1 = time.perf_counter()
        from dbmm_rl.data import trajectories_to_sequences

        sequences = trajectories_to_sequences(rollout)
        row, diagnostics = _evaluate(cfg, rollout, sequences, dbmm, loss_module, model, loop)
        t2 = time.perf_counter()
        buffer.new_loop()
        # Reference beliefs and done flags are evaluation-only; leaving them out keeps the buffer
        # (and every checkpoint, which holds it) a quarter smaller.
        buffer.extend(sequences.exclude(*_NOT_BUFFERED))
        dbmm.train()
        search = cfg.loop.get("init_search")
        if search is not None and loop in search.loops:  # global search of the likelihood basin
            from dbmm_rl.global_init import init_search

            found, population = init_search(dbmm, loss_module, buffer.all(), search,
                                            _derive_seed(cfg.seed, loop, "search"), population)
            if found["loaded"]:
                optimizer.state.clear()  # Adam's moments belong to the basin just left
            log.info("loop %d: basin search %s", loop, found)
        torch.manual_seed(_derive_seed(cfg.seed, loop, "torch"))
        buffer.generator.manual_seed(_derive_seed(cfg.seed, loop, "sample"))
        global_step, train_loss, steps = _update(cfg, loss_module, optimizer, scheduler, buffer, global_step, loop)
        t3 = time.perf_counter()
        row.update(loop=loop, buffer_trials=len(buffer), update_steps=steps, train_loss=train_loss,
                   lr=optimizer.param_groups[0]["lr"], kl_weight=float(loss_module.kl_weight),
                   collect_seconds=t1 - t0, eval_seconds=t2 - t1, train_seconds=t3 - t2)
        rows.append({c: row[c] for c in columns})
        save_checkpoint(ckpt_path, {
            "format": 1, "config": container, "loop": loop + 1, "global_step": global_step,
            "model": dbmm.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "buffer": buffer.state_dict(), "rows": rows, "diagnostics": diagnostics,
            "rng": capture_rng_state(generators),
            "search": None if population is None else vars(population),
        })
        _write_metrics(run_dir / METRICS, rows, columns)
        for key, value in row.items():
            logger.log_scalar(key, float(value), step=loop)
        headline = ("paper_ce_dbmm", "paper_ce_exact", "ce_dbmm", "ce_exact") if cfg.env.name in C.DISCRETE_ENVS \
            else ("mse_dbmm", "mse_pf", "mse_obs")
        loops.set_postfix({k: f"{row[k]:.4f}" for k in ("elbo", *headline)})
        log.info("loop %d: %s", loop, ", ".join(f"{k}={row[k]:.4f}" for k in ("elbo", *headline)))

    if not (run_dir / METRICS).exists() and rows:
        _write_metrics(run_dir / METRICS, rows, columns)
    summary = {"final": rows[-1] if rows else None, "loops": len(rows),
               "elbo_gap_pct": rows[-1].get("elbo_gap_pct") if rows else None,
               "wall_seconds_this_process": time.perf_counter() - start,
               # CPU time: with threads=1 it is what the wall time would be on an idle machine.
               "cpu_seconds_this_process": time.process_time() - cpu_start,
               "train_seconds_total": sum(r["train_seconds"] for r in rows),
               "config": container}
    tmp = run_dir / f".{SUMMARY}.tmp"
    tmp.write_text(json.dumps(_to_jsonable(summary), indent=2))
    os.replace(tmp, run_dir / SUMMARY)
    if rows and cfg.loop.figures:
        from dbmm_rl.plots import plot_run

        plot_run(rows, diagnostics, run_dir / FIGURES, discrete=cfg.env.name in C.DISCRETE_ENVS)
    return rows


# "../conf" resolved against this file rather than left relative: Hydra resolves a relative
# path against the *calling* module, which for the `dbmm-train` console script is not a file path.
CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


@hydra.main(config_path=CONF_DIR, config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-train``, ``python -m dbmm_rl.train``)."""
    from hydra.core.hydra_config import HydraConfig

    C.validate_config(cfg)
    run(cfg, HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    main()
