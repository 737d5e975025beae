"""Model uncertainty: ``dbmm-fit ensemble=N`` adds N members beside the fit, of two kinds.

``ensemble_kind=bootstrap``: N fits on bootstrap resamples of the trials.
``ensemble_kind=posterior``: N draws from an approximate posterior of the fitted hidden Markov
model's probabilities (Dirichlet rows of the fit's expected counts, :func:`posterior_draws`; no
refit, seconds instead of N fits).
``ensemble_kind=auto`` (default): posterior when the fit is a hidden Markov model with
categorical observations, bootstrap otherwise (:func:`resolve_kind`).

The run dir holds the fit on all records, as usual, plus ``members/<i>/`` for i = 0..N-1, each
with the layout of a fit dir (``model.pt``, ``learned_model.json``, ``summary.json``, ...) and
the resampled records it was fitted on (``records.csv``). Member i draws as many trials as the
records have, uniformly with replacement (seed ``seed + 1 + i``), a trial drawn twice appearing
as two trials ``<id>#0``, ``<id>#1``; its fit uses the seed ``seed + 1 + i`` too. The spaces
(action and observation counts) are those of the whole records, so that every member speaks of
the same actions and observation levels. ``ensemble.json`` lists the members.

A bootstrap member's validation split is drawn from its own resample, so copies of one trial can
fall on both sides; its validation score is then optimistic, which only matters for the choice
of K and early stopping within that member.

A posterior member keeps the fit's states, networks and reward model and draws every probability
row of the fit's hidden Markov model (initial belief, transition row per action and state,
observation row per state) from the Dirichlet posterior ``Dirichlet(n + prior)``: ``n`` the
row's expected counts on all records under the fit (its smoothed posterior, the logged rewards
included when the reward model was fitted jointly with the inspections), ``prior`` the pseudo
count per entry (``ensemble_prior``, default 1: the uniform prior on each row). A row the records
visit rarely (the states after a rare repair) is drawn widely; the spread is the
uncertainty the records leave about each row given the fit's state assignment (the counts are the
fit's expected ones, taken as observed: the uncertainty about which state was which is not in it,
so the spread is a lower estimate).
Member i draws with the seed ``seed + 1 + i``; its states are the fit's, in the same order.
Beside the members, ``posterior_mean/`` holds the model whose every row is the posterior mean
``(n + prior) / (N + L·prior)`` (L the row's length): the posterior-predictive model of the next step, on which
``dbmm-solve`` solves the ensemble's robust policy.
"""
from __future__ import annotations

import copy
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dbmm_rl.common.checkpoint import atomic_write_text
from dbmm_rl.common.errors import UserError

__all__ = ["bootstrap_trials", "check_posterior", "clear_ensemble", "ENSEMBLE_KINDS", "MIN_PRIOR", "fit_ensemble",
           "posterior_counts", "posterior_draws", "posterior_ensemble", "posterior_mean", "resolve_kind", "MEMBERS_DIR",
           "POSTERIOR_MEAN_DIR"]

MEMBERS_DIR = "members"
POSTERIOR_MEAN_DIR = "posterior_mean"
ENSEMBLE_KINDS = ("auto", "bootstrap", "posterior")
MIN_PRIOR = 0.05  # smaller pseudo-counts make Gamma draws underflow to rows of zeros


