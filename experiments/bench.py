"""Speed of training, collection and filtering against targets: a driver over the per-part scripts.

    python experiments/bench.py [--quick] [--json PATH] [--markdown BENCHMARKS.md]
        [--plot docs/figures/bench_scaling.png] [--profile DIR] [--ttq-timeout 900] [overrides ...]

Every figure runs the project's own code paths with the trainer's defaults (composed from
``conf/``, bridge; Hydra ``overrides`` change them):

* ``grad_step_ms``, ``scaling``: one ELBO gradient step, batch 50, T 100, hidden 100, and
  against T / batch / hidden (``bench_grad_step.py``);
* ``collect_s``, ``epoch_s``, ``filter_ratio``, ``time_to_quality_s``, ``time_to_ce10_s``,
  ``time_to_ce2_s``:
  500 bridge trials through the trainer's ``collect``; one epoch of its ``update``;
  ``BeliefFilter`` / ``ExactBayesFilter`` step at batch 4096; the default trainer in a subprocess
  until ``paper_ce_dbmm`` is within 1 % of exact, the proper CE within 10 % and within 2 % (report
  only) (``bench_trainer.py``);
* ``env_steps_per_s``: bridge env rollout at batch 4096 (``bench_env.py``);
* ``continuous_step_ms`` / ``continuous_step_ratio``, ``population_step_ms`` / ``population_step_ratio``,
  ``continuous_population_step_ratio``, ``default_step_ratio``, ``grad_step_vs_authors``: the fast
  paths side by side with their reference loops in this process, interleaved (ratio = fast /
  reference; ``bench_speedup.py``);
* ``compile_s``: 0 (nothing is compiled; the first-step overhead is ``warmup_s``);
* full mode also: every architecture, thread counts, and ``collector=single`` against
  ``collector=multi`` on bridge and continuous (``details.collectors``).

Each timing is the median of ``repeats`` runs after warm-up. The machine may be shared: the
load average at start and end is recorded, and with one torch thread the process CPU time of
a measurement is what an idle machine's wall time would be (``*_cpu`` beside the wall-clock
figures). ``--quick``: fewer repeats, a coarser scaling grid, no time-to-quality run.
``--markdown`` renders the result with ``bench_render.py``.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

EXPERIMENTS = Path(__file__).resolve().parent
if str(EXPERIMENTS) not in sys.path:  # the per-part scripts are plain modules, not a package
    sys.path.insert(0, str(EXPERIMENTS))

import bench_grad_step  # noqa: E402
import bench_speedup  # noqa: E402
import bench_trainer  # noqa: E402
from bench_common import (  # noqa: E402
    ROOT,
    BenchConfig,
    add_allocator_arg,
    apply_allocator,
    machine_info,
    set_threads,
    trainer_config,
)

__all__ = ["TARGETS", "evaluate_targets", "run", "main"]


@dataclass(frozen=True)
class Target:
    """A speed goal: ``value <= bound`` (``higher_is_better=False``) or ``>=``."""

    bound: float
    higher_is_better: bool = False
    unit: str = ""
    authors: str = ""  # the authors' Pyro implementation on a 2-core machine, for comparison
    moonshot: float | None = None


TARGETS: dict[str, Target] = {
    "grad_step_ms": Target(40.0, unit="ms", authors="1256 ms", moonshot=12.6),
    "epoch_s": Target(0.25, unit="s", authors="12.6 s (batch 50)"),
    "compile_s": Target(60.0, unit="s"),
    "collect_s": Target(0.26, unit="s", authors="26 s (one trial at a time)"),
    "env_steps_per_s": Target(1e6, higher_is_better=True, unit="steps/s"),
    "filter_ratio": Target(3.0, unit="×"),
    "time_to_quality_s": Target(120.0, unit="s"),
    "time_to_ce10_s": Target(300.0, unit="s"),
    # side by side in one process, interleaved (bench_speedup.py): fused moment filter / generic loop
    "continuous_step_ratio": Target(1 / 3, unit="×"),
    # the authors' recorded 1256 ms over the default network's step (pyro is not installed here)
    "grad_step_vs_authors": Target(50.0, higher_is_better=True, unit="×"),
}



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



def env_throughput(bench: BenchConfig) -> dict[str, Any]:
    """``env_steps_per_s``: bridge env (exact belief inside) at batch ``filter_batch`` (``bench_env.py``)."""
    import bench_env

    with contextlib.redirect_stdout(io.StringIO()):
        out = bench_env.main(bench_env.BenchConfig(batch=bench.filter_batch, steps=bench.env_steps,
                                                    repeats=max(bench.repeats, 3)))
    return {"env_steps_per_s": out["rollout_steps_per_s_median"], "env_steps_per_s_best": out["rollout_steps_per_s"],
            "env_steps_per_cpu_s": out["rollout_steps_per_cpu_s"],
            "bare_step_steps_per_s": out["bare_step_steps_per_s"], "batch": out["batch"], "steps": out["steps"]}


def run(bench: BenchConfig, log: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> dict[str, Any]:
    """Every benchmark of ``bench``; the JSON-ready result."""
    started = time.perf_counter()
    load_start = [round(x, 2) for x in os.getloadavg()]
    cfg = trainer_config(bench.overrides, trials=bench.trials)
    set_threads(cfg)
    result: dict[str, Any] = {"mode": "quick" if bench.quick else "full", "bench_config": asdict(bench),
                              "trainer_defaults": {"architecture": cfg.model.architecture, "hidden": cfg.model.hidden,
                                                   "estimator": cfg.loss.estimator, "prior": cfg.loss.prior,
                                                   "batch_size": int(cfg.loop.batch_size),
                                                   "updates": int(cfg.loop.updates), "threads": cfg.threads,
                                                   "collector": cfg.collector.name, "lr": float(cfg.optim.lr)},
                              "loadavg_start": load_start}
    details: dict[str, Any] = {}
    log("grad step ...")
    details["grad_step"] = bench_grad_step.measure(cfg, bench)
    log("collect ...")
    parts = bench_trainer._parts(cfg)
    details["collect"], rollout = bench_trainer.collect(cfg, bench, parts)
    log("epoch ...")
    details["epoch"] = bench_trainer.epoch(cfg, bench, rollout, parts)
    del parts, rollout
    log("env ...")
    details["env"] = env_throughput(bench)
    log("filter ratio ...")
    details["filter"] = bench_trainer.filter_ratio(cfg, bench)
    if not bench.quick:
        import bench_filters

        log("reference filters, grad step and filter ratio of every architecture, threads ...")
        details["exact_filter_reference"] = bench_filters.bench_exact(
            bench_filters.BenchConfig(bridge_batch=bench.filter_batch, repeats=3))
        details["architectures"] = bench_trainer.architectures(bench)
        details["threads"] = bench_grad_step.threads(cfg, bench)
        log("collector=single against collector=multi ...")
        details["collectors"] = bench_trainer.collectors(bench)
    log("scaling ...")
    result["scaling"] = bench_grad_step.scaling(cfg, bench)
    if not bench.quick:
        log(f"time to quality (trainer subprocess, up to {bench.ttq_timeout:.0f} s) ...")
        details["time_to_quality"] = bench_trainer.time_to_quality(bench)
    log("fast paths against their reference loops, interleaved (continuous step, populations) ...")
    # the bridge overrides (sizes) apply to every benchmark of the comparison; its own sizes otherwise
    speedup = bench_speedup.run(quick=bench.quick, trials=min(bench.trials, 60), batch=bench.grad_batch,
                                length=bench.grad_length, hidden=bench.grad_hidden, overrides=bench.overrides)
    details["speedup"] = speedup.pop("speedup_details")
    details["speedup"]["loadavg"] = speedup.pop("speedup_loadavg")
    result.update(speedup)
    ttq = details.get("time_to_quality", {})
    result.update(grad_step_ms=details["grad_step"]["grad_step_ms"],
                  compile_s=0.0,  # nothing in the training path is torch.compile'd
                  collect_s=details["collect"]["collect_s"], epoch_s=details["epoch"]["epoch_s"],
                  env_steps_per_s=details["env"]["env_steps_per_s"], filter_ratio=details["filter"]["filter_ratio"],
                  time_to_quality_s=ttq.get("time_to_quality_s"), time_to_ce10_s=ttq.get("time_to_ce10_s"),
                  time_to_ce2_s=ttq.get("time_to_ce2_s"))
    result["details"] = details
    result["targets"] = evaluate_targets(result)
    result["machine"] = machine_info()
    result["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    result["bench_wall_s"] = time.perf_counter() - started
    return result


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer repeats, coarse scaling, no time-to-quality")
    parser.add_argument("--json", default=None, help="write the result here")
    parser.add_argument("--markdown", default=None, help="write the BENCHMARKS.md table here")
    parser.add_argument("--plot", default=str(ROOT / "docs" / "figures" / "bench_scaling.png"),
                        help="scaling plot (PNG), written with --markdown")
    parser.add_argument("--profile", default=None, help="also write cProfile dumps to this folder")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--ttq-timeout", type=float, default=None)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the trainer config (e.g. loop.batch_size=250)")
    add_allocator_arg(parser)
    args = parser.parse_args(argv)
    allocator = apply_allocator(args.allocator)
    kwargs: dict[str, Any] = {"overrides": tuple(args.overrides)}
    if args.repeats is not None:
        kwargs["repeats"] = args.repeats
    if args.ttq_timeout is not None:
        kwargs["ttq_timeout"] = args.ttq_timeout
    bench = BenchConfig.quick_config(**kwargs) if args.quick else BenchConfig(**kwargs)
    result = run(bench)
    result.update(allocator)
    if args.profile:
        result["profiles"] = bench_trainer.profile_all(trainer_config(bench.overrides, trials=bench.trials),
                                                       bench, Path(args.profile))
    text = json.dumps(result, indent=1, default=str)
    if args.json:
        Path(args.json).write_text(text + "\n")
    if args.markdown:
        from bench_render import plot_scaling, write_markdown

        write_markdown(result, Path(args.markdown), plot_scaling(result, Path(args.plot)), args.json)
    summary = {k: result["targets"][k]["value"] for k in TARGETS}
    summary["time_to_ce2_s"] = result.get("time_to_ce2_s")
    print(json.dumps({"summary": summary, "met": {k: v["met"] for k, v in result["targets"].items()}}, indent=1))
    return result


if __name__ == "__main__":
    main()
