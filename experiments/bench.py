"""The benchmark suite of issue 5: speed of training, collection and filtering, against targets.

    python experiments/bench.py [--quick] [--json PATH] [--markdown BENCHMARKS.md]
        [--plot docs/figures/bench_scaling.png] [--profile DIR] [--ttq-timeout 900]

Every figure runs the project's own code paths with the trainer's defaults (composed from
``conf/``, bridge): the DBMM architecture, estimator, prior, batch size, optimiser and threads.

* ``grad_step_ms``: one ELBO gradient step (forward + backward + Adam), bridge data, batch 50,
  T 100, hidden 100 (``experiments/bench_grad_step.time_grad_step``);
* ``epoch_s``: one epoch of the trainer's update (``dbmm_rl.train._update`` with
  ``loop.epochs=1``: minibatches from the replay buffer, clipping, lr schedule) over 500
  collected bridge trials at the default batch size;
* ``compile_s``: time spent compiling (nothing is compiled, so 0; the first-step overhead of the
  grad-step warm-up is reported as ``warmup_s``);
* ``collect_s``: 500 bridge trials of 100 steps through the trainer's collection
  (``dbmm_rl.train._collect``: torchrl ``Collector`` on ``TransformedEnv(bridge,
  Compose(BeliefFilter(dbmm), ExactBayesFilter))``, collector construction included);
* ``env_steps_per_s``: bridge env (which computes the exact belief) rolled out at batch 4096
  (``experiments/bench_env``, median);
* ``filter_ratio``: ``BeliefFilter._step`` / ``ExactBayesFilter._step`` at batch 4096, both
  transforms inside one ``TransformedEnv``, timed interleaved;
* ``time_to_quality_s`` (full mode): the default bridge trainer in a subprocess until
  ``paper_ce_dbmm`` is within 1 % of ``paper_ce_exact``; ``time_to_ce2_s`` until ``ce_dbmm`` is
  within 2 % of ``ce_exact`` (null if not reached before the run ends or ``--ttq-timeout``);
* ``scaling``: ``grad_step_ms`` against T, batch and hidden size.

Each timing is the median of ``repeats`` runs after warm-up. The machine is shared: the load
average at start and end is recorded, and with one torch thread the process CPU time of a
measurement is what an idle machine's wall time would be, so ``*_cpu`` figures are given beside
the wall-clock ones. ``--quick`` uses fewer repeats and a coarser scaling grid (under 50 s on an
idle machine) and skips the time-to-quality run.
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = Path(__file__).resolve().parent
if str(EXPERIMENTS) not in sys.path:  # the per-part scripts are plain modules, not a package
    sys.path.insert(0, str(EXPERIMENTS))

__all__ = ["BenchConfig", "TARGETS", "machine_info", "trainer_config", "timed", "bench_grad_step",
           "bench_scaling", "bench_collect", "bench_epoch", "bench_env_throughput", "bench_filter_ratio",
           "bench_time_to_quality", "bench_architectures", "quality_times", "evaluate_targets", "run", "plot_scaling",
           "write_markdown"]


@dataclass(frozen=True)
class Target:
    """One goal of issue 5: ``value <= bound`` (``higher_is_better=False``) or ``>=``."""

    bound: float
    higher_is_better: bool = False
    unit: str = ""
    authors: str = ""  # the authors' Pyro implementation on a 2-core machine (REFERENCE.md)
    moonshot: float | None = None


TARGETS: dict[str, Target] = {
    "grad_step_ms": Target(40.0, unit="ms", authors="1256 ms", moonshot=12.6),
    "epoch_s": Target(0.25, unit="s", authors="12.6 s (batch 50)"),
    "compile_s": Target(60.0, unit="s"),
    "collect_s": Target(0.26, unit="s", authors="26 s (one trial at a time)"),
    "env_steps_per_s": Target(1e6, higher_is_better=True, unit="steps/s"),
    "filter_ratio": Target(3.0, unit="×"),
    "time_to_quality_s": Target(120.0, unit="s"),
}


@dataclass
class BenchConfig:
    """What to measure and how often.

    Attributes:
        quick: fewer repeats, coarser scaling grid, no time-to-quality run.
        repeats / warmup: timed runs (median reported) and untimed runs before them.
        grad_batch, grad_length, grad_hidden: the ``grad_step_ms`` problem (issue 5).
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


# ----------------------------------------------------------------------------- helpers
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

    from dbmm_rl.config import validate_config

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