def bootstrap_trials(df, seed: int):
    """A bootstrap resample of the trials of a records DataFrame (same number of trials).

    >>> import pandas as pd
    >>> df = pd.DataFrame({"trial": ["a", "a", "b"], "t": [0, 1, 0], "action": [0, None, None],
    ...                    "observation": [1, 2, 0]})
    >>> out = bootstrap_trials(df, seed=0)
    >>> sorted(out["trial"].unique()), len(out)
    (['b#0', 'b#1'], 2)
    """
    import pandas as pd

    if "trial" not in df.columns:
        raise UserError("ensemble: bootstrap resamples trials; the records have no 'trial' column")
    codes, uniques = pd.factorize(df["trial"], sort=False)
    n = len(uniques)
    if n < 2:
        raise UserError(f"ensemble: bootstrap resamples trials; the records have {n} trial")
    draws = np.random.default_rng(int(seed)).integers(0, n, n)
    rows_of = pd.Series(np.arange(len(df))).groupby(codes).apply(lambda s: s.to_numpy()).to_dict()
    parts, ids = [], []
    copies: dict[int, int] = {}
    for j in draws:
        k = copies.get(int(j), 0)
        copies[int(j)] = k + 1
        rows = rows_of[int(j)]
        parts.append(rows)
        ids.append(np.full(len(rows), f"{uniques[j]}#{k}", dtype=object))
    out = df.iloc[np.concatenate(parts)].reset_index(drop=True)
    out["trial"] = np.concatenate(ids)
    return out


def clear_ensemble(run_dir: str | os.PathLike) -> list[str]:
    """Remove the ensemble files of an earlier fit in ``run_dir`` (``members/``, ``posterior_mean/``,
    ``ensemble.json``): they describe that fit, not the one about to be written. Returns what was
    removed (logged)."""
    import logging
    import shutil

    run_dir = Path(run_dir)
    removed = []
    for name in (MEMBERS_DIR, POSTERIOR_MEAN_DIR, "ensemble.json"):
        path = run_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        else:
            continue
        removed.append(str(path))
    if removed:
        logging.getLogger(__name__).info("removed the ensemble of an earlier fit in this dir: %s", removed)
    return removed


def _n_members(cfg) -> int:
    n = cfg.ensemble
    if isinstance(n, bool) or int(n) < 1:
        raise UserError(f"config key 'ensemble' = {n!r}: expected a number of members >= 1")
    return int(n)


def fit_ensemble(cfg, run_dir: str | os.PathLike, fit) -> list[dict[str, Any]]:
    """Fit ``cfg.ensemble`` members into ``run_dir/members/<i>/`` with ``fit(cfg_i, dir)``.

    ``cfg`` is the ``dbmm-fit`` config; each member's config is a copy with ``data`` = its
    resample, ``seed`` = ``seed + 1 + i``, the spaces of the whole records declared, ``ensemble``
    0 and no figures. Returns the members' summaries.
    """
    from omegaconf import OmegaConf

    from dbmm_rl.records.format import read_table, records_from_dataframe, write_table

    n = _n_members(cfg)
    run_dir = Path(run_dir)
    df = read_table(cfg.data)
    whole = records_from_dataframe(df, source=str(cfg.data), actions=cfg.actions, observations=cfg.observations,
                                   n_actions=cfg.n_actions, n_observations=cfg.n_observations)
    members = []
    for i in range(n):
        member_dir = run_dir / MEMBERS_DIR / str(i)
        member_dir.mkdir(parents=True, exist_ok=True)
        seed = int(cfg.seed) + 1 + i
        data = write_table(bootstrap_trials(df, seed), member_dir / "records.csv")
        member_cfg = cfg.copy()
        OmegaConf.update(member_cfg, "data", str(data))
        OmegaConf.update(member_cfg, "seed", seed)
        OmegaConf.update(member_cfg, "ensemble", 0)
        OmegaConf.update(member_cfg, "figures", False)
        if whole.discrete_actions:
            OmegaConf.update(member_cfg, "actions", "discrete")
            OmegaConf.update(member_cfg, "n_actions", whole.n_actions)
        if whole.discrete_observations:
            OmegaConf.update(member_cfg, "observations", "discrete")
            OmegaConf.update(member_cfg, "n_observations", whole.n_observations)
        summary = fit(member_cfg, member_dir)
        members.append({"member": i, "dir": str(member_dir), "seed": seed, "n_states": summary.get("n_states"),
                        "val_elbo": summary.get("val_elbo")})
        atomic_write_text(run_dir / "ensemble.json", json.dumps({"n_members": n, "members": members}, indent=2))
    return members


