"""How fragile is mca_ratio_min to pure estimation error?

Maximum-likelihood IO-HMMs (L-BFGS in EM's metric, dbmm_rl.training.global_init.lbfgs_fit, started at
the true model) fitted on
  - the run's own replay buffer (10 000 trials, from the checkpoint): the MLE the DBMM could reach;
  - D independent datasets of the same size drawn from the true bridge with the trainer's
    behaviour policy (train.collect with other seeds, loops 0..19),
then each fitted model's exact filter is scored with the project's metric on held-out evaluation trials
(the run's seed, loops 20..24; train.collect) against the true model's exact filter.

usage: python experiments/class_accuracy_refits.py RUN_DIR [--datasets 6] [--evals 80] [--out out.json]
"""
from __future__ import annotations

import argparse
import json
import time

import torch

torch.set_num_threads(1)

from omegaconf import OmegaConf  # noqa: E402

from dbmm_rl.benchmarks.metrics import align_states, multiclass_accuracy, permute_belief  # noqa: E402
from dbmm_rl.common.checkpoint import load_checkpoint  # noqa: E402
from dbmm_rl.training import train as T  # noqa: E402
from dbmm_rl.training.data import trajectories_to_sequences  # noqa: E402
from dbmm_rl.training.global_init import HMMParams, hmm_loglik, lbfgs_fit  # noqa: E402
from envs import hmm  # noqa: E402


def collect_data(cfg, parts, seed, loops):
    c = cfg.copy()
    c.seed = seed
    obs, act, st, ex = [], [], [], []
    for loop in loops:
        with torch.no_grad():
            r = T.collect(c, parts.env, parts.policy, parts.dbmm, loop, parts.horizon)
        seq = trajectories_to_sequences(r)
        obs.append(seq["observation"])
        act.append(seq["action"])
        st.append(r["next", "state"])
        ex.append(r["next", "bayes_belief"].double())
    return torch.cat(obs), torch.cat(act), torch.cat(st), torch.cat(ex)


