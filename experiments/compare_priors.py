"""Which KL prior and which network structure? Short bridge training runs, measured.

Data: 500 bridge trials × 100 steps under the authors' ε = 0.2 do-nothing mixture, sampled from
the paper's matrices (training set, seed 0) and a held-out evaluation set of 500 trials (seed 1).
Each variant trains with Adam on minibatches of whole sequences for a fixed wall-time budget, then
reports on the evaluation set:

- ``elbo``: enumerated ELBO per step with the *filtering* prior (comparable across variants; the
  exact model's per-step log-likelihood ``loglik_exact`` is its upper bound), and ``elbo_train``,
  the variant's own objective;
- ``ce``: proper cross-entropy −log b(s_true) after aligning learned to true states (``ce_exact``
  for the exact belief), ``paper_ce`` (the paper's metric), and ``acc_vs_exact``: how often the
  DBMM's argmax state equals the exact belief's argmax.

``--env railway`` runs the same comparison on the railway benchmark (uniform random policy,
T = 50, truncated Student-t autoregressive κ) and adds per-class accuracy ``mca``.

Usage::

    python experiments/compare_priors.py [--env railway] --seconds 75 --variants filtering:mlp open_loop:mlp ...
        [--lr 3e-3] [--batch 50] [--restarts 1] [--matrix-init sticky] [--json out.json]

A variant is ``prior:architecture[:matrix_init[:obs_init[:noresidual]]]``; names as in
``build_dbmm`` (``noresidual``: ``residual=False``).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict


@dataclass
class RunConfig:
    seconds: float = 75.0
    lr: float = 3e-3
    batch: int = 50
    hidden: int = 100
    n_trials: int = 500
    horizon: int = 100
    epsilon: float = 0.2
    restarts: int = 1
    anneal_steps: int = 0  # KL weight linearly 0 → 1 over this many steps (0: no annealing)
    lr_decay: float = 1.0  # multiplicative lr decay per step
    seed: int = 0


def _with_exact_belief(model, td: TensorDict) -> TensorDict:
    """Add the true model's exact belief and per-step log-likelihood (one exact-filter pass)."""
    from envs.inference import exact_filter

    result = exact_filter(model, td["observation"], td["action"])
    td["loglik_exact"] = result.log_evidence
    td["exact_belief"] = result.filtered
    return td


def sample_bridge(n_trials: int, horizon: int, epsilon: float, seed: int) -> TensorDict:
    """Trials from the true bridge model under the authors' ε do-nothing mixture, with the exact
    Bayes belief and log-likelihood.

    >>> td = sample_bridge(n_trials=2, horizon=4, epsilon=0.2, seed=0)
    >>> td["exact_belief"].shape, td["loglik_exact"].shape
    (torch.Size([2, 4, 5]), torch.Size([2, 4]))
    """
    from envs.bridge import BridgeModel
    from envs.inference import sample_trajectory

    def policy(observation, t, g):
        explore = torch.rand(n_trials, generator=g) < epsilon
        return torch.where(explore, torch.randint(0, 4, (n_trials,), generator=g),
                           torch.zeros(n_trials, dtype=torch.int64))

    model = BridgeModel()
    td = sample_trajectory(model, policy, torch.Generator().manual_seed(seed), n=n_trials, length=horizon)
    return _with_exact_belief(model, td)


def sample_railway(n_trials: int, horizon: int, epsilon: float, seed: int) -> TensorDict:
    """Railway trials (uniform random policy, the paper's) with the exact belief and log-likelihood."""
    from envs.inference import sample_trajectory
    from envs.railway import RailwayModel

    model = RailwayModel()
    uniform = lambda observation, t, g: torch.randint(0, 3, (n_trials,), generator=g)  # noqa: E731
    td = sample_trajectory(model, uniform, torch.Generator().manual_seed(seed), n=n_trials, length=horizon)
    return _with_exact_belief(model, td)


def build_variant(env: str, arch: str, hidden: int, matrix_init: str, obs_init: str, residual: bool):
    from dbmm_rl.model.dbmm import build_dbmm

    if env == "bridge":
        return build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                          n_observations=3, architecture=arch, hidden=hidden, matrix_init=matrix_init,
                          obs_init=obs_init, residual=residual)
    return build_dbmm(belief="categorical", n_states=4, n_actions=3, observation="truncated_student_t",
                      obs_upper_bound=0.0, autoregressive_obs=True, architecture=arch, hidden=hidden,
                      matrix_init=matrix_init, residual=residual)


