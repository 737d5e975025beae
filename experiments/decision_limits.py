"""What bounds the records-only policies of ``run_decisions.py``: two measurements on its work dirs.

    python experiments/decision_limits.py oracle --work WORK --env bridge --seeds 2 4
    python experiments/decision_limits.py select --work WORK --env bridge_noisy --seeds 0 1 2 3 4
    python experiments/decision_limits.py posterior --work WORK --env bridge_noisy --seeds 0 1 2 3 4

``WORK/<env>/seed<k>/`` is a ``run_decisions.py`` work dir: ``records.csv``, ``fit/``, ``solve/``
(and with ``--ensemble N`` ``fit/members/<i>/``, ``solve/members/<i>/``, ``solve/robust/``).

* ``oracle`` — is a policy's loss the fit's fault or the data's? The joint EM of ``dbmm-fit``
  (inspections and logged rewards, the same M-step settings) is started from the *true* model on
  the same records and run to convergence: the maximum-likelihood model next to the truth. Its
  PBVI policy and the fit's are measured in the true system against the true model's policy (all
  three on the same trials). Then the row-swap attribution: for each action, the true model with
  the ML model's transition rows of that action, and the ML model with the true rows, each solved
  and measured — which estimated rows cost the value. Also, from the logged rewards (which tell
  the states apart on these benchmarks), how often the records fail right after each (action,
  state): the raw counts behind the estimated failure probabilities.
* ``select`` — with an ensemble: would choosing among the candidate policies (the single fit's,
  each member's, the robust mixture's) by their worst or their mean value across the members
  pick a better policy in the true system than the single fit? Every candidate's value under
  every member and in the true system (common random numbers within each world).
* ``posterior`` — the prior of ``ensemble_kind=posterior`` as one model: PBVI on the posterior-mean
  model of the fit's expected counts with ``--priors`` pseudo-counts per entry, and PBVI over the
  mixture of ``--draws`` posterior draws (prior 1, ``--mixture-seconds`` of search), each measured
  in the true system beside the fit's own policy.

Values are Monte-Carlo discounted returns (``evaluate_alpha_policy``: γ = 0.95, 2000 trials,
100 steps); losses in % of the true model's policy in the true system. Prints JSON and writes it
to ``--out`` when given.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

EXPERIMENTS = Path(__file__).resolve().parent
if str(EXPERIMENTS) not in sys.path:
    sys.path.insert(0, str(EXPERIMENTS))

from dbmm_rl.decisions.solve import learned_problem, make_env, member_dirs  # noqa: E402
from dbmm_rl.decisions.solver import (  # noqa: E402
    PBVIConfig,
    POMDPArrays,
    evaluate_alpha_policy,
    mixture_arrays,
    pomdp_arrays,
    solve_pomdp,
)
from dbmm_rl.records.format import load_records, model_input  # noqa: E402
from dbmm_rl.records.rewards import logged_rewards  # noqa: E402
from dbmm_rl.training import global_init as gi  # noqa: E402

GAMMA, TRIALS, STEPS = 0.95, 2000, 100
EM = {"pseudo_count": 1e-3, "sd_floor": 1e-3}  # dbmm-fit's defaults (conf/fit.yaml, reward_em)


def _value(world: POMDPArrays, model: POMDPArrays, alphas, actions, seed: int) -> tuple[float, float]:
    return evaluate_alpha_policy(world, model, alphas, actions, GAMMA, TRIALS, STEPS, seed=seed)


def _solved(world: POMDPArrays, model: POMDPArrays, seed: int) -> dict:
    sol = solve_pomdp(model, GAMMA, PBVIConfig())
    v, se = _value(world, model, sol.alphas, sol.actions, seed)
    return {"lower": sol.lower, "upper": sol.upper, "true_world": v, "se": se,
            "alpha_actions": sorted(set(sol.actions.tolist()))}


def _hmm(arrays: POMDPArrays) -> gi.HMMParams:
    return gi.HMMParams(torch.tensor(arrays.initial_belief)[None], torch.tensor(arrays.transition)[None],
                        torch.tensor(arrays.first_observation)[None])


def _arrays(params: gi.HMMParams, reward: np.ndarray) -> POMDPArrays:
    t = params.transition[0].numpy() / params.transition[0].numpy().sum(-1, keepdims=True)
    e = params.emission[0].numpy() / params.emission[0].numpy().sum(-1, keepdims=True)
    b = params.initial[0].numpy() / params.initial[0].numpy().sum()
    return POMDPArrays(transition=t, observation=np.broadcast_to(e, (t.shape[0], *e.shape)).copy(),
                       reward=np.array(reward, dtype=np.float64), initial_belief=b, first_observation=e)


def _failure_counts(truth: POMDPArrays, action: np.ndarray, reward: np.ndarray) -> dict:
    """Per (action, state) of a logged step whose reward names its state (the value is that
    state's alone for the action): how many, and how many were in the failed (last) state at the
    next step — told by the next logged reward, which is the failed state's for every action."""
    last = truth.n_states - 1
    state = np.full(reward.shape, -1)
    for a in range(truth.n_actions):
        for s in range(truth.n_states):
            if np.isclose(truth.reward[a], truth.reward[a, s]).sum() == 1:  # the value names s
                state[(action == a) & np.isclose(reward, truth.reward[a, s])] = s
    logged = ~np.isnan(reward)
    failed = np.zeros(reward.shape, bool)
    for a in range(truth.n_actions):
        failed |= (action == a) & np.isclose(reward, truth.reward[a, last])
    out = {}
    for a in range(truth.n_actions):
        for s in range(truth.n_states - 1):
            here = (action[:, :-1] == a) & (state[:, :-1] == s) & logged[:, 1:]
            if here.any():
                out[f"a{a}s{s}"] = {"n": int(here.sum()), "failed_next": int((here & failed[:, 1:]).sum()),
                                    "true_p": float(truth.transition[a, s, last])}
    return out


def _aligned_difference(a: np.ndarray, b: np.ndarray) -> float | None:
    """Largest |a − b| of two ``[A, S, S]`` transition arrays under the relabelling of b's states
    that makes it smallest (the fit's published state order need not be the truth's)."""
    if a.shape != b.shape:
        return None
    return min(float(np.abs(a - b[:, p][:, :, p]).max()) for p in map(list, itertools.permutations(range(a.shape[1]))))


def oracle(work: Path, env: str, seed: int, eval_seed: int) -> dict:
    start = time.perf_counter()
    run = work / env / f"seed{seed}"
    truth = pomdp_arrays(make_env(env))
    spaces = {"n_actions": truth.n_actions, "n_observations": truth.n_observations}
    records = load_records(run / "records.csv", **spaces)
    data = model_input(records.data)
    reward = logged_rewards(records)  # NaN where none is logged and on a trial's last row
    obs, act, mask, observed = data["observation"], data["action"], data["mask"], data["observed"]
    floor = gi.reward_floor(act, reward, truth.n_actions, EM["sd_floor"])
    mean = torch.tensor(truth.reward)[None]
    # sd at the M-step's floor: where a deterministic reward's sd converges (a start below the
    # floor would lose likelihood at the first step)
    start_rewards = gi.RewardParams(mean.clone(), floor.view(1, -1, 1).expand_as(mean).clone())
    params, rewards, history = gi.baum_welch_rewards(_hmm(truth), start_rewards, obs, act, mask, reward,
                                                     observed=observed, iterations=3000, tol=1e-7, **EM)
    ml = _arrays(params, rewards.mean[0].numpy())
    fitted = learned_problem(run / "fit", None)[0]
    fit_summary = json.loads((run / "fit" / "summary.json").read_text()).get("reward_fit", {})
    out = {"seed": seed, "em_iterations": int(history.shape[0] - 1),
           "joint_loglik_per_trial": {"ml_from_truth": float(history[-1, 0]),
                                      "fit": fit_summary.get("joint_loglik_per_trial")},
           "largest_transition_difference_ml_vs_fit": _aligned_difference(ml.transition, fitted.transition),
           "failure_counts": _failure_counts(truth, act.numpy(), reward.numpy())}
    rows = {"true model": _solved(truth, truth, eval_seed), "ML from the truth": _solved(truth, ml, eval_seed),
            "the fit": _solved(truth, fitted, eval_seed)}
    for a in range(truth.n_actions):
        t = truth.transition.copy()
        t[a] = ml.transition[a]
        rows[f"truth with the ML rows of action {a}"] = _solved(truth, dataclasses.replace(truth, transition=t),
                                                                eval_seed)
        t = ml.transition.copy()
        t[a] = truth.transition[a]
        rows[f"ML with the true rows of action {a}"] = _solved(truth, dataclasses.replace(ml, transition=t),
                                                               eval_seed)
    base = rows["true model"]["true_world"]
    for row in rows.values():
        row["loss_pct"] = 100 * (row["true_world"] - base) / abs(base)
    out["policies"] = rows
    out["seconds"] = time.perf_counter() - start
    return out


def _policy(path: Path) -> tuple[np.ndarray, np.ndarray]:
    saved = torch.load(path / "policy.pt", weights_only=True)
    return saved["alphas"].numpy(), saved["actions"].numpy()


def select(work: Path, env: str, seed: int, eval_seed: int) -> dict:
    start = time.perf_counter()
    run = work / env / f"seed{seed}"
    truth = pomdp_arrays(make_env(env))
    dirs = member_dirs(run / "fit")
    if not dirs:
        raise SystemExit(f"{run / 'fit'}: no members/ (run run_decisions.py with --ensemble N)")
    members = [learned_problem(d, None)[0] for d in dirs]
    candidates = [("single fit", learned_problem(run / "fit", None)[0], _policy(run / "solve"))]
    candidates += [(f"member {d.name}", m, _policy(run / "solve" / "members" / d.name)) for d, m in zip(dirs, members)]
    candidates += [("robust mixture", mixture_arrays(members), _policy(run / "solve" / "robust"))]
    true_alphas = solve_pomdp(truth, GAMMA, PBVIConfig())
    base = _value(truth, truth, true_alphas.alphas, true_alphas.actions, eval_seed)[0]
    rows = {}
    for name, model, (alphas, actions) in candidates:
        under = [_value(w, model, alphas, actions, eval_seed + 1 + i)[0] for i, w in enumerate(members)]
        v, se = _value(truth, model, alphas, actions, eval_seed)
        rows[name] = {"mean_over_members": float(np.mean(under)), "worst_over_members": float(np.min(under)),
                      "true_world": v, "se": se, "loss_pct": 100 * (v - base) / abs(base)}
    pick_worst = max(rows, key=lambda k: rows[k]["worst_over_members"])
    pick_mean = max(rows, key=lambda k: rows[k]["mean_over_members"])
    return {"seed": seed, "true_model_true_world": base, "candidates": rows,
            "max_min_pick": pick_worst, "max_mean_pick": pick_mean, "seconds": time.perf_counter() - start}


def posterior(work: Path, env: str, seed: int, eval_seed: int, priors=(0.5, 1.0, 2.0), draws: int = 5,
              mixture_seconds: float = 30.0) -> dict:
    from dbmm_rl.records.ensemble import posterior_counts, posterior_draws, posterior_mean
    from dbmm_rl.records.io import load_model

    start = time.perf_counter()
    run = work / env / f"seed{seed}"
    truth = pomdp_arrays(make_env(env))
    fitted = learned_problem(run / "fit", None)[0]
    records = load_records(run / "records.csv", n_actions=truth.n_actions, n_observations=truth.n_observations)
    counts = posterior_counts(load_model(run / "fit"), records)
    base = _solved(truth, truth, eval_seed)["true_world"]
    rows = {"the fit": _solved(truth, fitted, eval_seed)}

    for prior in priors:
        rows[f"posterior mean, prior {prior}"] = _solved(truth, _arrays(posterior_mean(counts, prior), fitted.reward),
                                                         eval_seed)
    members = [_arrays(p, fitted.reward) for p in posterior_draws(counts, draws, 1.0, seed + 1)]
    mix = mixture_arrays(members)
    sol = solve_pomdp(mix, GAMMA, dataclasses.replace(PBVIConfig(), max_seconds=mixture_seconds))
    v, se = _value(truth, mix, sol.alphas, sol.actions, eval_seed)
    rows[f"mixture of {draws} draws, prior 1"] = {"lower": sol.lower, "upper": sol.upper, "true_world": v, "se": se}
    for row in rows.values():
        row["loss_pct"] = 100 * (row["true_world"] - base) / abs(base)
    return {"seed": seed, "transition_counts_per_row": counts.transition[0].sum(-1).tolist(), "policies": rows,
            "seconds": time.perf_counter() - start}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("study", choices=("oracle", "select", "posterior"))
    parser.add_argument("--work", type=Path, required=True, help="run_decisions.py's --work dir")
    parser.add_argument("--env", default="bridge")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--eval-seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    study = {"oracle": oracle, "select": select, "posterior": posterior}[args.study]
    out = {"study": args.study, "env": args.env, "gamma": GAMMA, "trials": TRIALS, "steps": STEPS,
           "seeds": [study(args.work, args.env, s, args.eval_seed) for s in args.seeds]}
    text = json.dumps(out, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return out


if __name__ == "__main__":
    main()
