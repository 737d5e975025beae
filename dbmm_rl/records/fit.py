"""``dbmm-fit``: fit a DBMM from logged records only (no simulator).

``dbmm-fit data=PATH model.n_states=K hydra.run.dir=DIR`` (config ``conf/fit.yaml``):

1. load the records (:mod:`dbmm_rl.records.format`) and hold some out for validation
   (:func:`make_validation`): whole trials (``validation`` fraction, seeded by ``seed``) when
   at least ``min_validation_trials`` would be held out, else the last ``block`` fraction of every
   trial (the filter runs through the block; only its predictive terms are scored);
2. for each number of states K (``model.n_states``: an int, a list, or ``auto`` =
   ``model.auto_states``) fit several restarts: for a hidden Markov model (categorical beliefs,
   ``bayes``/``bayes_kappa`` without residual networks, categorical κ) the basin search
   :func:`dbmm_rl.training.global_init.basin_search` (random Dirichlet and structured starts,
   Baum–Welch, L-BFGS, split–merge moves), each fit loaded into the DBMM
   (:func:`~dbmm_rl.training.global_init.load_hmm`); otherwise ``restarts`` randomly initialised
   models trained by Adam, early-stopped on the validation score in optimiser steps;
3. keep the restart with the best validation log-likelihood (ELBO) per scored step, with the
   paired standard error to the runner-up; choose K (``select_k``): the smallest K within one
   paired standard error of the best (``one_se``) or the best (``best``);
4. refit the chosen model on every record (``refit``), and write ``metrics.csv``,
   ``summary.json``, ``model.pt`` (:func:`dbmm_rl.records.io.save_model`),
   ``learned_model.json`` (transition matrices per action, observation model, initial belief;
   states ordered so that state 0 is the most frequent initial state) and ``figures/``.

ELBO per step: the enumerated (categorical beliefs) or Monte-Carlo (Gaussian) bound of the
filtering prior, summed over the scored steps, divided by their number. For a hidden Markov
model it is the exact predictive log-likelihood per observed step, directly comparable to a known
model's.

Data-parallel fitting (Adam restarts): under ``torchrun --nproc_per_node N dbmm-fit …`` every
process loads the records, takes its share of each minibatch, and gradients are summed with
``torch.distributed`` (gloo on CPU, NCCL on GPU), weighted so that the step equals a single
process's at the same global batch. The basin search runs on every process alike. Rank 0 writes
the outputs.
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf
from tensordict import TensorDict
from tqdm.auto import tqdm

from dbmm_rl.common.app import hydra_app
from dbmm_rl.common.checkpoint import atomic_write_text
from dbmm_rl.common.config import ConfigError, schema_field, validate_schema
from dbmm_rl.common.metrics_csv import write_metrics
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.records.ensemble import ENSEMBLE_KINDS, MIN_PRIOR, check_posterior, clear_ensemble
from dbmm_rl.records.format import SPACE_KINDS, load_records, model_input
from dbmm_rl.records.learned import learned_model, publish_state_order, state_order  # noqa: F401  (re-exported)
from dbmm_rl.records.rewards import attach_reward_model, check_joint, joint_in_order, joint_reward_fit, uses_joint
from dbmm_rl.training import global_init
from dbmm_rl.training.config import CONF_DIR, CONF_PATH  # noqa: F401  (CONF_DIR: for initialize_config_dir)

__all__ = ["FitConfig", "fit", "main", "elbo_sums", "step_terms", "learned_model", "make_validation",
           "Validation", "METRIC_COLUMNS"]

log = logging.getLogger(__name__)

METRIC_COLUMNS = ["n_states", "restart", "stage", "epoch", "train_elbo", "val_elbo", "steps", "seconds"]
VALIDATION_SCHEMES = ("auto", "trials", "blocks")
SELECT_K = ("one_se", "best")
REWARD_MODELS = ("auto", "least_squares", "joint")  # records/rewards.py


# ----------------------------------------------------------------------------- config schema
@dataclass
class FitModelConfig:
    n_states: Any = 5                 # int, list of ints, or "auto"
    auto_states: list[int] = field(default_factory=lambda: [2, 3, 4, 5, 6])
    architecture: str = "bayes_kappa"
    residual: bool | None = None      # null: false for the Bayes-structured architectures
    hidden: int = 100
    depth: int = 1
    belief: str | None = None         # null: categorical for discrete observations, else gaussian
    observation: str | None = None    # null: categorical / gaussian from the records
    obs_upper_bound: float | None = None
    autoregressive_obs: bool = False
    initial: str = "learned"          # learned | stationary | fixed (b̃_0; build_dbmm(initial=...))
    initial_probs: list[float] | None = None  # the fixed b̃_0, with initial=fixed
    extra: dict[str, Any] = field(default_factory=dict)  # further build_dbmm keyword arguments


@dataclass
class FitOptimConfig:
    lr: float = schema_field(1.0e-2, low=0.0, low_open=True)
    batch_size: int = schema_field(50, low=1)
    max_steps: int = schema_field(2400, low=1)
    patience_steps: int = schema_field(120, low=1)
    min_delta: float = 1.0e-5
    clip_value: float | None = 10.0


@dataclass
class FitSearchConfig:
    enabled: Any = "auto"             # auto | true | false
    random: int = schema_field(8, low=0)
    structured: int = schema_field(4, low=0)
    concentration: float = schema_field(1.0, low=0.0, low_open=True)
    em_iterations: int = schema_field(60, low=0)
    keep: int = schema_field(3, low=0)
    lbfgs_passes: int = schema_field(150, low=0)
    split_merge_rounds: int = schema_field(2, low=0)
    split_merge_top: int = schema_field(3, low=1)
    split_merge_screen: int = schema_field(10, low=0)
    polish_steps: int = schema_field(0, low=0)


@dataclass
class FitRewardEMConfig:
    random: int = schema_field(12, low=0)
    structured: int = schema_field(12, low=0)
    screen_iterations: int = schema_field(40, low=0)
    keep: int = schema_field(4, low=1)
    iterations: int = schema_field(400, low=0)
    tol: float = schema_field(1.0e-6, low=0.0)
    sd_floor: float = schema_field(1.0e-3, low=0.0, low_open=True)
    pseudo_count: float = schema_field(1.0e-3, low=0.0)


@dataclass
class FitConfig:
    data: str = MISSING
    actions: str = schema_field("auto", choices=SPACE_KINDS)
    observations: str = schema_field("auto", choices=SPACE_KINDS)
    n_actions: int | None = None
    n_observations: int | None = None
    validation: float = schema_field(0.2, low=0.0, high=1.0, low_open=True, high_open=True)
    validation_scheme: str = schema_field("auto", choices=lambda: VALIDATION_SCHEMES)
    block: float = schema_field(0.2, low=0.0, high=1.0, low_open=True, high_open=True)
    min_validation_trials: int = schema_field(10, low=1)
    select_k: str = schema_field("one_se", choices=lambda: SELECT_K)
    refit: bool = True
    seed: int = 0
    restarts: int = schema_field(4, low=1)
    screen_steps: int = schema_field(64, low=0)
    mc_samples: int = schema_field(16, low=1)
    threads: int | None = 1
    progress: bool = True
    figures: bool = True
    ensemble: int = schema_field(0, low=0)  # N > 0: also N members (records/ensemble.py)
    ensemble_kind: str = schema_field("auto", choices=lambda: ENSEMBLE_KINDS)
    ensemble_prior: float = schema_field(1.0, low=MIN_PRIOR)
    reward_model: str = schema_field("auto", choices=lambda: REWARD_MODELS)
    reward_em: FitRewardEMConfig = field(default_factory=FitRewardEMConfig)
    model: FitModelConfig = field(default_factory=FitModelConfig)
    optim: FitOptimConfig = field(default_factory=FitOptimConfig)
    search: FitSearchConfig = field(default_factory=FitSearchConfig)


def _register() -> None:
    cs = ConfigStore.instance()
    cs.store(name="fit_schema", node=FitConfig)


_register()


# ----------------------------------------------------------------------------- helpers
def _dist():
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def _rank_world() -> tuple[int, int]:
    d = _dist()
    return (d.get_rank(), d.get_world_size()) if d else (0, 1)


def _validate(cfg: Any) -> list[int]:
    def bad(key, value, expected):
        raise ConfigError(f"config key {key!r} = {value!r}: expected {expected}")

    validate_schema(FitConfig, cfg)  # keys, types, choices and ranges (ConfigError naming the key)
    if cfg.search.enabled not in ("auto", True, False):
        bad("search.enabled", cfg.search.enabled, "auto, true or false")
    if cfg.search.random + cfg.search.structured < 1:
        bad("search.random", cfg.search.random, "search.random + search.structured >= 1")
    ns = cfg.model.n_states
    if ns == "auto":
        ns = list(cfg.model.auto_states)
    elif isinstance(ns, int) and not isinstance(ns, bool):
        ns = [ns]
    elif isinstance(ns, (list, tuple)) or OmegaConf.is_list(ns):
        ns = list(ns)
    else:
        bad("model.n_states", ns, "an int, a list of ints, or 'auto'")
    if not ns or not all(isinstance(k, int) and not isinstance(k, bool) and k >= 1 for k in ns):
        bad("model.n_states", cfg.model.n_states, "ints >= 1 (or 'auto' with model.auto_states)")
    return sorted(set(ns), key=ns.index)


def build_kwargs_for(cfg: Any, records, n_states: int) -> dict[str, Any]:
    """``build_dbmm`` keyword arguments for ``records`` with ``n_states`` latent states."""
    m = cfg.model
    observation = m.observation or ("categorical" if records.discrete_observations else "gaussian")
    belief = m.belief or ("categorical" if records.discrete_observations or observation != "gaussian"
                          else "gaussian")
    kwargs: dict[str, Any] = {"belief": belief, "n_states": int(n_states), "observation": observation,
                              "architecture": m.architecture, "hidden": int(m.hidden), "depth": int(m.depth),
                              "autoregressive_obs": bool(m.autoregressive_obs)}
    if m.obs_upper_bound is not None:
        kwargs["obs_upper_bound"] = float(m.obs_upper_bound)
    residual = m.get("residual", None)
    if residual is None:
        # Residual networks off by default for the structured nets: measured on bridge records,
        # they fit the training trials and end further from the true likelihood (docs/records.md).
        residual = m.architecture not in ("bayes", "bayes_kappa") or belief != "categorical"
        residual = residual or bool(m.autoregressive_obs)
    if not residual:
        kwargs["residual"] = False
    if m.get("initial", "learned") != "learned":  # b̃_0 convention (model.initial, model.initial_probs)
        kwargs.update(initial=str(m.initial), initial_probs=None if m.initial_probs is None else list(m.initial_probs))
    kwargs.update(records.dbmm_spaces())
    if observation != "categorical":
        kwargs.pop("n_observations", None)
    kwargs.update(OmegaConf.to_container(m.extra, resolve=True) if OmegaConf.is_config(m.extra) else dict(m.extra))
    return kwargs


@torch.no_grad()
def step_terms(dbmm, data: TensorDict, mc_samples: int = 16, generator: torch.Generator | None = None) -> torch.Tensor:
    """The ELBO's term of every step of ``data`` ``[B, L]`` (float64 ``[B, L]``, 0 where the step is
    padding or its observation missing).

    Categorical beliefs: the enumerated bound (exact; for a hidden Markov model the predictive
    log-likelihood ``log p(o_t | o_<t, a_<t)``); Gaussian beliefs: ``mc_samples`` reparameterised
    draws of E_b[log κ] and the closed-form KL.
    """
    from dbmm_rl.model.loss import elbo_terms

    inp = model_input(data)
    out = dbmm.filter(inp["observation"], inp["action"], mask=inp["mask"], observed=inp["observed"])
    weight = data["mask"] & data["observed"]
    if dbmm.categorical:
        exp_ll, kl = elbo_terms(out)
        terms = exp_ll - kl
    else:
        fam = dbmm.family
        post, prior = out["posterior_belief"], out["prior_belief"]
        draws = fam.mc_states(post, mc_samples, generator)
        terms = dbmm.expected_obs_loglik(inp["observation"], draws) - fam.kl(post, prior)
    return torch.where(weight, terms.double(), torch.zeros((), dtype=torch.float64))


def elbo_sums(dbmm, data: TensorDict, mc_samples: int = 16, generator: torch.Generator | None = None
              ) -> tuple[float, int]:
    """``(Σ ELBO terms over observed steps, number of observed steps)`` of ``data`` ``[B, L]``
    (:func:`step_terms` summed).

    >>> from tensordict import TensorDict
    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> m = build_dbmm(belief="categorical", n_states=2, n_actions=2, observation="categorical",
    ...                n_observations=3, architecture="bayes_kappa", hidden=4)
    >>> ones = torch.ones(1, 3, dtype=torch.bool)
    >>> td = TensorDict({"observation": torch.tensor([[0, 2, 1]]), "action": torch.tensor([[1, 0, 0]]),
    ...                  "mask": ones, "observed": torch.tensor([[True, False, True]])}, [1, 3])
    >>> total, count = elbo_sums(m, td)
    >>> count, total < 0
    (2, True)
    """
    terms = step_terms(dbmm, data, mc_samples, generator)
    return float(terms.sum()), int((data["mask"] & data["observed"]).sum())


# ----------------------------------------------------------------------------- validation
@dataclass
class Validation:
    """What the models are fitted on and how they are scored.

    Attributes:
        scheme: ``"trials"`` (whole trials held out) or ``"blocks"`` (the end of every trial).
        fit: ``[B_fit, L]`` trials the models are fitted on (blocks: every trial, the block's
            observations marked missing).
        val: ``[B_val, L]`` trials the filter runs through when scoring.
        scored: bool ``[B_val, L]``: the steps whose predictive terms are scored (never none).
        units: int64 ``[B_val, L]``: the unit (trial, or block chunk) of every scored step, -1
            elsewhere; standard errors are taken over units.
        text: the scheme in words (logged and written to ``summary.json``).
    """

    scheme: str
    fit: TensorDict
    val: TensorDict
    scored: torch.Tensor
    units: torch.Tensor
    n_units: int
    text: str
    fit_trials: list
    val_trials: list

    @property
    def n_scored(self) -> int:
        return int(self.scored.sum())

    def unit_sums(self, terms: torch.Tensor) -> torch.Tensor:
        """Σ of ``terms [B_val, L]`` over the scored steps of every unit: float64 ``[n_units]``."""
        keep = self.scored
        return torch.zeros(self.n_units, dtype=torch.float64).index_add_(0, self.units[keep], terms[keep].double())


def make_validation(records, cfg) -> Validation:
    """The validation scheme of ``cfg`` for ``records`` (see the module docstring).

    ``validation_scheme=auto``: whole trials when ``round(validation · B)`` >= ``min_validation_trials``,
    else blocks. Blocks: the last ``ceil(block · L_b)`` steps of every trial of >= 2 steps; the
    units are the trials when there are >= 10 of them, else chunks of consecutive scored steps
    (about 10 units, at least 5 steps each). Raises ValueError when nothing would be scored.
    """
    n = len(records)
    n_val = int(round(float(cfg.validation) * n))
    scheme = cfg.validation_scheme
    if scheme == "auto":
        scheme = "trials" if n_val >= int(cfg.min_validation_trials) and n - n_val >= 1 else "blocks"
    data = records.data
    if scheme == "trials":
        if n < 2:
            raise ValueError(f"config key 'validation_scheme' = 'trials': the records have {n} trial(s); "
                             "use validation_scheme=blocks (or auto)")
        train, val = records.split(float(cfg.validation), seed=int(cfg.seed))
        scored = val.data["mask"] & val.data["observed"]
        if not scored.any():
            raise ValueError(f"the {len(val)} validation trials have no observed step; use validation_scheme=blocks")
        units = torch.where(scored, torch.arange(len(val)).unsqueeze(1).expand_as(scored), -1)
        text = (f"trials: {len(val)} of {n} trials held out (validation={cfg.validation}, seed {cfg.seed}); "
                f"{int(scored.sum())} scored steps; standard errors over the {len(val)} trials")
        return Validation("trials", train.data, val.data, scored, units, len(val), text,
                          list(train.trials), list(val.trials))
    lengths = records.lengths
    held = torch.where(lengths >= 2, torch.ceil(float(cfg.block) * lengths.double()).long().clamp(1), 0)
    held = torch.minimum(held, (lengths - 1).clamp_min(0))
    steps = torch.arange(data.batch_size[1]).unsqueeze(0)
    in_block = (steps >= (lengths - held).unsqueeze(1)) & data["mask"]
    scored = in_block & data["observed"]
    if not scored.any():
        raise ValueError(f"validation by blocks: the last {cfg.block:g} of the trials hold no observed step "
                         "(raise 'block', or record more steps)")
    fit = data.clone()
    fit["observed"] = data["observed"] & ~in_block
    if n >= 10:
        units = torch.where(scored, torch.arange(n).unsqueeze(1).expand_as(scored), -1)
        n_units, unit_text = n, f"the {n} trials' blocks"
    else:
        chunk = max(5, math.ceil(int(scored.sum()) / 10))
        rank = torch.cumsum(scored.flatten().long(), 0).reshape(scored.shape) - 1  # global order of scored steps
        units = torch.where(scored, rank // chunk, -1)
        n_units = int(units.max()) + 1
        unit_text = (f"{n_units} chunks of {chunk} consecutive scored steps (neighbouring steps are correlated: "
                     "the standard errors are indicative)")
    text = (f"blocks: the last {cfg.block:g} of every trial held out ({int(in_block.sum())} steps, "
            f"{int(scored.sum())} observed and scored; the filter runs through them), the rest fitted; "
            f"standard errors over {unit_text}")
    trials = list(records.trials)
    return Validation("blocks", fit, data, scored, units, n_units, text, trials, trials)


def _paired(a: torch.Tensor, b: torch.Tensor, n_steps: int) -> tuple[float, float]:
    """``(mean per step of a − b, its standard error)`` from per-unit sums ``a``, ``b`` ``[U]``."""
    diff = a - b
    se = float(diff.std() * math.sqrt(diff.numel())) / n_steps if diff.numel() > 1 else float("nan")
    return float(diff.sum()) / n_steps, se


# ----------------------------------------------------------------------------- restarts
@dataclass
class Restart:
    """One fitted restart: where it started, its best state and its scores."""

    restart: int
    origin: str
    state: dict
    val: float                # validation ELBO per scored step
    units: torch.Tensor       # the validation terms summed per unit [n_units]
    train: float              # training ELBO (log-likelihood) per observed step
    iterations: dict
    seconds: float

    def report(self) -> dict:
        return {"restart": self.restart, "origin": self.origin, "val_elbo": self.val, "train_elbo": self.train,
                **self.iterations, "seconds": self.seconds}


def _score(dbmm, plan: Validation, cfg, seed: int) -> tuple[float, torch.Tensor]:
    """(validation ELBO per scored step, per-unit sums) of ``dbmm`` (eval mode, seeded MC draws)."""
    was = dbmm.training
    dbmm.eval()
    terms = step_terms(dbmm, plan.val, int(cfg.mc_samples), torch.Generator().manual_seed(seed))
    dbmm.train(was)
    terms = torch.where(plan.scored, terms, torch.zeros((), dtype=torch.float64))
    return float(terms.sum()) / plan.n_scored, plan.unit_sums(terms)


def _steps_of(batch: TensorDict) -> int:
    return int((batch["mask"] & batch["observed"]).sum())


class _Trainer:
    """One model: Adam on the negative ELBO, one pass over the fitted trials at a time, tracking
    its best state by the validation score."""

    def __init__(self, cfg, kwargs: dict, plan: Validation, seed: int, state: dict | None = None):
        from dbmm_rl.model.loss import DBMMLoss

        torch.manual_seed(seed)
        self.cfg, self.seed, self.plan = cfg, seed, plan
        self.dbmm = build_dbmm(**kwargs)
        if state is not None:
            self.dbmm.load_state_dict(state)
        self.loss = DBMMLoss(self.dbmm, estimator="enumerate" if self.dbmm.categorical else "mc",
                             n_samples=int(cfg.mc_samples) if not self.dbmm.categorical else 1)
        self.params = [p for p in self.loss.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=float(cfg.optim.lr))
        self.train_data = model_input(plan.fit)
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.epoch, self.steps, self.best_step, self.last_train = 0, 0, 0, float("nan")
        self.best, self.best_units = _score(self.dbmm, plan, cfg, seed)
        self.initial_val = self.best
        self.best_state = {k: v.detach().clone() for k, v in self.dbmm.state_dict().items()}
        self.best_epoch = 0

    def run_epoch(self) -> tuple[float, float]:
        """One pass over the fitted trials; returns (train ELBO per step, validation ELBO per step)."""
        rank, world = _rank_world()
        d = _dist()
        n = self.train_data.batch_size[0]
        bs = int(self.cfg.optim.batch_size)
        order = torch.randperm(n, generator=self.generator)
        clip = self.cfg.optim.clip_value
        total, count = 0.0, 0.0
        for lo in range(0, n, bs):
            batch = self.train_data[order[lo:lo + bs]]
            # DBMMLoss averages over the steps that carry an observation (neither padding nor missing)
            global_steps = max(float(_steps_of(batch)), 1.0)
            local = batch[rank::world]
            local_steps = float(_steps_of(local)) if local.batch_size[0] else 0.0
            self.optimizer.zero_grad(set_to_none=True)
            if local_steps > 0:
                out = self.loss(local)
                loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"epoch {self.epoch}: the loss is {loss.item()}")
                # DBMMLoss averages over its own steps: reweight to the global batch's mean.
                (loss * (local_steps / global_steps)).backward()
                total += float(out["elbo"]) * local_steps
                count += local_steps
            if d:
                for p in self.params:
                    if p.grad is None:
                        p.grad = torch.zeros_like(p)
                    d.all_reduce(p.grad)
            if clip is not None:
                torch.nn.utils.clip_grad_value_(self.params, float(clip))
            self.optimizer.step()
            self.steps += 1
        if d:
            t = torch.tensor([total, count], dtype=torch.float64)
            d.all_reduce(t)
            total, count = float(t[0]), float(t[1])
        self.epoch += 1
        self.last_train = total / max(count, 1.0)
        val, units = _score(self.dbmm, self.plan, self.cfg, self.seed)
        if val > self.best + float(self.cfg.optim.min_delta):
            self.best, self.best_units, self.best_epoch, self.best_step = val, units, self.epoch, self.steps
            self.best_state = {k: v.detach().clone() for k, v in self.dbmm.state_dict().items()}
        return self.last_train, val

    def train(self, max_steps: int, on_epoch) -> None:
        """Epochs until ``max_steps`` optimiser steps in all, or ``optim.patience_steps`` steps without
        a better validation score (steps, not epochs: the same patience for 1 trial as for 1000)."""
        while self.steps < max_steps:
            tr, va = self.run_epoch()
            on_epoch(self, tr, va)
            if self.steps - self.best_step >= int(self.cfg.optim.patience_steps):
                return

    def restore_best(self):
        self.dbmm.load_state_dict(self.best_state)
        self.dbmm.eval()
        return self.dbmm


def _count_parameters(dbmm) -> tuple[int, int]:
    """(trainable parameters, free parameters of the structured HMM part: matrices, κ table, b̃_0)."""
    total = sum(p.numel() for p in dbmm.parameters() if p.requires_grad)
    kw = getattr(dbmm, "build_kwargs", {}) or {}
    k = kw.get("n_states", 0)
    if dbmm.categorical and kw.get("n_actions") and kw.get("observation") == "categorical":
        structured = kw["n_actions"] * k * (k - 1) + k * (kw["n_observations"] - 1) + (k - 1)
    else:
        structured = total
    return total, structured


def _restart_seed(cfg, k: int, r: int) -> int:
    return int(np.random.SeedSequence([int(cfg.seed), int(k), r]).generate_state(1)[0])


def _is_hidden_markov(cfg, kwargs: dict) -> bool:
    """Whether this K is fitted by the basin search (``search.enabled``; auto: hidden Markov models)."""
    enabled = cfg.search.enabled
    if enabled is False:
        return False
    hidden_markov = global_init.is_hidden_markov(build_dbmm(**kwargs))
    if enabled is True and not hidden_markov:
        raise ValueError("config key 'search.enabled' = true: the basin search needs a hidden Markov model "
                         "(model.belief=categorical, model.architecture=bayes or bayes_kappa, model.residual=false, "
                         "a categorical non-autoregressive observation model); set search.enabled=auto")
    return hidden_markov


def _search_restarts(cfg, kwargs: dict, plan: Validation, k: int, t0: float) -> list[Restart]:
    """The basin search's fits on ``plan.fit``, each loaded into a DBMM and scored on ``plan.val``."""
    s = cfg.search
    obs, act = plan.fit["observation"], plan.fit["action"]
    mask = plan.fit["mask"] & plan.fit["observed"]
    g = torch.Generator().manual_seed(_restart_seed(cfg, k, 0))
    fits, infos = global_init.basin_search(
        obs, act, mask, k, int(kwargs["n_actions"]), int(kwargs["n_observations"]), g, random=int(s.random),
        structured=int(s.structured), concentration=float(s.concentration), em_iterations=int(s.em_iterations),
        keep=int(s.keep), lbfgs_passes=int(s.lbfgs_passes), split_merge_rounds=int(s.split_merge_rounds),
        split_merge_top=int(s.split_merge_top), split_merge_screen=int(s.split_merge_screen))
    dbmm = build_dbmm(**kwargs)
    per_step = obs.shape[0] / max(int(mask.sum()), 1)  # basin_search reports means per trial
    out = []
    for r, info in enumerate(infos):
        global_init.load_hmm(dbmm, fits.select(r))
        val, units = _score(dbmm, plan, cfg, _restart_seed(cfg, k, r))
        out.append(Restart(r, info.origin, {n: v.detach().clone() for n, v in dbmm.state_dict().items()}, val, units,
                           info.train_loglik * per_step,
                           {"em_iterations": info.em_iterations, "lbfgs_passes": info.lbfgs_passes},
                           time.perf_counter() - t0))
    return out