def _cpu_share(fn: Callable[[], Any]) -> tuple[Any, float]:
    """``fn()`` and the fraction of one core it got (process CPU / wall; 1 on an idle machine)."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    wall = time.perf_counter() - t
    return out, (time.process_time() - c) / wall if wall > 0 else 1.0


def _set_threads(cfg) -> None:
    import torch

    if cfg.threads is not None:
        torch.set_num_threads(int(cfg.threads))


# ----------------------------------------------------------------------------- benchmarks
def bench_grad_step(cfg, bench: BenchConfig) -> dict[str, Any]:
    """``grad_step_ms`` with the trainer's architecture / estimator / prior (``cfg.model``, ``cfg.loss``)."""
    from bench_grad_step import time_grad_step

    out, share = _cpu_share(lambda: time_grad_step(
        batch=bench.grad_batch, length=bench.grad_length, hidden=bench.grad_hidden,
        architecture=cfg.model.architecture, estimator=cfg.loss.estimator, prior=cfg.loss.prior,
        repeats=max(bench.repeats, 5), warmup=max(bench.warmup, 1)))
    return {"grad_step_ms": out["grad_step_ms"], "grad_step_ms_cpu": out["grad_step_ms"] * min(share, 1.0),
            "warmup_s": out["compile_s"], "cpu_share": share,
            **{k: out[k] for k in ("batch", "T", "hidden", "architecture", "estimator", "prior")}}


def bench_scaling(cfg, bench: BenchConfig) -> dict[str, dict[int, float]]:
    """``grad_step_ms`` along T, batch and hidden (the others at the ``grad_*`` defaults)."""
    from bench_grad_step import time_grad_step

    common = dict(architecture=cfg.model.architecture, estimator=cfg.loss.estimator, prior=cfg.loss.prior,
                  repeats=bench.scaling_repeats, warmup=1)
    base = dict(batch=bench.grad_batch, length=bench.grad_length, hidden=bench.grad_hidden)

    def point(**change) -> float:
        return round(time_grad_step(**{**base, **change}, **common)["grad_step_ms"], 3)

    return {"T": {t: point(length=t) for t in bench.scaling_T},
            "batch": {b: point(batch=b) for b in bench.scaling_batch},
            "hidden": {h: point(hidden=h) for h in bench.scaling_hidden}}


class _Trainer:
    """The trainer's objects for the default config: DBMM, filtered env, policy, loss, optimiser."""

    def __init__(self, cfg):
        from omegaconf import OmegaConf

        from dbmm_rl import config as C
        from dbmm_rl import train as T

        _set_threads(cfg)
        self.cfg = cfg
        probe = C.build_env(cfg, batch_size=1, seed=0)
        self.horizon = probe.horizon
        self.dbmm = C.build_dbmm(cfg, probe)
        n_trials = int(cfg.loop.trials)
        container = OmegaConf.to_container(cfg, resolve=True)
        self.tenv = T._make_filtered_env(container, None, n_trials, dbmm=self.dbmm) \
            if cfg.collector.name == "single" else None
        self.policy = C.build_policy(cfg, self.tenv.base_env, seed=0) if self.tenv is not None else None
        self.loss = C.build_loss(cfg, self.dbmm)
        params = [p for p in self.loss.parameters() if p.requires_grad]
        self.optimizer = C.build_optimizer(cfg, params)
        self.scheduler = C.build_lr_scheduler(cfg, self.optimizer)

    def collect(self, loop: int = 0):
        from dbmm_rl import train as T

        self.dbmm.eval()
        return T._collect(self.cfg, self.tenv, self.policy, self.dbmm, loop, self.horizon)


def bench_collect(cfg, bench: BenchConfig, trainer: _Trainer | None = None) -> tuple[dict[str, Any], Any]:
    """``collect_s``: one loop's ``trials`` trials through the trainer's collection; returns the rollout too."""
    trainer = trainer or _Trainer(cfg)
    loops = iter(range(10**6))
    rollouts = []
    stats = timed(lambda: rollouts.append(trainer.collect(next(loops))), bench.repeats, bench.warmup)
    rollout = rollouts[-1]
    keys = sorted(str(k) for k in rollout["next"].keys())
    return {"collect_s": stats["median_s"], "collect_s_cpu": stats["cpu_median_s"], "collect_min_s": stats["min_s"],
            "trials": int(cfg.loop.trials), "steps": trainer.horizon, "repeats": bench.repeats,
            "collector": cfg.collector.name, "next_keys": keys}, rollout


