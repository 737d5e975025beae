"""Measure how hard the railway benchmark is for the exact Bayes belief.

Runs ``--trials`` uniform-random-policy trials of ``horizon`` steps of the railway model
(``envs.railway.RailwayParams`` defaults unless overridden), filters them with the exact Bayes
filter on the true model, and prints JSON with the per-class accuracy of the belief's argmax
(MCA, one entry per true state; every row t = 0..T−1, belief b_t after o_t), the proper
cross-entropy −log b_t(s_t), the paper-style CE (torch's CrossEntropyLoss applied to belief
probabilities as logits, see docs/benchmarks.md) and the state counts. The paper's exact-belief row
is [0.934, 0.875, 0.760, 0.893]; the project's tolerance is ±0.05 per class.

``--through-env`` runs the same measurement through :class:`envs.railway.RailwayMaintenanceEnv`
(batch = trials, env seed ``seed``, policy seed ``seed + 1``) instead of the vectorised model simulation.

    python experiments/calibrate_railway.py --trials 500 --seed 0
"""
from __future__ import annotations

import argparse
import json
import math
import time

import torch

from envs.inference import exact_filter, sample_trajectory
from envs.railway import RailwayModel, RailwayParams

PAPER_MCA = (0.934, 0.875, 0.760, 0.893)


def simulate_model(model: RailwayModel, trials: int, horizon: int, seed: int):
    """Uniform-random-policy rollouts of the model with the exact filter.

    Returns:
        ``(state [trials, horizon] int64, belief [trials, horizon, S] float32)``.

    >>> state, belief = simulate_model(RailwayModel(), trials=3, horizon=5, seed=0)
    >>> state.shape, belief.shape
    (torch.Size([3, 5]), torch.Size([3, 5, 4]))
    """
    def uniform(observation, t, g):
        return torch.randint(0, model.n_actions, (trials,), generator=g)

    td = sample_trajectory(model, uniform, torch.Generator().manual_seed(seed), n=trials, length=horizon)
    return td["state"], exact_filter(model, td["observation"], td["action"]).filtered


def simulate_env(params: RailwayParams, trials: int, seed: int):
    """Same measurement through the TorchRL env: ``batch_size=(trials,)``, ``seed``, and the
    project's :class:`~dbmm_rl.training.policies.UniformRandomPolicy` seeded with ``seed + 1``.

    Returns:
        ``(state [trials, horizon] int64, belief [trials, horizon, S] float32)`` of rows t = 0..T−1.
    """
    from dbmm_rl.training.policies import UniformRandomPolicy
    from envs.railway import RailwayMaintenanceEnv

    env = RailwayMaintenanceEnv(params, batch_size=(trials,), seed=seed, ground_truth=True)
    policy = UniformRandomPolicy(env.action_spec, seed=seed + 1)
    rollout = env.rollout(params.horizon, policy, break_when_any_done=False)
    return rollout["state"], rollout["exact_belief"]


def belief_metrics(state: torch.Tensor, belief: torch.Tensor) -> dict:
    """MCA per true class, proper CE, paper-style CE and KL-to-one-hot (= proper CE).

    Args:
        state: ``[trials, T]`` int64; belief: ``[trials, T, S]`` probabilities.

    >>> out = belief_metrics(torch.tensor([[0, 1]]), torch.tensor([[[0.9, 0.1], [0.4, 0.6]]]))
    >>> out["mca"], out["accuracy"]
    ([1.0, 1.0], 1.0)
    """
    n_states = belief.shape[-1]
    s, b = state.reshape(-1), belief.reshape(-1, n_states).double()
    pred = b.argmax(-1)
    mca, counts = [], []
    for k in range(n_states):
        rows = s == k
        counts.append(int(rows.sum()))
        mca.append(float((pred[rows] == k).double().mean()) if rows.any() else math.nan)
    proper_ce = float(-torch.log(b.gather(-1, s.unsqueeze(-1)).clamp_min(1e-300)).mean())
    paper_ce = float(torch.nn.functional.cross_entropy(b, s))
    return {"mca": mca, "state_counts": counts, "accuracy": float((pred == s).double().mean()),
            # KL(one-hot(s) || b) = −log b(s): the proper CE; the paper's "KL loss" is not specified further.
            "proper_ce": proper_ce, "kl_onehot": proper_ce, "paper_ce": paper_ce}


def measure(params: RailwayParams = RailwayParams(), trials: int = 500, seed: int = 0,
            through_env: bool = False) -> dict:
    if through_env:
        state, belief = simulate_env(params, trials, seed)
    else:
        state, belief = simulate_model(RailwayModel(params), trials, params.horizon, seed)
    out = belief_metrics(state, belief)
    out["mca_minus_paper"] = [m - p for m, p in zip(out["mca"], PAPER_MCA)]
    out["within_0.05"] = all(abs(d) <= 0.05 for d in out["mca_minus_paper"])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--through-env", action="store_true")
    args = parser.parse_args()
    if args.trials < 1:
        raise ValueError(f"--trials must be positive, got {args.trials}")
    start = time.perf_counter()
    result = measure(trials=args.trials, seed=args.seed, through_env=args.through_env)
    result.update(trials=args.trials, seed=args.seed, through_env=args.through_env, paper_mca=list(PAPER_MCA),
                  seconds=round(time.perf_counter() - start, 2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