def _gradient_restarts(cfg, kwargs: dict, plan: Validation, k: int, t0: float, on_epoch) -> list[Restart]:
    """``restarts`` randomly initialised models, each trained ``screen_steps`` optimiser steps; the best
    continues to ``optim.max_steps`` (``screen_steps=0`` or one restart: each to the end)."""
    trainers = [_Trainer(cfg, kwargs, plan, _restart_seed(cfg, k, r)) for r in range(int(cfg.restarts))]
    max_steps = int(cfg.optim.max_steps)
    screen = min(int(cfg.screen_steps), max_steps)
    if len(trainers) > 1 and screen > 0:
        for r, trainer in enumerate(trainers):
            trainer.train(screen, on_epoch(r, "screen"))
        best = max(range(len(trainers)), key=lambda r: trainers[r].best)
        trainers[best].train(max_steps, on_epoch(best, "train"))
    else:
        for r, trainer in enumerate(trainers):
            trainer.train(max_steps, on_epoch(r, "train"))
    return [Restart(r, "random (Adam)", t.best_state, t.best, t.best_units, t.last_train,
                    {"epochs": t.epoch, "steps": t.steps, "best_epoch": t.best_epoch, "best_step": t.best_step,
                     "initial_val_elbo": t.initial_val}, time.perf_counter() - t0)
            for r, t in enumerate(trainers)]


