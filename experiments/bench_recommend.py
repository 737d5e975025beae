"""Benchmark: ``recommend`` on many assets — the next action for every row of a large record file.

    python experiments/bench_recommend.py --policy SOLVE_DIR [--trials 10000] [--steps 100] [--repeats 3]

``SOLVE_DIR`` is a ``dbmm-solve run=FIT_DIR`` output (``policy.pt`` naming the fitted model), e.g.
one of ``experiments/run_decisions.py``'s ``<work>/<env>/seed<k>/solve``. The records are exported
from the policy model's benchmark (``--env``, default ``bridge_noisy``) with the ε = 0.2
do-nothing behaviour policy and 10 % of the inspections missing, as in ``run_decisions.py``.
Times (wall and process CPU, one torch thread): ``recommend`` from the DataFrame and from a CSV
file of the same rows, each the median of ``repeats`` calls; prints JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parent
if str(EXPERIMENTS) not in sys.path:
    sys.path.insert(0, str(EXPERIMENTS))


def _timed(fn, repeats: int) -> dict:
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return {"wall_s": statistics.median(wall), "cpu_s": statistics.median(cpu), "rows": len(out)}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--policy", type=Path, required=True, help="a dbmm-solve dir of a fitted model")
    parser.add_argument("--env", default="bridge_noisy", help="benchmark the records are exported from")
    parser.add_argument("--trials", type=int, default=10_000)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--missing", type=float, default=0.1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    from bench_common import add_allocator_arg, apply_allocator

    add_allocator_arg(parser)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    allocator = apply_allocator(args.allocator)
    from run_decisions import export_records

    from dbmm_rl.decisions.policy import load_policy, recommend
    from dbmm_rl.records.format import write_table

    policy = load_policy(args.policy)
    # each trial's latest row has no action yet: it is the decision to make now
    table = export_records(args.env, args.trials, args.steps, args.seed, 0.2, args.missing)
    out = {"policy": str(args.policy), "env": args.env, "trials": args.trials, "steps": args.steps,
           "missing": args.missing, "load_before": os.getloadavg(), **allocator}
    out["dataframe"] = _timed(lambda: recommend(policy, table), args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "records.csv"
        write_table(table, path)
        out["csv"] = _timed(lambda: recommend(policy, path), args.repeats)
    out["load_after"] = os.getloadavg()
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
