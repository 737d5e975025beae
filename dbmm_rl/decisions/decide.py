"""``dbmm-decide``: the next action for every asset (config ``conf/decide.yaml``).

``dbmm-decide policy=DIR data=records.csv out=actions.csv`` writes one row per (trial, t) of the
records: ``trial, t, action`` (recommended after that row's observation, given the trial's
history up to it; a trial's last row is its current decision), ``value`` (expected discounted
reward-to-go under the model), the belief ``b_0..b_{K-1}`` and, for an ensemble, ``agree``.
``DIR`` is a ``dbmm-solve`` or ``dbmm-rl`` run dir. The Python API is
:func:`dbmm_rl.load_policy` and :func:`dbmm_rl.recommend`.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig

from dbmm_rl.common.app import hydra_app
from dbmm_rl.training.config import CONF_DIR, CONF_PATH  # noqa: F401  (CONF_DIR: for initialize_config_dir)

__all__ = ["DecideConfig", "decide", "main"]

log = logging.getLogger(__name__)


@dataclass
class DecideConfig:
    """Schema of ``conf/decide.yaml``."""

    policy: str = MISSING
    data: str = MISSING
    out: str = "actions.csv"
    threads: int | None = 1


ConfigStore.instance().store(name="decide_schema", node=DecideConfig)


def decide(policy: str, data: str, out: str):
    """Load the policy, recommend on the records ``data``, write ``out`` atomically; returns the DataFrame."""
    from dbmm_rl.decisions.policy import load_policy, recommend
    from dbmm_rl.records.format import write_table

    t0 = time.perf_counter()
    loaded = load_policy(policy)
    df = recommend(loaded, data)
    t1 = time.perf_counter()
    write_table(df, out)
    log.info("%d rows, %d trials: recommend %.2f s, write %.2f s -> %s", len(df), df["trial"].nunique(),
             t1 - t0, time.perf_counter() - t1, out)
    return df


@hydra_app("decide", "dbmm-decide")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-decide``, ``python -m dbmm_rl.decisions.decide``)."""
    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))
    decide(cfg.policy, cfg.data, cfg.out)


if __name__ == "__main__":
    main()
