"""Decisions from records, measured in the true system: records → dbmm-fit → dbmm-solve → recommend.

    python experiments/run_decisions.py --env bridge_noisy --seeds 0 1 2 3 4 [--ensemble 5]
        [--policy NAME=DIR ...] [--fit-args "model.n_states=5 ..."] [--work runs/decisions]

Per data seed: records exported from the benchmark (``--trials`` 500 × ``--steps`` 60, the
ε = 0.2 do-nothing behaviour policy, ``--missing`` 10 % of inspections removed, with the reward
column), ``dbmm-fit`` on them with its defaults (the reward model of the records' reward column
included; ``--ensemble N``: and N members, posterior draws for these hidden Markov fits (the
default ``ensemble_kind=auto``) or bootstrap fits with ``--fit-args ensemble_kind=bootstrap``),
``dbmm-solve run=FIT_DIR``, then
:func:`dbmm_rl.recommend` acting online in the true env: at every step the records so far of every trial go through ``recommend`` and its action for
the trial's last row is taken. Beside it, on the same ``--eval-trials`` fresh trials (common
random numbers: the env draws one uniform per transition and per observation, whatever the
actions):

* the true model's PBVI policy (``dbmm-solve env=ENV``, through ``recommend`` too);
* the best rule on the last inspection (all 4³ tables), on the last two inspections (coordinate
  ascent over the 4⁹ tables from the best last-inspection rule) and the best periodic policy
  (an action every k steps), each tuned on separate trials (``--tune-trials``, ``--tune-seed``);
* every ``--policy NAME=DIR`` (a ``dbmm-solve`` or ``dbmm-rl`` run dir), through ``recommend``;
* with ``--ensemble``, the robust policy ``dbmm-solve`` writes for the ensemble (acting on the
  joint belief of the members' mixture, or for posterior members on the belief of the
  posterior-mean model).

Every number is the discounted return ``Σ_{t<T} γ^t r_t`` over the env's horizon, and the
paired difference to the true model's PBVI policy in % of its value with a 95 % interval.
Writes ``<out>.json`` and ``<out>.md`` and prints the table; timings per stage.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dbmm_rl.benchmarks.registry import discrete_env  # noqa: E402
from dbmm_rl.decisions.policy import load_policy, recommend  # noqa: E402
from dbmm_rl.records.format import records_from_dataframe, write_table  # noqa: E402


# ------------------------------------------------------------------------------ records
@torch.no_grad()
def export_records(env_name: str, trials: int, steps: int, seed: int, epsilon: float, missing: float) -> pd.DataFrame:
    """Trials of the benchmark under the ε-do-nothing behaviour policy, in the record format."""
    env = discrete_env(env_name, trials, seed)
    model, g = env.model, torch.Generator().manual_seed(seed)
    state = model.sample_initial_state((trials,), g)
    obs = model.sample_observation(state, None, None, torch.ones(trials, dtype=torch.bool), g)
    rows = {"observation": [], "action": [], "reward": []}
    for _ in range(steps):
        a = torch.randint(env.n_actions, (trials,), generator=g)
        a = torch.where(torch.rand(trials, generator=g) < epsilon, a, torch.zeros_like(a))
        rows["observation"].append(obs)
        rows["action"].append(a)
        rows["reward"].append(env._reward(state, a).reshape(trials))
        state = model.sample_transition(state, a, g)
        obs = model.sample_observation(state, obs, a, torch.zeros(trials, dtype=torch.bool), g)
    o, a, r = (torch.stack(rows[k], 1).numpy() for k in ("observation", "action", "reward"))
    observed = torch.rand(trials, steps, generator=g).numpy() >= missing
    last = np.zeros((trials, steps), bool)
    last[:, -1] = True
    df = pd.DataFrame({"trial": np.repeat(np.arange(trials), steps), "t": np.tile(np.arange(steps), trials),
                       "action": pd.array(a.reshape(-1), dtype="Int64"),
                       "observation": pd.array(o.reshape(-1), dtype="Int64"),
                       "reward": np.where(last, np.nan, r).reshape(-1)})
    df.loc[last.reshape(-1), "action"] = pd.NA
    df.loc[~observed.reshape(-1), "observation"] = pd.NA
    return df


def run_app(module: str, *overrides: str) -> float:
    """``python -m module overrides...`` as a user would run it; returns the wall seconds."""
    start = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-m", module, *overrides], capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise SystemExit(f"{module} {' '.join(overrides)} failed:\n{done.stderr[-3000:]}")
    return time.perf_counter() - start


# ------------------------------------------------------------------------------ acting online
def act_online(env_name: str, trials: int, seed: int, gamma: float, decide) -> np.ndarray:
    """Per-trial discounted returns ``[N]`` of ``decide(history) -> actions [N]`` in the true env.

    ``history`` is ``{"observation": [N, t+1], "action": [N, t], "t": t}`` (every inspection is
    observed online). The env is seeded with ``seed`` and draws the same random numbers whatever
    the actions (common random numbers).
    """
    env = discrete_env(env_name, trials, seed)
    env.set_seed(seed)
    td = env.reset()
    horizon = env.horizon
    obs = np.zeros((trials, horizon), np.int64)
    act = np.zeros((trials, horizon), np.int64)
    returns = np.zeros(trials)
    for t in range(horizon):
        obs[:, t] = td["observation"].numpy()
        act[:, t] = decide({"observation": obs[:, :t + 1], "action": act[:, :t], "t": t})
        td["action"] = torch.from_numpy(act[:, t].copy())
        td = env.step(td)
        returns += gamma ** t * td["next", "reward"][:, 0].double().numpy()
        td = td["next"].exclude("reward")
    return returns


def recommender(policy):
    """``decide`` for :func:`act_online` through :func:`dbmm_rl.recommend` on the records so far."""
    def decide(history):
        obs, act, t = history["observation"], history["action"], history["t"]
        n = obs.shape[0]
        actions = np.concatenate([act, np.full((n, 1), -1)], 1).astype(np.float64)
        actions[:, -1] = np.nan  # the current decision: no action yet
        df = pd.DataFrame({"trial": np.repeat(np.arange(n), t + 1), "t": np.tile(np.arange(t + 1), n),
                           "action": actions.reshape(-1), "observation": obs.reshape(-1)})
        records = records_from_dataframe(df, actions="discrete", n_actions=policy.n_actions,
                                         observations="discrete", n_observations=policy.n_observations)
        out = recommend(policy, records)
        return out["action"].to_numpy()[out["t"].to_numpy() == t]
    return decide


def rule_last(table):
    table = np.asarray(table)
    return lambda h: table[h["observation"][:, -1]]


def rule_last_two(table):
    table = np.asarray(table).reshape(3, 3)
    return lambda h: table[h["observation"][:, -2 if h["t"] > 0 else -1], h["observation"][:, -1]]


def periodic(period, action):
    return lambda h: np.full(h["observation"].shape[0], action if (h["t"] + 1) % period == 0 else 0)


def tune_heuristics(env_name: str, trials: int, seed: int, gamma: float) -> dict:
    """The best last-inspection, last-two-inspection and periodic rules on the tuning trials."""
    n_actions = discrete_env(env_name, 1, 0).n_actions

    def score(decide):
        return float(act_online(env_name, trials, seed, gamma, decide).mean())

    best_last = max(itertools.product(range(n_actions), repeat=3), key=lambda tab: score(rule_last(tab)))
    table = [best_last[o2] for o1 in range(3) for o2 in range(3)]  # start: the last-inspection rule
    current = score(rule_last_two(table))
    for _ in range(4):  # coordinate ascent over the 9 entries
        improved = False
        for i, a in itertools.product(range(9), range(n_actions)):
            if a == table[i]:
                continue
            trial = table.copy()
            trial[i] = a
            value = score(rule_last_two(trial))
            if value > current + 1e-9:
                table, current, improved = trial, value, True
        if not improved:
            break
    best_periodic = max(((k, a) for k in range(1, 31) for a in range(1, n_actions)),
                        key=lambda ka: score(periodic(*ka)))
    return {"last": list(best_last), "last_two": table, "periodic": list(best_periodic)}


# ------------------------------------------------------------------------------ report
def paired(returns: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    diff = (returns - ref) / abs(ref.mean()) * 100
    return float(diff.mean()), float(1.96 * diff.std(ddof=1) / np.sqrt(len(diff)))


def write_report(rows: dict, ref: np.ndarray, out: Path, meta: dict) -> str:
    """The table (markdown) and ``<out>.json``, rewritten after every row."""
    lines = ["| policy | discounted return (95 % CI) | vs true PBVI (paired 95 % CI) | note |", "|---|---|---|---|"]
    summary = {}
    for name, r in rows.items():
        rel, half = paired(r["returns"], ref)
        ci = 1.96 * r["returns"].std(ddof=1) / np.sqrt(len(ref))
        summary[name] = {"mean": float(r["returns"].mean()), "ci95": float(ci), "rel_percent": rel,
                         "rel_ci95": half, "note": r["note"]}
        lines.append(f"| {name} | {r['returns'].mean():.1f} ± {ci:.1f} | {rel:+.2f} ± {half:.2f} % | {r['note']} |")
    table = "\n".join(lines)
    out.with_suffix(".md").write_text(table + "\n")
    out.with_suffix(".json").write_text(json.dumps({"rows": summary, **meta}, indent=2, default=str))
    return table


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="bridge_noisy")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--trials", type=int, default=500)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--epsilon", type=float, default=0.2)
    parser.add_argument("--missing", type=float, default=0.1)
    parser.add_argument("--eval-trials", type=int, default=2000)
    parser.add_argument("--eval-seed", type=int, default=2026)
    parser.add_argument("--tune-trials", type=int, default=500)
    parser.add_argument("--tune-seed", type=int, default=7)
    parser.add_argument("--gamma", type=float, default=0.95)
    parser.add_argument("--ensemble", type=int, default=0, help="ensemble members per fit (0: none; their kind: --fit-args ensemble_kind=...)")
    parser.add_argument("--fit-args", default="", help="extra dbmm-fit overrides, space separated")
    parser.add_argument("--solve-args", default="", help="extra dbmm-solve overrides, space separated")
    parser.add_argument("--skip-fit", action="store_true", help="reuse existing records and fit dirs")
    parser.add_argument("--policy", action="append", default=[], metavar="NAME=DIR")
    parser.add_argument("--work", default="runs/decisions")
    parser.add_argument("--out", default=None, help="output prefix (default docs/figures/decisions_<env>_records)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    work = Path(args.work) / args.env
    out = Path(args.out or f"docs/figures/decisions_{args.env}_records")
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    common = dict(env_name=args.env, trials=args.eval_trials, seed=args.eval_seed, gamma=args.gamma)
    rows: dict[str, dict] = {}

    # the reference: the true model's PBVI policy, acting through recommend like the others
    true_dir = work / "true_solve"
    if not (true_dir / "policy.pt").is_file():
        run_app("dbmm_rl.decisions.solve", f"env={args.env}", f"gamma={args.gamma}", f"hydra.run.dir={true_dir}")
    bounds = json.loads((true_dir / "solution.json").read_text())
    start = time.perf_counter()
    ref = act_online(decide=recommender(load_policy(true_dir)), **common)
    rows["true model, PBVI"] = {"returns": ref, "note": f"bounds [{bounds['lower']:.1f}, {bounds['upper']:.1f}], "
                                f"{time.perf_counter() - start:.0f} s online"}
    tuned = tune_heuristics(args.env, args.tune_trials, args.tune_seed, args.gamma)
    rows["best last-inspection rule"] = {"returns": act_online(decide=rule_last(tuned["last"]), **common),
                                         "note": f"action by o_t: {tuned['last']}"}
    rows["best last-two-inspections rule"] = {"returns": act_online(decide=rule_last_two(tuned["last_two"]), **common),
                                              "note": f"action by (o_t-1, o_t): {tuned['last_two']}"}
    k, a = tuned["periodic"]
    rows["best periodic"] = {"returns": act_online(decide=periodic(k, a), **common), "note": f"action {a} every {k}"}
    for item in args.policy:
        name, _, path = item.partition("=")
        rows[name] = {"returns": act_online(decide=recommender(load_policy(path)), **common), "note": path}

    timings = {}
    write_report(rows, ref, out, {"tuned": tuned, "args": vars(args)})
    print(f"references done, {time.perf_counter() - t0:.0f} s", flush=True)
    for seed in args.seeds:
        seed_dir = work / f"seed{seed}"
        seed_dir.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        data = seed_dir / "records.csv"
        if args.skip_fit and (seed_dir / "fit" / "model.pt").is_file():
            fit_seconds = float(json.loads((seed_dir / "fit" / "summary.json").read_text()).get("wall_seconds", 0))
        else:
            write_table(export_records(args.env, args.trials, args.steps, seed, args.epsilon, args.missing), data)
            fit_seconds = run_app("dbmm_rl.records.fit", f"data={data}", f"seed={seed}", "progress=false",
                                  f"ensemble={args.ensemble}", f"hydra.run.dir={seed_dir / 'fit'}",
                                  *args.fit_args.split())
        solve_seconds = run_app("dbmm_rl.decisions.solve", f"run={seed_dir / 'fit'}", f"gamma={args.gamma}",
                                f"hydra.run.dir={seed_dir / 'solve'}", *args.solve_args.split())
        start_rec = time.perf_counter()
        policy = load_policy(seed_dir / "solve")
        recommend(policy, data)  # the path's last stage: the next action for every trial of the records
        rec_seconds = time.perf_counter() - start_rec
        timings[seed] = {"fit": fit_seconds, "solve": solve_seconds, "recommend_records": rec_seconds,
                         "path": time.perf_counter() - start}
        solution = json.loads((seed_dir / "solve" / "solution.json").read_text())
        rows[f"records seed {seed}: PBVI on the fit"] = {
            "returns": act_online(decide=recommender(policy), **common),
            "note": f"K={policy.n_states}, bounds [{solution['lower']:.1f}, {solution['upper']:.1f}]; "
                    f"fit {fit_seconds:.0f} s, solve {solution_seconds(solution, solve_seconds):.0f} s"}
        write_report(rows, ref, out, {"tuned": tuned, "timings": timings, "args": vars(args)})
        print(f"seed {seed}: {timings[seed]}", flush=True)
        robust = seed_dir / "solve" / "robust"
        if (robust / "policy.pt").is_file():
            rows[f"records seed {seed}: ensemble-robust"] = {
                "returns": act_online(decide=recommender(load_policy(robust)), **common), "note": str(robust)}

    table = write_report(rows, ref, out, {"tuned": tuned, "timings": timings, "args": vars(args)})
    print(table)
    print(f"\n{args.eval_trials} trials, env seed {args.eval_seed}, γ = {args.gamma}; path timings {timings}; "
          f"total {time.perf_counter() - t0:.0f} s")


def solution_seconds(solution: dict, wall: float) -> float:
    return float(solution.get("seconds", wall))


if __name__ == "__main__":
    main()
