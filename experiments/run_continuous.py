"""Continuous benchmark (paper Figures: MSE per loop vs observations and EnKF; KL; reliability).

    python experiments/run_continuous.py [--seed 0] [--run-dir runs/continuous-seed0] [hydra overrides]

Runs ``dbmm-train env=continuous`` with the default config (20 loops × 500 trials, uniform
policy, newest-loop buffer, EnKF 1000 members and a 10⁴-particle filter as references on the
first 100 trials of each loop).
The paper reports curves, not numbers: its DBMM ends below the observation MSE and below the EnKF,
with calibrated beliefs (PIT close to uniform).
"""
from _common import parse, table, train


def main() -> None:
    args = parse("continuous", __doc__)
    rows, wall = train("continuous", args)
    first, last = rows[0], rows[-1]
    table([
        ("MSE observation", last["mse_obs"], "red line (above DBMM)"),
        ("MSE DBMM, first loop", first["mse_dbmm"], "random"),
        ("MSE DBMM, last loop", last["mse_dbmm"], "below obs and EnKF"),
        ("MSE EnKF (1000, true model)", last["mse_enkf"], "green line"),
        ("MSE particle filter (gold)", last["mse_pf"], None),
        ("MSE ratio DBMM / PF (same trials)", last.get("mse_ratio_pf", last["mse_dbmm"] / last["mse_pf"]), None),
        ("KL(PF ‖ DBMM)", last["kl_dbmm"], None),
        ("KL(PF ‖ EnKF)", last["kl_enkf"], None),
        ("PIT KS distance DBMM", last["pit_ks_dbmm"], "close to uniform"),
        ("ELBO / step", last["elbo"], None),
        ("simulator W1 (floor)", f"{last['gen_w1']:.4f} ({last['gen_w1_floor']:.4f})", None),
    ], args.run_dir, wall)


if __name__ == "__main__":
    main()
