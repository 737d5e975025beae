"""What a Gaussian belief can reach on the continuous benchmark, and where a trained DBMM loses.

    python experiments/continuous_floor.py [--run runs/c_cont_0] [--trials 200] [--particles 10000]

On fresh trials of the true env (uniform policy, seed 12345) it runs

* the bootstrap particle filter (the metrics' gold standard) and scores its moment-matched
  Gaussian (mean, std) like the trainer scores the DBMM: MSE, PIT-KS — the floor of KL and PIT
  for *any* Gaussian belief read out of the true posterior;
* the Gaussian assumed-density filter (ADF) of the true model: a recursive filter that keeps a
  Gaussian belief and projects the exact predict and update steps onto the Gaussian family by
  moment matching (quadrature). The DBMM with a Gaussian belief is such a recursion, so the ADF's
  MSE / KL(PF ‖ ADF) / PIT-KS is what the Gaussian family can reach *recursively*;
* with ``--run``, the trained DBMM of a ``dbmm-train`` run directory on the same trials, the
  per-time MSE (t = 1 .. T) and its learned parts against the true ones: κ's std, T_ω's mean
  and std, b̃_0.
"""
from __future__ import annotations

import argparse

import torch


def adf(model, observation, action, nodes: int = 801, width: float = 8.0):
    """Moment-matched Gaussian filter of the true continuous model: beliefs ``[N, L, 2]`` (mean, std).

    Predict: ``s' | s ~ N(μ(s, a), σ(s, a)²)`` integrated over ``s ~ N(m, v)`` on a grid of
    ``nodes`` points over ``m ± width·√v``; update: the posterior ∝ prior × ``N(o; s, obs_std(s)²)``
    on the same kind of grid around the predicted moments.
    """
    n, length = observation.shape[:2]
    z = torch.linspace(-width, width, nodes, dtype=torch.float64)
    logw = -0.5 * z**2

    def update(m, s, o):
        x = m.unsqueeze(-1) + s.unsqueeze(-1) * z  # [N, G]
        ll = model.obs_loglik(o.unsqueeze(-1), x)
        w = torch.softmax(logw + ll, -1)
        mean = (w * x).sum(-1)
        return mean, ((w * (x - mean.unsqueeze(-1)) ** 2).sum(-1)).sqrt()

    obs = observation[..., 0].double()
    act = action[..., 0].double()
    p = model.params
    m = torch.full((n,), p.initial_mean, dtype=torch.float64)
    s = torch.full((n,), max(p.initial_std, 1e-7), dtype=torch.float64)
    out = []
    m, s = update(m, s, obs[:, 0])
    out.append(torch.stack([m, s], -1))
    w0 = torch.softmax(logw, 0)
    for t in range(1, length):
        x = m.unsqueeze(-1) + s.unsqueeze(-1) * z
        mu, sd = model.transition_mean_std(x, act[:, t - 1].unsqueeze(-1))
        pm = (w0 * mu).sum(-1)
        pv = (w0 * (sd**2 + (mu - pm.unsqueeze(-1)) ** 2)).sum(-1)
        m, s = update(pm, pv.sqrt(), obs[:, t])
        out.append(torch.stack([m, s], -1))
    return torch.stack(out, 1)


