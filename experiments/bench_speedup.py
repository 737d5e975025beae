"""Benchmark: the fast paths side by side with their reference loops, interleaved in one process.

    python experiments/bench_speedup.py [--quick] [--rounds 7] [--members 12]

Every pair (fast, reference) runs alternately, fast then reference, ``rounds`` times after a
warm-up, on the same data; the figure of a pair is the median of the per-round time ratios
(fast / reference), which a shared machine disturbs far less than absolute times:

* ``continuous_step``: one gradient step (forward, backward, Adam) of the continuous benchmark's
  default DBMM (``architecture=moment``, Monte-Carlo ELBO, a minibatch of 50 trials × 101 steps):
  the fused moment filter (``DBMM.fused = "numpy"``) against the generic autograd loop
  (``DBMM.fused = False``, the reference);
* ``population_step``: one gradient step of every member of the railway population
  (``members`` DBMMs, minibatch 50 × 51): members filtering and stepping together
  (:meth:`~dbmm_rl.training.population.Population.together`) against one member after the other;
  ``continuous_population_step`` the same for the continuous benchmark's 2 members;
* ``default_step``: the bridge default network's step (``bayes_kappa``, batch 50 × 100, hidden
  100): the fused Bayes-structured filter against the generic autograd loop.

The authors' Pyro code cannot run here (no ``pyro`` in the environment); ``grad_step_vs_authors``
divides their recorded step on this machine (1256 ms, ``bench.py``'s ``TARGETS``) by the
measured one.

Times: wall medians and process-CPU medians (with one torch thread the CPU time is what an idle
machine's wall time would be).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

EXPERIMENTS = Path(__file__).resolve().parent
if str(EXPERIMENTS) not in sys.path:
    sys.path.insert(0, str(EXPERIMENTS))

import torch  # noqa: E402
from bench_common import add_allocator_arg, apply_allocator, trainer_config  # noqa: E402

__all__ = ["interleaved", "continuous_step", "population_step", "default_step", "run", "AUTHORS_STEP_MS"]

#: the authors' Pyro gradient step (batch 50 × 100, hidden 100, gated network) measured on this machine
AUTHORS_STEP_MS = 1256.0


def interleaved(fast: Callable[[], Any], reference: Callable[[], Any], rounds: int, warmup: int = 1) -> dict:
    """Run ``fast`` and ``reference`` alternately; medians of wall and CPU ms and of the per-round ratio.

    >>> out = interleaved(lambda: sum(range(10)), lambda: sum(range(1000)), rounds=3, warmup=0)
    >>> sorted(out)
    ['cpu_ratio', 'fast_cpu_ms', 'fast_ms', 'ratio', 'reference_cpu_ms', 'reference_ms', 'rounds']
    """
    for _ in range(warmup):
        fast()
        reference()
    wall: dict[str, list[float]] = {"fast": [], "reference": []}
    cpu: dict[str, list[float]] = {"fast": [], "reference": []}
    for _ in range(rounds):
        for name, fn in (("fast", fast), ("reference", reference)):
            t, c = time.perf_counter(), time.process_time()
            fn()
            wall[name].append((time.perf_counter() - t) * 1e3)
            cpu[name].append((time.process_time() - c) * 1e3)
    ratio = [a / b for a, b in zip(wall["fast"], wall["reference"])]
    cpu_ratio = [a / b for a, b in zip(cpu["fast"], cpu["reference"]) if b > 0]
    return {"fast_ms": statistics.median(wall["fast"]), "reference_ms": statistics.median(wall["reference"]),
            "fast_cpu_ms": statistics.median(cpu["fast"]), "reference_cpu_ms": statistics.median(cpu["reference"]),
            "ratio": statistics.median(ratio), "cpu_ratio": statistics.median(cpu_ratio) if cpu_ratio else None,
            "rounds": rounds}


def _minibatch(cfg, batch: int):
    """One loop of ``cfg``'s trials collected with its DBMM, and the trainer's parts."""
    from dbmm_rl.training.data import trajectories_to_sequences
    from dbmm_rl.training.train import build_parts, collect

    parts = build_parts(cfg)
    rollout = collect(cfg, parts.env, parts.policy, parts.dbmm, loop=0, horizon=parts.horizon)
    return parts, trajectories_to_sequences(rollout)[:batch]


def _step(loss_module, optimizer, batch, clip) -> None:
    out = loss_module(batch)
    loss = sum(v for k, v in out.items() if k.startswith("loss_"))
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if clip is not None:
        torch.nn.utils.clip_grad_value_([p for p in loss_module.parameters() if p.requires_grad], float(clip))
    optimizer.step()


def continuous_step(rounds: int, trials: int = 60, batch: int = 50, overrides=()) -> dict:
    """The continuous default DBMM's gradient step: fused moment filter vs the generic loop."""
    cfg = trainer_config(["env=continuous", *overrides], trials=trials)
    parts, batch = _minibatch(cfg, batch)
    dbmm = parts.dbmm
    dbmm.train()

    def with_mode(mode):
        def step():
            dbmm.fused = mode
            _step(parts.loss_module, parts.optimizer, batch, cfg.optim.clip_value)
        return step

    out = interleaved(with_mode("numpy"), with_mode(False), rounds)
    dbmm.fused = "numpy"
    return {**out, "batch": list(batch.batch_size), "architecture": cfg.model.architecture}