def bench_epoch(cfg, bench: BenchConfig, rollout, trainer: _Trainer | None = None) -> dict[str, Any]:
    """``epoch_s``: one epoch of the trainer's update over the trials of ``rollout``."""
    from omegaconf import OmegaConf

    from dbmm_rl import train as T
    from dbmm_rl.data import make_replay_buffer, trajectories_to_sequences

    trainer = trainer or _Trainer(cfg)
    sequences = trajectories_to_sequences(rollout)
    buffer = make_replay_buffer(sequences.batch_size[0], seed=0)
    buffer.new_loop()
    buffer.extend(sequences)
    epoch_cfg = OmegaConf.merge(cfg, {"loop": {"epochs": 1, "progress": False}})
    trainer.dbmm.train()
    steps = []
    stats = timed(lambda: steps.append(T._update(epoch_cfg, trainer.loss, trainer.optimizer, trainer.scheduler,
                                                 buffer, 0, 0)[2]), bench.repeats, bench.warmup)
    return {"epoch_s": stats["median_s"], "epoch_s_cpu": stats["cpu_median_s"], "epoch_min_s": stats["min_s"],
            "trials": int(sequences.batch_size[0]), "sequence_length": int(sequences.batch_size[1]),
            "batch_size": int(cfg.loop.batch_size), "steps_per_epoch": steps[-1],
            "ms_per_step": stats["median_s"] / steps[-1] * 1e3}


def bench_env_throughput(bench: BenchConfig) -> dict[str, Any]:
    """``env_steps_per_s``: bridge env (exact belief inside) at batch 4096 (``experiments/bench_env``)."""
    import bench_env

    with contextlib.redirect_stdout(io.StringIO()):
        out = bench_env.main(bench_env.BenchConfig(batch=bench.filter_batch, steps=bench.env_steps,
                                                    repeats=max(bench.repeats, 3)))
    return {"env_steps_per_s": out["rollout_steps_per_s_median"], "env_steps_per_s_best": out["rollout_steps_per_s"],
            "env_steps_per_cpu_s": out["rollout_steps_per_cpu_s"],
            "bare_step_steps_per_s": out["bare_step_steps_per_s"], "batch": out["batch"], "steps": out["steps"]}


def bench_filter_ratio(cfg, bench: BenchConfig) -> dict[str, Any]:
    """``filter_ratio``: ``BeliefFilter._step`` / ``ExactBayesFilter._step`` at batch ``filter_batch``.

    Both transforms sit in one ``TransformedEnv`` and are timed on the same step data,
    alternating run by run so load changes hit both. ``dbmm_step`` times ``DBMM.step`` alone
    (the model's compute without the transform's validation and bookkeeping).
    """
    import torch
    from torchrl.envs import Compose, TransformedEnv

    from dbmm_rl import config as C
    from dbmm_rl.filter import BeliefFilter
    from dbmm_rl.reference_filters import ExactBayesFilter

    _set_threads(cfg)
    base = C.build_env(cfg, batch_size=bench.filter_batch, seed=0)
    dbmm = C.build_dbmm(cfg, base).eval()
    belief, exact = BeliefFilter(dbmm), ExactBayesFilter(base.model)
    env = TransformedEnv(base, Compose(belief, exact))
    policy = C.build_policy(cfg, base, seed=0)
    td = env.step(policy(env.reset()))
    root, nxt = td.exclude("next"), td["next"]
    prev = root["posterior_belief"]
    action, obs = root["action"], nxt["observation"]
    n = bench.filter_steps

    def run_belief():
        for _ in range(n):
            belief._step(root, nxt.clone(False))

    def run_exact():
        for _ in range(n):
            exact._step(root, nxt.clone(False))

    def run_model():
        with torch.no_grad():
            for _ in range(n):
                dbmm.step(prev, action, obs)

    runs = {"belief": run_belief, "exact": run_exact, "dbmm_step": run_model}
    for fn in runs.values():
        for _ in range(max(bench.warmup, 1)):
            fn()
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(bench.repeats):
        for name, fn in runs.items():
            t = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t) / n)
    ms = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    return {"filter_ratio": ms["belief"] / ms["exact"], "belief_filter_step_ms": ms["belief"],
            "exact_filter_step_ms": ms["exact"], "dbmm_step_ms": ms["dbmm_step"],
            "transform_overhead_ms": ms["belief"] - ms["dbmm_step"], "batch": bench.filter_batch,
            "architecture": cfg.model.architecture}


ARCHITECTURES = ("mlp", "gated", "bayes", "bayes_kappa")


