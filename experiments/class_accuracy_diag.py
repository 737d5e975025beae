"""Which part of a trained bridge DBMM loses per-class accuracy?

For one run directory: load checkpoint.pt (final model), regenerate evaluation trials exactly as
the trainer does (train.collect with the run's seed and a loop index: same env / policy /
reference-filter seeds
the final model filters online), then compare per-class accuracy of
  (1) the DBMM's own online belief (rollout["next","posterior_belief"], as the metric uses it),
  (2) the exact HMM filter of the DBMM's learned arrays (b~_0, M = T_w's matrices, kappa table),
      residual / correction networks ignored,
  (3) the exact filter of the true model (rollout["next","bayes_belief"], the env's own).
Alignment as the project's metric: perm = align_states(state, dbmm_belief.argmax) per loop;
the same perm (the model's state labels) is applied to (2).

usage: python experiments/class_accuracy_diag.py RUN_DIR [--loops 15,16,17,18,19] [--out out.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import torch

torch.set_num_threads(1)

from omegaconf import OmegaConf  # noqa: E402

from dbmm_rl.benchmarks.metrics import align_states, confusion_matrix, multiclass_accuracy, permute_belief  # noqa: E402
from dbmm_rl.common.checkpoint import load_checkpoint  # noqa: E402
from dbmm_rl.training import train as T  # noqa: E402
from dbmm_rl.training.data import trajectories_to_sequences  # noqa: E402
from envs import hmm  # noqa: E402


def learned_arrays(dbmm):
    with torch.no_grad():
        init = dbmm.initial_prior(()).double()
        M = dbmm.transition_net.matrices().double()  # [A, K, K]
        kappa = dbmm.kappa
        table = kappa.enumerated_loglik(torch.arange(kappa.n_params)).T.exp().double()  # [K, O]
    return init, M, table


def align_arrays(init, M, table, perm):
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(perm.numel())
    return init[inv], M[:, inv][:, :, inv], table[inv]


def top2_gap(b):
    top = b.topk(2, -1).values
    return top[..., 0] - top[..., 1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--loops", default="15,16,17,18,19")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    loops = [int(x) for x in args.loops.split(",")]

    state = load_checkpoint(f"{args.run_dir}/checkpoint.pt")
    cfg = OmegaConf.create(state["config"])
    cfg.threads = 1
    parts = T.build_parts(cfg)
    dbmm = parts.dbmm
    dbmm.load_state_dict(state["model"])
    dbmm.eval()
    model = parts.model  # true BridgeModel
    K = model.n_states
    print(f"run {args.run_dir}: checkpoint loop {state['loop']}, arch {cfg.model.architecture}, "
          f"T_w {type(dbmm.transition_net).__name__}, Q_psi {type(dbmm.inference_net).__name__} "
          f"uses_kappa={dbmm.inference_net.uses_obs_loglik}", flush=True)
    with torch.no_grad():
        res_t = dbmm.transition_net.residual
        res_q = dbmm.inference_net.trunk
        print(f"  |w_out| residual T: {res_t.w_out.abs().max():.3g}, correction g_psi: {res_q.w_out.abs().max():.3g}")

    init, M, table = learned_arrays(dbmm)
    true_M = model.transition.double()
    true_O = model.observation_matrix.double()
    true_init = model.initial_belief.double()

    states, b1, b2, b3, perms = [], [], [], [], []
    per_loop = []
    for loop in loops:
        t0 = time.time()
        with torch.no_grad():
            rollout = T.collect(cfg, parts.env, parts.policy, dbmm, loop, parts.horizon)
        seq = trajectories_to_sequences(rollout)
        nxt = rollout["next"]
        s = nxt["state"]
        learned = nxt["posterior_belief"].double()
        exact = nxt["bayes_belief"].double()
        perm = align_states(s, learned.argmax(-1), K)
        # (2) exact filter of the learned arrays over o_0..o_T; keep b_1..b_T
        obs, act = seq["observation"], seq["action"]
        loglik = torch.log(table).T[obs]  # [N, T+1, K]
        lh = hmm.hmm_filter(init, M, loglik, act).filtered[:, 1:]
        # sanity: offline DBMM filter of the same sequences reproduces the online belief
        with torch.no_grad():
            off = dbmm.filter(obs, act)["posterior_belief"][:, 1:].double()
        # sanity: the exact filter of the true model reproduces the env's bayes_belief
        th = hmm.hmm_filter(true_init, true_M, torch.log(true_O).T[obs], act).filtered[:, 1:]
        # swaps: true M + learned kappa/init, learned M/init + true kappa (aligned by perm)
        inv = torch.empty_like(perm)
        inv[perm] = torch.arange(K)
        ia_, Ma_, Oa_ = align_arrays(init, M, table, perm)
        swap_k = hmm.hmm_filter(true_init, true_M, torch.log(Oa_).T[obs], act).filtered[:, 1:]
        swap_m = hmm.hmm_filter(ia_, Ma_, torch.log(true_O).T[obs], act).filtered[:, 1:]
        swap_a = []
        for a_ in range(M.shape[0]):
            Mx = true_M.clone()
            Mx[a_] = Ma_[a_]
            swap_a.append(hmm.hmm_filter(true_init, Mx, torch.log(true_O).T[obs], act).filtered[:, 1:])
        ll_learned = float(hmm.hmm_filter(init, M, loglik, act).log_evidence.mean())
        ll_true = float(hmm.hmm_filter(true_init, true_M, torch.log(true_O).T[obs], act).log_evidence.mean())
        perm_h = align_states(s, lh.argmax(-1), K)
        a1 = permute_belief(learned, perm)
        a2 = permute_belief(lh, perm)
        mca = [multiclass_accuracy(s, b.argmax(-1), K) for b in (a1, a2, exact, swap_k, swap_m, *swap_a)]
        row = {"loop": loop, "perm": perm.tolist(), "perm_learned_hmm_own": perm_h.tolist(),
               "offline_vs_online_maxdiff": float((off - learned).abs().max()),
               "true_filter_vs_env_maxdiff": float((th - exact).abs().max()),
               "mca_dbmm": mca[0].tolist(), "mca_lhmm": mca[1].tolist(), "mca_exact": mca[2].tolist(),
               "mca_trueM_learnedKappa": mca[3].tolist(), "mca_learnedM_trueKappa": mca[4].tolist(),
               "loglik_per_step_learned": ll_learned, "loglik_per_step_true": ll_true,
               "loglik_gap_pct": 100 * (ll_true - ll_learned) / abs(ll_true)}
        ratios = {}
        for name, m in (("dbmm", mca[0]), ("lhmm", mca[1]), ("trueM_learnedKappa", mca[3]), ("learnedM_trueKappa", mca[4]),
                        *((f"truth_with_learnedM{a_}", mca[5 + a_]) for a_ in range(M.shape[0]))):
            ratios[name] = min(float(m[k] / mca[2][k]) for k in range(K) if mca[2][k] >= 0.3)
        row.update({f"mca_ratio_min_{k}": v for k, v in ratios.items()})
        per_loop.append(row)
        print(f"  loop {loop}: {time.time() - t0:.0f}s perm {perm.tolist()} (lhmm own {perm_h.tolist()}), "
              f"offline-online {row['offline_vs_online_maxdiff']:.2g}, truefilter-env {row['true_filter_vs_env_maxdiff']:.2g}, "
              "ratio_min " + " ".join(f"{k} {v:.3f}" for k, v in ratios.items()) + f", loglik gap {row['loglik_gap_pct']:.4f}%", flush=True)
        states.append(s.reshape(-1))
        b1.append(a1.reshape(-1, K))
        b2.append(a2.reshape(-1, K))
        b3.append(exact.reshape(-1, K))
        perms.append(perm)

    s = torch.cat(states)
    b1 = torch.cat(b1)
    b2 = torch.cat(b2)
    b3 = torch.cat(b3)
    p1, p2, p3 = b1.argmax(-1), b2.argmax(-1), b3.argmax(-1)
    mca1, mca2, mca3 = (multiclass_accuracy(s, p, K) for p in (p1, p2, p3))
    out = {"run": args.run_dir, "loops": loops, "n_steps": int(s.numel()), "per_loop": per_loop}
    out["pooled"] = {
        "mca_dbmm": mca1.tolist(), "mca_lhmm": mca2.tolist(), "mca_exact": mca3.tolist(),
        "ratio_dbmm": (mca1 / mca3).tolist(), "ratio_lhmm": (mca2 / mca3).tolist(),
        "ratio_dbmm_vs_lhmm": (mca1 / mca2).tolist(),
        "accuracy": [float((p == s).double().mean()) for p in (p1, p2, p3)],
        "ce": [float(-torch.log(b.gather(-1, s.unsqueeze(-1)).clamp_min(1e-12)).mean()) for b in (b1, b2, b3)],
    }
    # confusion on true states 1,2 (rows) vs predicted 1,2 (cols)
    out["confusion_12"] = {name: confusion_matrix(s, p, K)[1:3].tolist()
                           for name, p in (("dbmm", p1), ("lhmm", p2), ("exact", p3))}
    # belief distances
    tv = lambda a, b: float(0.5 * (a - b).abs().sum(-1).mean())  # noqa: E731
    out["mean_tv"] = {"dbmm_exact": tv(b1, b3), "lhmm_exact": tv(b2, b3), "dbmm_lhmm": tv(b1, b2)}
    # argmax disagreements and near-ties of the exact belief
    gap3 = top2_gap(b3)
    top2_3 = b3.topk(2, -1).indices
    dis = {}
    for name, p in (("dbmm", p1), ("lhmm", p2)):
        d = p != p3
        pair12 = d & (((p == 1) & (p3 == 2)) | ((p == 2) & (p3 == 1)))
        # when they disagree, is the other filter's choice the exact belief's runner-up?
        runner_up = d & (p == top2_3[:, 1])
        dis[name] = {"frac_steps_disagree": float(d.double().mean()),
                     "frac_disagreements_between_1_and_2": float(pair12.sum() / d.sum().clamp_min(1)),
                     "frac_disagreements_exact_gap_lt_0.1": float((d & (gap3 < 0.1)).sum() / d.sum().clamp_min(1)),
                     "frac_disagreements_exact_gap_lt_0.05": float((d & (gap3 < 0.05)).sum() / d.sum().clamp_min(1)),
                     "frac_disagreements_pick_exact_runner_up": float(runner_up.sum() / d.sum().clamp_min(1)),
                     "median_exact_gap_on_disagreements": float(gap3[d].median()) if d.any() else None}
    d12 = (p1 != p2)
    dis["dbmm_vs_lhmm"] = {"frac_steps_disagree": float(d12.double().mean())}
    out["disagreements"] = dis
    out["frac_all_steps_exact_gap_lt_0.1"] = float((gap3 < 0.1).double().mean())
    s12 = (s == 1) | (s == 2)
    out["frac_true12_steps_exact_gap_lt_0.1"] = float((gap3[s12] < 0.1).double().mean())
    # learned arrays vs truth, aligned with the last loop's perm (all loops' perms reported above)
    perm = perms[-1]
    ia, Ma, Oa = align_arrays(init, M, table, perm)
    out["arrays"] = {
        "perm": perm.tolist(),
        "kappa_learned_aligned": Oa.tolist(), "kappa_true": true_O.tolist(),
        "kappa_maxabs": float((Oa - true_O).abs().max()),
        "M_maxabs_per_action": [float((Ma[a] - true_M[a]).abs().max()) for a in range(M.shape[0])],
        "M_maxabs_per_action_rows012": [float((Ma[a, :3] - true_M[a, :3]).abs().max()) for a in range(M.shape[0])],
        "M_learned_aligned_a0": Ma[0].tolist(), "M_true_a0": true_M[0].tolist(),
        "init_learned_aligned": ia.tolist(),
        "init_maxabs": float((ia - true_init).abs().max()),
    }
    # state-visit counts per action (how much data each matrix row has)
    text = json.dumps(out, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    p = out["pooled"]
    print("pooled per-class accuracy (state 0..4):")
    for name in ("mca_dbmm", "mca_lhmm", "mca_exact", "ratio_dbmm", "ratio_lhmm", "ratio_dbmm_vs_lhmm"):
        print(f"  {name:20s}", " ".join(f"{x:.3f}" for x in p[name]))
    print("  accuracy dbmm/lhmm/exact", [round(x, 4) for x in p["accuracy"]], "ce", [round(x, 4) for x in p["ce"]])
    print("confusion rows true 1,2:", json.dumps(out["confusion_12"]))
    print("mean TV:", out["mean_tv"])
    print("disagreements:", json.dumps(dis, indent=1))
    print("frac all steps exact gap<0.1:", out["frac_all_steps_exact_gap_lt_0.1"],
          "on true 1/2 steps:", out["frac_true12_steps_exact_gap_lt_0.1"])
    a = out["arrays"]
    print("kappa max|diff|", round(a["kappa_maxabs"], 4), "M max|diff| per action", [round(x, 4) for x in a["M_maxabs_per_action"]],
          "rows 0-2", [round(x, 4) for x in a["M_maxabs_per_action_rows012"]], "init", round(a["init_maxabs"], 4))
    print("kappa learned (aligned):", [[round(x, 3) for x in r] for r in a["kappa_learned_aligned"]])


if __name__ == "__main__":
    sys.exit(main())