def posterior_counts(dbmm, records):
    """Expected counts of the hidden Markov model inside ``dbmm`` on ``records``: an
    :class:`~dbmm_rl.training.global_init.HMMParams` of counts ``(initial [1, K], transition
    [1, A, K, K], emission [1, K, M])``, from the smoothed posterior of the model (missing
    inspections add no emission count; with a jointly fitted reward model in ``dbmm.meta`` the
    logged rewards weigh the states too, as in the fit)."""
    import torch

    from dbmm_rl.records.format import model_input
    from dbmm_rl.records.rewards import JOINT_METHOD, logged_rewards
    from dbmm_rl.training import global_init as gi

    params = gi.dbmm_hmm(dbmm)
    data = model_input(records.data)
    obs, act, mask, observed = data["observation"], data["action"], data["mask"], data["observed"]
    extra = None
    entry = (getattr(dbmm, "meta", None) or {}).get("reward_model") or {}
    if entry.get("method") == JOINT_METHOD and "reward" in records.data.keys():
        reward = logged_rewards(records)
        law = gi.RewardParams(torch.tensor(entry["table"], dtype=torch.float64)[None],
                              torch.tensor(entry["sd"], dtype=torch.float64)[None])
        extra = gi.reward_loglik(law, act, reward, **gi.reward_law(reward))
    counts = gi.expected_counts(params, obs, act, mask, observed=observed, extra_loglik=extra)
    return gi.HMMParams(*counts)


def posterior_draws(counts, n: int, prior: float, seed: int):
    """``n`` draws (a list of one-restart :class:`~dbmm_rl.training.global_init.HMMParams`): every
    probability row ~ ``Dirichlet(count + prior)``, draw i from the generator seeded ``seed + i``.

    >>> import torch
    >>> from dbmm_rl.training.global_init import HMMParams
    >>> c = HMMParams(torch.tensor([[30., 10.]]), torch.tensor([[[[8., 2.], [0., 10.]]]]),
    ...               torch.tensor([[[5., 5.], [1., 9.]]]))
    >>> d = posterior_draws(c, 2, 1.0, seed=0)
    >>> len(d), [round(float(x.transition.sum(-1).max()), 6) for x in d]
    (2, [1.0, 1.0])
    """
    import torch

    from dbmm_rl.training import global_init as gi

    if not (isinstance(prior, (int, float)) and prior >= MIN_PRIOR):
        raise UserError(f"config key 'ensemble_prior' = {prior!r}: expected a pseudo count >= {MIN_PRIOR}")
    out = []
    for i in range(int(n)):
        g = torch.Generator().manual_seed(int(seed) + i)
        rows = (counts.initial, counts.transition, counts.emission)
        out.append(gi.HMMParams(*(gi.dirichlet_rows(c.double() + float(prior), g) for c in rows)))
    return out


def posterior_mean(counts, prior: float):
    """The one-restart :class:`~dbmm_rl.training.global_init.HMMParams` whose every row is the
    posterior mean ``(n + prior) / (N + L·prior)`` of its counts (L the row's length)."""
    from dbmm_rl.training import global_init as gi

    rows = [c.double() + float(prior) for c in (counts.initial, counts.transition, counts.emission)]
    return gi.HMMParams(*(r / r.sum(-1, keepdim=True) for r in rows))


def _posterior_refusal(fit) -> str | None:
    """Why posterior draws cannot be made of ``fit`` (None: they can)."""
    from dbmm_rl.training import global_init as gi

    kw = getattr(fit, "build_kwargs", None) or {}
    if not gi.is_hidden_markov(fit):
        return ("the model is not a hidden Markov model with categorical observations (architecture "
                f"{kw.get('architecture')!r}, residual {kw.get('residual')!r}, observation {kw.get('observation')!r})")
    order = (getattr(fit, "meta", None) or {}).get("state_order")
    if order is not None and list(order) != list(range(len(order))):
        return f"its networks keep their own state order {list(order)} (the draws need the published one)"
    return None


def _posterior_able(fit) -> bool:
    return _posterior_refusal(fit) is None