def population_step(env: str, members: int, rounds: int, trials: int = 60, batch: int = 50, overrides=()) -> dict:
    """One gradient step of every live member: together vs one member after the other."""
    from dbmm_rl.training.population import Population

    cfg = trainer_config([f"env={env}", *overrides, f"loop.population.size={members}",
                          "loop.population.select_at=[1]", "loop.population.keep=[1]"], trials=trials)
    parts, batch = _minibatch(cfg, batch)
    population = Population.build(cfg, parts)
    together = population.together()
    together.train()
    clip = cfg.optim.clip_value

    def at_once():
        _step(together.loss_module, together.optimizer, batch, clip)

    def one_after_the_other():
        for m in population.members:
            _step(m.loss_module, m.optimizer, batch, clip)

    out = interleaved(at_once, one_after_the_other, rounds)
    return {**out, "members": members, "batch": list(batch.batch_size), "architecture": cfg.model.architecture}


def default_step(rounds: int, batch: int = 50, length: int = 100, hidden: int = 100) -> dict:
    """The bridge default network's step (bench_grad_step's problem): fused vs the generic loop."""
    from bench_grad_step import bridge_batch

    from dbmm_rl.model.dbmm import build_dbmm
    from dbmm_rl.model.loss import DBMMLoss

    torch.manual_seed(0)
    data = bridge_batch(batch, length)
    model = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                       n_observations=3, architecture="bayes_kappa", hidden=hidden)
    loss_module = DBMMLoss(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)

    def with_mode(mode):
        def step():
            model.fused = mode
            _step(loss_module, optimizer, data, None)
        return step

    out = interleaved(with_mode("numpy"), with_mode(False), rounds)
    out["vs_authors"] = AUTHORS_STEP_MS / out["fast_ms"]
    out["vs_authors_cpu"] = AUTHORS_STEP_MS / out["fast_cpu_ms"]
    return out


def run(quick: bool = False, rounds: int | None = None, members: int = 12, trials: int = 60, batch: int = 50,
        length: int = 100, hidden: int = 100, overrides=()) -> dict:
    """Every pair; the JSON-ready result (``details`` per pair, headline keys at the top).

    ``trials`` collected per benchmark (minibatch ``batch`` of them), ``overrides`` of every
    benchmark's config; ``length``/``hidden`` of the bridge default step."""
    torch.set_num_threads(1)
    rounds = rounds or (3 if quick else 7)
    batch = min(batch, trials)
    load_start = [round(x, 2) for x in os.getloadavg()]
    common = {"trials": trials, "batch": batch, "overrides": tuple(overrides)}
    details = {"continuous_step": continuous_step(rounds, **common),
               "population_step": population_step("railway", 4 if quick else members, rounds, **common),
               "continuous_population_step": population_step("continuous", 2, rounds, **common),
               "default_step": default_step(rounds, batch, length, hidden)}
    return {"continuous_step_ms": details["continuous_step"]["fast_ms"],
            "continuous_step_ratio": details["continuous_step"]["ratio"],
            "population_step_ms": details["population_step"]["fast_ms"],
            "population_step_ratio": details["population_step"]["ratio"],
            "continuous_population_step_ratio": details["continuous_population_step"]["ratio"],
            "default_step_ratio": details["default_step"]["ratio"],
            "grad_step_vs_authors": details["default_step"]["vs_authors"],
            "speedup_details": details, "speedup_loadavg": [load_start, [round(x, 2) for x in os.getloadavg()]]}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="3 rounds, a railway population of 4")
    parser.add_argument("--rounds", type=int, default=None)
    parser.add_argument("--members", type=int, default=12, help="railway population size (full mode)")
    add_allocator_arg(parser)
    args = parser.parse_args(argv)
    allocator = apply_allocator(args.allocator)
    result = {**run(args.quick, args.rounds, args.members), **allocator}
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
