"""Speed of the known-model reference filters (dbmm_rl.benchmarks.reference_filters).

Measures
  * ``exact_step_ms``: one :class:`ExactBayesFilter` ``_step`` on bridge data at batch 4096
    (the transform alone; the denominator of the BeliefFilter/exact-filter ratio);
  * ``exact_rollout_steps_per_s``: ``TransformedEnv(BridgeMaintenanceEnv(4096), ExactBayesFilter)``
    rollout of 100 steps, env steps per second (and the bare env for comparison);
  * ``continuous``: wall time of 500 trials × 100 steps on the continuous env
    (``TransformedEnv(ContinuousMaintenanceEnv(500), filter).rollout(100)``) for the EnKF
    (1000 members) and the particle filter (10⁴ and 10⁵ particles), minus nothing: the bare
    env's time is reported beside them (``env_only``).

The machine is shared: each figure is the best of ``repeats`` (the least disturbed run), and the
load average is recorded. Prints one JSON object (and writes it to ``--json`` if given).

    python experiments/bench_filters.py [--quick] [--json PATH] [--threads 2]

``--quick`` runs 10 continuous steps instead of 100 and scales the time by 10 (``*_s`` keys are
then estimates; ``steps`` says which).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field


@dataclass
class BenchConfig:
    bridge_batch: int = 4096
    bridge_steps: int = 100
    continuous_trials: int = 500
    continuous_steps: int = 100
    enkf_members: int = 1000
    pf_particles: tuple[int, ...] = field(default=(10_000, 100_000))
    repeats: int = 3
    threads: int = 2
    seed: int = 0


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def bench_exact(cfg: BenchConfig) -> dict:
    import torch
    from torchrl.envs import TransformedEnv

    from dbmm_rl.benchmarks.reference_filters import ExactBayesFilter
    from dbmm_rl.training.policies import UniformRandomPolicy
    from envs.bridge import BridgeMaintenanceEnv

    base = BridgeMaintenanceEnv(batch_size=cfg.bridge_batch, seed=cfg.seed)
    filt = ExactBayesFilter(base.model)
    env = TransformedEnv(base, filt)
    policy = UniformRandomPolicy(env.action_spec, seed=cfg.seed)
    td = env.reset()
    td = env.step(policy(td))
    root, nxt = td.exclude("next"), td["next"]

    def transform_steps(n=100):
        for _ in range(n):
            filt._step(root, nxt.clone(False))

    transform_steps(5)
    step_s = _best(transform_steps, cfg.repeats) / 100
    env.rollout(3, policy, break_when_any_done=False)
    with_filter = _best(lambda: env.rollout(cfg.bridge_steps, policy, break_when_any_done=False), cfg.repeats)
    bare = BridgeMaintenanceEnv(batch_size=cfg.bridge_batch, seed=cfg.seed)
    bare.rollout(3, policy, break_when_any_done=False)
    without = _best(lambda: bare.rollout(cfg.bridge_steps, policy, break_when_any_done=False), cfg.repeats)
    frames = cfg.bridge_batch * cfg.bridge_steps
    return {
        "exact_step_ms": round(step_s * 1e3, 4),
        "exact_rollout_steps_per_s": round(frames / with_filter),
        "bridge_env_rollout_steps_per_s": round(frames / without),
        "batch": cfg.bridge_batch,
        "steps": cfg.bridge_steps,
    }


def bench_continuous(cfg: BenchConfig) -> dict:
    from torchrl.envs import TransformedEnv

    from dbmm_rl.benchmarks.reference_filters import EnsembleKalmanFilter, ParticleFilter
    from dbmm_rl.training.policies import UniformRandomPolicy
    from envs.continuous import ContinuousMaintenanceEnv

    scale = 100 / cfg.continuous_steps  # report per 100-step trials

    def run(make_transform, repeats):
        base = ContinuousMaintenanceEnv(batch_size=cfg.continuous_trials, seed=cfg.seed)
        env = base if make_transform is None else TransformedEnv(base, make_transform(base.model))
        policy = UniformRandomPolicy(env.action_spec, seed=cfg.seed)
        env.rollout(2, policy, break_when_any_done=False)
        return round(_best(lambda: env.rollout(cfg.continuous_steps, policy, break_when_any_done=False),
                           repeats) * scale, 3)

    out = {"trials": cfg.continuous_trials, "steps": cfg.continuous_steps, "env_only_s": run(None, cfg.repeats)}
    out[f"enkf_{cfg.enkf_members}_s"] = run(lambda m: EnsembleKalmanFilter(m, members=cfg.enkf_members, seed=cfg.seed),
                                            cfg.repeats)
    for n in cfg.pf_particles:
        # One repeat for the big filters: minutes each, and contention only inflates the figure.
        out[f"pf_{n}_s"] = run(lambda m, n=n: ParticleFilter(m, particles=n, seed=cfg.seed), 1 if n > 10_000 else cfg.repeats)
    return out


def main(cfg: BenchConfig) -> dict:
    import tensordict
    import torch
    import torchrl

    torch.set_num_threads(cfg.threads)
    load_before = os.getloadavg()
    result = {"config": asdict(cfg), "exact_bridge": bench_exact(cfg), "continuous": bench_continuous(cfg)}
    result["machine"] = {
        "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__, "torchrl": torchrl.__version__, "tensordict": tensordict.__version__,
        "python": platform.python_version(),
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="10 continuous steps, scaled to 100")
    parser.add_argument("--json", default=None, help="also write the result to this path")
    parser.add_argument("--threads", type=int, default=BenchConfig.threads)
    parser.add_argument("--repeats", type=int, default=BenchConfig.repeats)
    args = parser.parse_args()
    config = BenchConfig(threads=args.threads, repeats=args.repeats)
    if args.quick:
        config.continuous_steps = 10
    output = main(config)
    text = json.dumps(output, indent=1)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
