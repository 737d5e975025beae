"""Split–merge moves from a finished bridge run's IO-HMM: do they reach the right basin?

    python experiments/split_merge_bridge.py runs/q_bridge_2 [--fit-trials 1500] [--iterations 25]

Takes the IO-HMM inside the run's final DBMM (matrices, κ's table, b̃_0), builds every
split–merge candidate (merge two states, split a third), runs batched Baum–Welch on a seeded
subsample of the run's replay buffer and prints per candidate the log-likelihood per step on
the held-out buffer trials (every 5th, never fitted) and the proper CE of its filter on fresh
ε = 0.2 trials (states aligned to the truth) against the exact filter's, next to the run's
IO-HMM and EM started at the true matrices (the reference; the search never sees it).
Results: docs/EXPERIMENTS.md, section "Split–merge moves in the basin search".
"""
import argparse
import time
from pathlib import Path

import torch
from search_bridge import load_run, sample_bridge, true_params

from dbmm_rl.benchmarks import metrics as M
from dbmm_rl.training.global_init import (
    HMMParams,
    baum_welch,
    dbmm_hmm,
    hmm_filter,
    hmm_loglik,
    split_merge_candidates,
    split_merge_search,
    state_occupancy,
)


def proper_ce(params, obs, act, state):
    belief = hmm_filter(params, obs, act).float()
    out = []
    for r in range(params.restarts):
        b = belief[r, :, 1:]
        perm = M.align_states(state[:, 1:], b.argmax(-1), b.shape[-1])
        b = M.permute_belief(b, perm)
        out.append((M.proper_ce(b, state[:, 1:]).item(),
                    M.multiclass_accuracy(state[:, 1:], b.argmax(-1), b.shape[-1]).tolist()))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--fit-trials", type=int, default=1500)
    ap.add_argument("--iterations", type=int, default=25)
    ap.add_argument("--perturb", type=float, default=0.5)
    ap.add_argument("--eval-trials", type=int, default=2000)
    ap.add_argument("--polish", type=int, default=0, help="EM iterations on the run's IO-HMM before the moves")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dtype", default="float64")
    ap.add_argument("--screen", type=int, default=0,
                    help="screen all candidates by this many EM iterations, keep --top for the full fit")
    ap.add_argument("--top", type=int, default=4)
    ap.add_argument("--draws", type=int, default=1)
    ap.add_argument("--screen-trials", type=int, default=None, help="trials of the screening (default: all fitted)")
    ap.add_argument("--rounds", type=int, default=1, help="split-merge rounds, each from the previous best")
    ap.add_argument("--history", default="", help="comma-separated EM iterations at which to print the "
                    "training log-likelihood rank of every start")
    args = ap.parse_args()
    torch.set_num_threads(1)
    dtype = getattr(torch, args.dtype)
    _, dbmm, obs, act, mask = load_run(args.run)
    n = obs.shape[0]
    index = torch.arange(n)
    hold, rest = index[index % 5 == 0], index[index % 5 != 0]
    g = torch.Generator().manual_seed(args.seed)
    fit = rest[torch.randperm(rest.numel(), generator=g)[: args.fit_trials]]
    model, obs_e, act_e, st_e = sample_bridge(args.eval_trials, 123_456)
    truth = true_params(model)
    cast = lambda p: HMMParams(p.initial.to(dtype), p.transition.to(dtype), p.emission.to(dtype))  # noqa: E731
    own = cast(dbmm_hmm(dbmm))
    if args.polish:
        own, _ = baum_welch(own, obs[fit], act[fit], mask[fit], iterations=args.polish)
    t0 = time.process_time()
    base = own
    for round_ in range(args.rounds):
        if args.screen:
            sf = fit[: args.screen_trials] if args.screen_trials else fit
            cand, moves = split_merge_search(base, obs[sf], act[sf], mask[sf], g, perturb=args.perturb,
                                             screen_iterations=args.screen, top=args.top,
                                             draws=args.draws)
        else:
            occupancy = state_occupancy(base, obs[fit], act[fit], mask[fit])[0]
            cand, moves = split_merge_candidates(base, g, args.perturb, occupancy, draws=args.draws)
        starts = HMMParams.cat([own, cast(truth), cand])
        fitted, hist = baum_welch(starts, obs[fit], act[fit], mask[fit], iterations=args.iterations)
        if args.rounds > 1:
            best = 2 + int(hist[-1, 2:].argmax())
            print(f"round {round_}: best candidate {moves[best - 2]}, train ll {hist[-1, best].item():.4f}, "
                  f"own {hist[-1, 0].item():.4f}, truth {hist[-1, 1].item():.4f}")
            base = fitted.select(best)
    cpu = time.process_time() - t0
    steps = mask[hold].sum().item()
    held = hmm_loglik(fitted, obs[hold], act[hold], mask[hold]).double()
    held_ll = held.sum(1) / steps
    ce = proper_ce(fitted, obs_e, act_e, st_e)
    ce_exact = proper_ce(truth, obs_e, act_e, st_e)[0][0]
    ce_own = proper_ce(own, obs_e, act_e, st_e)[0][0]
    print(f"{starts.restarts} starts x {args.iterations} EM iterations on {fit.numel()} trials: {cpu:.1f} s CPU; "
          f"exact CE {ce_exact:.4f}, the run's IO-HMM before EM {ce_own / ce_exact:.3f}x")
    marks = [int(x) for x in args.history.split(",") if x]
    if marks:
        print("training log-lik rank at EM iterations " + ", ".join(map(str, marks)))
    names = ["the run's IO-HMM + EM", "true matrices + EM"] + [f"merge {i}+{j}, split {k}" for i, j, k in moves]
    order = torch.argsort(held_ll, descending=True).tolist()
    for r in order:
        d = held[r] - held[0]
        z = d.mean() / (d.std() / d.numel() ** 0.5).clamp_min(1e-12)
        print(f"| {names[r]} | {held_ll[r].item():.6f} | {z.item():+.1f} | {hist[-1, r].item():.4f} | "
              f"{ce[r][0] / ce_exact:.3f} | {', '.join(f'{x:.2f}' for x in ce[r][1])} |"
              + "".join(f" {int((hist[m] > hist[m, r]).sum())}" for m in marks))


if __name__ == "__main__":
    main()
