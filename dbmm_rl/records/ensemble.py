"""Model uncertainty: ``dbmm-fit ensemble=N`` fits N members on bootstrap resamples of the trials.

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
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dbmm_rl.common.checkpoint import atomic_write_text
from dbmm_rl.common.errors import UserError

__all__ = ["bootstrap_trials", "fit_ensemble", "MEMBERS_DIR"]

MEMBERS_DIR = "members"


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


def fit_ensemble(cfg, run_dir: str | os.PathLike, fit) -> list[dict[str, Any]]:
    """Fit ``cfg.ensemble`` members into ``run_dir/members/<i>/`` with ``fit(cfg_i, dir)``.

    ``cfg`` is the ``dbmm-fit`` config; each member's config is a copy with ``data`` = its
    resample, ``seed`` = ``seed + 1 + i``, the spaces of the whole records declared, ``ensemble``
    0 and no figures. Returns the members' summaries.
    """
    from omegaconf import OmegaConf

    from dbmm_rl.records.format import read_table, records_from_dataframe, write_table

    n = int(cfg.ensemble)
    if isinstance(cfg.ensemble, bool) or n < 1:
        raise UserError(f"config key 'ensemble' = {cfg.ensemble!r}: expected a number of members >= 1")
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
