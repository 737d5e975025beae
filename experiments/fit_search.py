"""dbmm-fit's basin search against the maximum-likelihood floor (and hmmlearn's CPU time).

    /work/tools/heavy python experiments/fit_search.py kind=bridge seeds=0,1,2 [trials=500] [steps=60]
        [missing=0.1] [test_trials=2000] [hmmlearn=false] [out=runs/fit_search] [key=value ... for dbmm-fit]

``kind``: ``bridge`` (records of the bridge benchmark, ε = 0.2 behaviour policy), ``iohmm`` (a random
input-output HMM: 5 states, 2 actions chosen at random, 4 symbols, sticky transitions) or ``hmm``
(the same with one action). Per data seed: ``trials × steps`` records with a fraction ``missing`` of
the observations removed at random, written as a records CSV and fitted by ``dbmm-fit`` with its
defaults (``model.n_states`` = the true number of states unless overridden); a fresh set of
``test_trials`` trials from the same model (the same missing fraction) scores, per observed step:

- ``truth``: the true model's log-likelihood;
- ``floor``: Baum–Welch started at the true parameters on the same records (to convergence: 500
  iterations, then 300 L-BFGS passes) — the maximum-likelihood floor of those records;
- ``fit``: the model dbmm-fit saved.

Gaps are reported as percentages of |truth| below the truth; the target is ``fit_gap − floor_gap``
<= 0.1 percentage point. With ``hmmlearn=true`` (``kind=hmm``, ``missing=0``: hmmlearn has no
missing observations) also hmmlearn's ``CategoricalHMM`` best of 10 random restarts (``n_iter=1000``,
``tol=1e-4``) and its CPU time. Writes ``<out>/<kind>_seed<k>.json`` and prints one line per seed.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))


def random_iohmm(n_actions: int, seed: int, k: int = 5, m: int = 4):
    """A sticky random IO-HMM: ``(initial [K], transition [A, K, K], emission [K, M])`` float64."""
    g = np.random.default_rng(1000 + seed)
    trans = np.stack([0.75 * np.eye(k) + 0.25 * g.dirichlet(np.ones(k), size=k) for _ in range(n_actions)])
    emission = g.dirichlet(np.full(m, 0.6), size=k)
    initial = g.dirichlet(np.ones(k))
    return torch.tensor(initial), torch.tensor(trans), torch.tensor(emission)


def simulate_hmm(params, trials: int, steps: int, missing: float, seed: int) -> dict:
    initial, trans, emission = params
    g = torch.Generator().manual_seed(seed)
    n_actions = trans.shape[0]
    s = torch.multinomial(initial.float(), trials, replacement=True, generator=g)
    obs, act = [], []
    for _ in range(steps):
        obs.append(torch.multinomial(emission[s].float(), 1, generator=g)[:, 0])
        a = torch.randint(n_actions, (trials,), generator=g)
        act.append(a)
        s = torch.multinomial(trans[a, s].float(), 1, generator=g)[:, 0]
    return {"observation": torch.stack(obs, 1), "action": torch.stack(act, 1),
            "observed": torch.rand(trials, steps, generator=g) >= missing}


def records_csv(sim: dict, path: Path) -> Path:
    import pandas as pd

    from dbmm_rl.records.format import write_table

    n, steps = sim["observation"].shape
    t = np.tile(np.arange(steps), n)
    last = t == steps - 1
    action = pd.array(sim["action"].numpy().reshape(-1), dtype="Int64")
    action[last] = pd.NA
    obs = pd.array(sim["observation"].numpy().reshape(-1), dtype="Int64")
    obs[~sim["observed"].numpy().reshape(-1)] = pd.NA
    return write_table(pd.DataFrame({"trial": np.repeat(np.arange(n), steps), "t": t, "action": action,
                                     "observation": obs}), path)


def per_step(params, data) -> float:
    from dbmm_rl.training.global_init import hmm_loglik

    mask = data["mask"] & data["observed"]
    return float(hmm_loglik(params, data["observation"], data["action"], mask).sum() / mask.sum())


def floor_fit(truth, data):
    """EM from the truth to convergence, then L-BFGS: the maximum-likelihood point of its basin."""
    from dbmm_rl.training.global_init import baum_welch, lbfgs_fit

    mask = data["mask"] & data["observed"]
    em, _ = baum_welch(truth, data["observation"], data["action"], mask, iterations=500, tol=1e-9)
    polished, _ = lbfgs_fit(em, data["observation"], data["action"], mask, evaluations=300)
    return polished


def hmmlearn_fit(data, k: int, restarts: int = 10):
    """hmmlearn CategoricalHMM, best training log-likelihood of ``restarts`` random starts; CPU seconds."""
    from hmmlearn.hmm import CategoricalHMM

    from dbmm_rl.training.global_init import HMMParams

    obs = data["observation"].numpy()
    x = obs.reshape(-1, 1)
    lengths = [obs.shape[1]] * obs.shape[0]
    c0 = time.process_time()
    best, best_score = None, -np.inf
    for r in range(restarts):
        model = CategoricalHMM(n_components=k, n_iter=1000, tol=1e-4, random_state=r,
                               n_features=int(obs.max()) + 1)
        model.fit(x, lengths)
        score = model.score(x, lengths)
        if score > best_score:
            best, best_score = model, score
    cpu = time.process_time() - c0
    params = HMMParams(torch.tensor(best.startprob_).unsqueeze(0), torch.tensor(best.transmat_)[None, None],
                       torch.tensor(best.emissionprob_).unsqueeze(0))
    return params, cpu


def main(argv: list[str]) -> list[dict]:
    from export_records import DEFAULTS, make_env, simulate, to_dataframe
    from hydra import compose, initialize_config_dir

    from dbmm_rl.records.fit import elbo_sums, fit
    from dbmm_rl.records.format import load_records, write_table
    from dbmm_rl.records.io import load_model
    from dbmm_rl.training.global_init import HMMParams

    torch.set_num_threads(1)
    args = dict(a.split("=", 1) for a in argv)
    kind = args.pop("kind", "bridge")
    seeds = [int(s) for s in args.pop("seeds", "0,1,2").split(",")]
    trials, steps = int(args.pop("trials", 500)), int(args.pop("steps", 60))
    missing = float(args.pop("missing", 0.1))
    test_trials = int(args.pop("test_trials", 2000))
    use_hmmlearn = args.pop("hmmlearn", "false").lower() == "true"
    out = Path(args.pop("out", "runs/fit_search"))
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for seed in seeds:
        run = out / f"{kind}_seed{seed}"
        if kind == "bridge":
            model = make_env("bridge", 1, 0).model
            truth = HMMParams(model.initial_belief.double()[None], model.transition.double()[None],
                              model.observation_matrix.double()[None])
            sim = simulate("bridge", trials, steps, seed, DEFAULTS["bridge"]["policy"], 0.2, missing)
            test = simulate("bridge", test_trials, steps, 10_000 + seed, DEFAULTS["bridge"]["policy"], 0.2, missing)
            path = write_table(to_dataframe(sim), run.with_suffix(".csv"))
            test_path = write_table(to_dataframe(test), out / f"{kind}_seed{seed}_test.csv")
        elif kind in ("iohmm", "hmm"):
            params = random_iohmm(2 if kind == "iohmm" else 1, seed)
            truth = HMMParams(*(p.unsqueeze(0) for p in params))
            path = records_csv(simulate_hmm(params, trials, steps, missing, seed), run.with_suffix(".csv"))
            test_path = records_csv(simulate_hmm(params, test_trials, steps, missing, 10_000 + seed),
                                    out / f"{kind}_seed{seed}_test.csv")
        else:
            raise SystemExit(f"kind={kind!r}: expected bridge, iohmm or hmm")
        k = truth.initial.shape[1]
        spaces = {"n_actions": truth.transition.shape[1], "n_observations": truth.emission.shape[2]}
        records = load_records(path, **spaces)
        test_records = load_records(test_path, **spaces)
        overrides = [f"data={path}", f"seed={seed}", f"model.n_states={k}", "progress=false", "figures=false",
                     f"n_actions={spaces['n_actions']}", f"n_observations={spaces['n_observations']}"]
        overrides += [f"{key}={value}" for key, value in args.items()]
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
            cfg = compose("fit", overrides=overrides)
        t0, c0 = time.perf_counter(), time.process_time()
        summary = fit(cfg, run)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        fitted = load_model(run)
        total, count = elbo_sums(fitted, test_records.data)
        truth_ll = per_step(truth, test_records.data)
        floor_ll = per_step(floor_fit(truth, records.data), test_records.data)
        fit_ll = total / count
        gap = lambda x: 100 * (truth_ll - x) / abs(truth_ll)  # noqa: E731
        result = {"kind": kind, "seed": seed, "trials": trials, "steps": steps, "missing": missing,
                  "test_trials": test_trials, "overrides": overrides, "truth": truth_ll, "floor": floor_ll,
                  "fit": fit_ll, "floor_gap_pct": gap(floor_ll), "fit_gap_pct": gap(fit_ll),
                  "excess_pp": gap(fit_ll) - gap(floor_ll), "n_states": summary["n_states"],
                  "validation": summary["validation"], "val_elbo": summary["val_elbo"],
                  "restarts": summary["per_k"][0]["restarts"], "wall_seconds": wall, "cpu_seconds": cpu,
                  "load_average": os.getloadavg()}
        if use_hmmlearn:
            hl, hl_cpu = hmmlearn_fit(records.data, k)
            result.update({"hmmlearn": per_step(hl, test_records.data), "hmmlearn_cpu_seconds": hl_cpu,
                           "hmmlearn_gap_pct": gap(per_step(hl, test_records.data)),
                           "cpu_ratio": cpu / hl_cpu})
        (out / f"{kind}_seed{seed}.json").write_text(json.dumps(result, indent=2))
        line = (f"{kind} seed {seed}: truth {truth_ll:.5f}, floor {floor_ll:.5f} ({result['floor_gap_pct']:.3f} %), "
                f"fit {fit_ll:.5f} ({result['fit_gap_pct']:.3f} %), excess {result['excess_pp']:+.3f} pp; "
                f"dbmm-fit {wall:.1f} s wall, {cpu:.1f} s CPU")
        if use_hmmlearn:
            line += (f"; hmmlearn {result['hmmlearn']:.5f} ({result['hmmlearn_gap_pct']:.3f} %), {hl_cpu:.1f} s CPU, "
                     f"ratio {result['cpu_ratio']:.3f}")
        print(line + f"; load {os.getloadavg()[0]:.2f}", flush=True)
        results.append(result)
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
