"""Shared driver of the benchmark scripts: compose the default config, run the trainer, and
print our final numbers beside the paper's (docs/benchmarks.md, published numbers)."""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def parse(benchmark: str, description: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", default=None, help=f"default: runs/{benchmark}-seed<seed>")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run in --run-dir")
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides, e.g. loop.evaluations=5")
    args = parser.parse_args()
    args.run_dir = Path(args.run_dir or ROOT / "runs" / f"{benchmark}-seed{args.seed}")
    return args


def train(benchmark: str, args: argparse.Namespace) -> tuple[list[dict], float]:
    """Run the default config of ``benchmark``; returns (metrics rows, wall seconds)."""
    from hydra import compose, initialize_config_dir

    from dbmm_rl.training.train import run

    overrides = [f"env={benchmark}", f"seed={args.seed}", f"resume={str(args.resume).lower()}", *args.overrides]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose("config", overrides=overrides)
    start = time.perf_counter()
    rows = run(cfg, args.run_dir)
    wall = time.perf_counter() - start
    return rows, wall


def fmt(x) -> str:
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(fmt(v) for v in x) + "]"
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{x:.3f}" if isinstance(x, float) else str(x)


def table(lines: list[tuple[str, object, object]], run_dir: Path, wall: float) -> None:
    width = max(len(name) for name, _, _ in lines)
    print(f"\n{'metric'.ljust(width)}  {'ours':>34}  {'paper':>34}")
    for name, ours, paper in lines:
        print(f"{name.ljust(width)}  {fmt(ours):>34}  {fmt(paper):>34}")
    print(f"\nwall time of this process: {wall:.1f} s; outputs in {run_dir} "
          f"(metrics.csv, summary.json, figures/)")
    summary = json.loads((run_dir / "summary.json").read_text())
    print(f"train_seconds over all loops: {summary['train_seconds_total']:.1f} s")
