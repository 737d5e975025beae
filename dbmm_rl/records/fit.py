"""``dbmm-fit``: fit a DBMM from logged records only (no simulator).

``dbmm-fit data=PATH model.n_states=K hydra.run.dir=DIR`` (config ``conf/fit.yaml``):

1. load the records (:mod:`dbmm_rl.records.format`) and split them by trial into training and
   validation (``validation`` fraction, seeded by ``seed``);
2. for each number of states K (``model.n_states``: an int, a list, or ``auto`` =
   ``model.auto_states``) train ``restarts`` randomly initialised models for ``screen_epochs``
   epochs each, continue the one with the best validation ELBO until the validation ELBO has not
   improved for ``optim.patience`` epochs (or ``optim.max_epochs``), and keep its best epoch;
3. pick the K with the best validation ELBO per step (BIC-style penalised values are reported too);
4. write ``metrics.csv`` (one row per epoch of every restart: training and validation ELBO per
   observed step), ``summary.json``, ``model.pt`` (:func:`dbmm_rl.records.io.save_model`),
   ``learned_model.json`` (transition matrices per action, observation model, initial belief;
   states ordered so that state 0 is the most frequent initial state) and ``figures/``.

ELBO per step: the enumerated (categorical beliefs) or Monte-Carlo (Gaussian) bound of the
filtering prior, summed over the steps whose observation is present, divided by their number —
directly comparable to a known model's log-likelihood per observed step.

Data-parallel fitting: under ``torchrun --nproc_per_node N dbmm-fit …`` every process loads the
records, takes its share of each minibatch and of the validation trials, and gradients are summed
with ``torch.distributed`` (gloo on CPU, NCCL on GPU), weighted so that the step equals a single
process's at the same global batch. Rank 0 writes the outputs.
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
from dbmm_rl.common.config import ConfigError
from dbmm_rl.common.metrics_csv import write_metrics
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.training.config import CONF_DIR, CONF_PATH  # noqa: F401  (CONF_DIR: for initialize_config_dir)

__all__ = ["FitConfig", "fit", "main", "elbo_sums", "learned_model", "METRIC_COLUMNS"]

log = logging.getLogger(__name__)

METRIC_COLUMNS = ["n_states", "restart", "epoch", "train_elbo", "val_elbo", "steps", "seconds"]


# ----------------------------------------------------------------------------- config schema
@dataclass
class FitModelConfig:
    n_states: Any = 5                 # int, list of ints, or "auto"
    auto_states: list = field(default_factory=lambda: [2, 3, 4, 5, 6])
    architecture: str = "bayes_kappa"
    residual: bool | None = None      # null: false for the Bayes-structured architectures
    hidden: int = 100
    depth: int = 1
    belief: str | None = None         # null: categorical for discrete observations, else gaussian
    observation: str | None = None    # null: categorical / gaussian from the records
    obs_upper_bound: float | None = None
    autoregressive_obs: bool = False
    extra: dict = field(default_factory=dict)  # further build_dbmm keyword arguments


@dataclass
class FitOptimConfig:
    lr: float = 1.0e-2
    batch_size: int = 50
    max_epochs: int = 300
    patience: int = 15
    min_delta: float = 1.0e-5
    clip_value: float | None = 10.0


@dataclass
class FitConfig:
    data: str = MISSING
    actions: str = "auto"
    observations: str = "auto"
    n_actions: int | None = None
    n_observations: int | None = None
    validation: float = 0.2
    seed: int = 0
    restarts: int = 4
    screen_epochs: int = 8
    mc_samples: int = 16
    threads: int | None = 1
    progress: bool = True
    figures: bool = True
    model: FitModelConfig = field(default_factory=FitModelConfig)
    optim: FitOptimConfig = field(default_factory=FitOptimConfig)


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


def _supports_observed() -> bool:
    import inspect

    from dbmm_rl.model.dbmm import DBMM

    return "observed" in inspect.signature(DBMM.filter).parameters


def _model_input(data: TensorDict) -> TensorDict:
    """Loss input: NaN placeholders of missing float observations replaced by 0 (never read)."""
    out = data.exclude("reward")
    obs = out["observation"]
    if obs.is_floating_point():
        out["observation"] = torch.nan_to_num(obs, nan=0.0)
    if not _supports_observed():
        if bool((out["mask"] & ~out["observed"]).any()):
            raise ValueError("the records have missing observations, but this version of DBMM.filter has no "
                             "'observed' argument")
        out = out.exclude("observed")
    return out


def _validate(cfg: Any) -> list[int]:
    from dbmm_rl.records.format import SPACE_KINDS

    def bad(key, value, expected):
        raise ConfigError(f"config key {key!r} = {value!r}: expected {expected}")

    if cfg.actions not in SPACE_KINDS:
        bad("actions", cfg.actions, f"one of {SPACE_KINDS}")
    if cfg.observations not in SPACE_KINDS:
        bad("observations", cfg.observations, f"one of {SPACE_KINDS}")
    if not (isinstance(cfg.validation, (int, float)) and 0 < cfg.validation < 1):
        bad("validation", cfg.validation, "a fraction in (0, 1)")
    for key, low in (("restarts", 1), ("screen_epochs", 0), ("mc_samples", 1)):
        if not isinstance(cfg[key], int) or cfg[key] < low:
            bad(key, cfg[key], f"an int >= {low}")
    for key, low in (("batch_size", 1), ("max_epochs", 1), ("patience", 1)):
        if not isinstance(cfg.optim[key], int) or cfg.optim[key] < low:
            bad(f"optim.{key}", cfg.optim[key], f"an int >= {low}")
    if not cfg.optim.lr > 0:
        bad("optim.lr", cfg.optim.lr, "a number > 0")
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
    return ns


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
    kwargs.update(records.dbmm_spaces())
    if observation != "categorical":
        kwargs.pop("n_observations", None)
    kwargs.update(OmegaConf.to_container(m.extra, resolve=True) if OmegaConf.is_config(m.extra) else dict(m.extra))
    return kwargs



@torch.no_grad()
def elbo_sums(dbmm, data: TensorDict, mc_samples: int = 16, generator: torch.Generator | None = None
              ) -> tuple[float, int]:
    """``(Σ ELBO terms over observed steps, number of observed steps)`` of ``data`` ``[B, L]``.

    Categorical beliefs: the enumerated bound (exact); Gaussian beliefs: ``mc_samples``
    reparameterised draws of E_b[log κ] and the closed-form KL.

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
    from dbmm_rl.model.loss import elbo_terms

    inp = _model_input(data)
    kwargs = {"observed": inp["observed"]} if "observed" in inp.keys() else {}
    out = dbmm.filter(inp["observation"], inp["action"], mask=inp["mask"], **kwargs)
    weight = data["mask"] & data["observed"]
    if dbmm.categorical:
        exp_ll, kl = elbo_terms(out)
        terms = exp_ll - kl
    else:
        fam = dbmm.family
        post, prior = out["posterior_belief"], out["prior_belief"]
        draws = fam.mc_states(post, mc_samples, generator)
        terms = dbmm.expected_obs_loglik(inp["observation"], draws) - fam.kl(post, prior)
    terms = torch.where(weight, terms, torch.zeros_like(terms))
    return float(terms.double().sum()), int(weight.sum())