def bench_architectures(bench: BenchConfig) -> dict[str, dict[str, float]]:
    """``grad_step_ms`` and ``filter_ratio`` of every DBMM architecture (the others as the trainer's)."""
    out = {}
    for arch in ARCHITECTURES:
        cfg = trainer_config((*bench.overrides, f"model.architecture={arch}"), trials=bench.trials)
        g, f = bench_grad_step(cfg, bench), bench_filter_ratio(cfg, bench)
        out[arch] = {"grad_step_ms": g["grad_step_ms"], "grad_step_ms_cpu": g["grad_step_ms_cpu"],
                     "filter_ratio": f["filter_ratio"], "belief_filter_step_ms": f["belief_filter_step_ms"],
                     "exact_filter_step_ms": f["exact_filter_step_ms"]}
    return out


def bench_threads(cfg, bench: BenchConfig, counts: tuple[int, ...] = (1, 2)) -> dict[int, float]:
    """``grad_step_ms`` with each torch intra-op thread count (the trainer's setting restored after)."""
    import torch

    before = torch.get_num_threads()
    out = {}
    try:
        for n in counts:
            torch.set_num_threads(n)
            out[n] = bench_grad_step(cfg, bench)["grad_step_ms"]
    finally:
        torch.set_num_threads(before)
    return out


