"""``dbmm-solve``: bound the optimal discounted value of a benchmark and save the PBVI policy.

``dbmm-solve env=bridge gamma=0.95 hydra.run.dir=DIR`` prints and writes ``DIR/solution.json``
(``lower``, ``upper``, ``gamma``, ``belief``: the bounds at the env's initial belief before
o_0, averaged over o_0) and ``DIR/policy.pt`` (the alpha vectors; load them with
:func:`dbmm_rl.decisions.solver.load_solution` to act on the exact belief ``bayes_belief``).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from dbmm_rl.common.app import hydra_app
from dbmm_rl.common.config import ConfigError, schema_field, validate_schema
from dbmm_rl.decisions.solver import PBVIConfig, pomdp_arrays, save_solution, solve_pomdp
from dbmm_rl.training.config import CONF_DIR, CONF_PATH  # noqa: F401  (CONF_DIR: for initialize_config_dir)

SOLVABLE_ENVS = ("bridge",)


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
    gamma: float = schema_field(0.95, low=0.0, high=1.0, low_open=True, high_open=True)
    pbvi: PBVIConfig = dataclasses.field(default_factory=PBVIConfig)
    seed: int = schema_field(0, low=0)


ConfigStore.instance().store(name="solve_schema", node=SolveConfig)


def make_env(name: str, batch_size: int = 1, seed: int = 0):
    """The benchmark env ``name`` (``bridge`` or ``railway``)."""
    if name == "bridge":
        from envs import BridgeMaintenanceEnv

        return BridgeMaintenanceEnv(batch_size=(batch_size,), seed=seed)
    if name == "railway":
        from envs import RailwayMaintenanceEnv

        return RailwayMaintenanceEnv(batch_size=(batch_size,), seed=seed)
    raise ValueError(f"env: expected one of ('bridge', 'railway'), got {name!r}")


def solve(cfg: DictConfig, run_dir: str | Path) -> dict:
    """Solve ``cfg.env`` and write the solution into ``run_dir``; returns the summary."""
    validate_schema(SolveConfig, cfg)  # keys, types, ranges (ConfigError naming the key)
    name = cfg.env.name
    if name not in SOLVABLE_ENVS:
        raise ConfigError(f"env: the solver supports {SOLVABLE_ENVS} (finite observations); got {name!r}. "
                          "The railway's observations are continuous and depend on the previous one "
                          "(see docs/decisions.md)")
    pbvi = PBVIConfig(**OmegaConf.to_container(cfg.pbvi))
    arrays = pomdp_arrays(make_env(name, seed=cfg.seed))
    start = time.perf_counter()
    solution = solve_pomdp(arrays, float(cfg.gamma), pbvi)
    seconds = time.perf_counter() - start
    save_solution(solution, run_dir, meta={"env": name, "seconds": seconds})
    return json.loads((Path(run_dir) / "solution.json").read_text())


@hydra_app("solve", "dbmm-solve")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``dbmm-solve``, ``python -m dbmm_rl.decisions.solve``)."""
    from hydra.core.hydra_config import HydraConfig

    summary = solve(cfg, HydraConfig.get().runtime.output_dir)
    print(json.dumps({k: summary[k] for k in ("lower", "upper", "gamma", "belief", "relative_gap")}))


if __name__ == "__main__":
    main()
