"""Where a finished bridge run's beliefs lose against the exact filter, on fresh trials.

    python experiments/analyse_bridge_run.py runs/q_bridge_0 [--trials 2000]

Scores on fresh ε = 0.2 trials: the DBMM itself, the IO-HMM inside it (matrices, κ's table,
b̃_0 without the residual r and the correction g_ψ, filtered exactly), that IO-HMM after
Baum–Welch on the run's buffer, the maximum-likelihood fit of the buffer started at the true
matrices, and the true model: proper CE (aligned), per-class accuracy.
"""
import argparse
from pathlib import Path

import torch
from search_bridge import load_run, sample_bridge, true_params

from dbmm_rl.benchmarks import metrics as M
from dbmm_rl.training.global_init import HMMParams, baum_welch, dbmm_hmm, hmm_filter


def scores(belief, state):
    b, s = belief[:, 1:], state[:, 1:]
    perm = M.align_states(s, b.argmax(-1), b.shape[-1])
    b = M.permute_belief(b, perm)
    return M.proper_ce(b, s).item(), M.multiclass_accuracy(s, b.argmax(-1), b.shape[-1]).tolist()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--em-iterations", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(1)
    _, dbmm, buf_obs, buf_act, buf_mask = load_run(args.run)
    dbmm.eval()
    model, obs, act, st = sample_bridge(args.trials, 123_456)
    rows = {}
    with torch.no_grad():
        rows["DBMM"] = scores(dbmm.filter(obs, act)["posterior_belief"], st)
        own = dbmm_hmm(dbmm)
        rows["its IO-HMM (r = g = 0)"] = scores(hmm_filter(own, obs, act)[0].float(), st)
        polished, _ = baum_welch(own.to(torch.float32), buf_obs, buf_act, buf_mask, iterations=args.em_iterations)
        rows[f"its IO-HMM + {args.em_iterations} EM iterations on the buffer"] = scores(
            hmm_filter(polished, obs, act)[0].float(), st)
        truth = true_params(model)
        from_truth, _ = baum_welch(truth.to(torch.float32), buf_obs, buf_act, buf_mask, iterations=args.em_iterations)
        rows[f"true model + {args.em_iterations} EM iterations on the buffer"] = scores(
            hmm_filter(from_truth, obs, act)[0].float(), st)
        rows["true model (exact filter)"] = scores(hmm_filter(truth, obs, act)[0].float(), st)
    ce_exact = rows["true model (exact filter)"][0]
    for name, (ce, mca) in rows.items():
        print(f"| {name} | {ce:.4f} ({ce / ce_exact:.3f}x) | {', '.join(f'{x:.3f}' for x in mca)} |")


if __name__ == "__main__":
    main()