def _best(restarts: list, plan: Validation | None = None) -> int:
    """The restart :func:`fit` keeps: the best validation score; with ``plan``, of the restarts
    within one paired standard error of that best (held-out data cannot tell them apart, and the
    maximum of many noisy scores favours luck), the one most likely on the fitted trials."""
    top = max(range(len(restarts)), key=lambda r: restarts[r].val)
    if plan is None:
        return top
    ties = []
    for r, restart in enumerate(restarts):
        diff, se = _paired(restarts[top].units, restart.units, plan.n_scored)
        if r == top or (math.isfinite(se) and diff <= se):
            ties.append(r)
    return max(ties, key=lambda r: (restarts[r].train, r == top))


def _polish(cfg, kwargs: dict, plan: Validation, winner: Restart, k: int, on_epoch) -> Restart:
    """``search.polish_steps`` Adam steps from the search's winner, kept only if validation improves."""
    trainer = _Trainer(cfg, kwargs, plan, _restart_seed(cfg, k, winner.restart), state=winner.state)
    start = trainer.best
    trainer.train(int(cfg.search.polish_steps), on_epoch(winner.restart, "polish"))
    if trainer.best <= start:
        return winner
    return Restart(winner.restart, winner.origin + " + Adam polish", trainer.best_state, trainer.best,
                   trainer.best_units, trainer.last_train, {**winner.iterations, "polish_steps": trainer.steps},
                   winner.seconds)


