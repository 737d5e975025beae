"""Per-seed table of the belief-quality targets from finished ``dbmm-train`` run directories.

    python experiments/seed_table.py /work/runs/q_bridge_{0,1,2,3,4}
    python experiments/seed_table.py --loop -1 runs/railway_*      # default: the last loop

Prints one markdown row per run: proper-CE ratio, paper-CE ratio, ELBO gap to the true
log-likelihood (%), per-class accuracy ratio DBMM / exact for the classes whose exact accuracy
is >= 0.3, and the wall time from ``summary.json``; for the continuous env the MSE ratio to the
particle filter, ``kl_dbmm`` and ``pit_ks_dbmm``. Every run given is printed (no selection).
"""
import argparse
import csv
import json
from pathlib import Path


def read(run: Path, loop: int) -> tuple[dict, dict]:
    with open(run / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    return {k: float(v) for k, v in rows[loop].items()}, summary | {"n_loops": len(rows)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--loop", type=int, default=-1, help="row of metrics.csv (default: the last)")
    args = ap.parse_args()
    for run in args.runs:
        row, summary = read(run, args.loop)
        wall = summary.get("wall_seconds_this_process")
        wall_s = f"{wall:.0f} s" if wall else "?"
        loop = int(row["loop"])
        if "ce_dbmm" in row:
            k = sum(1 for c in row if c.startswith("mca_exact_"))
            ratios = [row[f"mca_dbmm_{i}"] / row[f"mca_exact_{i}"] for i in range(k) if row[f"mca_exact_{i}"] >= 0.3]
            gap = row.get("elbo_gap_pct", 100 * (row["loglik_exact"] - row["elbo"]) / abs(row["loglik_exact"]))
            print(f"| {run.name} | {loop} | {row['ce_dbmm'] / row['ce_exact']:.3f} | "
                  f"{row['paper_ce_dbmm'] / row['paper_ce_exact']:.4f} | {gap:.3f} | "
                  f"{', '.join(f'{r:.2f}' for r in ratios)} (min {min(ratios):.2f}) | {wall_s} |")
        else:
            print(f"| {run.name} | {loop} | {row['mse_dbmm'] / row['mse_pf']:.3f} | {row['kl_dbmm']:.3f} | "
                  f"{row['pit_ks_dbmm']:.3f} | {wall_s} |")


if __name__ == "__main__":
    main()