def check_posterior(dbmm) -> None:
    """Raise :class:`UserError` unless ``ensemble_kind=posterior`` can draw members of ``dbmm``
    (checked before the fit spends its time)."""
    reason = _posterior_refusal(dbmm)
    if reason is not None:
        raise UserError(f"ensemble_kind=posterior: draws the probability tables of a hidden Markov model; {reason}; "
                        "expected a hidden Markov model (architecture bayes or bayes_kappa, model.residual=false, "
                        "categorical observations), or ensemble_kind=bootstrap")


def resolve_kind(kind: str, run_dir: str | os.PathLike) -> str:
    """``ensemble_kind`` for the fit at ``run_dir``: ``auto`` is ``posterior`` for a hidden Markov
    model with categorical observations (in its published state order), else ``bootstrap``."""
    from dbmm_rl.records.io import load_model

    if kind != "auto":
        return kind
    return "posterior" if _posterior_able(load_model(Path(run_dir) / "model.pt")) else "bootstrap"


def posterior_ensemble(cfg, run_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """Write ``cfg.ensemble`` posterior draws of the fit at ``run_dir`` into ``run_dir/members/<i>/``
    (each a fit dir: ``model.pt``, ``learned_model.json``, ``summary.json``). Returns their summaries.

    Raises:
        UserError: the fit is not a hidden Markov model with categorical observations (the
            posterior is that of its probability tables), or ``ensemble_prior`` is below
            :data:`MIN_PRIOR`.
    """
    from dbmm_rl.records.format import read_table, records_from_dataframe
    from dbmm_rl.records.io import load_model, save_model
    from dbmm_rl.records.learned import learned_model
    from dbmm_rl.training import global_init as gi

    n = _n_members(cfg)
    run_dir = Path(run_dir)
    fit = load_model(run_dir / "model.pt")
    check_posterior(fit)
    whole = records_from_dataframe(read_table(cfg.data), source=str(cfg.data), actions=cfg.actions,
                                   observations=cfg.observations, n_actions=cfg.n_actions,
                                   n_observations=cfg.n_observations)
    counts = posterior_counts(fit, whole)
    draws = posterior_draws(counts, n, cfg.ensemble_prior, int(cfg.seed) + 1)
    learned_fit = json.loads((run_dir / "learned_model.json").read_text())
    prior = float(cfg.ensemble_prior)

    def write(target: Path, params, meta: dict, summary: dict) -> None:
        target.mkdir(parents=True, exist_ok=True)
        model = copy.deepcopy(fit)
        gi.load_hmm(model, params)
        save_model(model, target / "model.pt", meta={**(fit.meta or {}), **meta, "prior": prior,
                                                     "fit": str(run_dir / "model.pt")})
        learned = learned_model(model)
        if "reward_model" in learned_fit:
            learned["reward_model"] = learned_fit["reward_model"]
        atomic_write_text(target / "learned_model.json", json.dumps(learned, indent=2))
        atomic_write_text(target / "summary.json", json.dumps(
            {**summary, "prior": prior, "n_states": fit.family.n_states,
             "counts_per_transition_row": counts.transition[0].sum(-1).tolist()}, indent=2))

    write(run_dir / POSTERIOR_MEAN_DIR, posterior_mean(counts, prior), {"source": "dbmm-fit posterior mean"},
          {"kind": "posterior_mean"})
    members = []
    for i, params in enumerate(draws):
        seed = int(cfg.seed) + 1 + i
        member_dir = run_dir / MEMBERS_DIR / str(i)
        write(member_dir, params, {"source": "dbmm-fit posterior draw", "member": i, "seed": seed},
              {"kind": "posterior", "member": i, "seed": seed})
        members.append({"member": i, "dir": str(member_dir), "seed": seed, "n_states": fit.family.n_states,
                        "kind": "posterior"})
    atomic_write_text(run_dir / "ensemble.json", json.dumps({"n_members": n, "kind": "posterior",
                                                             "prior": prior,
                                                             "posterior_mean": str(run_dir / POSTERIOR_MEAN_DIR),
                                                             "members": members}, indent=2))
    return members
