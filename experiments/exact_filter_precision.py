"""Float32 precision of the exact filter's per-step log-likelihood, against float64.

Rolls out ``--trials`` uniform-policy trials of the bridge and railway envs, runs
``envs.inference.forward_loglik`` on the float32 model (the form every part uses: prediction on
probabilities) and, for comparison, a log-space forward pass (prediction by ``logsumexp``),
and compares both with ``forward_loglik`` on a float64 copy of the model. Prints JSON.

    python experiments/exact_filter_precision.py [--trials 500] [--seed 0]
"""
from __future__ import annotations

import argparse
import copy
import json

import torch


def log_space_loglik(model, observation, action):
    """The forward algorithm with the prediction in log-space (the alternative form)."""
    from envs.inference import bayes_update, log_predict

    batch, length = observation.shape[:2]
    log_transition = torch.log(model.transition)
    log_belief = torch.log(model.initial_belief).expand(batch, -1)
    out = []
    for t in range(length):
        if t == 0:
            log_prior = log_belief
            loglik = model.obs_loglik(observation[:, 0], None, None, torch.ones(batch, dtype=torch.bool))
        else:
            log_prior = log_predict(log_belief, log_transition, action[:, t - 1])
            loglik = model.obs_loglik(observation[:, t], observation[:, t - 1], action[:, t - 1],
                                      torch.zeros(batch, dtype=torch.bool))
        log_belief, log_evidence = bayes_update(log_prior, loglik)
        out.append(log_evidence)
    return torch.stack(out, 1)


def float64_copy(model):
    m64 = copy.copy(model)
    m64.transition = model.transition.double()
    m64.initial_belief = model.initial_belief.double()
    if hasattr(model, "observation_matrix"):  # bridge: its log-likelihood table
        m64._log_obs_by_obs = torch.log(model.observation_matrix.double()).T.contiguous()
    return m64


def measure(trials: int, seed: int) -> dict:
    from dbmm_rl.training.policies import UniformRandomPolicy
    from envs.bridge import BridgeMaintenanceEnv
    from envs.inference import forward_loglik
    from envs.railway import RailwayMaintenanceEnv

    out = {}
    for name, cls in (("bridge", BridgeMaintenanceEnv), ("railway", RailwayMaintenanceEnv)):
        env = cls(batch_size=(trials,), seed=seed)
        rollout = env.rollout(env.horizon, UniformRandomPolicy(env.action_spec, seed=seed + 1),
                              break_when_any_done=False)
        obs = torch.cat([rollout["observation"], rollout["next", "observation"][:, -1:]], 1)
        act = rollout["action"]
        reference = forward_loglik(float64_copy(env.model), obs.double() if obs.is_floating_point() else obs, act)
        for form, value in (("probability_space", forward_loglik(env.model, obs, act)),
                            ("log_space", log_space_loglik(env.model, obs, act))):
            err = value.double() - reference
            out[f"{name}_{form}"] = {"mean_abs_error": err.abs().mean().item(), "max_abs_error": err.abs().max().item(),
                                     "error_of_mean": (value.double().mean() - reference.mean()).item()}
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(json.dumps(measure(args.trials, args.seed), indent=1))
