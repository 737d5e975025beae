"""``dbmm-solve``: bound the optimal discounted value of a benchmark and save the PBVI policy.

``dbmm-solve env=bridge gamma=0.95 hydra.run.dir=DIR`` prints and writes ``DIR/solution.json``
(``lower``, ``upper``, ``gamma``, ``belief``: the bounds at the env's initial belief before
o_0, averaged over o_0) and ``DIR/policy.pt`` (the alpha vectors; load them with
:func:`dbmm_rl.decisions.solver.load_solution` to act on the exact belief ``bayes_belief``).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from dbmm_rl.benchmarks.registry import BENCHMARKS
from dbmm_rl.decisions.solver import PBVIConfig, pomdp_arrays, save_solution, solve_pomdp
from dbmm_rl.training.config import CONF_DIR, CONF_PATH  # noqa: F401  (CONF_DIR: for initialize_config_dir)

SOLVABLE_ENVS = ("bridge", "bridge_noisy")


@dataclasses.dataclass
class SolveConfig:
    """Schema of ``conf/solve.yaml``."""

    # the benchmark group conf/env/<name>.yaml (shared with dbmm-train); only env.name is read
    env: Any = None
    # set by the env group for dbmm-train (an env file may retune them); unused here
    model: Any = None
    loss: Any = None
    optim: Any = None
    loop: Any = None
    gamma: float = 0.95
    pbvi: PBVIConfig = dataclasses.field(default_factory=PBVIConfig)
    seed: int = 0


ConfigStore.instance().store(name="solve_schema", node=SolveConfig)


def make_env(name: str, batch_size: int = 1, seed: int = 0):
    """The registered benchmark env ``name``."""
    if name not in BENCHMARKS:
        raise ValueError(f"env: expected one of {tuple(BENCHMARKS)}, got {name!r}")
    return BENCHMARKS[name].make_env(batch_size, seed=seed)


def solve(cfg: DictConfig, run_dir: str | Path) -> dict:
    """Solve ``cfg.env`` and write the solution into ``run_dir``; returns the summary."""
    name = cfg.env.name
    if name not in SOLVABLE_ENVS:
        raise ValueError(f"env: the solver supports {SOLVABLE_ENVS} (finite observations); got {name!r}. "
                         "The railway's observations are continuous and depend on the previous one "
                         "(see docs/decisions.md)")
    pbvi = PBVIConfig(**OmegaConf.to_container(cfg.pbvi))
    env = make_env(name, seed=cfg.seed)
    arrays = pomdp_arrays(env)
    solution = solve_pomdp(arrays, float(cfg.gamma), pbvi)
    save_solution(solution, run_dir, horizon=env.horizon, costs=f"the {name} benchmark's own rewards",
                  model=name, benchmark=name, extra={"env": name})
    return json.loads((Path(run_dir) / "solution.json").read_text())


@hydra.main(config_path=CONF_PATH, config_name="solve", version_base=None)
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-solve``, ``python -m dbmm_rl.decisions.solve``)."""
    from hydra.core.hydra_config import HydraConfig

    try:
        summary = solve(cfg, HydraConfig.get().runtime.output_dir)
    except ValueError as err:
        raise SystemExit(f"dbmm-solve: {err}") from None
    print(json.dumps({k: summary[k] for k in ("lower", "upper", "gap", "gamma", "seconds")}))


if __name__ == "__main__":
    main()