def quality_times(rows: list[dict[str, float]], paper_tol: float = 0.01, ce_tol: float = 0.02) -> dict[str, Any]:
    """Seconds of trainer work until the bridge quality criteria first hold, from ``metrics.csv`` rows.

    Row ``i`` evaluates the DBMM trained in loops ``0..i-1``; the time to reach it is every earlier
    loop's collect + eval + train seconds plus its own collect + eval seconds (process start-up and
    checkpoint writes excluded: they are reported by the caller).

    Returns ``time_to_quality_s`` (``|paper_ce_dbmm / paper_ce_exact - 1| <= paper_tol``),
    ``time_to_ce2_s`` (``|ce_dbmm / ce_exact - 1| <= ce_tol``), the loops where they first held
    (``None`` if never) and the gradient steps taken before.
    """
    out: dict[str, Any] = {"time_to_quality_s": None, "quality_loop": None, "quality_update_steps": None,
                           "time_to_ce2_s": None, "ce2_loop": None, "ce2_update_steps": None}
    elapsed, steps = 0.0, 0
    for i, row in enumerate(rows):
        reached = elapsed + float(row["collect_seconds"]) + float(row["eval_seconds"])
        checks = {"quality": abs(float(row["paper_ce_dbmm"]) / float(row["paper_ce_exact"]) - 1) <= paper_tol,
                  "ce2": abs(float(row["ce_dbmm"]) / float(row["ce_exact"]) - 1) <= ce_tol}
        for name, ok in checks.items():
            key = "time_to_quality_s" if name == "quality" else "time_to_ce2_s"
            if ok and out[key] is None:
                out[key], out[f"{name}_loop"], out[f"{name}_update_steps"] = reached, i, steps
        elapsed = reached + float(row["train_seconds"])
        steps += int(float(row["update_steps"]))
    return out


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def bench_time_to_quality(bench: BenchConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Run the default bridge trainer (``python -m dbmm_rl.train``) until both criteria hold,
    the run ends, or ``bench.ttq_timeout`` seconds pass; times from its ``metrics.csv``."""
    tmp = None
    if run_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="dbmm-bench-")
        run_dir = Path(tmp.name) / "run"
    command = [sys.executable, "-m", "dbmm_rl.train", f"hydra.run.dir={run_dir}", "loop.progress=false",
               "loop.figures=false", *bench.overrides]
    import resource

    usage0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    first_row_at = None
    stopped = "finished"
    rows: list[dict[str, str]] = []
    try:
        while proc.poll() is None:
            time.sleep(1.0)
            rows = _read_rows(run_dir / "metrics.csv")
            if rows and first_row_at is None:
                first_row_at = time.perf_counter() - start
            found = quality_times(rows)
            if found["time_to_quality_s"] is not None and found["time_to_ce2_s"] is not None:
                stopped = "both criteria met"
                break
            if time.perf_counter() - start > bench.ttq_timeout:
                stopped = f"timeout {bench.ttq_timeout:.0f} s"
                break
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
    wall = time.perf_counter() - start
    usage1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # Fraction of one core the trainer (1 thread) got: scales its wall times to an idle machine's.
    share = ((usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)) / wall
    if proc.returncode not in (0, None) and stopped == "finished":
        stderr = proc.stderr.read()[-2000:] if proc.stderr else ""
        raise RuntimeError(f"trainer failed (exit {proc.returncode}): {stderr}")
    rows = _read_rows(run_dir / "metrics.csv")
    found = quality_times(rows)
    last = rows[-1] if rows else {}
    result = {**found, "cpu_share": share,
              "time_to_quality_s_cpu": None if found["time_to_quality_s"] is None
              else found["time_to_quality_s"] * min(share, 1.0),
              "stopped": stopped, "loops_run": len(rows), "wall_s": wall,
              # start-up (imports, building env, DBMM, buffer) before loop 0's collection: the first
              # row's appearance (1 s polling) minus that loop's own seconds
              "startup_s": None if first_row_at is None or not rows else
              first_row_at - sum(float(rows[0][k]) for k in ("collect_seconds", "eval_seconds", "train_seconds")),
              "command": " ".join(["python", "-m", "dbmm_rl.train", "hydra.run.dir=<tmp>", *command[4:]]),
              "per_loop": [{k: float(r[k]) for k in ("paper_ce_dbmm", "paper_ce_exact", "ce_dbmm", "ce_exact",
                                                     "collect_seconds", "eval_seconds", "train_seconds")}
                           for r in rows]}
    if last:
        result["final_paper_ce_ratio"] = float(last["paper_ce_dbmm"]) / float(last["paper_ce_exact"])
        result["final_ce_ratio"] = float(last["ce_dbmm"]) / float(last["ce_exact"])
    if tmp is not None:
        tmp.cleanup()
    return result


# ----------------------------------------------------------------------------- profiling
def profile_all(cfg, bench: BenchConfig, out_dir: Path) -> dict[str, str]:
    """cProfile of one grad step, one collection and one epoch; top functions to ``out_dir/*.txt``."""
    import cProfile
    import pstats

    from bench_grad_step import time_grad_step

    out_dir.mkdir(parents=True, exist_ok=True)
    trainer = _Trainer(cfg)
    _, rollout = bench_collect(cfg, BenchConfig(repeats=1, warmup=0, trials=bench.trials), trainer)
    jobs = {
        "grad_step": lambda: time_grad_step(batch=bench.grad_batch, length=bench.grad_length, hidden=bench.grad_hidden,
                                            architecture=cfg.model.architecture, estimator=cfg.loss.estimator,
                                            prior=cfg.loss.prior, repeats=5, warmup=0),
        "collect": lambda: trainer.collect(1),
        "epoch": lambda: bench_epoch(cfg, BenchConfig(repeats=1, warmup=0, trials=bench.trials), rollout, trainer),
    }
    paths = {}
    for name, fn in jobs.items():
        prof = cProfile.Profile()
        prof.enable()
        fn()
        prof.disable()
        stream = io.StringIO()
        stats = pstats.Stats(prof, stream=stream).strip_dirs()
        stats.sort_stats("tottime").print_stats(30)
        stats.sort_stats("cumulative").print_stats(40)
        path = out_dir / f"{name}.txt"
        path.write_text(stream.getvalue())
        paths[name] = str(path)
    return paths


# ----------------------------------------------------------------------------- targets / driver
def evaluate_targets(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{key: {value, target, met, ...}}`` for every target whose figure was measured (else ``met: None``)."""
    out = {}
    for key, target in TARGETS.items():
        value = result.get(key)
        met = None if value is None else (value >= target.bound if target.higher_is_better else value <= target.bound)
        entry = {"value": value, "target": target.bound, "op": ">=" if target.higher_is_better else "<=",
                 "met": met, "unit": target.unit}
        if target.moonshot is not None:
            entry["moonshot"] = target.moonshot
            entry["moonshot_met"] = None if value is None else value <= target.moonshot
        if target.authors:
            entry["authors"] = target.authors
        out[key] = entry
    return out


def run(bench: BenchConfig, log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> dict[str, Any]:
    """Every benchmark of ``bench``; the JSON-ready result."""
    started = time.perf_counter()
    load_start = [round(x, 2) for x in os.getloadavg()]
    cfg = trainer_config(bench.overrides, trials=bench.trials)
    _set_threads(cfg)
    result: dict[str, Any] = {"mode": "quick" if bench.quick else "full", "bench_config": asdict(bench),
                              "trainer_defaults": {"architecture": cfg.model.architecture, "hidden": cfg.model.hidden,
                                                   "estimator": cfg.loss.estimator, "prior": cfg.loss.prior,
                                                   "batch_size": int(cfg.loop.batch_size),
                                                   "updates": int(cfg.loop.updates), "threads": cfg.threads,
                                                   "collector": cfg.collector.name, "lr": float(cfg.optim.lr)},
                              "loadavg_start": load_start}
    details: dict[str, Any] = {}

    log("grad step ...")
    details["grad_step"] = bench_grad_step(cfg, bench)
    result["grad_step_ms"] = details["grad_step"]["grad_step_ms"]
    result["compile_s"] = 0.0  # nothing in the training path is torch.compile'd
    log("collect ...")
    trainer = _Trainer(cfg)
    details["collect"], rollout = bench_collect(cfg, bench, trainer)
    result["collect_s"] = details["collect"]["collect_s"]
    log("epoch ...")
    details["epoch"] = bench_epoch(cfg, bench, rollout, trainer)
    result["epoch_s"] = details["epoch"]["epoch_s"]
    del trainer, rollout
    log("env ...")
    details["env"] = bench_env_throughput(bench)
    result["env_steps_per_s"] = details["env"]["env_steps_per_s"]
    log("filter ratio ...")
    details["filter"] = bench_filter_ratio(cfg, bench)
    result["filter_ratio"] = details["filter"]["filter_ratio"]
    if not bench.quick:
        log("reference filter benchmark (bench_filters.bench_exact) ...")
        import bench_filters

        details["exact_filter_reference"] = bench_filters.bench_exact(
            bench_filters.BenchConfig(bridge_batch=bench.filter_batch, repeats=3))
    if not bench.quick:
        log("grad step and filter ratio of every architecture ...")
        details["architectures"] = bench_architectures(bench)
        log("threads ...")
        details["threads"] = bench_threads(cfg, bench)
    log("scaling ...")
    result["scaling"] = bench_scaling(cfg, bench)
    if bench.quick:
        result["time_to_quality_s"] = None
        result["time_to_ce2_s"] = None
    else:
        log(f"time to quality (trainer subprocess, up to {bench.ttq_timeout:.0f} s) ...")
        details["time_to_quality"] = bench_time_to_quality(bench)
        result["time_to_quality_s"] = details["time_to_quality"]["time_to_quality_s"]
        result["time_to_ce2_s"] = details["time_to_quality"]["time_to_ce2_s"]
    result["details"] = details
    result["targets"] = evaluate_targets(result)
    result["machine"] = machine_info()
    result["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    result["bench_wall_s"] = time.perf_counter() - started
    return result


# ----------------------------------------------------------------------------- outputs
def plot_scaling(result: dict[str, Any], path: Path) -> Path:
    """PNG of ``grad_step_ms`` against T, batch and hidden (log-log, with a linear-cost guide)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401  (matplotlib.ticker below)

    scaling = result["scaling"]
    labels = {"T": "sequence length T", "batch": "batch (sequences)", "hidden": "hidden units"}
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (axis, label) in zip(axes, labels.items()):
        points = sorted((int(k), float(v)) for k, v in scaling[axis].items())
        xs, ys = [p[0] for p in points], [p[1] for p in points]
        ax.loglog(xs, ys, "o-", label="measured")
        ax.loglog(xs, [ys[0] * x / xs[0] for x in xs], "k:", label="∝ size (linear)")
        ax.axhline(TARGETS["grad_step_ms"].bound, color="tab:red", lw=0.8, ls="--", label="target 40 ms")
        ax.set_xlabel(label)
        ax.set_ylabel("grad step (ms)")
        ax.set_xticks(xs, [str(x) for x in xs])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    d = result["trainer_defaults"]
    fig.suptitle(f"DBMM ELBO gradient step, bridge ({d['architecture']}, {d['estimator']}, {d['prior']} prior); "
                 f"others at batch 50, T 100, hidden 100; load avg {result['loadavg_start'][0]}", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


FINDINGS_MARKER = "<!-- findings: everything below this line is kept when the file is regenerated -->"


def _fmt(value: Any, unit: str = "") -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float)):
        if unit == "steps/s" or abs(value) >= 1e5:
            return f"{value:.3g}"
        return f"{value:.3g}" if abs(value) < 100 else f"{value:.0f}"
    return str(value)


def write_markdown(result: dict[str, Any], path: Path, plot_path: Path | None, json_path: str | None) -> Path:
    """``BENCHMARKS.md``: targets table, commands, machine, scaling table and plot.

    Text after :data:`FINDINGS_MARKER` in an existing file (the profile findings) is kept.
    """
    path = Path(path)
    kept = ""
    if path.exists():
        text = path.read_text()
        if FINDINGS_MARKER in text:
            kept = text.split(FINDINGS_MARKER, 1)[1]
    m, d, det = result["machine"], result["trainer_defaults"], result["details"]
    cpu = {"grad_step_ms": det["grad_step"].get("grad_step_ms_cpu"), "epoch_s": det["epoch"].get("epoch_s_cpu"),
           "collect_s": det["collect"].get("collect_s_cpu"), "env_steps_per_s": det["env"].get("env_steps_per_cpu_s"),
           "time_to_quality_s": (det.get("time_to_quality") or {}).get("time_to_quality_s_cpu")}
    lines = ["# Benchmarks", "",
             "Generated by `experiments/bench.py` from its JSON "
             f"({result['mode']} mode{', ' + json_path if json_path else ''}); the profile findings at the end are "
             "written by hand.", "",
             "## Results against the targets of issue 5", "",
             "| metric | measured (wall, median) | CPU-time figure¹ | target | met (wall / CPU figure) | "
             "authors' Pyro code |",
             "|---|---|---|---|---|---|"]
    for key, t in result["targets"].items():
        goal = f"{t['op']} {_fmt(float(t['target']), t['unit'])} {t['unit']}".strip()
        if "moonshot" in t:
            goal += f" (moonshot ≤ {t['moonshot']})"
        met = _fmt(t["met"]) if t["met"] is not None else "not measured"
        if t.get("moonshot_met"):
            met += " (moonshot too)"
        c = cpu.get(key)
        if c is not None and t["met"] is not None:
            cpu_met = c >= t["target"] if t["op"] == ">=" else c <= t["target"]
            met += f" / {_fmt(cpu_met)}"
            if "moonshot" in t and c <= t["moonshot"]:
                met += " (moonshot too)"
        lines.append(f"| `{key}` | {_fmt(t['value'], t['unit'])} {t['unit'] if t['value'] is not None else ''} | "
                     f"{_fmt(cpu.get(key), t['unit'])} | {goal} | {met} | {t.get('authors', '')} |")
    ttq = det.get("time_to_quality")
    lines += ["", f"`time_to_ce2_s` (proper CE within 2 % of exact; report only): "
                  f"{_fmt(result.get('time_to_ce2_s'))}" + (" s" if result.get("time_to_ce2_s") else "")]
    if ttq:
        lines += ["", f"Time-to-quality run: `{ttq['command']}`; stopped: {ttq['stopped']} after {ttq['loops_run']} "
                      f"loops ({ttq['wall_s']:.0f} s wall, process start-up ≈ {_fmt(ttq.get('startup_s'))} s, not counted); "
                      f"paper-CE criterion at loop {_fmt(ttq['quality_loop'])} after "
                      f"{_fmt(ttq['quality_update_steps'])} gradient steps; proper-CE 2 % at loop "
                      f"{_fmt(ttq['ce2_loop'])}; final paper-CE ratio {_fmt(ttq.get('final_paper_ce_ratio'))}, "
                      f"proper-CE ratio {_fmt(ttq.get('final_ce_ratio'))}. Times count the loops' collect + evaluation "
                      "+ training seconds up to the evaluation that met the criterion."]
    f, e, c, g = det["filter"], det["epoch"], det["collect"], det["grad_step"]
    lines += ["", "¹ Process CPU seconds of the measurement with one torch thread: what the wall time would be on an "
                  "idle machine (the machine was shared while measuring; see load average below). For "
                  "`grad_step_ms` and `time_to_quality_s` it is the wall figure × the share of a core the process got.", "",
              "Details:", "",
              f"- grad step: {g['architecture']} / {g['estimator']} / {g['prior']}, batch {g['batch']}, T {g['T']}, "
              f"hidden {g['hidden']}; first-step (warm-up) overhead {g['warmup_s']:.2f} s; nothing is compiled, "
              "so `compile_s` = 0.",
              f"- epoch: {e['trials']} trials × {e['sequence_length']} observations, batch {e['batch_size']} → "
              f"{e['steps_per_epoch']} gradient steps, {e['ms_per_step']:.1f} ms per step including buffer sampling "
              "and clipping.",
              f"- collect: {c['trials']} trials × {c['steps']} steps, collector `{c['collector']}`, "
              "BeliefFilter + ExactBayesFilter (the trainer's `_collect`, collector construction included).",
              f"- filter ratio at batch {f['batch']}: BeliefFilter step {f['belief_filter_step_ms']:.3f} ms "
              f"(of which `DBMM.step` {f['dbmm_step_ms']:.3f} ms), ExactBayesFilter step "
              f"{f['exact_filter_step_ms']:.3f} ms."]
    if "exact_filter_reference" in det:
        r = det["exact_filter_reference"]
        lines.append(f"- `experiments/bench_filters.py` (best of 3): ExactBayesFilter step {r['exact_step_ms']} ms, "
                     f"bridge + ExactBayesFilter rollout {r['exact_rollout_steps_per_s']:.3g} steps/s, bare env "
                     f"{r['bridge_env_rollout_steps_per_s']:.3g} steps/s.")
    if "architectures" in det:
        lines += ["", "Other DBMM architectures (`model.architecture=...`, everything else the trainer's default):", "",
                  "| architecture | grad step (ms) | CPU-time figure | BeliefFilter / exact step at batch "
                  f"{f['batch']} |", "|---|---|---|---|"]
        for arch, a in det["architectures"].items():
            mark = " (default)" if arch == d["architecture"] else ""
            lines.append(f"| `{arch}`{mark} | {a['grad_step_ms']:.1f} | {a['grad_step_ms_cpu']:.1f} | "
                         f"{a['filter_ratio']:.2f} ({a['belief_filter_step_ms']:.2f} / {a['exact_filter_step_ms']:.2f} ms) |")
    if "threads" in det:
        lines += ["", "Gradient step against torch threads: " + ", ".join(
            f"{n} thread(s) {float(v):.1f} ms" for n, v in det["threads"].items()) + "."]
    lines += ["", "## Scaling of the gradient step", "",
              f"![grad step scaling]({os.path.relpath(plot_path, path.parent) if plot_path else ''})", "",
              "| axis | size → grad step (ms) |", "|---|---|"]
    for axis, points in result["scaling"].items():
        lines.append(f"| {axis} | " + ", ".join(f"{k}: {float(v):.1f}" for k, v in points.items()) + " |")
    lines += ["", "## Commands", "", "```",
              "python experiments/bench.py --json bench.json --markdown BENCHMARKS.md "
              "--plot docs/figures/bench_scaling.png   # full, ~6 min (mostly the trainer run)",
              "python experiments/bench.py --quick --json /tmp/bench_quick.json                  # < 50 s idle",
              "python experiments/bench.py --quick --profile /tmp/bench_profile                   # + cProfile dumps",
              "```", "",
              "## Machine", "",
              f"- {m['cpu_count']} cores ({m['processor']}), {m['platform']}, Python {m['python']}",
              f"- torch {m['torch']} ({m['torch_threads']} thread(s), the trainer's `threads` = {d['threads']}), "
              f"torchrl {m['torchrl']}, tensordict {m['tensordict']}",
              f"- load average at start {result['loadavg_start']}, at end {result['loadavg_end']} "
              "(1, 5, 15 min; other jobs shared the 2 cores)",
              f"- trainer defaults used: {json.dumps(d)}",
              f"- benchmark wall time {result['bench_wall_s']:.0f} s", "", FINDINGS_MARKER]
    path.write_text("\n".join(lines) + (kept if kept else "\n"))
    return path


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer repeats, coarse scaling, no time-to-quality")
    parser.add_argument("--json", default=None, help="write the result here")
    parser.add_argument("--markdown", default=None, help="write the BENCHMARKS.md table here")
    parser.add_argument("--plot", default=str(ROOT / "docs" / "figures" / "bench_scaling.png"),
                        help="scaling plot (PNG), written with --markdown")
    parser.add_argument("--from-json", default=None, help="skip measuring: regenerate markdown/plot from this JSON")
    parser.add_argument("--profile", default=None, help="also write cProfile dumps to this folder")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--ttq-timeout", type=float, default=None)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the trainer config (e.g. loop.batch_size=250)")
    args = parser.parse_args(argv)
    kwargs: dict[str, Any] = {"overrides": tuple(args.overrides)}
    if args.repeats is not None:
        kwargs["repeats"] = args.repeats
    if args.ttq_timeout is not None:
        kwargs["ttq_timeout"] = args.ttq_timeout
    bench = BenchConfig.quick_config(**kwargs) if args.quick else BenchConfig(**kwargs)
    if args.from_json:
        result = json.loads(Path(args.from_json).read_text())
    else:
        result = run(bench)
        if args.profile:
            result["profiles"] = profile_all(trainer_config(bench.overrides, trials=bench.trials), bench,
                                             Path(args.profile))
    text = json.dumps(result, indent=1, default=str)
    if args.json and not args.from_json:
        Path(args.json).write_text(text + "\n")
    if args.markdown:
        plot = plot_scaling(result, Path(args.plot))
        write_markdown(result, Path(args.markdown), plot, args.json or args.from_json)
    summary = {k: result["targets"][k]["value"] for k in TARGETS}
    summary["time_to_ce2_s"] = result.get("time_to_ce2_s")
    print(json.dumps({"summary": summary, "met": {k: v["met"] for k, v in result["targets"].items()}}, indent=1))
    return result


if __name__ == "__main__":
    main()
