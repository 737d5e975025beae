"""One series, K regimes: dbmm-fit with its defaults against statsmodels' MarkovRegression.

    /work/tools/heavy python experiments/fit_series.py [seeds=0,1,2] [ks=2,3] [length=200]
        [public=true] [out=runs/fit_series] [key=value ... for dbmm-fit]

Series: for every seed and K a simulated regime-switching Gaussian series of ``length`` values
(sticky transitions, regime means −1, 1, 3 and standard deviations 0.5, 1, 0.7 for K = 3, the first
two for K = 2), and the public quarterly real-GDP growth of ``statsmodels.datasets.macrodata``
(100 · Δ log realgdp, 202 values). Each is written as ``t,observation`` (one trial, no action
column) and fitted by ``dbmm-fit data=series.csv model.n_states=K model.belief=categorical``; the
saved model's log-likelihood of the whole series (its ELBO: exact for a categorical belief with
the Bayes-structured inference) is compared with ``MarkovRegression(y, k_regimes=K, trend="c",
switching_variance=True).fit(search_reps=20)``'s ``llf``.

Initial distribution: statsmodels uses the ergodic (stationary) distribution of its transition
matrix; dbmm-fit learns b̃_0. Both conventions are reported: ``dbmm`` (learned b̃_0) and
``dbmm_stationary`` (the same fitted model with b̃_0 replaced by the stationary distribution of its
transition matrix, no refit: a lower bound on what a stationary-initial fit reaches). Writes
``<out>/results.json`` and prints one line per series.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def simulate(k: int, length: int, seed: int) -> np.ndarray:
    g = np.random.default_rng(seed)
    means, stds = np.array([-1.0, 1.0, 3.0])[:k], np.array([0.5, 1.0, 0.7])[:k]
    trans = np.full((k, k), 0.08 / (k - 1)) + np.eye(k) * (0.92 - 0.08 / (k - 1))
    s, out = g.integers(k), []
    for _ in range(length):
        out.append(means[s] + stds[s] * g.standard_normal())
        s = g.choice(k, p=trans[s])
    return np.asarray(out)


def gdp_growth() -> np.ndarray:
    from statsmodels.datasets import macrodata

    gdp = macrodata.load_pandas().data["realgdp"].to_numpy()
    return 100 * np.diff(np.log(gdp))


def statsmodels_llf(y: np.ndarray, k: int) -> tuple[float, float]:
    import warnings

    from statsmodels.tsa.regime_switching.markov_regression import MarkovRegression

    c0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = MarkovRegression(y, k_regimes=k, trend="c", switching_variance=True).fit(search_reps=20, disp=False)
    return float(res.llf), time.process_time() - c0


@torch.no_grad()
def stationary_loglik(dbmm, records) -> float:
    from dbmm_rl.records.fit import elbo_sums

    t = dbmm.transition.module.matrices()[0].double()  # [K, K], one action
    vals, vecs = torch.linalg.eig(t.T)
    pi = vecs[:, torch.argmin((vals - 1).abs())].real
    pi = (pi / pi.sum()).clamp_min(1e-12)
    saved = dbmm.initial_prior_raw.clone()
    dbmm.initial_prior_raw.copy_(torch.log(pi / pi.sum()).to(saved.dtype))
    total, _ = elbo_sums(dbmm, records.data)
    dbmm.initial_prior_raw.copy_(saved)
    return total


def main(argv: list[str]) -> list[dict]:
    from hydra import compose, initialize_config_dir

    from dbmm_rl.records.fit import elbo_sums, fit
    from dbmm_rl.records.format import load_records, write_table
    from dbmm_rl.records.io import load_model

    torch.set_num_threads(1)
    args = dict(a.split("=", 1) for a in argv)
    seeds = [int(s) for s in args.pop("seeds", "0,1,2").split(",")]
    ks = [int(k) for k in args.pop("ks", "2,3").split(",")]
    length = int(args.pop("length", 200))
    public = args.pop("public", "true").lower() == "true"
    out = Path(args.pop("out", "runs/fit_series"))
    out.mkdir(parents=True, exist_ok=True)
    series = [(f"simulated K={k} seed {s}", k, simulate(k, length, s)) for k in ks for s in seeds]
    if public:
        series += [(f"macrodata realgdp growth, K={k}", k, gdp_growth()) for k in ks]
    results = []
    for name, k, y in series:
        slug = name.replace(" ", "_").replace(",", "").replace("=", "")
        path = write_table(pd.DataFrame({"t": np.arange(len(y)), "observation": y}), out / f"{slug}.csv")
        overrides = [f"data={path}", f"model.n_states={k}", "model.belief=categorical", "progress=false",
                     "figures=false"] + [f"{a}={b}" for a, b in args.items()]
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
            cfg = compose("fit", overrides=overrides)
        t0, c0 = time.perf_counter(), time.process_time()
        summary = fit(cfg, out / slug)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        model = load_model(out / slug)
        records = load_records(path)
        ours, _ = elbo_sums(model, records.data)
        ours_stat = stationary_loglik(model, records)
        sm, sm_cpu = statsmodels_llf(y, k)
        r = {"series": name, "n": len(y), "k": k, "dbmm": ours, "dbmm_stationary": ours_stat, "statsmodels": sm,
             "diff": ours - sm, "diff_stationary": ours_stat - sm, "validation": summary["validation"],
             "val_elbo": summary["val_elbo"], "refit": summary["refit"], "restarts": summary["per_k"][0]["restarts"],
             "wall_seconds": wall, "cpu_seconds": cpu, "statsmodels_cpu_seconds": sm_cpu,
             "load_average": os.getloadavg(), "overrides": overrides}
        results.append(r)
        print(f"{name}: dbmm-fit {ours:.3f} (stationary b0: {ours_stat:.3f}), statsmodels {sm:.3f}; "
              f"diff {ours - sm:+.3f} ({ours_stat - sm:+.3f}) nats; {wall:.0f} s wall, {cpu:.0f} s CPU; "
              f"load {os.getloadavg()[0]:.2f}", flush=True)
        (out / "results.json").write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
