"""Per-seed table of the belief-quality targets from finished ``dbmm-train`` run directories.

    python experiments/seed_table.py runs/q_bridge_{0,1,2,3,4}
    python experiments/seed_table.py --loop -1 runs/railway_*      # default: the last loop

Prints one markdown row per run: proper-CE ratio, paper-CE ratio, ELBO gap to the true
log-likelihood (%), per-class accuracy ratio DBMM / exact for the classes whose exact accuracy
is >= 0.3, the trainer seconds until the paper-CE ratio is within 1 % and until the proper-CE
ratio is <= 1.10 (``time_to_quality_s`` / ``time_to_ce10_s``, wall time of the loaded machine),
and the wall (and CPU) time from ``summary.json``; for the continuous env the MSE ratio to the
particle filter (``mse_ratio_pf``: on the trials the filter ran on), ``kl_dbmm``, ``pit_ks_dbmm``. Every run given is printed (no selection).
"""
import argparse
import csv
import json
from pathlib import Path


def read(run: Path, loop: int) -> tuple[dict, dict, list[dict]]:
    with open(run / "metrics.csv") as handle:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(handle)]
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    return rows[loop], summary | {"n_loops": len(rows)}, rows


def time_to(rows: list[dict], check) -> float | None:
    """Trainer seconds until ``check(row)`` first holds (as experiments/bench.py's quality_times:
    row i evaluates the DBMM after loops 0..i-1; its collect + eval time counts, start-up does not)."""
    elapsed = 0.0
    for row in rows:
        reached = elapsed + row["collect_seconds"] + row["eval_seconds"]
        if check(row):
            return reached
        elapsed = reached + row["train_seconds"]
    return None


def _fmt(x: float | None) -> str:
    return "never" if x is None else f"{x:.0f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--loop", type=int, default=-1, help="row of metrics.csv (default: the last)")
    args = ap.parse_args()
    for run in args.runs:
        row, summary, rows = read(run, args.loop)
        wall = summary.get("wall_seconds_this_process")
        wall_s = f"{wall:.0f} s" if wall else "?"
        cpu = summary.get("cpu_seconds_this_process")
        if cpu:  # with one torch thread: the wall time of an idle machine
            wall_s += f" (CPU {cpu:.0f} s)"
        loop = int(row["loop"])
        if "ce_dbmm" in row:
            k = sum(1 for c in row if c.startswith("mca_exact_"))
            ratios = [row[f"mca_dbmm_{i}"] / row[f"mca_exact_{i}"] for i in range(k) if row[f"mca_exact_{i}"] >= 0.3]
            gap = row.get("elbo_gap_pct", 100 * (row["loglik_exact"] - row["elbo"]) / abs(row["loglik_exact"]))
            t_paper = time_to(rows, lambda r: abs(r["paper_ce_dbmm"] / r["paper_ce_exact"] - 1) <= 0.01)
            t_ce10 = time_to(rows, lambda r: r["ce_dbmm"] / r["ce_exact"] <= 1.10)
            print(f"| {run.name} | {loop} | {row['ce_dbmm'] / row['ce_exact']:.3f} | "
                  f"{row['paper_ce_dbmm'] / row['paper_ce_exact']:.4f} | {gap:.3f} | "
                  f"{', '.join(f'{r:.2f}' for r in ratios)} (min {min(ratios):.2f}) | "
                  f"{_fmt(t_paper)} | {_fmt(t_ce10)} | {wall_s} |")
        else:
            # the paired ratio (same trials) when the reference filters ran on a subset
            ratio = row.get("mse_ratio_pf", row["mse_dbmm"] / row["mse_pf"])
            print(f"| {run.name} | {loop} | {ratio:.3f} | {row['kl_dbmm']:.3f} | "
                  f"{row['pit_ks_dbmm']:.3f} | {wall_s} |")


if __name__ == "__main__":
    main()
