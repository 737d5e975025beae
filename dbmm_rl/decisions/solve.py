"""``dbmm-solve``: bound the optimal discounted value of a known POMDP and save the PBVI policy.

Two sources of the POMDP:

* ``dbmm-solve env=bridge_noisy gamma=0.95 hydra.run.dir=DIR`` — a benchmark, with its own
  rewards;
* ``dbmm-solve run=FIT_DIR [costs=costs.yaml] gamma=0.95 hydra.run.dir=DIR`` — the model
  ``dbmm-fit`` learned from records (its transition matrices, categorical κ and initial belief,
  in ``learned_model.json``'s state order), with the rewards of the fit's reward model (fitted
  from the records' ``reward`` column) or of the cost file (which takes precedence). Without
  either it is an error: a benchmark's rewards are never used for a learned model.

Writes ``DIR/solution.json`` (``lower``, ``upper``, ``gap`` = relative gap, ``gamma``,
``horizon``, ``n_alpha``, ``seconds``, ``costs``, ``model``, the solver's statistics and, by
default, the exact values of the rule baselines, ``heuristics``) and ``DIR/policy.pt`` (the
alpha vectors; see :func:`~dbmm_rl.decisions.solver.save_solution`).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from dbmm_rl.benchmarks.registry import BENCHMARKS
from dbmm_rl.common.app import hydra_app
from dbmm_rl.common.config import ConfigError, schema_field, validate_schema
from dbmm_rl.common.errors import UserError
from dbmm_rl.decisions.heuristics import best_heuristics
from dbmm_rl.decisions.solver import (
    PBVIConfig,
    evaluate_alpha_policy,
    learned_pomdp_arrays,
    mixture_arrays,
    pomdp_arrays,
    save_solution,
    solve_pomdp,
)
from dbmm_rl.records.ensemble import POSTERIOR_MEAN_DIR
from dbmm_rl.training.config import CONF_DIR, CONF_PATH  # noqa: F401  (CONF_DIR: for initialize_config_dir)

SOLVABLE_ENVS = ("bridge", "bridge_noisy")


@dataclasses.dataclass
class EnsembleConfig:
    """What ``dbmm-solve run=FIT_DIR`` does when FIT_DIR holds ``members/<i>/`` (``dbmm-fit ensemble=N``).

    Attributes:
        evaluate: the single-fit policy's value under every member (Monte Carlo).
        robust: also solve a policy robust across the members into ``DIR/robust/`` and evaluate
            it under every member: PBVI on the posterior-mean model for posterior members
            (``ensemble.json`` of kind ``posterior``, ``posterior_mean/`` beside them), else PBVI
            over the members' mixture (joint (member, state) belief).
        member_policies: each member's own policy into ``DIR/members/<i>/`` (for agreement counts).
        trials, steps: Monte-Carlo trials and steps per evaluation.
        robust_seconds: time limit of the mixture's heuristic-search trials (the posterior-mean
            model is solved with ``pbvi`` as it stands).
    """

    evaluate: bool = True
    robust: bool = True
    member_policies: bool = True
    trials: int = 2000
    steps: int = 200
    robust_seconds: float = 30.0


@dataclasses.dataclass
class SolveConfig:
    """Schema of ``conf/solve.yaml``."""

    # the benchmark group conf/env/<name>.yaml (shared with dbmm-train); only env.name is read,
    # and only without run=
    env: Any = None
    # set by the env group for dbmm-train (an env file may retune them); unused here
    model: Any = None
    loss: Any = None
    optim: Any = None
    loop: Any = None
    # a dbmm-fit run dir (or its model.pt): solve the learned model instead of a benchmark
    run: str | None = None
    # a cost file (docs/decisions.md, "Costs in your terms"); with run= only
    costs: str | None = None
    gamma: float = schema_field(0.95, low=0.0, high=1.0, low_open=True, high_open=True)
    # recorded in solution.json (the bounds are for the infinite discounted horizon); null: the
    # benchmark's own horizon, or none for a learned model
    horizon: int | None = None
    pbvi: PBVIConfig = dataclasses.field(default_factory=PBVIConfig)
    # evaluate the rule baselines exactly (best rule on the last / last two inspections, best
    # periodic policy) and the fully observed MDP; written to solution.json["heuristics"]
    heuristics: bool = True
    ensemble: EnsembleConfig = dataclasses.field(default_factory=EnsembleConfig)
    seed: int = schema_field(0, low=0)


ConfigStore.instance().store(name="solve_schema", node=SolveConfig)


def make_env(name: str, batch_size: int = 1, seed: int = 0):
    """The registered benchmark env ``name``."""
    if name not in BENCHMARKS:
        raise UserError(f"env: expected one of {tuple(BENCHMARKS)}, got {name!r}")
    return BENCHMARKS[name].make_env(batch_size, seed=seed)


def heuristics_summary(arrays, gamma: float, lower: float) -> dict:
    """:func:`~dbmm_rl.decisions.heuristics.best_heuristics` with each value's ``loss`` against the
    solver's lower bound, ``(lower − value) / |lower|`` (negative: better than the bound, as the MDP)."""
    start = time.perf_counter()
    out = best_heuristics(arrays, gamma)
    for entry in out.values():
        entry["loss"] = (lower - entry["value"]) / abs(lower)
    out["seconds"] = time.perf_counter() - start
    return out