@torch.no_grad()
def evaluate(dbmm, data: TensorDict) -> dict:
    from dbmm_rl.benchmarks import metrics as M
    from dbmm_rl.model.loss import elbo_terms

    filtered = dbmm.filter(data["observation"], data["action"])
    exp_ll, kl = elbo_terms(filtered, "filtering")
    belief = filtered["posterior_belief"]
    state, exact = data["state"], data["exact_belief"]
    k = belief.shape[-1]
    perm = M.align_states(state.reshape(-1), belief.argmax(-1).reshape(-1), k)
    aligned = M.permute_belief(belief, perm)
    mca = M.multiclass_accuracy(state.reshape(-1), aligned.argmax(-1).reshape(-1), k)
    mca_exact = M.multiclass_accuracy(state.reshape(-1), exact.argmax(-1).reshape(-1), k)
    return {
        "mca": [round(x, 3) for x in mca.tolist()],
        "mca_exact": [round(x, 3) for x in mca_exact.tolist()],
        "elbo": (exp_ll - kl).mean().item(),
        "loglik_exact": data["loglik_exact"].mean().item(),
        "ce": M.proper_ce(aligned, state).item(),
        "ce_exact": M.proper_ce(exact, state).item(),
        "paper_ce": M.paper_ce(aligned, state).item(),
        "paper_ce_exact": M.paper_ce(exact, state).item(),
        "acc_vs_exact": (aligned.argmax(-1) == exact.argmax(-1)).float().mean().item(),
        "kl_exact_dbmm": M.kl_categorical(exact, aligned).item(),
    }


def train_variant(variant: str, train: TensorDict, test: TensorDict, cfg: RunConfig, env: str = "bridge") -> dict:
    from dbmm_rl.model.loss import DBMMLoss

    parts = variant.split(":")
    prior, arch = parts[0], parts[1]
    matrix_init = parts[2] if len(parts) > 2 else "sticky"
    obs_init = parts[3] if len(parts) > 3 else "random"
    residual = not (len(parts) > 4 and parts[4] == "noresidual")
    best = None
    for restart in range(cfg.restarts):
        torch.manual_seed(cfg.seed + 1000 * restart)
        dbmm = build_variant(env, arch, cfg.hidden, matrix_init, obs_init, residual)
        loss_fn = DBMMLoss(dbmm, prior=prior)
        optim = torch.optim.Adam([p for p in dbmm.parameters() if p.requires_grad], lr=cfg.lr)
        schedule = torch.optim.lr_scheduler.ExponentialLR(optim, cfg.lr_decay)
        g = torch.Generator().manual_seed(cfg.seed + restart)
        start, steps, curve = time.perf_counter(), 0, []
        while time.perf_counter() - start < cfg.seconds / cfg.restarts:
            idx = torch.randint(0, train.shape[0], (cfg.batch,), generator=g)
            if cfg.anneal_steps:
                loss_fn.kl_weight = min(1.0, steps / cfg.anneal_steps)
            out = loss_fn(train[idx])
            optim.zero_grad(set_to_none=True)
            (out["loss_nll"] + out["loss_kl"]).backward()
            optim.step()
            schedule.step()
            steps += 1
            if steps % 200 == 0:
                curve.append((steps, round(evaluate(dbmm, test)["elbo"], 4)))
        with torch.no_grad():
            elbo_train = DBMMLoss(dbmm, prior=prior)(test)["elbo"].item()
        result = {"variant": variant, "restart": restart, "steps": steps,
                  "ms_per_step": 1e3 * (time.perf_counter() - start) / max(steps, 1),
                  "elbo_train": elbo_train, **evaluate(dbmm, test), "curve": curve}
        if best is None or result["elbo"] > best["elbo"]:
            best = result
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=[
        "filtering:mlp", "open_loop:mlp", "filtering:gated", "open_loop:gated",
        "filtering:bayes", "open_loop:bayes", "filtering:bayes_kappa", "open_loop:bayes_kappa"])
    parser.add_argument("--json", default=None)
    parser.add_argument("--env", choices=["bridge", "railway"], default="bridge")
    parser.add_argument("--threads", type=int, default=1)
    for name, value in asdict(RunConfig()).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = RunConfig(**{k: getattr(args, k) for k in asdict(RunConfig())})
    sampler = sample_bridge if args.env == "bridge" else sample_railway
    if args.env == "railway" and cfg.horizon == RunConfig.horizon:
        cfg.horizon = 50  # the railway benchmark's horizon
    train = sampler(cfg.n_trials, cfg.horizon, cfg.epsilon, seed=cfg.seed)
    test = sampler(cfg.n_trials, cfg.horizon, cfg.epsilon, seed=cfg.seed + 1)
    results = []
    for variant in args.variants:
        r = train_variant(variant, train, test, cfg, args.env)
        results.append(r)
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": asdict(cfg), "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