def _val_elbo(dbmm, val: TensorDict, mc_samples: int, seed: int) -> float:
    """Validation ELBO per observed step; data-parallel: each rank its share, sums reduced."""
    rank, world = _rank_world()
    dbmm.eval()
    share = val[rank::world]
    g = torch.Generator().manual_seed(seed)
    total, count = elbo_sums(dbmm, share, mc_samples, g) if share.batch_size[0] else (0.0, 0)
    d = _dist()
    if d:
        t = torch.tensor([total, float(count)], dtype=torch.float64)
        d.all_reduce(t)
        total, count = float(t[0]), int(t[1])
    dbmm.train()
    return total / max(count, 1)


class _Trainer:
    """One model: Adam on the negative ELBO, one epoch at a time, tracking its best state."""

    def __init__(self, cfg, kwargs: dict, train: TensorDict, val: TensorDict, seed: int):
        from dbmm_rl.model.loss import DBMMLoss

        torch.manual_seed(seed)
        self.cfg, self.seed = cfg, seed
        self.dbmm = build_dbmm(**kwargs)
        self.loss = DBMMLoss(self.dbmm, estimator="enumerate" if self.dbmm.categorical else "mc",
                             n_samples=int(cfg.mc_samples) if not self.dbmm.categorical else 1)
        self.params = [p for p in self.loss.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=float(cfg.optim.lr))
        self.train_data, self.val_data = _model_input(train), val
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.epoch, self.steps = 0, 0
        self.best = -math.inf
        self.best_state: dict | None = None
        self.best_epoch = -1
        self.initial_val = _val_elbo(self.dbmm, val, cfg.mc_samples, seed)

    @staticmethod
    def _steps(batch: TensorDict) -> int:
        keep = batch["mask"] & batch["observed"] if "observed" in batch.keys() else batch["mask"]
        return int(keep.sum())

    def run_epoch(self) -> tuple[float, float]:
        """One pass over the training trials; returns (train ELBO per step, validation ELBO per step)."""
        rank, world = _rank_world()
        d = _dist()
        n = self.train_data.batch_size[0]
        bs = int(self.cfg.optim.batch_size)
        order = torch.randperm(n, generator=self.generator)
        clip = self.cfg.optim.clip_value
        total, count = 0.0, 0
        for lo in range(0, n, bs):
            batch = self.train_data[order[lo:lo + bs]]
            # DBMMLoss averages over the steps that carry an observation (neither padding nor missing)
            global_steps = max(float(self._steps(batch)), 1.0)
            local = batch[rank::world]
            local_steps = float(self._steps(local))
            self.optimizer.zero_grad(set_to_none=True)
            if local.batch_size[0]:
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
        val = _val_elbo(self.dbmm, self.val_data, self.cfg.mc_samples, self.seed)
        if val > self.best + float(self.cfg.optim.min_delta) or self.best_state is None:
            self.best, self.best_epoch = val, self.epoch
            self.best_state = {k: v.detach().clone() for k, v in self.dbmm.state_dict().items()}
        return total / max(count, 1.0), val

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


