"""Env speed benchmark: bridge env (with its exact belief) at batch 4096, 100 steps.

Measures env steps per second (batch × steps / wall time) for
  * ``rollout``: ``env.rollout(100, policy, break_when_any_done=False)`` with the uniform
    random policy (everything TorchRL does per step included);
  * ``bare_step``: a loop calling the env's ``_step`` directly (the physics + Bayes update
    alone), to separate TorchRL's overhead.
Prints one JSON line (wall-clock figures, and figures per second of this process's CPU time,
which are what an idle machine gives when other jobs share the cores). Target: ≥ 1 000 000 env steps/s on 2 cores.

    python experiments/bench_env.py [--batch 4096] [--steps 100] [--repeats 5] [--threads 1]
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass


@dataclass
class BenchConfig:
    batch: int = 4096
    steps: int = 100
    repeats: int = 5  # best of N: the machine is shared, the minimum is the least disturbed run
    # 1 thread: the per-step tensors are tiny ([4096, 5]), so intra-op threading only adds
    # synchronisation; on a loaded 2-core machine 2 threads measured ~30x slower (spin-waits).
    threads: int = 1
    seed: int = 0


def main(cfg: BenchConfig) -> dict:
    import torch
    from tensordict import TensorDict

    from dbmm_rl.training.policies import UniformRandomPolicy
    from envs.bridge import BridgeMaintenanceEnv

    torch.set_num_threads(cfg.threads)
    env = BridgeMaintenanceEnv(batch_size=cfg.batch, seed=cfg.seed, ground_truth=True)  # with its exact belief
    policy = UniformRandomPolicy(env.action_spec, seed=cfg.seed)
    env.rollout(3, policy, break_when_any_done=False)  # warm-up

    rollout_times, rollout_cpu = [], []
    for _ in range(cfg.repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        td = env.rollout(cfg.steps, policy, break_when_any_done=False)
        rollout_times.append(time.perf_counter() - start)
        rollout_cpu.append(time.process_time() - start_cpu)
    assert td["next", "exact_belief"].shape == (cfg.batch, cfg.steps, env.n_states)

    bare_times, bare_cpu = [], []
    for _ in range(cfg.repeats):
        env.reset()
        start, start_cpu = time.perf_counter(), time.process_time()
        for _ in range(cfg.steps):
            env._step(policy(TensorDict({}, batch_size=env.batch_size)))
        bare_times.append(time.perf_counter() - start)
        bare_cpu.append(time.process_time() - start_cpu)

    frames = cfg.batch * cfg.steps
    result = {
        "env": "BridgeMaintenanceEnv",
        **asdict(cfg),
        "rollout_steps_per_s": round(frames / min(rollout_times)),
        "rollout_steps_per_s_median": round(frames / sorted(rollout_times)[len(rollout_times) // 2]),
        "bare_step_steps_per_s": round(frames / min(bare_times)),
        # Frames per second of this process's CPU time: with 1 thread, what an otherwise idle
        # machine would give; robust to other jobs competing for the cores.
        "rollout_steps_per_cpu_s": round(frames / min(rollout_cpu)),
        "bare_step_steps_per_cpu_s": round(frames / min(bare_cpu)),
        "rollout_s": round(min(rollout_times), 4),
        "bare_step_s": round(min(bare_times), 4),
        "torch_threads": torch.get_num_threads(),
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = BenchConfig()
    for name, value in asdict(defaults).items():
        parser.add_argument(f"--{name}", type=type(value), default=value)
    main(BenchConfig(**vars(parser.parse_args())))
