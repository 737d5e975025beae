"""The optional features of the training loop, behind one interface (:class:`LoopHook`).

:func:`dbmm_rl.training.train.run` is Algorithm 1 (collect → evaluate → update → record); each
feature that changes what a loop does is a hook built from the config by :func:`build_hooks`:

- :class:`Averaging` (``optim.ema_decay``): collect and evaluate with a weight average;
- :class:`Restarts` (``loop.population``): score DBMM restarts on the fresh trials, move the best
  into the trainer's slot, train every live member;
- :class:`BasinSearch` (``loop.init_search``): Baum–Welch search of the likelihood basin before
  the update, polish after it.

Per loop the trainer calls, for every hook in order: :meth:`LoopHook.collecting` around
collection and evaluation, :meth:`LoopHook.before_update` (its metrics columns) and
:meth:`LoopHook.after_update` around the trainer's own gradient steps; every hook's
:meth:`LoopHook.state_dict` is a checkpoint entry under its :attr:`LoopHook.key`, so ``kill -9`` +
``resume=true`` reproduces the uninterrupted run.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from typing import Any

from omegaconf import DictConfig

__all__ = ["LoopHook", "Averaging", "Restarts", "BasinSearch", "build_hooks"]

log = logging.getLogger(__name__)


class LoopHook:
    """One optional feature of the training loop; every method's default does nothing.

    Attributes:
        key: the hook's checkpoint entry.
        columns: the ``metrics.csv`` columns :meth:`before_update` returns.

    >>> hook = LoopHook()
    >>> hook.before_update(0, None, None), hook.state_dict()
    ({}, None)
    """

    key: str = ""
    columns: tuple[str, ...] = ()

    def collecting(self) -> AbstractContextManager:
        """Around collection and evaluation: the weights the loop collects and is evaluated with."""
        return nullcontext()

    def before_update(self, loop: int, sequences, buffer) -> dict[str, float]:
        """After the loop's trials entered the buffer, before the trainer's gradient steps;
        returns this loop's values of :attr:`columns`."""
        return {}

    def trainable(self) -> Any:
        """What the trainer's gradient steps train instead of its own DBMM (an object with
        ``loss_module``, ``optimizer``, ``scheduler`` and ``average``), or ``None``."""
        return None

    def after_update(self, loop: int, buffer, step_before: int) -> None:
        """After the trainer's gradient steps (``step_before``: the global step they started at)."""

    def state_dict(self) -> Any:
        return None

    def load_state_dict(self, state: Any) -> None:
        """Restore :meth:`state_dict` from a checkpoint (``None`` when the entry is empty)."""


class Averaging(LoopHook):
    """``optim.ema_decay``: the loop collects and is evaluated with the trainer's
    :class:`~dbmm_rl.training.averaging.WeightAverage`; :func:`~dbmm_rl.training.train.update`
    feeds it after every gradient step (``average=hook.average``)."""

    key = "average"

    def __init__(self, dbmm, decay: float):
        from dbmm_rl.training.averaging import WeightAverage

        self.dbmm, self.average = dbmm, WeightAverage(dbmm, decay)

    def collecting(self) -> AbstractContextManager:
        return self.average.applied(self.dbmm)

    def state_dict(self) -> Any:
        return self.average.state_dict()

    def load_state_dict(self, state: Any) -> None:
        if state is None:
            raise KeyError(self.key)
        self.average.load_state_dict(state)


class Restarts(LoopHook):
    """``loop.population``: before the update, score the live members on the loop's trials (held
    out: not trained on yet), move the best into slot 0, drop the losers at a ``select_at`` loop
    (:mod:`dbmm_rl.training.population`); the update then trains every live member together
    (one recursion for all, the same minibatches and Monte-Carlo draws as slot 0)."""

    key = "population"

    def __init__(self, cfg: DictConfig, parts, average, score_seed: Callable[[int], int]):
        from dbmm_rl.training.population import POPULATION_COLUMNS, Population

        self.score_seed = score_seed
        self.columns = tuple(POPULATION_COLUMNS)
        self.population = Population.build(cfg, parts, average)  # with optim.ema_decay: an average per member

    def before_update(self, loop: int, sequences, buffer) -> dict[str, float]:
        restarts = self.population
        evaluated = restarts.members[0].ident
        if restarts.size == 1:
            return {"population_size": 1, "population_member": evaluated,
                    "population_elbo_best": math.nan, "population_elbo_worst": math.nan}
        # the evaluation's seed: slot 0's score is the row's own elbo (with optim.ema_decay every
        # member is scored with its averaged weights, as slot 0's row is evaluated)
        info = restarts.select(restarts.score(sequences, self.score_seed(loop)), loop)
        log.info("loop %d: population held-out ELBO %s; member %d kept in slot 0 (%d alive)", loop,
                 ", ".join(f"{k}: {v:.5f}" for k, v in info["scores"].items()), info["ident"], restarts.size)
        return {"population_size": info["size"], "population_member": evaluated,
                "population_elbo_best": info["elbo_best"], "population_elbo_worst": info["elbo_worst"]}

    def trainable(self) -> Any:
        if self.population.size <= 1:
            return None
        together = self.population.together()  # members differ by initialisation only
        together.train()
        return together

    def state_dict(self) -> Any:
        return self.population.state_dict()

    def load_state_dict(self, state: Any) -> None:
        if state is None:
            raise KeyError(self.key)
        self.population.load_state_dict(state)