def _choose_k(winners: list[Restart], ks: list[int], plan: Validation, rule: str) -> tuple[int, list[dict]]:
    """Index of the chosen K and, per K, its paired difference to the best K and that difference's
    standard error (per scored step). ``one_se``: the smallest K within one standard error of the best."""
    best = _best(winners)
    table = []
    for k, w in zip(ks, winners):
        diff, se = _paired(w.units, winners[best].units, plan.n_scored)
        table.append({"n_states": k, "diff_to_best": diff, "se": se,
                      "within_one_se": bool(diff == 0.0 or (math.isfinite(se) and -diff <= se))})
    if rule == "best":
        return best, table
    candidates = [i for i, row in enumerate(table) if row["within_one_se"]]
    return min(candidates, key=lambda i: ks[i]), table


def _refit(cfg, kwargs: dict, winner: Restart, records, hidden_markov: bool, on_epoch) -> tuple[Any, dict]:
    """The chosen model refitted on every record from its selected state: L-BFGS for a hidden Markov
    model, else Adam early-stopped on the ELBO of all records."""
    t0 = time.perf_counter()
    data = records.data
    observed = data["mask"] & data["observed"]
    n_obs = int(observed.sum())
    dbmm = build_dbmm(**kwargs)
    dbmm.load_state_dict(winner.state)
    dbmm.eval()
    before = elbo_sums(dbmm, data, int(cfg.mc_samples), torch.Generator().manual_seed(0))[0] / n_obs
    if hidden_markov:
        fitted, _ = global_init.lbfgs_fit(global_init.dbmm_hmm(dbmm), data["observation"], data["action"], observed,
                                          evaluations=max(int(cfg.search.lbfgs_passes), 1))
        global_init.load_hmm(dbmm, fitted)
        method = f"L-BFGS, {max(int(cfg.search.lbfgs_passes), 1)} passes"
    else:
        units = torch.where(observed, 0, -1)
        everything = Validation("all", data, data, observed, units, 1, "all records", list(records.trials), [])
        trainer = _Trainer(cfg, kwargs, everything, _restart_seed(cfg, 0, winner.restart), state=winner.state)
        trainer.train(int(cfg.optim.max_steps), on_epoch(winner.restart, "refit"))
        dbmm = trainer.restore_best()
        method = f"Adam, {trainer.steps} steps"
    after = elbo_sums(dbmm, data, int(cfg.mc_samples), torch.Generator().manual_seed(0))[0] / n_obs
    return dbmm, {"method": method, "all_elbo_before": before, "all_elbo": after, "seconds": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- learned model
# ----------------------------------------------------------------------------- outputs
def _atomic_text(path: Path, text: str) -> None:
    atomic_write_text(path, text)


def _write_metrics(path: Path, rows: list[dict]) -> None:
    write_metrics(path, rows, METRIC_COLUMNS)


def _figures(run_dir: Path, rows: list[dict], learned: dict, per_k: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir = run_dir / "figures"
    fig_dir.mkdir(exist_ok=True)

    from dbmm_rl.training.plots import save_figure

    def save(fig, name):
        save_figure(fig, fig_dir / name, tight=True)

    fig, ax = plt.subplots(figsize=(6.5, 4))
    rows = [row for row in rows if row["stage"] != "refit"]
    for (k, r) in sorted({(row["n_states"], row["restart"]) for row in rows}):
        sel = [row for row in rows if row["n_states"] == k and row["restart"] == r]
        ep = [row["steps"] for row in sel]
        line, = ax.plot(ep, [row["val_elbo"] for row in sel], marker="o" if len(sel) == 1 else None,
                        label=f"K={k} r{r} val")
        ax.plot(ep, [row["train_elbo"] for row in sel], ls=":", color=line.get_color())
    ax.set_xlabel("optimiser steps (basin search: EM iterations + L-BFGS passes)")
    ax.set_ylabel("ELBO per observed step")
    ax.set_title("training (dotted) and validation ELBO")
    ax.legend(fontsize=6, ncol=2)
    save(fig, "elbo.png")
    if len(per_k) > 1:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ks = [p["n_states"] for p in per_k]
        ax.errorbar(ks, [p["val_elbo"] for p in per_k], yerr=[p["val_elbo_se"] for p in per_k], fmt="o-",
                    capsize=3, label="validation ELBO per step (± standard error)")
        ax.plot(ks, [p["val_elbo_bic_structured"] for p in per_k], "s--", label="BIC-penalised (structured params)")
        ax.set_xlabel("number of states K")
        ax.set_ylabel("per observed step")
        ax.legend(fontsize=7)
        save(fig, "n_states.png")
    if "transition" in learned:
        mats = np.asarray(learned["transition"])
        n_a = mats.shape[0]
        extra = 1 if "probabilities" in learned.get("observation", {}) else 0  # a table (not autoregressive)
        fig, axes = plt.subplots(1, n_a + extra, figsize=(2.8 * (n_a + extra), 2.8))
        axes = np.atleast_1d(axes)
        for a in range(n_a):
            im = axes[a].imshow(mats[a], vmin=0, vmax=1, cmap="viridis")
            axes[a].set_title(f"T, action {a}", fontsize=9)
            axes[a].set_xlabel("next state")
            if a == 0:
                axes[a].set_ylabel("state")
        if extra:
            table = np.asarray(learned["observation"]["probabilities"])
            axes[-1].imshow(table, vmin=0, vmax=1, cmap="magma")
            axes[-1].set_title("p(o | s)", fontsize=9)
            axes[-1].set_xlabel("observation")
            axes[-1].set_ylabel("state")
        fig.colorbar(im, ax=axes.tolist(), shrink=0.8)
        save(fig, "learned_model.png")


# ----------------------------------------------------------------------------- fit
def _init_distributed() -> bool:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1)."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return False
    dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return True


def fit(cfg: DictConfig | FitConfig, run_dir: str | os.PathLike) -> dict[str, Any]:
    """Fit ``cfg`` (``conf/fit.yaml``) and write the outputs into ``run_dir`` (rank 0).

    Returns the summary (also ``summary.json``). From Python::

        from hydra import compose, initialize_config_dir
        with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
            cfg = compose("fit", overrides=["data=records.csv", "model.n_states=auto"])
        summary = fit(cfg, "runs/fit1")

    Raises:
        ValueError: a bad config key, bad records (naming file, row and column).
    """
    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg)
    ks = _validate(cfg)
    started = _init_distributed()
    try:
        return _fit(cfg, Path(run_dir), ks)
    finally:
        if started:
            import torch.distributed as dist

            dist.destroy_process_group()


