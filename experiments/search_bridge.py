"""Baum–Welch restarts on bridge data: how often does a random start reach the right basin?

    python experiments/search_bridge.py [--trials 500] [--restarts 32] [--iterations 200] [--seed 0]

Samples bridge trials with the default ε = 0.2 behaviour policy, fits the IO-HMM by batched
Baum–Welch from random starts, and prints per restart the held-out log-likelihood gap to the true
model and the proper cross-entropy of its filter (states aligned to the truth) against the exact
filter's. Results: docs/EXPERIMENTS.md, section "Global search of the likelihood basin".
"""
import argparse
import time

import torch

from dbmm_rl.benchmarks import metrics as M
from dbmm_rl.training.global_init import HMMParams, baum_welch, hmm_filter, hmm_loglik, random_hmm, structured_hmm


def sample_bridge(n, seed, epsilon=0.2):
    from envs.bridge import BridgeModel

    model = BridgeModel()
    g = torch.Generator().manual_seed(seed)
    horizon = 100
    state = model.sample_initial_state((n,), g)
    obs = [model.sample_observation(state, generator=g)]
    states, acts = [state], []
    for _ in range(horizon):
        explore = torch.rand(n, generator=g) < epsilon
        a = torch.where(explore, torch.randint(0, 4, (n,), generator=g), torch.zeros(n, dtype=torch.long))
        state = model.sample_transition(state, a, g)
        acts.append(a)
        states.append(state)
        obs.append(model.sample_observation(state, generator=g))
    acts.append(torch.zeros(n, dtype=torch.long))
    return model, torch.stack(obs, 1), torch.stack(acts, 1), torch.stack(states, 1)


def load_run(run):
    """A finished bridge run's config, final DBMM and replay buffer: ``(cfg, dbmm, observation,
    action, mask)`` (``run`` a run directory holding ``checkpoint.pt``; the buffer's ``[N, L]``
    trials)."""
    from pathlib import Path

    from omegaconf import OmegaConf

    from dbmm_rl.common.checkpoint import load_checkpoint
    from dbmm_rl.training import config as C

    state = load_checkpoint(Path(run) / "checkpoint.pt")
    cfg = OmegaConf.create(state["config"])
    dbmm = C.build_dbmm_from_config(cfg, C.build_env(cfg, batch_size=1, seed=0))
    dbmm.load_state_dict(state["model"])
    buf, n = state["buffer"]["trials"], int(state["buffer"]["n_trials"])
    return cfg, dbmm, buf["observation"][:n], buf["action"][:n], buf["mask"][:n].bool()


def true_params(model):
    return HMMParams(model.initial_belief.double()[None], model.transition.double()[None],
                     model.observation_matrix.double()[None])


def score(params, obs, act, state):
    """(held-out mean log-lik per trial [R], proper CE [R]) of every restart."""
    ll = hmm_loglik(params, obs, act).mean(1)
    belief = hmm_filter(params, obs, act).float()
    ce = []
    for r in range(params.restarts):
        b = belief[r, :, 1:]
        perm = M.align_states(state[:, 1:], b.argmax(-1), b.shape[-1])
        ce.append(M.proper_ce(M.permute_belief(b, perm), state[:, 1:]).item())
    return ll, torch.tensor(ce)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=500)
    ap.add_argument("--restarts", type=int, default=32)
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--concentration", type=float, default=1.0)
    ap.add_argument("--structured", action="store_true", help="starts around an ordered deterioration model")
    ap.add_argument("--noise", type=float, default=0.5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, obs, act, state = sample_bridge(args.trials, args.seed)
    _, obs_h, act_h, state_h = sample_bridge(1000, 10_000 + args.seed)
    truth = true_params(model)
    ll_true, ce_true = score(truth, obs_h, act_h, state_h)
    fit_true, _ = baum_welch(truth, obs, act, iterations=args.iterations)
    ll_ft, ce_ft = score(fit_true, obs_h, act_h, state_h)
    print(f"EM from truth: train ll {hmm_loglik(fit_true, obs, act).mean().item():.3f}")
    print(f"true model: held-out ll {ll_true.item():.3f}/trial, CE {ce_true.item():.4f}; "
          f"EM from truth: ll gap {100 * (ll_true.item() - ll_ft.item()) / abs(ll_true.item()):.3f} %, "
          f"CE ratio {ce_ft.item() / ce_true.item():.3f}")
    g = torch.Generator().manual_seed(args.seed)
    if args.structured:
        start = structured_hmm(args.restarts, 5, 4, 3, g, concentration=args.concentration, noise=args.noise, dtype=torch.float32)
    else:
        start = random_hmm(args.restarts, 5, 4, 3, g, concentration=args.concentration, dtype=torch.float32)
    t0 = time.process_time()
    fit, hist = baum_welch(start, obs, act, iterations=args.iterations)
    cpu = time.process_time() - t0
    ll, ce = score(fit, obs_h, act_h, state_h)
    gap = 100 * (ll_true - ll) / ll_true.abs()
    order = torch.argsort(hist[-1], descending=True)
    print(f"{args.restarts} restarts x {args.iterations} iterations on {args.trials} trials: {cpu:.1f} s CPU")
    print("rank train_ll  heldout_gap_%  CE_ratio  (last-10-iteration rise)")
    for i, r in enumerate(order.tolist()):
        print(f"{i:3d} {hist[-1, r].item():9.3f} {gap[r].item():9.3f} {ce[r].item() / ce_true.item():9.3f}"
              f"  {(hist[-1, r] - hist[-11, r]).item():.2e}")


if __name__ == "__main__":
    main()