# ----------------------------------------------------------------------------- learned model
@torch.no_grad()
def state_order(dbmm, data: TensorDict) -> list[int]:
    """States sorted by how often they are the most likely state at t = 0 (then by mean posterior
    at t = 0): ``order[0]`` is the most frequent initial state."""
    if not dbmm.categorical:
        return list(range(dbmm.family.n_states if hasattr(dbmm.family, "n_states") else 1))
    inp = _model_input(data[:2000])
    kwargs = {"observed": inp["observed"]} if "observed" in inp.keys() else {}
    post = dbmm.filter(inp["observation"][:, :1], inp["action"][:, :1], mask=inp["mask"][:, :1],
                       **{k: v[:, :1] for k, v in kwargs.items()})["posterior_belief"][:, 0]
    k = post.shape[-1]
    counts = torch.bincount(post.argmax(-1), minlength=k).double()
    key = counts * 10 + post.mean(0).double()  # counts first, mean posterior breaks ties
    return torch.argsort(key, descending=True).tolist()


@torch.no_grad()
def learned_model(dbmm, order: list[int] | None = None, n_draws: int = 2000) -> dict[str, Any]:
    """What was learned, as numbers (states permuted by ``order``).

    Categorical beliefs: ``transition[a][i][j]`` = p(s' = j | s = i, a) of T_ω applied to point
    masses (including any residual network), ``bayes_matrices`` (the structured networks' own
    stochastic matrices), ``observation`` (categorical κ: p(o | s); otherwise mean and std of
    ``n_draws`` draws at a trial's first step) and ``initial_belief``.

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> m = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
    ...                n_observations=4, architecture="bayes_kappa", hidden=4)
    >>> d = learned_model(m, order=[2, 0, 1])
    >>> len(d["transition"]), len(d["transition"][0]), len(d["observation"]["probabilities"][0])
    (2, 3, 4)
    """
    kw = dict(getattr(dbmm, "build_kwargs", {}) or {})
    out: dict[str, Any] = {"build_kwargs": kw}
    if not dbmm.categorical:
        out["initial_belief"] = dbmm.initial_prior().tolist()
        return out
    k = dbmm.family.n_states
    order = list(range(k)) if order is None else list(order)
    perm = torch.tensor(order)
    out["state_order"] = order
    t_net = dbmm.transition_net
    eye = torch.eye(k)
    if hasattr(t_net.action_input, "n"):
        rows = []
        for a in range(t_net.action_input.n):
            prior, _ = t_net.log_forward(eye, torch.log(eye), torch.full((k,), a, dtype=torch.int64))
            rows.append(prior[perm][:, perm])
        out["transition"] = torch.stack(rows).tolist()
    if hasattr(t_net, "matrices"):
        out["bayes_matrices"] = t_net.matrices()[:, perm][:, :, perm].tolist()
    kappa = dbmm.kappa
    if kappa.kind == "categorical" and not kappa.autoregressive:
        table = kappa.enumerated_loglik(torch.arange(kappa.n_params)).exp().T  # [K, n_obs]
        out["observation"] = {"kind": "categorical", "probabilities": table[perm].tolist()}
    else:
        g = torch.Generator().manual_seed(0)
        states = torch.arange(k).repeat_interleave(n_draws)
        first = torch.ones(len(states), dtype=torch.bool)
        prev_obs = dbmm.placeholder_observation((len(states),))
        prev_act = dbmm.placeholder_action((len(states),))
        draws = kappa.sample(states, prev_obs, prev_act, first, generator=g).reshape(k, n_draws, -1).double()
        out["observation"] = {"kind": kappa.kind, "at": "first step of a trial", "draws": n_draws,
                              "mean": draws.mean(1)[perm].tolist(), "std": draws.std(1)[perm].tolist()}
    out["initial_belief"] = dbmm.initial_prior()[perm].tolist()
    return out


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
    for (k, r) in sorted({(row["n_states"], row["restart"]) for row in rows}):
        sel = [row for row in rows if row["n_states"] == k and row["restart"] == r]
        ep = [row["epoch"] for row in sel]
        line, = ax.plot(ep, [row["val_elbo"] for row in sel], label=f"K={k} r{r} val")
        ax.plot(ep, [row["train_elbo"] for row in sel], ls=":", color=line.get_color())
    ax.set_xlabel("epoch")
    ax.set_ylabel("ELBO per observed step")
    ax.set_title("training (dotted) and validation ELBO")
    ax.legend(fontsize=6, ncol=2)
    save(fig, "elbo.png")
    if len(per_k) > 1:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ks = [p["n_states"] for p in per_k]
        ax.plot(ks, [p["val_elbo"] for p in per_k], "o-", label="validation ELBO per step")
        ax.plot(ks, [p["val_elbo_bic_structured"] for p in per_k], "s--", label="BIC-penalised (structured params)")
        ax.set_xlabel("number of states K")
        ax.set_ylabel("per observed step")
        ax.legend(fontsize=7)
        save(fig, "n_states.png")
    if "transition" in learned:
        mats = np.asarray(learned["transition"])
        n_a = mats.shape[0]
        extra = 1 if learned.get("observation", {}).get("kind") == "categorical" else 0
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
    from dbmm_rl.records.format import load_records
    from dbmm_rl.records.io import save_model

    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg)
    ks = _validate(cfg)
    started = _init_distributed()
    rank, world = _rank_world()
    try:
        return _fit(cfg, Path(run_dir), ks, rank, world, load_records, save_model)
    finally:
        if started:
            import torch.distributed as dist

            dist.destroy_process_group()


