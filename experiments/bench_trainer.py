"""Trainer benchmarks: collection, one epoch of updates, the filter ratio, time to quality.

Each part runs the trainer's own code paths (``dbmm_rl.training.train.build_parts`` / ``collect`` /
``update``) with the trainer's config; ``bench.py`` runs them and maps their results to its
JSON keys. Run alone for one part::

    python experiments/bench_trainer.py collect|epoch|filter|ttq|collectors [--quick] [overrides ...]
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench_common import ROOT, BenchConfig, set_threads, timed, trainer_config

__all__ = ["collect", "epoch", "filter_ratio", "architectures", "quality_times", "time_to_quality", "profile_all",
           "collectors", "ARCHITECTURES"]


def _parts(cfg):
    from dbmm_rl.training.train import build_parts

    set_threads(cfg)
    return build_parts(cfg)


def _collect_once(cfg, parts, loop: int):
    from dbmm_rl.training import train as T
    parts.dbmm.eval()
    return T.collect(cfg, parts.env, parts.policy, parts.dbmm, loop, parts.horizon)


def collect(cfg, bench: BenchConfig, parts=None) -> tuple[dict[str, Any], Any]:
    """``collect_s``: one loop's ``trials`` trials through the trainer's ``collect`` (collector
    construction included); returns the last rollout too."""
    parts = parts or _parts(cfg)
    loops = iter(range(10**6))
    rollouts = []
    stats = timed(lambda: rollouts.append(_collect_once(cfg, parts, next(loops))), bench.repeats, bench.warmup)
    rollout = rollouts[-1]
    keys = sorted(str(k) for k in rollout["next"].keys())
    return {"collect_s": stats["median_s"], "collect_s_cpu": stats["cpu_median_s"], "collect_min_s": stats["min_s"],
            "trials": int(cfg.loop.trials), "steps": parts.horizon, "repeats": bench.repeats,
            "collector": cfg.collector.name, "next_keys": keys}, rollout


def epoch(cfg, bench: BenchConfig, rollout, parts=None) -> dict[str, Any]:
    """``epoch_s``: one epoch of the trainer's ``update`` (``loop.epochs=1``) over the trials of ``rollout``."""
    from omegaconf import OmegaConf

    from dbmm_rl.training import train as T
    from dbmm_rl.training.data import make_replay_buffer, trajectories_to_sequences

    parts = parts or _parts(cfg)
    sequences = trajectories_to_sequences(rollout)
    buffer = make_replay_buffer(sequences.batch_size[0], seed=0)
    buffer.new_loop()
    buffer.extend(sequences)
    epoch_cfg = OmegaConf.merge(cfg, {"loop": {"epochs": 1, "progress": False}})
    parts.dbmm.train()
    steps = []
    stats = timed(lambda: steps.append(T.update(epoch_cfg, parts.loss_module, parts.optimizer, parts.scheduler,
                                                buffer, 0, 0)[2]), bench.repeats, bench.warmup)
    return {"epoch_s": stats["median_s"], "epoch_s_cpu": stats["cpu_median_s"], "epoch_min_s": stats["min_s"],
            "trials": int(sequences.batch_size[0]), "sequence_length": int(sequences.batch_size[1]),
            "batch_size": int(cfg.loop.batch_size), "steps_per_epoch": steps[-1],
            "ms_per_step": stats["median_s"] / steps[-1] * 1e3}


def filter_ratio(cfg, bench: BenchConfig) -> dict[str, Any]:
    """``filter_ratio``: ``BeliefFilter._step`` / ``ExactBayesFilter._step`` at batch ``filter_batch``.

    Both transforms sit in one ``TransformedEnv`` and are timed on the same step data,
    alternating run by run so load changes hit both. ``dbmm_step`` times ``DBMM.step`` alone
    (the model's compute without the transform's validation and bookkeeping).
    """
    import torch
    from torchrl.envs import Compose, TransformedEnv

    from dbmm_rl.benchmarks.reference_filters import ExactBayesFilter
    from dbmm_rl.model.filter import BeliefFilter
    from dbmm_rl.training import config as C

    set_threads(cfg)
    base = C.build_env(cfg, batch_size=bench.filter_batch, seed=0)
    dbmm = C.build_dbmm_from_config(cfg, base).eval()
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