def score(params: HMMParams, ev, K):
    obs, act, st, exact = ev
    ll = torch.log(params.emission[0]).T[obs]
    filt = hmm.hmm_filter(params.initial[0], params.transition[0], ll, act).filtered[:, 1:]
    perm = align_states(st, filt.argmax(-1), K)
    b = permute_belief(filt, perm)
    m = multiclass_accuracy(st, b.argmax(-1), K)
    me = multiclass_accuracy(st, exact.argmax(-1), K)
    ratios = (m / me)
    rmin = min(float(ratios[k]) for k in range(K) if me[k] >= 0.3)
    ce = float(-torch.log(b.gather(-1, st.unsqueeze(-1)).clamp_min(1e-12)).mean())
    ce_e = float(-torch.log(exact.gather(-1, st.unsqueeze(-1)).clamp_min(1e-12)).mean())
    return {"perm": perm.tolist(), "mca": m.tolist(), "ratio": ratios.tolist(), "ratio_min": rmin,
            "ce_ratio": ce / ce_e}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--datasets", type=int, default=6)
    ap.add_argument("--evals", type=int, default=80)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    state = load_checkpoint(f"{args.run_dir}/checkpoint.pt")
    cfg = OmegaConf.create(state["config"])
    cfg.threads = 1
    parts = T.build_parts(cfg)
    parts.dbmm.load_state_dict(state["model"])
    parts.dbmm.eval()
    model = parts.model
    K = model.n_states
    truth = HMMParams(model.initial_belief.double()[None], model.transition.double()[None],
                      model.observation_matrix.double()[None])
    n_loops = int(cfg.loop.evaluations)
    ev = collect_data(cfg, parts, int(cfg.seed), range(n_loops, n_loops + 5))  # held out: never trained on
    ev_ll = lambda p: float(hmm.hmm_filter(p.initial[0], p.transition[0], torch.log(p.emission[0]).T[ev[0]],  # noqa: E731
                                           ev[1]).log_evidence.mean())
    ll_true_ev = ev_ll(truth)
    out = {"run": args.run_dir, "truth_on_eval": score(truth, ev, K), "fits": []}

    # the DBMM's own learned arrays (for reference)
    d = parts.dbmm
    with torch.no_grad():
        table = d.kappa.enumerated_loglik(torch.arange(d.kappa.n_params)).T.exp().double()
        dbmm_p = HMMParams(d.initial_prior(()).double()[None], d.transition_net.matrices().double()[None], table[None])
    out["dbmm"] = score(dbmm_p, ev, K)
    out["dbmm"]["eval_loglik_gap_pct"] = 100 * (ll_true_ev - ev_ll(dbmm_p)) / abs(ll_true_ev)
    print(f"truth {out['truth_on_eval']['ratio_min']:.3f}; dbmm ratio_min {out['dbmm']['ratio_min']:.3f} "
          f"ratio {[round(x, 3) for x in out['dbmm']['ratio']]} gap {out['dbmm']['eval_loglik_gap_pct']:.4f}%", flush=True)

    buf = state["buffer"]["trials"]
    # dbmm arrays in the truth's state order (start of a second fit on the buffer)
    perm = torch.tensor(out["dbmm"]["perm"])
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(K)
    dbmm_aligned = HMMParams(dbmm_p.initial[:, inv], dbmm_p.transition[:, :, inv][:, :, :, inv], dbmm_p.emission[:, inv])
    datasets = [("own_buffer", buf["observation"], buf["action"]), ("own_buffer_from_dbmm", buf["observation"], buf["action"])]
    for i in range(args.datasets):
        t0 = time.time()
        o, a, _, _ = collect_data(cfg, parts, 100_000 + i, range(n_loops))
        datasets.append((f"indep_{i}", o, a))
        print(f"  drew dataset {i} ({o.shape[0]} trials) in {time.time() - t0:.0f}s", flush=True)
        if i == 0:
            # the same law as the buffer? (action frequencies)
            out["action_freq_buffer"] = torch.bincount(buf["action"][:, :-1].reshape(-1), minlength=4).double().div(buf["action"][:, :-1].numel()).tolist()
            out["action_freq_indep0"] = torch.bincount(a[:, :-1].reshape(-1), minlength=4).double().div(a[:, :-1].numel()).tolist()
    for name, o, a in datasets:
        t0 = time.time()
        fit, hist = lbfgs_fit(dbmm_aligned if name.endswith("from_dbmm") else truth, o, a, evaluations=args.evals)
        ll_fit, ll_truth = float(hmm_loglik(fit, o, a).mean()), float(hmm_loglik(truth, o, a).mean())
        r = score(fit, ev, K)
        r.update(name=name, train_ll_gain_per_trial=ll_fit - ll_truth,
                 eval_loglik_gap_pct=100 * (ll_true_ev - ev_ll(fit)) / abs(ll_true_ev),
                 kappa_maxabs=float((fit.emission[0] - truth.emission[0]).abs().max()),
                 M_maxabs=[float((fit.transition[0, x] - truth.transition[0, x]).abs().max()) for x in range(4)],
                 kappa=fit.emission[0].tolist())
        if name.startswith("own_buffer"):
            # how close is the DBMM's learned model to the MLE of its own data (state order: align by perm)
            Oa = dbmm_aligned.emission[0]
            Ma = dbmm_aligned.transition[0]
            r["dbmm_vs_mle_kappa_maxabs"] = float((Oa - fit.emission[0]).abs().max())
            r["dbmm_vs_mle_M_maxabs"] = [float((Ma[x] - fit.transition[0, x]).abs().max()) for x in range(4)]
            r["dbmm_loglik_on_buffer_minus_mle_per_trial"] = float(hmm_loglik(dbmm_p, o, a).mean()) - ll_fit
        out["fits"].append(r)
        print(f"  {name}: fit {time.time() - t0:.0f}s, ratio_min {r['ratio_min']:.3f} ratio "
              f"{[round(x, 3) for x in r['ratio']]} ce_ratio {r['ce_ratio']:.4f} eval gap {r['eval_loglik_gap_pct']:.4f}% "
              f"kappa max|d| {r['kappa_maxabs']:.3f} M max|d| {[round(x, 3) for x in r['M_maxabs']]}"
              + (f" | dbmm vs this MLE: kappa {r['dbmm_vs_mle_kappa_maxabs']:.4f} M {[round(x, 4) for x in r['dbmm_vs_mle_M_maxabs']]}"
                 f" ll diff/trial {r['dbmm_loglik_on_buffer_minus_mle_per_trial']:.4f}" if name.startswith("own_buffer") else ""),
              flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
