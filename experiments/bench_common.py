"""What the benchmark scripts share: their settings, the trainer's config, timing helpers.

Used by ``bench.py`` (the driver) and the per-part scripts ``bench_grad_step.py`` and
``bench_trainer.py``.
"""
from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = Path(__file__).resolve().parent
if str(EXPERIMENTS) not in sys.path:  # the per-part scripts are plain modules, not a package
    sys.path.insert(0, str(EXPERIMENTS))

__all__ = ["ROOT", "BenchConfig", "machine_info", "trainer_config", "timed", "cpu_share", "set_threads",
           "add_allocator_arg", "apply_allocator"]


@dataclass
class BenchConfig:
    """What to measure and how often.

    Attributes:
        quick: fewer repeats, coarser scaling grid, no time-to-quality run.
        repeats / warmup: timed runs (median reported) and untimed runs before them.
        grad_batch, grad_length, grad_hidden: the ``grad_step_ms`` problem.
        trials, filter_batch: trials of ``collect_s``/``epoch_s``; env batch of the filter ratio.
        filter_steps: transform steps per timed run of the filter ratio.
        env_steps: rollout length of ``env_steps_per_s``.
        scaling_T, scaling_batch, scaling_hidden: grid of ``scaling`` (one axis varied at a time).
        scaling_repeats: repeats per scaling point.
        ttq_timeout: wall-clock cap of the time-to-quality run (s).
        overrides: extra Hydra overrides of the trainer's config (e.g. ``loop.batch_size=250``).
    """

    quick: bool = False
    repeats: int = 7
    warmup: int = 2
    grad_batch: int = 50
    grad_length: int = 100
    grad_hidden: int = 100
    trials: int = 500
    filter_batch: int = 4096
    filter_steps: int = 50
    env_steps: int = 100
    scaling_T: tuple[int, ...] = (50, 100, 200, 400)
    scaling_batch: tuple[int, ...] = (50, 100, 250, 500, 1000)
    scaling_hidden: tuple[int, ...] = (100, 200, 400)
    scaling_repeats: int = 5
    ttq_timeout: float = 900.0
    overrides: tuple[str, ...] = field(default=())

    def __post_init__(self):
        for name in ("repeats", "grad_batch", "grad_length", "grad_hidden", "trials", "filter_batch",
                     "filter_steps", "env_steps", "scaling_repeats"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"BenchConfig.{name} = {value!r}: expected a positive int")
        if not isinstance(self.warmup, int) or self.warmup < 0:
            raise ValueError(f"BenchConfig.warmup = {self.warmup!r}: expected an int >= 0")
        if not self.ttq_timeout > 0:
            raise ValueError(f"BenchConfig.ttq_timeout = {self.ttq_timeout!r}: expected > 0 seconds")

    @classmethod
    def quick_config(cls, **kwargs) -> "BenchConfig":
        base = dict(quick=True, repeats=3, warmup=1, filter_steps=20, scaling_T=(50, 100, 200, 400),
                    scaling_batch=(50, 250, 1000), scaling_hidden=(100, 400), scaling_repeats=1)
        base.update(kwargs)
        return cls(**base)


def machine_info() -> dict[str, Any]:
    import tensordict
    import torch
    import torchrl

    return {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "torchrl": torchrl.__version__, "tensordict": tensordict.__version__,
            "python": platform.python_version(), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "loadavg": [round(x, 2) for x in os.getloadavg()]}


def trainer_config(overrides: tuple[str, ...] | list[str] = (), trials: int | None = None):
    """The trainer's composed default config (``conf/``, bridge) with ``overrides`` (and
    ``loop.trials = trials`` if given), validated like the trainer does."""
    from hydra import compose, initialize_config_dir

    from dbmm_rl.training.config import validate_config

    extra = [] if trials is None else [f"loop.trials={trials}"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose("config", overrides=["loop.progress=false", "loop.figures=false", *extra, *overrides])
    validate_config(cfg)
    return cfg


def timed(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict[str, float]:
    """Median / min wall seconds and median process-CPU seconds of ``fn()`` over ``repeats`` runs.

    With one torch thread the CPU time is the wall time an otherwise idle machine would give.
    """
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return {"median_s": statistics.median(wall), "min_s": min(wall), "cpu_median_s": statistics.median(cpu),
            "repeats": repeats}


def cpu_share(fn: Callable[[], Any]) -> tuple[Any, float]:
    """``fn()`` and the fraction of one core it got (process CPU / wall; 1 on an idle machine)."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    wall = time.perf_counter() - t
    return out, (time.process_time() - c) / wall if wall > 0 else 1.0


def set_threads(cfg) -> None:
    import torch

    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))


def add_allocator_arg(parser) -> None:
    """``--allocator kept|default``: measure with the allocator setting every ``dbmm-*`` command
    uses (``kept``: freed buffers kept for reuse, :func:`dbmm_rl.common.memory.keep_freed_memory`)
    or with glibc's defaults."""
    parser.add_argument("--allocator", choices=("kept", "default"), default="kept",
                        help="kept: as the dbmm-* commands run (freed buffers reused); default: glibc's settings")


def apply_allocator(choice: str) -> dict[str, Any]:
    """Apply ``--allocator`` (before anything is measured); the entry for the result's JSON."""
    from dbmm_rl.common.memory import keep_freed_memory

    applied = keep_freed_memory() if choice == "kept" else False
    return {"allocator": choice, "allocator_applied": applied}