def architectures(bench: BenchConfig) -> dict[str, dict[str, float]]:
    """``grad_step_ms`` and ``filter_ratio`` of every DBMM architecture (the others as the trainer's)."""
    import bench_grad_step

    out = {}
    for arch in ARCHITECTURES:
        cfg = trainer_config((*bench.overrides, f"model.architecture={arch}"), trials=bench.trials)
        g, f = bench_grad_step.measure(cfg, bench), filter_ratio(cfg, bench)
        out[arch] = {"grad_step_ms": g["grad_step_ms"], "grad_step_ms_cpu": g["grad_step_ms_cpu"],
                     "filter_ratio": f["filter_ratio"], "belief_filter_step_ms": f["belief_filter_step_ms"],
                     "exact_filter_step_ms": f["exact_filter_step_ms"]}
    return out


def quality_times(rows: list[dict[str, float]], paper_tol: float = 0.01, ce_tol: float = 0.02,
                  ce10_tol: float = 0.10) -> dict[str, Any]:
    """Seconds of trainer work until the bridge quality criteria first hold, from ``metrics.csv`` rows.

    Row ``i`` evaluates the DBMM trained in loops ``0..i-1``; the time to reach it is every earlier
    loop's collect + eval + train seconds plus its own collect + eval seconds (process start-up and
    checkpoint writes excluded: they are reported by the caller).

    Returns ``time_to_quality_s`` (``|paper_ce_dbmm / paper_ce_exact - 1| <= paper_tol``),
    ``time_to_ce10_s`` (``|ce_dbmm / ce_exact - 1| <= ce10_tol``), ``time_to_ce2_s``
    (``|ce_dbmm / ce_exact - 1| <= ce_tol``), the loops where they first held (``None`` if never)
    and the gradient steps taken before.
    """
    names = {"quality": "time_to_quality_s", "ce10": "time_to_ce10_s", "ce2": "time_to_ce2_s"}
    out: dict[str, Any] = {}
    for name, key in names.items():
        out.update({key: None, f"{name}_loop": None, f"{name}_update_steps": None})
    elapsed, steps = 0.0, 0
    for i, row in enumerate(rows):
        reached = elapsed + float(row["collect_seconds"]) + float(row["eval_seconds"])
        ce_ratio = float(row["ce_dbmm"]) / float(row["ce_exact"])
        checks = {"quality": abs(float(row["paper_ce_dbmm"]) / float(row["paper_ce_exact"]) - 1) <= paper_tol,
                  "ce10": abs(ce_ratio - 1) <= ce10_tol, "ce2": abs(ce_ratio - 1) <= ce_tol}
        for name, ok in checks.items():
            if ok and out[names[name]] is None:
                out[names[name]], out[f"{name}_loop"], out[f"{name}_update_steps"] = reached, i, steps
        elapsed = reached + float(row["train_seconds"])
        steps += int(float(row["update_steps"]))
    return out


