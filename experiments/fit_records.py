"""Export simulator records, fit them with dbmm-fit, and compare with the true model.

    nice -n 10 python experiments/fit_records.py env=bridge trials=500 missing=0.1 seed=0 \
        out=runs/records_bridge [n_states=5|auto|[2,3,4]] [restarts=4] [key=value ... for dbmm-fit]

Writes ``<out>/records.csv`` and the dbmm-fit run into ``<out>/fit``, then prints the
validation ELBO per observed step against the true model's log-likelihood per observed step on
the same validation trials (discrete-state benchmarks: the forward algorithm, with the Bayes
update skipped where an observation is missing), and the wall/CPU time of the fit. Results are
also written to ``<out>/comparison.json``.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))


def true_loglik_per_step(model, records) -> float | None:
    """log p(o_observed) / #observed under the true discrete model (None if not computable)."""
    from envs.inference import bayes_update, log_predict

    data = records.data
    obs, act, mask, observed = data["observation"], data["action"], data["mask"], data["observed"]
    if obs.is_floating_point() and getattr(model, "autoregressive", False) and bool((mask & ~observed).any()):
        return None  # o_t's law depends on a missing o_{t-1}: no closed form
    b, length = mask.shape
    log_t = torch.log(model.transition)
    log_belief = torch.log(model.initial_belief).expand(b, -1)
    total = torch.zeros(b, dtype=torch.float64)
    obs_in = torch.nan_to_num(obs, nan=0.0) if obs.is_floating_point() else obs
    for t in range(length):
        if t == 0:
            log_prior = log_belief
            ll = model.obs_loglik(obs_in[:, 0], None, None, is_first=torch.ones(b, dtype=torch.bool))
        else:
            log_prior = log_predict(log_belief, log_t, act[:, t - 1])
            ll = model.obs_loglik(obs_in[:, t], obs_in[:, t - 1], act[:, t - 1], is_first=torch.zeros(b, dtype=torch.bool))
        post, ev = bayes_update(log_prior, ll)
        use = (mask[:, t] & observed[:, t])
        log_belief = torch.where(use.unsqueeze(-1), post, log_prior)
        total += torch.where(use, ev, torch.zeros_like(ev)).double()
    return float(total.sum() / (mask & observed).sum())


@torch.no_grad()
def pf_loglik_per_step(model, records, particles: int = 10000, seed: int = 0) -> float:
    """Continuous-state model: log p(o_observed) / #observed by a bootstrap particle filter
    (``particles`` per trial, multinomial resampling every step; unbiased in p, so its log is
    slightly low — at 10^4 particles by less than the reported digits)."""
    import math

    g = torch.Generator().manual_seed(seed)
    data = records.data
    obs, act, mask, observed = data["observation"], data["action"], data["mask"], data["observed"]
    b, length = mask.shape
    state = model.sample_initial_state((b, particles), g)  # [B, P, 1]
    total = torch.zeros(b, dtype=torch.float64)
    for t in range(length):
        if t > 0:
            state = model.sample_transition(state, act[:, t - 1].unsqueeze(1), g)
        use = mask[:, t] & observed[:, t]
        o = torch.nan_to_num(obs[:, t], nan=0.0).unsqueeze(1)  # [B, 1, 1]
        logw = model.obs_loglik(o, state)[..., 0]  # [B, P]
        ev = torch.logsumexp(logw, 1) - math.log(particles)
        total += torch.where(use, ev, torch.zeros_like(ev)).double()
        w = torch.softmax(logw, 1)
        idx = torch.multinomial(w, particles, replacement=True, generator=g)
        resampled = torch.gather(state, 1, idx.unsqueeze(-1))
        state = torch.where(use.view(b, 1, 1), resampled, state)
    return float(total.sum() / (mask & observed).sum())


def main(argv: list[str]) -> dict:
    from export_records import DEFAULTS, make_env, simulate, to_dataframe
    from hydra import compose, initialize_config_dir

    from dbmm_rl.records.fit import fit
    from dbmm_rl.records.format import load_records, write_table

    args = dict(a.split("=", 1) for a in argv)
    name = args.pop("env", "bridge")
    trials = int(args.pop("trials", 500))
    missing = float(args.pop("missing", 0.1))
    seed = int(args.pop("seed", 0))
    out = Path(args.pop("out", f"runs/records_{name}"))
    steps = int(args.pop("steps", DEFAULTS[name]["steps"]))
    out.mkdir(parents=True, exist_ok=True)
    sim = simulate(name, trials, steps, seed, DEFAULTS[name]["policy"], 0.2, missing)
    path = write_table(to_dataframe(sim, with_state=True), out / "records.csv")
    overrides = [f"data={path}", f"seed={seed}", "progress=false"] + [f"{k}={v}" for k, v in args.items()]
    if name == "continuous" and not any(k.startswith("model.extra") for k in args):
        overrides += ["+model.extra.obs_mean=identity", "+model.extra.inference_architecture=kalman",
                      "model.architecture=mlp", "model.n_states=1"]
    if name == "railway" and "model.observation" not in args:
        overrides += ["model.observation=truncated_student_t", "model.obs_upper_bound=0.0",
                      "model.autoregressive_obs=true", "model.n_states=4"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        cfg = compose("fit", overrides=overrides)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = fit(cfg, out / "fit")
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    records = load_records(path)
    val = records.subset([records.trials.index(t) for t in
                          [type(records.trials[0])(v) for v in summary["validation_trials"]]])
    env = make_env(name, 1, 0)
    exact = true_loglik_per_step(env.model, val) if env.is_discrete else pf_loglik_per_step(env.model, val)
    result = {"env": name, "trials": trials, "steps": steps, "missing": missing, "seed": seed,
              "overrides": overrides, "n_states": summary["n_states"], "val_elbo": summary["val_elbo"],
              "initial_val_elbo": summary["initial_val_elbo"], "true_loglik": exact,
              "gap_percent": None if exact is None else 100 * (exact - summary["val_elbo"]) / abs(exact),
              "per_k": summary["per_k"], "wall_seconds": wall, "cpu_seconds": cpu,
              "load_average": os.getloadavg()}
    (out / "comparison.json").write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "per_k"}, indent=2))
    for p in summary["per_k"]:
        print(f"K={p['n_states']}: val ELBO {p['val_elbo']:.5f}, BIC(all params) {p['val_elbo_bic']:.5f}, "
              f"BIC(structured) {p['val_elbo_bic_structured']:.5f}, restarts {p['restarts_val_elbo']}")
    return result


if __name__ == "__main__":
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    main(sys.argv[1:])