def model_file(run: str | Path) -> Path:
    """The model file of a ``dbmm-fit`` run dir (or the file itself); ``UserError`` if absent."""
    path = Path(run)
    if path.is_dir():
        path = path / "model.pt"
    if not path.is_file():
        raise UserError(f"run: no fitted model at {path} (expected a dbmm-fit run dir holding model.pt)")
    return path


def fitted_reward_model(dbmm, path: Path) -> np.ndarray | None:
    """The reward model ``R[a, k]`` stored with a fit (learned_model.json's order), or None."""
    entry = (getattr(dbmm, "meta", None) or {}).get("reward_model")
    learned = path.parent / "learned_model.json"
    if entry is None and learned.is_file():
        entry = json.loads(learned.read_text()).get("reward_model")
    if isinstance(entry, dict):
        entry = entry.get("table")
    return None if entry is None else np.asarray(entry, dtype=np.float64)


def learned_problem(run: str | Path, costs: str | None):
    """``(arrays, model path, costs description)`` of the fitted model at ``run``."""
    from dbmm_rl.decisions.costs import describe_costs, load_costs, reward_table
    from dbmm_rl.records.io import load_model

    path = model_file(run)
    try:
        dbmm = load_model(path)
    except UserError:
        raise
    except ValueError as err:
        raise UserError(f"run: {err}") from None
    arrays = learned_pomdp_arrays(dbmm, reward=None)
    if costs is not None:
        reward = reward_table(load_costs(costs), arrays.n_actions, arrays.n_states, arrays.observation[0],
                              where=f"costs {costs}")
        source = describe_costs(costs)
    else:
        reward = fitted_reward_model(dbmm, path)
        if reward is None:
            raise UserError(f"run: the fit at {path.parent} has no reward model (its records had no 'reward' "
                            "column) and no costs= was given; give costs=FILE (docs/decisions.md, "
                            "\"Costs in your terms\")")
        source = f"the reward model fitted from the records' reward column ({path.parent / 'learned_model.json'})"
    return dataclasses.replace(arrays, reward=reward), path, source