def _fit(cfg, run_dir: Path, ks: list[int]) -> dict[str, Any]:
    # set-up: records, validation scheme
    t_start, cpu_start = time.perf_counter(), time.process_time()
    rank, world = _rank_world()
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    records = load_records(cfg.data, actions=cfg.actions, observations=cfg.observations,
                           n_actions=cfg.n_actions, n_observations=cfg.n_observations)
    if cfg.reward_model == "joint":
        for k in ks:
            check_joint(build_dbmm(**build_kwargs_for(cfg, records, k)), records)
    if cfg.ensemble and cfg.ensemble_kind == "posterior":
        for k in ks:
            check_posterior(build_dbmm(**build_kwargs_for(cfg, records, k)))
    plan = make_validation(records, cfg)
    writer = rank == 0
    if writer:
        run_dir.mkdir(parents=True, exist_ok=True)
        clear_ensemble(run_dir)  # members of an earlier fit in this dir would not be this fit's
        log.info("%d trials (%d steps, %d observed), world size %d; validation by %s", len(records),
                 records.n_steps, int((records.data["mask"] & records.data["observed"]).sum()), world, plan.text)
    rows: list[dict] = []
    epoch_rows = _EpochRows(rows, run_dir if writer else None, bool(cfg.progress) and writer)
    # per K: restarts, then the one with the best validation score
    per_k, winners, kwargs_k, hidden_markov_k = [], [], [], []
    for k in ks:
        kwargs = build_kwargs_for(cfg, records, k)
        t0 = time.perf_counter()
        hidden_markov = _is_hidden_markov(cfg, kwargs)
        if hidden_markov:
            restarts = _search_restarts(cfg, kwargs, plan, k, t0)
            rows += [{"n_states": k, "restart": r.restart, "stage": "search", "epoch": 0, "train_elbo": r.train,
                      "val_elbo": r.val, "steps": r.iterations["em_iterations"] + r.iterations["lbfgs_passes"],
                      "seconds": r.seconds} for r in restarts]
        else:
            restarts = _gradient_restarts(cfg, kwargs, plan, k, t0, epoch_rows.for_k(k, t0))
        winner = restarts[_best(restarts, plan if hidden_markov else None)]
        if hidden_markov and int(cfg.search.polish_steps) > 0:
            winner = _polish(cfg, kwargs, plan, winner, k, epoch_rows.for_k(k, t0))
        per_k.append(_k_entry(cfg, kwargs, k, restarts, winner, plan, hidden_markov, records, t0))
        winners.append(winner)
        kwargs_k.append(kwargs)
        hidden_markov_k.append(hidden_markov)
        if writer:
            _log_k(per_k[-1])
            _write_metrics(run_dir / "metrics.csv", rows)
    chosen, k_table = _choose_k(winners, ks, plan, cfg.select_k)
    for entry, row in zip(per_k, k_table):
        entry.update({"diff_to_best_k": row["diff_to_best"], "se_to_best_k": row["se"],
                      "within_one_se": row["within_one_se"]})
    k_note = _k_note(ks, k_table, chosen, cfg.select_k)
    # export: the chosen model, refitted on every record
    winner = winners[chosen]
    if cfg.refit:
        dbmm, refit = _refit(cfg, kwargs_k[chosen], winner, records, hidden_markov_k[chosen],
                             epoch_rows.for_k(ks[chosen], time.perf_counter()))
    else:
        dbmm, refit = build_dbmm(**kwargs_k[chosen]), None
        dbmm.load_state_dict(winner.state)
        dbmm.eval()
    summary: dict[str, Any] = {
        "data": str(cfg.data), "n_trials": len(records), "n_train": len(plan.fit_trials),
        "n_validation": len(plan.val_trials) if plan.scheme == "trials" else 0,
        "validation_scheme": plan.scheme, "validation": plan.text, "validation_steps": plan.n_scored,
        "validation_units": plan.n_units,
        "validation_trials": [str(t) for t in plan.val_trials] if plan.scheme == "trials" else [],
        "n_steps": records.n_steps,
        "n_observed_steps": int((records.data["mask"] & records.data["observed"]).sum()),
        "inferred": records.inferred, "warnings": list(records.warnings),
        "n_states": ks[chosen], "n_states_rule": cfg.select_k, "n_states_note": k_note,
        "val_elbo": winner.val, "best_restart": winner.restart, "initial_val_elbo": per_k[chosen]["initial_val_elbo"],
        "refit": refit, "per_k": per_k, "world_size": world, "wall_seconds": time.perf_counter() - t_start,
        "cpu_seconds": time.process_time() - cpu_start, "config": OmegaConf.to_container(cfg, resolve=True)}
    if writer:
        _export(run_dir, cfg, dbmm, records, rows, per_k, summary)
        if k_note:
            log.info("%s", k_note)
        log.info("chosen: K=%d, validation ELBO per step %.5f (restart %d)%s; wrote %s", ks[chosen], winner.val,
                 winner.restart, "" if refit is None else
                 f"; refitted on every record ({refit['method']}): ELBO per step {refit['all_elbo']:.5f}", run_dir)
    return summary