class BasinSearch(LoopHook):
    """``loop.init_search``: at the loops listed, a batched Baum–Welch search over IO-HMM restarts
    may replace the DBMM's matrices before the update; from ``polish_from`` on, the DBMM's own
    IO-HMM fit replaces them after it (:mod:`dbmm_rl.training.global_init`). Either clears Adam's
    moments, which belong to the weights left behind."""

    key = "search"

    def __init__(self, cfg: DictConfig, dbmm, loss_module, optimizer, search_seed: Callable[[int], int]):
        self.search = cfg.loop.init_search
        self.dbmm, self.loss_module, self.optimizer, self.search_seed = dbmm, loss_module, optimizer, search_seed
        self.population = None  # the IO-HMM population, carried over between searches

    def before_update(self, loop: int, sequences, buffer) -> dict[str, float]:
        if loop in self.search.loops:
            from dbmm_rl.training.global_init import init_search

            found, self.population = init_search(self.dbmm, self.loss_module, buffer.all(), self.search,
                                                 self.search_seed(loop), self.population, loop)
            if found["loaded"]:
                self.optimizer.state.clear()  # Adam's moments belong to the basin just left
            log.info("loop %d: basin search %s", loop, found)
        return {}

    def after_update(self, loop: int, buffer, step_before: int) -> None:
        from dbmm_rl.training.global_init import polish, polish_method

        if polish_method(self.search, loop) is not None:  # to the top of the basin
            polished = polish(self.dbmm, buffer.all(), self.search, loop)
            self.optimizer.state.clear()
            log.info("loop %d: polish %s", loop, polished)

    def state_dict(self) -> Any:
        return None if self.population is None else vars(self.population)

    def load_state_dict(self, state: Any) -> None:
        from dbmm_rl.training.global_init import HMMParams

        self.population = None if state is None else HMMParams(**state)


def build_hooks(cfg: DictConfig, parts, *, derive_seed: Callable[[int, int, str], int]) -> list[LoopHook]:
    """The hooks ``cfg`` asks for, in the order the loop calls them (averaging first: the
    population's members take its decay).

    >>> from hydra import compose, initialize_config_dir
    >>> from dbmm_rl.training import train
    >>> with initialize_config_dir(config_dir=train.CONF_DIR, version_base=None):
    ...     cfg = compose("config", overrides=["env=continuous", "loop.trials=2", "env.horizon=3"])
    >>> hooks = build_hooks(cfg, train.build_parts(cfg), derive_seed=train._derive_seed)
    >>> [type(h).__name__ for h in hooks]
    ['Averaging', 'Restarts']
    """
    hooks: list[LoopHook] = []
    average = None
    if cfg.optim.get("ema_decay") is not None:
        hooks.append(Averaging(parts.dbmm, float(cfg.optim.ema_decay)))
        average = hooks[-1].average
    search = cfg.loop.get("init_search")
    if search is not None:
        from dbmm_rl.training.global_init import check_search

        check_search(search, parts.dbmm)
        if list(search.loops) or search.polish_from is not None:
            hooks.append(BasinSearch(cfg, parts.dbmm, parts.loss_module, parts.optimizer,
                                     lambda loop: derive_seed(cfg.seed, loop, "search")))
    population = cfg.loop.get("population")
    if population is not None and int(population.size) > 1:
        hooks.append(Restarts(cfg, parts, average, lambda loop: derive_seed(cfg.seed, loop, "eval")))
    return hooks
