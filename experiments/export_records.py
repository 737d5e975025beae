"""Export simulator trials in the record format (docs/records.md), to try dbmm-fit / dbmm-filter.

    python experiments/export_records.py env=bridge trials=500 seed=0 out=records.csv [missing=0.1]
        [steps=100] [policy=epsilon|uniform] [epsilon=0.2] [state=true]

One row per step: trial, t, action (empty on a trial's last row), observation (empty where
removed at random with probability ``missing``), reward (of that step's action), and with
``state=true`` the simulator's hidden ``state`` (ignored by the loader; for evaluation only).
Policies: ``epsilon`` = with probability ε a uniform random action, otherwise "do nothing"
(action 0), tossed per step; ``uniform``. Defaults per env: bridge ε = 0.2 and 100 steps,
continuous uniform and 100 steps, railway uniform and 50 steps.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULTS = {"bridge": {"policy": "epsilon", "steps": 100}, "bridge_noisy": {"policy": "epsilon", "steps": 100},
            "continuous": {"policy": "uniform", "steps": 100},
            "railway": {"policy": "uniform", "steps": 50}}


def make_env(name: str, n: int, seed: int):
    if name == "bridge":
        from envs.bridge import BridgeMaintenanceEnv as E
    elif name == "bridge_noisy":
        from envs.bridge import BridgeNoisyMaintenanceEnv as E
    elif name == "continuous":
        from envs.continuous import ContinuousMaintenanceEnv as E
    elif name == "railway":
        from envs.railway import RailwayMaintenanceEnv as E
    else:
        raise ValueError(f"env={name!r}: expected bridge, bridge_noisy, continuous or railway")
    return E(batch_size=(n,), seed=seed)


@torch.no_grad()
def simulate(name: str, trials: int, steps: int, seed: int, policy: str = "epsilon", epsilon: float = 0.2,
             missing: float = 0.0) -> dict[str, torch.Tensor]:
    """``state``, ``observation``, ``action``, ``reward``, ``observed`` of ``trials`` × ``steps``."""
    if not 0.0 <= missing < 1.0:
        raise ValueError(f"missing={missing!r}: expected a probability in [0, 1)")
    if policy not in ("epsilon", "uniform"):
        raise ValueError(f"policy={policy!r}: expected epsilon or uniform")
    env = make_env(name, trials, seed)
    model = env.model
    g = torch.Generator().manual_seed(seed)
    discrete = env.is_discrete
    n = trials

    def act(t):
        if discrete:
            a = torch.randint(env.n_actions, (n,), generator=g)
            if policy == "epsilon":
                a = torch.where(torch.rand(n, generator=g) < epsilon, a, torch.zeros_like(a))
            return a
        a = torch.rand(n, 1, generator=g)
        if policy == "epsilon":
            a = torch.where(torch.rand(n, 1, generator=g) < epsilon, a, torch.zeros_like(a))
        return a

    state = model.sample_initial_state((n,), g)
    if discrete:
        obs = model.sample_observation(state, None, None, torch.ones(n, dtype=torch.bool), g)
    else:
        obs = model.sample_observation(state, g)
    states, observations, actions, rewards = [], [], [], []
    for t in range(steps):
        a = act(t)
        states.append(state)
        observations.append(obs)
        actions.append(a)
        rewards.append(env._reward(state, a).reshape(n))
        if t + 1 < steps:
            state = model.sample_transition(state, a, g)
            if discrete:
                obs = model.sample_observation(state, obs, a, torch.zeros(n, dtype=torch.bool), g)
            else:
                obs = model.sample_observation(state, g)
    out = {"state": torch.stack(states, 1), "observation": torch.stack(observations, 1),
           "action": torch.stack(actions, 1), "reward": torch.stack(rewards, 1)}
    out["observed"] = torch.rand(n, steps, generator=g) >= missing
    return out


def to_dataframe(sim: dict[str, torch.Tensor], with_state: bool = False) -> pd.DataFrame:
    n, steps = sim["observed"].shape
    trial = np.repeat(np.arange(n), steps)
    t = np.tile(np.arange(steps), n)
    last = t == steps - 1
    observed = sim["observed"].numpy().reshape(-1)
    cols = {"trial": trial, "t": t}
    a = sim["action"].numpy().reshape(n * steps, -1)[:, 0]
    if np.issubdtype(a.dtype, np.integer):
        col = pd.array(a, dtype="Int64")
        col[last] = pd.NA
    else:
        col = np.where(last, np.nan, a.astype(np.float64))
    cols["action"] = col
    o = sim["observation"].numpy().reshape(n * steps, -1)
    if o.shape[1] == 1:
        if np.issubdtype(o.dtype, np.integer):
            col = pd.array(o[:, 0], dtype="Int64")
            col[~observed] = pd.NA
        else:
            col = np.where(observed, o[:, 0].astype(np.float64), np.nan)
        cols["observation"] = col
    else:
        for i in range(o.shape[1]):
            cols[f"observation_{i}"] = np.where(observed, o[:, i].astype(np.float64), np.nan)
    cols["reward"] = np.where(last, np.nan, sim["reward"].numpy().reshape(-1).astype(np.float64))
    if with_state:
        cols["state"] = sim["state"].numpy().reshape(n * steps, -1)[:, 0]
    return pd.DataFrame(cols)


def parse(argv: list[str]) -> dict[str, str]:
    args = {}
    for item in argv:
        if "=" not in item:
            raise SystemExit(f"argument {item!r}: expected key=value (see the module docstring)")
        k, v = item.split("=", 1)
        args[k] = v
    allowed = {"env", "trials", "seed", "out", "missing", "steps", "policy", "epsilon", "state"}
    unknown = set(args) - allowed
    if unknown:
        raise SystemExit(f"unknown argument(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    return args


def main(argv: list[str] | None = None) -> Path:
    from dbmm_rl.records.format import write_table

    args = parse(sys.argv[1:] if argv is None else argv)
    name = args.get("env", "bridge")
    if name not in DEFAULTS:
        raise SystemExit(f"env={name!r}: expected one of {sorted(DEFAULTS)}")
    d = DEFAULTS[name]
    sim = simulate(name, int(args.get("trials", 500)), int(args.get("steps", d["steps"])), int(args.get("seed", 0)),
                   args.get("policy", d["policy"]), float(args.get("epsilon", 0.2)), float(args.get("missing", 0.0)))
    out = Path(args.get("out", f"{name}_records.csv"))
    write_table(to_dataframe(sim, args.get("state", "false").lower() == "true"), out)
    print(f"wrote {out}: {sim['observed'].shape[0]} trials x {sim['observed'].shape[1]} steps, "
          f"{int((~sim['observed']).sum())} observations removed")
    return out


if __name__ == "__main__":
    main()