class _EpochRows:
    """``metrics.csv`` rows of Adam epochs, a progress bar, and the file rewritten every 10 epochs."""

    def __init__(self, rows: list, run_dir: Path | None, show: bool):
        self.rows, self.run_dir, self.show = rows, run_dir, show

    def for_k(self, k: int, t0: float):
        def for_restart(r: int, stage: str):
            bar = tqdm(desc=f"K={k} restart {r} ({stage})", leave=False, disable=not self.show, unit="epoch")

            def on_epoch(trainer, train, val):
                self.rows.append({"n_states": k, "restart": r, "stage": stage, "epoch": trainer.epoch,
                                  "train_elbo": train, "val_elbo": val, "steps": trainer.steps,
                                  "seconds": time.perf_counter() - t0})
                bar.update()
                bar.set_postfix(val=f"{val:.4f}", best=f"{trainer.best:.4f}")
                if self.run_dir is not None and trainer.epoch % 10 == 0:
                    _write_metrics(self.run_dir / "metrics.csv", self.rows)
            return on_epoch
        return for_restart


def _k_entry(cfg, kwargs, k, restarts: list[Restart], winner: Restart, plan: Validation, hidden_markov: bool,
             records, t0: float) -> dict:
    """One K's line of ``summary.json``: every restart's end point, the winner, the runner-up's distance."""
    n_train_obs = max(_steps_of(plan.fit), 2)
    torch.manual_seed(_restart_seed(cfg, k, 0))
    initial_val, _ = _score(build_dbmm(**kwargs), plan, cfg, 0)
    dbmm = build_dbmm(**kwargs)
    dbmm.load_state_dict(winner.state)
    n_params, n_struct = _count_parameters(dbmm)
    order = sorted(range(len(restarts)), key=lambda r: -restarts[r].val)
    runner = next((restarts[r] for r in order if restarts[r].restart != winner.restart), None)
    diff, se = _paired(winner.units, runner.units, plan.n_scored) if runner is not None else (float("nan"),) * 2
    within = [r.restart for r in restarts if r.restart != winner.restart and
              math.isfinite(_paired(winner.units, r.units, plan.n_scored)[1]) and
              _paired(winner.units, r.units, plan.n_scored)[0] <= _paired(winner.units, r.units, plan.n_scored)[1]]
    return {"n_states": k, "method": "basin search" if hidden_markov else "Adam restarts",
            "val_elbo": winner.val, "val_elbo_se": float(winner.units.std() * math.sqrt(plan.n_units)) / plan.n_scored
            if plan.n_units > 1 else float("nan"), "best_restart": winner.restart, "best_origin": winner.origin,
            "initial_val_elbo": initial_val, "runner_up_diff": diff, "runner_up_se": se,
            "restarts_within_one_se": within, "restarts": [r.report() for r in restarts],
            "restarts_val_elbo": [r.val for r in restarts], "parameters": n_params, "structured_parameters": n_struct,
            # BIC-style: log-likelihood per step − p log(N) / (2N), N = fitted observed steps
            "val_elbo_bic": winner.val - n_params * math.log(n_train_obs) / (2 * n_train_obs),
            "val_elbo_bic_structured": winner.val - n_struct * math.log(n_train_obs) / (2 * n_train_obs),
            "seconds": time.perf_counter() - t0}