def main() -> None:
    from torchrl.envs import Compose, TransformedEnv

    from dbmm_rl.benchmarks.metrics import gaussian_pit, kl_gaussian, mse, pit_ks
    from dbmm_rl.benchmarks.reference_filters import ParticleFilter
    from dbmm_rl.training.policies import UniformRandomPolicy
    from envs.continuous import ContinuousMaintenanceEnv

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None, help="a dbmm-train run directory (continuous)")
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--particles", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=12345)
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = ContinuousMaintenanceEnv(batch_size=(args.trials,), seed=args.seed, ground_truth=True)
    transforms = [ParticleFilter(env.model, particles=args.particles, seed=args.seed)]
    dbmm = None
    if args.run:
        from dbmm_rl import load_model
        from dbmm_rl.model.filter import BeliefFilter
        dbmm = load_model(args.run)
        transforms.append(BeliefFilter(dbmm))
    tenv = TransformedEnv(env, Compose(*transforms))
    policy = UniformRandomPolicy(env.action_spec, seed=args.seed)
    with torch.no_grad():
        roll = tenv.rollout(env.params.horizon, policy, break_when_any_done=False)
    # trials as sequences o_0..o_T with a_0..a_T
    obs = torch.cat([roll["observation"][:, :1], roll["next", "observation"]], 1)
    act = torch.cat([roll["action"], roll["action"][:, -1:]], 1)
    state = torch.cat([roll["state"][:, :1], roll["next", "state"]], 1)[:, 1:]
    pf = roll["next", "pf_belief"].double()
    ad = adf(env.model, obs, act)[:, 1:]

    def score(name, loc, std):
        row = {"mse": mse(loc, state).item(), "mse/pf": (mse(loc, state) / mse(pf[..., :1], state)).item(),
               "kl(pf||.)": kl_gaussian(pf[..., :1], pf[..., 1:].clamp_min(1e-6), loc, std).mean().item(),
               "pit_ks": pit_ks(gaussian_pit(state, loc, std)).item()}
        print(f"{name:28s} " + "  ".join(f"{k} {v:.4f}" for k, v in row.items()))

    score("particle filter (Gaussian)", pf[..., :1], pf[..., 1:].clamp_min(1e-6))
    score("ADF (true model)", ad[..., :1], ad[..., 1:])
    if dbmm is None:
        return
    fam = dbmm.family
    loc, scale = fam.split(roll["next", "posterior_belief"].double())
    score("DBMM", loc, scale)
    z = (state - loc) / scale
    z_pf = (state - pf[..., :1]) / pf[..., 1:].clamp_min(1e-6)
    print(f"standardised error z = (s - mean) / std: DBMM mean {float(z.mean()):.3f} std {float(z.std()):.3f}; "
          f"PF mean {float(z_pf.mean()):.3f} std {float(z_pf.std()):.3f}; DBMM std / PF std "
          f"{float((scale / pf[..., 1:].clamp_min(1e-6)).mean()):.3f}")
    err = ((loc - state) ** 2).mean((0, 2))
    err_pf = ((pf[..., :1] - state) ** 2).mean((0, 2))
    print("per-time mse_dbmm - mse_pf, t = 1..5:", [f"{v:.5f}" for v in (err - err_pf)[:5].tolist()],
          f"total excess {float((err - err_pf).mean()):.6f}, first step's share "
          f"{float((err - err_pf)[0] / (err - err_pf).sum()):.2f}")
    print("b0 prior:", dbmm.initial_prior().tolist())
    s = torch.linspace(0.0, 1.2, 7).unsqueeze(-1)
    kappa = dbmm.kappa
    with torch.no_grad():
        d = kappa._dist(s.float(), None, None, None).base_dist
    print("kappa std (learned vs true) at s =", [round(v, 2) for v in s[:, 0].tolist()])
    print("  learned", [round(v, 4) for v in d.scale[:, 0].tolist()])
    print("  true   ", [round(v, 4) for v in env.model.obs_std(s)[:, 0].tolist()])
    print("transition of a sharp belief N(s, 0.01): learned (mean, std) vs true, a = 0 / 0.5")
    for a in (0.0, 0.5):
        b = fam.join(s.float(), torch.full_like(s, 0.01).float()) if not hasattr(fam, "components") else None
        if b is None:
            break
        with torch.no_grad():
            prior, _ = dbmm.transition_net.log_forward(b, None, torch.full_like(s, a).float())
        tm, ts = env.model.transition_mean_std(s, torch.full_like(s, a))
        ts = (ts**2 + 0.01**2 * 1.0).sqrt()
        lm, ls = fam.split(prior)
        print(f"  a={a}: learned mean", [round(v, 3) for v in lm[:, 0].tolist()], "true", [round(v, 3) for v in tm[:, 0].tolist()])
        print("         learned std ", [round(v, 3) for v in ls[:, 0].tolist()], "true", [round(v, 3) for v in ts[:, 0].tolist()])


if __name__ == "__main__":
    main()
