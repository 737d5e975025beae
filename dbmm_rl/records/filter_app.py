"""``dbmm-filter``: beliefs of a trained DBMM on records (config ``conf/filter.yaml``).

``dbmm-filter run=DIR data=PATH out=beliefs.csv`` writes one row per (trial, t):
``trial, t, b_0..b_{K-1}`` (categorical beliefs; Gaussian: ``mean_i, std_i``) — the filtered
belief after o_t, the prior where o_t is missing — and ``predictive_loglik``
``log p(o_t | o_<t, a_<t)`` (empty where o_t is missing). With ``smooth=true`` also
``smoothed_0..smoothed_{K-1}`` = p(s_t | the whole trial) and ``viterbi``, the most likely state
path (models with a hidden-Markov structure). ``plot=N`` (or ``plot=[id,...]``) draws those
trials' beliefs, observations, missing steps and actions into ``<out stem>_plots/``. The Python API is
:func:`dbmm_rl.records.format.filter_records` (on :class:`~dbmm_rl.records.format.Records` or a DataFrame).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from dbmm_rl.common.app import hydra_app
from dbmm_rl.common.errors import UserError
from dbmm_rl.training.config import CONF_DIR, CONF_PATH  # noqa: F401  (CONF_DIR: for initialize_config_dir)

__all__ = ["FilterConfig", "main", "run_filter"]

log = logging.getLogger(__name__)


@dataclass
class FilterConfig:
    run: str = MISSING
    data: str = MISSING
    out: str = "beliefs.csv"
    log: str | None = None
    batch_size: int = 512
    mc_samples: int = 64
    seed: int = 0
    threads: int | None = 1
    smooth: bool = False
    plot: Any = 0


ConfigStore.instance().store(name="filter_schema", node=FilterConfig)


def run_filter(run: str, data: str, out: str, *, batch_size: int = 512, mc_samples: int = 64, seed: int = 0,
               smooth: bool = False, plot: Any = 0):
    """Load the model at ``run``, filter the records ``data``, write ``out`` atomically; returns the DataFrame.

    ``smooth``: also the columns ``smoothed_k`` and ``viterbi``
    (:func:`dbmm_rl.records.smoothing.smooth_records`). ``plot``: a number of trials (the first
    ones) or a list of trial ids whose figures go to ``<out stem>_plots/``
    (:func:`dbmm_rl.records.belief_plots.plot_trials`)."""
    from dbmm_rl.records.format import filter_records, load_records, model_load_kwargs, write_table
    from dbmm_rl.records.io import load_model

    if batch_size < 1:
        raise UserError(f"config key 'batch_size' = {batch_size!r}: expected an int >= 1")
    t0 = time.perf_counter()
    dbmm = load_model(run)
    records = load_records(data, **model_load_kwargs(dbmm))
    t1 = time.perf_counter()
    df = filter_records(dbmm, records, batch_size=batch_size, n_samples=mc_samples, seed=seed)
    if smooth:
        from dbmm_rl.records.smoothing import smooth_records

        smoothed = smooth_records(dbmm, records, batch_size=batch_size)
        df = df.join(smoothed.drop(columns=["trial", "t"]))
    t2 = time.perf_counter()
    write_table(df, out)
    if plot:
        from dbmm_rl.records.belief_plots import plot_dir, plot_trials, select_trials

        chosen = select_trials(plot, list(records.trials))
        plot_trials(df, records, chosen, plot_dir(out))
        log.info("figures of %d trials -> %s", len(chosen), plot_dir(out))
    t3 = time.perf_counter()
    log.info("%d trials, %d rows: load %.2f s, filter %.2f s, write %.2f s -> %s", len(records), len(df),
             t1 - t0, t2 - t1, t3 - t2, out)
    return df


@hydra_app("filter", "dbmm-filter", log_key="log")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-filter``, ``python -m dbmm_rl.records.filter_app``)."""
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    run_filter(cfg.run, cfg.data, cfg.out, batch_size=int(cfg.batch_size), mc_samples=int(cfg.mc_samples),
               seed=int(cfg.seed), smooth=bool(cfg.smooth),
               plot=OmegaConf.to_container(cfg.plot) if OmegaConf.is_config(cfg.plot) else cfg.plot)


if __name__ == "__main__":
    main()