def solve(cfg: DictConfig, run_dir: str | Path) -> dict:
    """Solve the benchmark ``cfg.env`` or the fit ``cfg.run`` into ``run_dir``; returns the summary."""
    validate_schema(SolveConfig, cfg)  # keys, types, ranges (ConfigError naming the key)
    pbvi = PBVIConfig(**OmegaConf.to_container(cfg.pbvi))
    gamma = float(cfg.gamma)
    if cfg.get("run") is not None:
        arrays, path, source = learned_problem(cfg.run, cfg.get("costs"))
        meta = {"horizon": cfg.get("horizon"), "costs": source, "model": str(path.resolve()),
                "model_path": str(path), "benchmark": None}
        extra: dict = {"run": str(Path(cfg.run).resolve())}
    else:
        if cfg.get("costs") is not None:
            raise UserError("costs: a cost file is for a learned model (run=FIT_DIR); a benchmark has its own rewards")
        name = cfg.env.name
        if name not in SOLVABLE_ENVS:
            raise ConfigError(f"env: the solver supports {SOLVABLE_ENVS} (finite observations); got {name!r}. "
                            "The railway's observations are continuous and depend on the previous one "
                            "(see docs/decisions.md)")
        env = make_env(name, seed=cfg.seed)
        arrays = pomdp_arrays(env)
        meta = {"horizon": cfg.get("horizon") or env.horizon, "costs": f"the {name} benchmark's own rewards",
                "model": name, "model_path": None, "benchmark": name}
        extra = {"env": name}
    solution = solve_pomdp(arrays, gamma, pbvi)
    if cfg.heuristics:
        extra["heuristics"] = heuristics_summary(arrays, gamma, solution.lower)
    if cfg.get("run") is not None and member_dirs(cfg.run):
        extra["ensemble"] = solve_ensemble(cfg, arrays, solution, Path(run_dir), pbvi)
    save_solution(solution, run_dir, extra=extra, **meta)
    return json.loads((Path(run_dir) / "solution.json").read_text())


def member_dirs(run: str | Path) -> list[Path]:
    """The members ``members/<i>/`` of an ensemble fit dir, in index order (empty for a single fit)."""
    root = Path(run)
    root = root if root.is_dir() else root.parent
    members = root / "members"
    if not members.is_dir():
        return []
    dirs = [d for d in members.iterdir() if d.is_dir() and (d / "model.pt").is_file()]
    return sorted(dirs, key=lambda d: (not d.name.isdigit(), int(d.name) if d.name.isdigit() else 0, d.name))


def _values(worlds, belief_model, alphas, actions, gamma, cfg) -> dict:
    runs = [evaluate_alpha_policy(w, belief_model, alphas, actions, gamma, cfg.ensemble.trials, cfg.ensemble.steps,
                                  seed=cfg.seed + i) for i, w in enumerate(worlds)]
    values = [v for v, _ in runs]
    return {"values": values, "standard_errors": [se for _, se in runs], "mean": float(np.mean(values)),
            "worst": float(np.min(values)), "worst_member": int(np.argmin(values))}