def _fit(cfg, run_dir: Path, ks, rank, world, load_records, save_model) -> dict[str, Any]:
    t_start, cpu_start = time.perf_counter(), time.process_time()
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    records = load_records(cfg.data, actions=cfg.actions, observations=cfg.observations,
                           n_actions=cfg.n_actions, n_observations=cfg.n_observations)
    train, val = records.split(float(cfg.validation), seed=int(cfg.seed))
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        log.info("%d trials (%d steps, %d observed): %d training, %d validation; world size %d",
                 len(records), records.n_steps, int((records.data["mask"] & records.data["observed"]).sum()),
                 len(train), len(val), world)
    n_train_obs = int((train.data["mask"] & train.data["observed"]).sum())
    rows: list[dict] = []
    per_k: list[dict] = []
    best_overall = None
    show = bool(cfg.progress) and rank == 0
    for k in ks:
        kwargs = build_kwargs_for(cfg, records, k)
        t0 = time.perf_counter()
        trainers = []
        for r in range(int(cfg.restarts)):
            seed = int(np.random.SeedSequence([int(cfg.seed), int(k), r]).generate_state(1)[0])
            trainers.append(_Trainer(cfg, kwargs, train.data, val.data, seed))

        def run(trainer, r, epochs, desc):
            bar = tqdm(range(epochs), desc=desc, leave=False, disable=not show)
            stale = 0
            for _ in bar:
                before = trainer.best
                tr, va = trainer.run_epoch()
                # run() is called within the iteration that defines it: k and t0 are current
                rows.append({"n_states": k, "restart": r, "epoch": trainer.epoch, "train_elbo": tr,  # noqa: B023
                             "val_elbo": va, "steps": trainer.steps,
                             "seconds": time.perf_counter() - t0})  # noqa: B023
                bar.set_postfix(val=f"{va:.4f}", best=f"{trainer.best:.4f}")
                if rank == 0 and trainer.epoch % 10 == 0:
                    _write_metrics(run_dir / "metrics.csv", rows)
                stale = 0 if trainer.best > before else stale + 1
                if stale >= int(cfg.optim.patience):
                    return
        screen = min(int(cfg.screen_epochs), int(cfg.optim.max_epochs))
        if int(cfg.restarts) > 1 and screen > 0:
            for r, trainer in enumerate(trainers):
                run(trainer, r, screen, f"K={k} restart {r} (screen)")
            best_r = max(range(len(trainers)), key=lambda i: trainers[i].best)
            run(trainers[best_r], best_r, int(cfg.optim.max_epochs) - trainers[best_r].epoch, f"K={k} restart {best_r}")
        else:
            for r, trainer in enumerate(trainers):
                run(trainer, r, int(cfg.optim.max_epochs), f"K={k} restart {r}")
            best_r = max(range(len(trainers)), key=lambda i: trainers[i].best)
        best = trainers[best_r]
        dbmm = best.restore_best()
        n_params, n_struct = _count_parameters(dbmm)
        entry = {"n_states": k, "val_elbo": best.best, "best_restart": best_r, "best_epoch": best.best_epoch,
                 "initial_val_elbo": best.initial_val,
                 "restarts_val_elbo": [t.best for t in trainers],
                 "parameters": n_params, "structured_parameters": n_struct,
                 # BIC-style: log-likelihood per step − p log(N) / (2N), N = training observed steps
                 "val_elbo_bic": best.best - n_params * math.log(max(n_train_obs, 2)) / (2 * n_train_obs),
                 "val_elbo_bic_structured": best.best - n_struct * math.log(max(n_train_obs, 2)) / (2 * n_train_obs),
                 "seconds": time.perf_counter() - t0}
        per_k.append(entry)
        if rank == 0:
            log.info("K=%d: validation ELBO per step %.5f (restart %d, epoch %d; restarts %s), %.1f s", k, best.best,
                     best_r, best.best_epoch, ", ".join(f"{v:.4f}" for v in entry["restarts_val_elbo"]),
                     entry["seconds"])
            _write_metrics(run_dir / "metrics.csv", rows)
        if best_overall is None or best.best > best_overall[1].best:
            best_overall = (k, best)
    k_best, best = best_overall
    dbmm = best.dbmm
    summary: dict[str, Any] = {
        "data": str(cfg.data), "n_trials": len(records), "n_train": len(train), "n_validation": len(val),
        "validation_trials": [str(t) for t in val.trials],
        "n_steps": records.n_steps,
        "n_observed_steps": int((records.data["mask"] & records.data["observed"]).sum()),
        "inferred": records.inferred, "n_states": k_best, "val_elbo": best.best,
        "initial_val_elbo": best.initial_val, "best_epoch": best.best_epoch, "per_k": per_k,
        "world_size": world, "wall_seconds": time.perf_counter() - t_start,
        "cpu_seconds": time.process_time() - cpu_start,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if rank == 0:
        order = state_order(dbmm, train.data)
        learned = learned_model(dbmm, order)
        save_model(dbmm, run_dir / "model.pt", meta={"source": "dbmm-fit", "data": str(cfg.data), "n_states": k_best,
                                                     "val_elbo": best.best, "state_order": order})
        _write_metrics(run_dir / "metrics.csv", rows)
        _atomic_text(run_dir / "learned_model.json", json.dumps(learned, indent=2))
        _atomic_text(run_dir / "summary.json", json.dumps(summary, indent=2))
        if cfg.figures:
            _figures(run_dir, rows, learned, per_k)
        log.info("best: K=%d, validation ELBO per step %.5f; wrote %s", k_best, best.best, run_dir)
    return summary


@hydra_app("fit", "dbmm-fit")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-fit``, ``python -m dbmm_rl.records.fit``)."""
    from hydra.core.hydra_config import HydraConfig

    fit(cfg, HydraConfig.get().runtime.output_dir)


if __name__ == "__main__":
    main()