def _log_k(entry: dict) -> None:
    for r in entry["restarts"]:
        its = ", ".join(f"{key} {value}" for key, value in r.items()
                        if key not in ("restart", "origin", "val_elbo", "train_elbo", "seconds", "initial_val_elbo"))
        log.info("K=%d restart %d (%s): validation %.5f, training %.5f per step; %s", entry["n_states"], r["restart"],
                 r["origin"], r["val_elbo"], r["train_elbo"], its)
    log.info("K=%d (%s): best restart %d, validation ELBO per step %.5f ± %.5f; runner-up %.5f ± %.5f below "
             "(paired)%s; %.1f s", entry["n_states"], entry["method"], entry["best_restart"], entry["val_elbo"],
             entry["val_elbo_se"], entry["runner_up_diff"], entry["runner_up_se"],
             f"; restarts {entry['restarts_within_one_se']} within one standard error"
             if entry["restarts_within_one_se"] else "", entry["seconds"])


def _k_note(ks: list[int], table: list[dict], chosen: int, rule: str) -> str:
    """The K choice in words when it is uncertain (several K within one standard error of the best)."""
    within = [row for row in table if row["within_one_se"]]
    if len(within) < 2:
        return ""
    parts = ", ".join(f"K={row['n_states']} ({row['diff_to_best']:+.5f} ± {row['se']:.5f})" for row in within)
    how = "the smallest of them" if rule == "one_se" else "the best"
    return (f"several numbers of states are within one standard error of the best validation score per step: "
            f"{parts}; chose K={ks[chosen]}, {how} — the data do not tell these apart")


