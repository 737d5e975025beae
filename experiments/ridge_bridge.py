"""The likelihood ridge of the bridge: EM from a finished run's IO-HMM and from the true matrices.

    python experiments/ridge_bridge.py runs/bridge_0 [--iterations 10,50,100,200,300] [--method em|lbfgs]

Runs Baum–Welch on the run's whole replay buffer from two starts side by side — the IO-HMM inside
the run's final DBMM and the true bridge matrices (the reference; the trainer never sees it) —
and prints, after
each number of iterations, the log-likelihood per step on the buffer, the difference in nats over
the whole buffer, and on 4000 fresh ε = 0.2 trials the proper CE and the per-class accuracy of each
fit's filter (states aligned to the truth) relative to the exact filter's (classes whose exact
accuracy is below 0.3 are left out, as in the trainer's targets). ``--method lbfgs`` runs
``global_init.lbfgs_fit`` instead of EM, afresh from both starts for every count of forward–backward
passes (``--iterations``), so its rows cost the sum of the counts.
Results: docs/EXPERIMENTS.md, section "The likelihood ridge of the bridge".
"""
import argparse
import time
from pathlib import Path

import torch
from search_bridge import load_run, sample_bridge, true_params
from split_merge_bridge import proper_ce

from dbmm_rl.training.global_init import HMMParams, baum_welch, dbmm_hmm, hmm_loglik, lbfgs_fit


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--iterations", default="10,50,100,200,300", help="cumulative iteration counts to report at")
    ap.add_argument("--eval-trials", type=int, default=4000)
    ap.add_argument("--method", choices=("em", "lbfgs"), default="em")
    args = ap.parse_args()
    torch.set_num_threads(1)
    _, dbmm, obs, act, mask = load_run(args.run)
    n = obs.shape[0]
    model, obs_e, act_e, st_e = sample_bridge(args.eval_trials, 123_456)
    truth = true_params(model)
    exact_ce, exact_acc = proper_ce(truth, obs_e, act_e, st_e)[0]
    start_params = params = HMMParams.cat([dbmm_hmm(dbmm), truth])
    steps = mask.sum()
    print(f"{n} buffer trials; exact filter: proper CE {exact_ce:.4f}, per-class accuracy "
          + ", ".join(f"{a:.3f}" for a in exact_acc))
    print(f"| {args.method} passes | start | log-lik per step | own − truth (nats) | proper CE / exact | per-class acc. / exact |")
    done = 0
    for target in [0] + [int(x) for x in args.iterations.split(",")]:
        start = time.process_time()
        if target > done and args.method == "lbfgs":
            params, _ = lbfgs_fit(start_params, obs, act, mask, evaluations=target)
            done = target
        elif target > done:
            params, _ = baum_welch(params, obs, act, mask, iterations=target - done)
            done = target
        ll = hmm_loglik(params, obs, act, mask).double().sum(1)
        scores = proper_ce(params, obs_e, act_e, st_e)
        for r, name in enumerate(["run's IO-HMM", "true matrices"]):
            ratio = ", ".join("–" if b < 0.3 else f"{a / b:.2f}" for a, b in zip(scores[r][1], exact_acc))
            print(f"| {done} | {name} | {(ll[r] / steps).item():.7f} | {(ll[0] - ll[1]).item():+.1f} | "
                  f"{scores[r][0] / exact_ce:.4f} | {ratio} |")
        print(f"  ({time.process_time() - start:.0f} s CPU)", flush=True)


if __name__ == "__main__":
    main()