def solve_ensemble(cfg, arrays, solution, run_dir: Path, pbvi: PBVIConfig) -> dict:
    """Values of the single-fit policy under every member; the members' own policies; a policy
    robust across them (PBVI on the posterior-mean model of posterior draws, else over the
    members' mixture). Returns the ``ensemble`` entry of solution.json."""
    gamma = float(cfg.gamma)
    dirs = member_dirs(cfg.run)
    problems = [learned_problem(d, cfg.get("costs")) for d in dirs]
    worlds = [p[0] for p in problems]
    out: dict = {"members": [str(p[1].resolve()) for p in problems],
                 "note": "values: Monte-Carlo discounted returns over 'steps' steps in each member model"}
    if cfg.ensemble.evaluate:
        out["single_fit_policy"] = _values(worlds, arrays, solution.alphas, solution.actions, gamma, cfg)
    member_uppers = []
    # the robust policy names the members' own policies (relative to its dir) for recommend's 'agree'
    voters = {"member_policies": [f"../members/{d.name}" for d in dirs]} if cfg.ensemble.member_policies else {}
    if cfg.ensemble.member_policies:
        for d, (member_arrays, path, source) in zip(dirs, problems):
            sol = solve_pomdp(member_arrays, gamma, pbvi)
            member_uppers.append(sol.upper)
            save_solution(sol, run_dir / "members" / d.name, costs=source, model=str(path.resolve()),
                          model_path=str(path), horizon=cfg.get("horizon"))
    fit_dir = Path(cfg.run) if Path(cfg.run).is_dir() else Path(cfg.run).parent
    listed = fit_dir / "ensemble.json"
    kind = json.loads(listed.read_text()).get("kind", "bootstrap") if listed.is_file() else "bootstrap"
    mean_dir = fit_dir / POSTERIOR_MEAN_DIR
    if cfg.ensemble.robust and kind == "posterior" and not (mean_dir / "model.pt").is_file():
        raise UserError(f"run: {listed} lists posterior members but {mean_dir / 'model.pt'} is missing; "
                        "expected the posterior-mean model dbmm-fit writes beside them (rerun dbmm-fit ensemble=N)")
    if cfg.ensemble.robust and kind == "posterior":
        # posterior draws: their states are the fit's, and the posterior-predictive model is one POMDP
        mean_arrays, path, source = learned_problem(mean_dir, cfg.get("costs"))
        robust = solve_pomdp(mean_arrays, gamma, pbvi)
        save_solution(robust, run_dir / "robust", costs=source, model=str(path.resolve()), model_path=str(path),
                      horizon=cfg.get("horizon"), extra={"robust": "PBVI on the posterior-mean model"},
                      policy_extra=voters)
        entry = _values(worlds, mean_arrays, robust.alphas, robust.actions, gamma, cfg)
        entry.update(method="PBVI on the posterior-mean model", model=str(path.resolve()))
    elif cfg.ensemble.robust:
        mixture = mixture_arrays(worlds)
        robust_cfg = dataclasses.replace(pbvi, max_seconds=float(cfg.ensemble.robust_seconds))
        robust = solve_pomdp(mixture, gamma, robust_cfg)
        mixture_upper = robust.upper
        if member_uppers:
            # knowing which member is right can only help: the members' mean optimum (each below its
            # upper bound) bounds the mixture's optimum too, often tighter than the mixture's own bound
            robust = dataclasses.replace(robust, upper=min(robust.upper, float(np.mean(member_uppers))))
        save_solution(robust, run_dir / "robust", costs=problems[0][2], model="mixture of the ensemble's members",
                      horizon=cfg.get("horizon"),
                      extra={"members": out["members"], "member_sizes": [w.n_states for w in worlds],
                             "state_order": "(member, state) blocks, each in its learned_model.json's order",
                             "mixture_upper": mixture_upper,
                             "members_informed_upper": float(np.mean(member_uppers)) if member_uppers else None},
                      policy_extra={"members": out["members"], "member_sizes": [w.n_states for w in worlds],
                                    "state_order": "members", **voters})
        entry = _values(worlds, mixture, robust.alphas, robust.actions, gamma, cfg)
        entry.update(method="PBVI over the members' mixture", mixture_upper=mixture_upper)
        if member_uppers:
            entry["members_informed_upper"] = float(np.mean(member_uppers))
    if cfg.ensemble.robust:
        entry.update(lower=robust.lower, upper=robust.upper,
                     gap=(robust.upper - robust.lower) / max(abs(robust.lower), 1e-12), dir=str(run_dir / "robust"))
        out["robust_policy"] = entry
    return out


@hydra_app("solve", "dbmm-solve")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-solve``, ``python -m dbmm_rl.decisions.solve``)."""
    from hydra.core.hydra_config import HydraConfig

    summary = solve(cfg, HydraConfig.get().runtime.output_dir)
    print(json.dumps({k: summary[k] for k in ("lower", "upper", "gap", "gamma", "seconds")}))


if __name__ == "__main__":
    main()