def _export(run_dir: Path, cfg, dbmm, records, rows, per_k, summary) -> None:
    from dbmm_rl.records.io import save_model

    # joint: the logged rewards refit the model with the inspections (records/rewards.py)
    joint = joint_reward_fit(dbmm, records, cfg.reward_em, int(cfg.seed)) \
        if uses_joint(cfg.reward_model, dbmm, records) else None
    published = state_order(dbmm, records.data)
    order = publish_state_order(dbmm, records.data, published)  # the network's own states become the published order
    if joint is not None:
        summary["reward_fit"] = joint["info"]
        summary["wall_seconds"] += joint["info"]["seconds"]  # the whole fit, the refit included
        summary["cpu_seconds"] += joint["info"]["cpu_seconds"]
        joint = joint_in_order(joint, published)
    learned = learned_model(dbmm, order)
    # reward model from the records' reward column (into learned_model.json too)
    reward_meta = attach_reward_model(dbmm, records, order, learned, joint)
    save_model(dbmm, run_dir / "model.pt", meta={"source": "dbmm-fit", "data": str(cfg.data),
                                                 "n_states": summary["n_states"], "val_elbo": summary["val_elbo"],
                                                 "state_order": order, **reward_meta})
    _write_metrics(run_dir / "metrics.csv", rows)
    _atomic_text(run_dir / "learned_model.json", json.dumps(learned, indent=2))
    _atomic_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    if cfg.figures:
        _figures(run_dir, rows, learned, per_k)


@hydra_app("fit", "dbmm-fit")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-fit``, ``python -m dbmm_rl.records.fit``)."""
    from hydra.core.hydra_config import HydraConfig

    fit(cfg, HydraConfig.get().runtime.output_dir)
    if cfg.ensemble:  # ensemble=N: the members, in <run dir>/members/<i>/ (dbmm_rl/records/ensemble.py)
        from dbmm_rl.records.ensemble import fit_ensemble, posterior_ensemble, resolve_kind

        run_dir = HydraConfig.get().runtime.output_dir
        kind = resolve_kind(cfg.ensemble_kind, run_dir)
        log.info("ensemble: %d %s members (ensemble_kind=%s)", int(cfg.ensemble), kind, cfg.ensemble_kind)
        if kind == "posterior":
            posterior_ensemble(cfg, run_dir)
        else:
            fit_ensemble(cfg, run_dir, fit)


if __name__ == "__main__":
    main()