def _read_rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def time_to_quality(bench: BenchConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Run the default bridge trainer (``python -m dbmm_rl.training.train``) until every criterion of
    :func:`quality_times` holds,
    the run ends, or ``bench.ttq_timeout`` seconds pass; times from its ``metrics.csv``."""
    tmp = None
    if run_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="dbmm-bench-")
        run_dir = Path(tmp.name) / "run"
    command = [sys.executable, "-m", "dbmm_rl.training.train", f"hydra.run.dir={run_dir}", "loop.progress=false",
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
            if all(found[k] is not None for k in ("time_to_quality_s", "time_to_ce10_s", "time_to_ce2_s")):
                stopped = "every criterion met"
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
              **{f"{key}_cpu": None if found[key] is None else found[key] * min(share, 1.0)
                 for key in ("time_to_quality_s", "time_to_ce10_s", "time_to_ce2_s")},
              "stopped": stopped, "loops_run": len(rows), "wall_s": wall,
              # start-up (imports, building env, DBMM, buffer) before loop 0's collection: the first
              # row's appearance (1 s polling) minus that loop's own seconds
              "startup_s": None if first_row_at is None or not rows else
              first_row_at - sum(float(rows[0][k]) for k in ("collect_seconds", "eval_seconds", "train_seconds")),
              "command": " ".join(["python", "-m", "dbmm_rl.training.train", "hydra.run.dir=<tmp>", *command[4:]]),
              "per_loop": [{k: float(r[k]) for k in ("paper_ce_dbmm", "paper_ce_exact", "ce_dbmm", "ce_exact",
                                                     "collect_seconds", "eval_seconds", "train_seconds")}
                           for r in rows]}
    if last:
        result["final_paper_ce_ratio"] = float(last["paper_ce_dbmm"]) / float(last["paper_ce_exact"])
        result["final_ce_ratio"] = float(last["ce_dbmm"]) / float(last["ce_exact"])
    if tmp is not None:
        tmp.cleanup()
    return result


def profile_all(cfg, bench: BenchConfig, out_dir: Path) -> dict[str, str]:
    """cProfile of one grad step, one collection and one epoch; top functions to ``out_dir/*.txt``."""
    import cProfile
    import pstats

    from bench_grad_step import time_grad_step

    out_dir.mkdir(parents=True, exist_ok=True)
    parts = _parts(cfg)
    _, rollout = collect(cfg, BenchConfig(repeats=1, warmup=0, trials=bench.trials), parts)
    jobs = {
        "grad_step": lambda: time_grad_step(batch=bench.grad_batch, length=bench.grad_length, hidden=bench.grad_hidden,
                                            architecture=cfg.model.architecture, estimator=cfg.loss.estimator,
                                            prior=cfg.loss.prior, repeats=5, warmup=0),
        "collect": lambda: _collect_once(cfg, parts, 1),
        "epoch": lambda: epoch(cfg, BenchConfig(repeats=1, warmup=0, trials=bench.trials), rollout, parts),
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


def collectors(bench: BenchConfig, envs: tuple[str, ...] = ("bridge", "continuous"), workers: int = 2) -> dict:
    """Wall seconds of one loop's collection with ``collector=single`` and ``collector=multi``
    (``workers`` processes, started and stopped inside every loop as the trainer does), per env.

    ``multi`` pays a fixed worker start-up (imports, env and DBMM construction) per loop, so it
    is faster only when a loop's collection is long against that: with the heavy particle
    filter of the continuous benchmark and free cores, not for the bridge.
    """
    out = {}
    for env in envs:
        row = {}
        for kind in ("single", "multi"):
            extra = [f"collector={kind}"] + ([f"collector.workers={workers}"] if kind == "multi" else [])
            cfg = trainer_config((*bench.overrides, f"env={env}", *extra), trials=bench.trials)
            parts = _parts(cfg)
            stats = timed(lambda: _collect_once(cfg, parts, 0), repeats=1, warmup=0)
            row[f"{kind}_s"] = stats["median_s"]
        row["speedup_multi"] = row["single_s"] / row["multi_s"]
        out[env] = row
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("part", choices=("collect", "epoch", "filter", "ttq", "collectors"))
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the trainer config")
    args = parser.parse_args(argv)
    bench = (BenchConfig.quick_config if args.quick else BenchConfig)(overrides=tuple(args.overrides))
    cfg = trainer_config(bench.overrides, trials=bench.trials)
    if args.part == "ttq":
        out = time_to_quality(bench)
    elif args.part == "collectors":
        out = collectors(bench)
    elif args.part == "filter":
        out = filter_ratio(cfg, bench)
    else:
        out, rollout = collect(cfg, bench)
        if args.part == "epoch":
            out = epoch(cfg, bench, rollout)
    print(json.dumps(out, indent=1, default=str))
    return out


if __name__ == "__main__":
    main()
