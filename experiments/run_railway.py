"""Railway benchmark (paper Table: per-class accuracy and KL of exact and DBMM beliefs).

    python experiments/run_railway.py [--seed 0] [--run-dir runs/railway-seed0] [hydra overrides]

Runs ``dbmm-train env=railway`` with the default config (20 loops × 500 trials, T = 50, uniform
policy, truncated Student-t likelihood). The paper's "KL loss" of beliefs w.r.t. the hidden
states is KL(δ_s ‖ b) = −log b(s): our proper CE.
"""
from _common import parse, table, train

PAPER = {"mca_exact": [0.934, 0.875, 0.760, 0.893], "mca_dbmm": [0.800, 0.477, 0.608, 0.665],
         "kl_exact": 0.89, "kl_dbmm": 1.28}


def main() -> None:
    args = parse("railway", __doc__)
    rows, wall = train("railway", args)
    last = rows[-1]
    mca = lambda who: [last[f"mca_{who}_{k}"] for k in range(4)]  # noqa: E731
    table([
        ("MCA exact", mca("exact"), PAPER["mca_exact"]),
        ("MCA DBMM (aligned)", mca("dbmm"), PAPER["mca_dbmm"]),
        ("MCA ratio DBMM / exact", [d / e for d, e in zip(mca("dbmm"), mca("exact"))],
         [d / e for d, e in zip(PAPER["mca_dbmm"], PAPER["mca_exact"])]),
        ("KL to states = proper CE, exact", last["ce_exact"], PAPER["kl_exact"]),
        ("KL to states = proper CE, DBMM", last["ce_dbmm"], PAPER["kl_dbmm"]),
        ("CE ratio DBMM / exact", last["ce_dbmm"] / last["ce_exact"], PAPER["kl_dbmm"] / PAPER["kl_exact"]),
        ("paper-CE DBMM / exact", f"{last['paper_ce_dbmm']:.3f} / {last['paper_ce_exact']:.3f}", None),
        ("ELBO / step vs true log-lik / step", f"{last['elbo']:.3f} / {last['loglik_exact']:.3f}", None),
        ("simulator W1 (floor)", f"{last['gen_w1']:.3f} ({last['gen_w1_floor']:.3f})", None),
    ], args.run_dir, wall)


if __name__ == "__main__":
    main()
