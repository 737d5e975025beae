"""Bridge benchmark (paper Figure: CE per evaluation loop; exact vs DBMM per-class accuracy).

    python experiments/run_bridge.py [--seed 0] [--run-dir runs/bridge-seed0] [hydra overrides]

Runs ``dbmm-train env=bridge`` with the default config (20 loops × 500 trials, ε=0.2 policy)
and prints the final loop's numbers beside the paper's (docs/benchmarks.md).
"""
from _common import parse, table, train

PAPER = {"paper_ce_exact": 1.064, "paper_ce_dbmm": 1.075, "paper_ce_dbmm_first": 1.59,
         "mca_exact": [0.958, 0.355, 0.466, 0.071, 0.990], "mca_dbmm": [0.801, 0.255, 0.611, 0.000, 1.000]}


def main() -> None:
    args = parse("bridge", __doc__)
    rows, wall = train("bridge", args)
    first, last = rows[0], rows[-1]
    mca = lambda row, who: [row[f"mca_{who}_{k}"] for k in range(5)]  # noqa: E731
    table([
        ("paper-CE DBMM, first loop", first["paper_ce_dbmm"], PAPER["paper_ce_dbmm_first"]),
        ("paper-CE DBMM, last loop", last["paper_ce_dbmm"], PAPER["paper_ce_dbmm"]),
        ("paper-CE exact belief", last["paper_ce_exact"], PAPER["paper_ce_exact"]),
        ("paper-CE ratio DBMM / exact", last["paper_ce_dbmm"] / last["paper_ce_exact"],
         PAPER["paper_ce_dbmm"] / PAPER["paper_ce_exact"]),
        ("proper CE DBMM", last["ce_dbmm"], None),
        ("proper CE exact", last["ce_exact"], None),
        ("proper CE ratio DBMM / exact", last["ce_dbmm"] / last["ce_exact"], None),
        ("ELBO / step (DBMM)", last["elbo"], None),
        ("log-lik / step (true model)", last["loglik_exact"], None),
        ("KL(exact ‖ DBMM)", last["kl_exact_dbmm"], None),
        ("MCA exact", mca(last, "exact"), PAPER["mca_exact"]),
        ("MCA DBMM (aligned)", mca(last, "dbmm"), PAPER["mca_dbmm"]),
        ("simulator TV (floor)", f"{last['gen_tv']:.3f} ({last['gen_tv_floor']:.3f})", None),
    ], args.run_dir, wall)


if __name__ == "__main__":
    main()
