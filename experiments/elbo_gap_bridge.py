"""What bounds a finished bridge run's ELBO gap to the true log-likelihood, on fresh trials.

    python experiments/elbo_gap_bridge.py runs/q_bridge_0 [runs/q_bridge_1 ...] [--trials 5000]

Per run, on fresh ε = 0.2 trials (never trained on), the gap (true log-likelihood − x) / |true|
in percent of: the DBMM's ELBO; the exact log-likelihood of the IO-HMM inside it (matrices,
κ's table, b̃_0, without the residual r and the correction g_ψ); that IO-HMM after Baum–Welch
on the run's replay buffer; and the maximum-likelihood fit of the buffer started at the true
matrices (the estimation error of 10 000 trials, a floor no learner of this data goes below).
Results: docs/EXPERIMENTS.md, section "Split–merge moves in the basin search".
"""
import argparse
from pathlib import Path

import torch
from search_bridge import load_run, sample_bridge, true_params

from dbmm_rl.training import config as C
from dbmm_rl.training.global_init import HMMParams, _dbmm_elbo_per_trial, baum_welch, dbmm_hmm, hmm_loglik


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--trials", type=int, default=5000)
    ap.add_argument("--em-iterations", type=int, default=30)
    ap.add_argument("--seed", type=int, default=123_456)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, obs, act, _ = sample_bridge(args.trials, args.seed)
    mask = torch.ones(obs.shape, dtype=torch.bool)
    steps = mask.sum().item()
    truth = true_params(model)
    true_ll = hmm_loglik(truth, obs, act).sum().item() / steps
    print(f"true log-likelihood per step on {args.trials} fresh trials: {true_ll:.6f}")
    print("| run | DBMM ELBO | its IO-HMM | its IO-HMM + EM | true matrices + EM |")
    gap = lambda x: 100 * (true_ll - x) / abs(true_ll)  # noqa: E731
    for run in args.runs:
        cfg, dbmm, b_obs, b_act, b_mask = load_run(run)
        loss = C.build_loss(cfg, dbmm)
        elbo = _dbmm_elbo_per_trial(dbmm, loss, obs, act, mask).sum().item() / steps
        own = dbmm_hmm(dbmm)
        fitted, _ = baum_welch(HMMParams.cat([own.to(torch.float32), truth.to(torch.float32)]), b_obs, b_act, b_mask,
                               iterations=args.em_iterations)
        fitted = fitted.to(torch.float64)
        own_ll = hmm_loglik(own, obs, act).sum().item() / steps
        em_ll = hmm_loglik(fitted, obs, act).sum(1) / steps
        print(f"| {run.name} | {gap(elbo):.4f} % | {gap(own_ll):.4f} % | {gap(em_ll[0].item()):.4f} % | "
              f"{gap(em_ll[1].item()):.4f} % |")


if __name__ == "__main__":
    main()
