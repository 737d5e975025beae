"""Does Adam keep an EM-polished bridge DBMM where EM left it? The ELBO gap on fresh trials.

    python experiments/adam_after_polish.py runs/q_bridge_0 [--steps 300] [--lr 1e-2]

Loads a finished run's DBMM and replay buffer, fits its IO-HMM by Baum–Welch on the whole
buffer, loads the fit into the DBMM (:func:`dbmm_rl.training.global_init.load_hmm`: residual and
correction zeroed) and then runs the run's own gradient steps (minibatches of 250 trials from
the buffer, Adam with fresh moments at ``--lr``), printing the ELBO gap to the true
log-likelihood on fresh ε = 0.2 trials every ``--every`` steps.
Results: docs/EXPERIMENTS.md, section "Split–merge moves in the basin search".
"""
import argparse
from pathlib import Path

import torch
from search_bridge import load_run, sample_bridge, true_params

from dbmm_rl.training import config as C
from dbmm_rl.training.global_init import HMMParams, _dbmm_elbo_per_trial, baum_welch, dbmm_hmm, hmm_loglik, load_hmm


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run", type=Path)
    ap.add_argument("--trials", type=int, default=3000)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--every", type=int, default=50)
    ap.add_argument("--lr", type=float, default=1e-2)
    ap.add_argument("--em-iterations", type=int, default=30)
    ap.add_argument("--no-polish", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model, obs, act, _ = sample_bridge(args.trials, 123_456)
    mask = torch.ones(obs.shape, dtype=torch.bool)
    steps = mask.sum().item()
    true_ll = hmm_loglik(true_params(model), obs, act).sum().item() / steps
    cfg, dbmm, b_obs, b_act, b_mask = load_run(args.run)
    loss = C.build_loss(cfg, dbmm)
    n = b_obs.shape[0]
    gap = lambda: 100 * (true_ll - _dbmm_elbo_per_trial(dbmm, loss, obs, act, mask).sum().item() / steps) / abs(true_ll)  # noqa: E731
    print(f"{args.run.name}: the run's DBMM {gap():.4f} %")
    if not args.no_polish:
        own = dbmm_hmm(dbmm)
        fitted, _ = baum_welch(own.to(torch.float32),
                               b_obs, b_act, b_mask, iterations=args.em_iterations)
        load_hmm(dbmm, fitted)
        print(f"after {args.em_iterations} EM iterations on the buffer, loaded: {gap():.4f} %")
    from tensordict import TensorDict

    optimizer = torch.optim.Adam([p for p in loss.parameters() if p.requires_grad], lr=args.lr,
                                 betas=tuple(cfg.optim.betas))
    g = torch.Generator().manual_seed(1)
    dbmm.train()
    for step in range(1, args.steps + 1):
        idx = torch.randperm(n, generator=g)[: int(cfg.loop.batch_size)]
        batch = TensorDict({"observation": b_obs[idx], "action": b_act[idx], "mask": b_mask[idx]},
                           batch_size=[idx.numel()])
        optimizer.zero_grad()
        out = loss(batch)
        (out["loss_nll"] + out["loss_kl"]).backward()
        if cfg.optim.clip_value is not None:
            torch.nn.utils.clip_grad_value_(loss.parameters(), float(cfg.optim.clip_value))
        optimizer.step()
        if step % args.every == 0:
            print(f"Adam step {step}: {gap():.4f} %")


if __name__ == "__main__":
    main()
