"""Decisions side by side: the discounted return of every policy on the same fresh trials.

    python experiments/compare_policies.py --env bridge --policy ppo_exact=RUN_DIR --policy ...

Evaluates, over ``--trials`` fresh trials of the env's horizon with common random numbers (one
env seed for every policy: the env draws one uniform per transition and per observation, so
every policy sees the same random stream), the mean discounted return ``Σ_{t<T} γ^t r_t`` from
reset and its 95 % interval, for:

* the PBVI policy on the exact belief (bridge; solved here unless ``--solution DIR``);
* every ``dbmm-rl`` run dir given with ``--policy NAME=DIR`` (its own input: exact / dbmm / none
  / lstm belief; learned-simulator runs are evaluated in the true env like the others);
* heuristics: always do nothing; a repair action every k steps (best k and action); a repair
  action when the exact belief's failure probability exceeds a threshold (best threshold and
  action). The heuristics' parameters are chosen on separate tuning trials (``--tune-trials``,
  another seed), then evaluated on the common trials.

Writes a markdown table (stdout and ``--table``), a JSON file and a bar chart PNG.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dbmm_rl.benchmarks.registry import discrete_env  # noqa: E402
from dbmm_rl.decisions.heuristics import ConstantPolicy, PeriodicPolicy, ThresholdPolicy  # noqa: E402
from dbmm_rl.decisions.rl import env_horizon, evaluate_policy, load_frozen_dbmm, load_policy, make_env  # noqa: E402


def evaluate(policy, env_name: str, belief: str, trials: int, seed: int, gamma: float, dbmm=None, primers=()):
    env = make_env(discrete_env(env_name, trials, seed), belief, dbmm)
    for primer in primers:
        env.append_transform(primer.clone())
    env.set_seed(seed)
    return evaluate_policy(policy, env, gamma)


def best_heuristics(env_name: str, tune_trials: int, tune_seed: int, gamma: float) -> dict:
    probe = discrete_env(env_name, 1, 0)
    n_actions, failed = probe.n_actions, probe.n_states - 1
    horizon = probe.horizon
    found = {}
    best = None
    for action in range(1, n_actions):
        for period in range(1, min(horizon, 20) + 1):
            stats = evaluate(PeriodicPolicy(period, action), env_name, "exact", tune_trials, tune_seed, gamma)
            if best is None or stats["mean"] > best[0]:
                best = (stats["mean"], period, action)
    found["periodic"] = {"period": best[1], "action": best[2], "tune_mean": best[0]}
    best = None
    for action in range(1, n_actions):
        for threshold in [0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]:
            stats = evaluate(ThresholdPolicy(threshold, action, failed_state=failed), env_name, "exact",
                             tune_trials, tune_seed, gamma)
            if best is None or stats["mean"] > best[0]:
                best = (stats["mean"], threshold, action)
    found["threshold"] = {"threshold": best[1], "action": best[2], "tune_mean": best[0]}
    return found


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="bridge", choices=("bridge", "railway"))
    parser.add_argument("--trials", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=2026, help="env seed of the common trials")
    parser.add_argument("--tune-trials", type=int, default=300)
    parser.add_argument("--tune-seed", type=int, default=7)
    parser.add_argument("--gamma", type=float, default=0.95)
    parser.add_argument("--solution", default=None, help="dbmm-solve run dir (bridge; solved here if absent)")
    parser.add_argument("--policy", action="append", default=[], metavar="NAME=PATH",
                        help="a dbmm-rl run dir (its policy.pt: the last policy) or a policy file (e.g. policy_best.pt)")
    parser.add_argument("--reference", default=None, help="name of the row the others are compared to "
                        "(default: pbvi on the bridge, else the first --policy)")
    parser.add_argument("--out", default=None, help="output prefix (default docs/figures/decisions_<env>)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out or f"docs/figures/decisions_{args.env}")
    out.parent.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict] = {}
    start = time.perf_counter()
    common = dict(env_name=args.env, trials=args.trials, seed=args.seed, gamma=args.gamma)

    if args.env == "bridge":
        from dbmm_rl.decisions.solver import AlphaVectorPolicy, load_solution, pomdp_arrays, solve_pomdp

        if args.solution:
            policy = load_solution(args.solution)
            bounds = json.loads((Path(args.solution) / "solution.json").read_text())
        else:
            sol = solve_pomdp(pomdp_arrays(discrete_env("bridge", 1, 0)), args.gamma)
            policy = AlphaVectorPolicy(sol.alphas, sol.actions)
            bounds = {"lower": sol.lower, "upper": sol.upper}
        rows["pbvi (exact belief)"] = evaluate(policy, belief="exact", **common)
        rows["pbvi (exact belief)"]["note"] = f"bounds [{bounds['lower']:.1f}, {bounds['upper']:.1f}] (γ-discounted, ∞ horizon)"

    for item in args.policy:
        name, _, path = item.partition("=")
        if not path:
            raise SystemExit(f"--policy: expected NAME=DIR, got {item!r}")
        pol, cfg = load_policy(path)
        dbmm = load_frozen_dbmm(cfg.dbmm_path) if cfg.belief == "dbmm" else None
        rows[name] = evaluate(pol.actor, belief=cfg.belief, dbmm=dbmm, primers=pol.primers, **common)
        run_dir = Path(path) if Path(path).is_dir() else Path(path).parent
        summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
        rows[name]["note"] = (f"{cfg.rl.name}, input {cfg.belief}, sim {cfg.sim}, "
                              f"{summary.get('env_steps', '?')} env steps, {summary.get('seconds', 0):.0f} s")

    rows["always do nothing"] = evaluate(ConstantPolicy(0), belief="exact", **common)
    tuned = best_heuristics(args.env, args.tune_trials, args.tune_seed, args.gamma)
    p, t = tuned["periodic"], tuned["threshold"]
    failed = discrete_env(args.env, 1, 0).n_states - 1
    rows[f"every {p['period']} steps: action {p['action']}"] = evaluate(PeriodicPolicy(p["period"], p["action"]),
                                                                        belief="exact", **common)
    rows[f"b(failed) > {t['threshold']}: action {t['action']}"] = evaluate(
        ThresholdPolicy(t["threshold"], t["action"], failed_state=failed), belief="exact", **common)

    ref_name = args.reference or ("pbvi (exact belief)" if args.env == "bridge" else next(iter(rows)))
    ref = rows[ref_name]["mean"]
    ref_returns = rows[ref_name]["returns"]
    lines = [f"| policy | discounted return (95 % CI) | vs {ref_name} (paired 95 % CI) | note |",
             "|---|---|---|---|"]
    for name, r in rows.items():
        # common random numbers: the per-trial difference has a far smaller spread than either return
        diff = (r["returns"] - ref_returns) / abs(ref) * 100
        half = 1.96 * float(diff.std()) / len(diff) ** 0.5
        r["rel_diff_percent"], r["rel_diff_ci95"] = float(diff.mean()), half
        lines.append(f"| {name} | {r['mean']:.1f} ± {r['ci95']:.1f} | {float(diff.mean()):+.2f} ± {half:.2f} % "
                     f"| {r.get('note', '')} |")
    table = "\n".join(lines)
    print(table)
    print(f"\n{args.trials} trials, env seed {args.seed}, γ = {args.gamma}, horizon "
          f"{env_horizon(discrete_env(args.env, 1, 0))}; {time.perf_counter() - start:.0f} s")
    (out.with_suffix(".md")).write_text(table + "\n")
    for r in rows.values():
        r.pop("returns")
    (out.with_suffix(".json")).write_text(json.dumps({"rows": rows, "tuned": tuned, "args": vars(args)}, indent=2))
    _bar_chart(rows, out.with_suffix(".png"), f"{args.env}: discounted return over {args.trials} common trials")


def _bar_chart(rows: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rows)
    means = [rows[n]["mean"] for n in names]
    cis = [rows[n]["ci95"] for n in names]
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(names) + 1.5))
    ax.barh(range(len(names)), [-m for m in means], xerr=cis, color="tab:blue", alpha=0.8)
    ax.set_yticks(range(len(names)), names)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("discounted cost  −Σ γ^t r_t  (log scale, lower is better)")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
