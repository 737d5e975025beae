"""Behaviour policies: distributions (chi-square / KS), ε-mixture rates, shapes, seeding."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, Composite

from dbmm_rl.training.policies import EpsilonDoNothingPolicy, UniformRandomPolicy
from envs.bridge import BridgeMaintenanceEnv
from envs.continuous import ContinuousMaintenanceEnv

N = 40000


def _td(n=N):
    return TensorDict({}, batch_size=[n])


def test_uniform_categorical_frequencies():
    policy = UniformRandomPolicy(Categorical(4, shape=(N,)), seed=0)
    action = policy(_td())["action"]
    assert action.shape == (N,) and action.dtype == torch.int64
    counts = torch.bincount(action, minlength=4).numpy()
    assert counts.size == 4
    assert stats.chisquare(counts).pvalue > 1e-4


def test_uniform_bounded_is_uniform_on_low_high():
    spec = Bounded(-2.0, 3.0, shape=(N, 1), dtype=torch.float32)
    action = UniformRandomPolicy(spec, seed=0)(_td())["action"]
    assert action.shape == (N, 1) and action.dtype == torch.float32
    assert action.min() >= -2.0 and action.max() <= 3.0
    assert stats.kstest(action.double().numpy().ravel(), "uniform", args=(-2.0, 5.0)).pvalue > 1e-4


@pytest.mark.parametrize("epsilon", [0.2, 0.7])
def test_epsilon_do_nothing_discrete_rates(epsilon):
    policy = EpsilonDoNothingPolicy(Categorical(4, shape=(N,)), epsilon=epsilon, do_nothing=0, seed=1)
    action = policy(_td())["action"]
    counts = torch.bincount(action, minlength=4).numpy()
    # Action 0 has probability 1 − ε + ε/4; each other action ε/4.
    probs = np.array([1 - epsilon + epsilon / 4] + [epsilon / 4] * 3)
    assert stats.chisquare(counts, N * probs).pvalue > 1e-4


def test_epsilon_do_nothing_continuous():
    spec = Bounded(0.0, 1.0, shape=(N, 1), dtype=torch.float32)
    action = EpsilonDoNothingPolicy(spec, epsilon=0.2, seed=2)(_td())["action"]
    zero = (action == 0).double().mean().item()
    assert abs(zero - 0.8) < 5 * math.sqrt(0.16 / N)
    random_part = action[action != 0].double().numpy()
    assert stats.kstest(random_part, "uniform").pvalue > 1e-4


def test_shapes_from_composite_and_unbatched_specs():
    env = BridgeMaintenanceEnv(batch_size=5, seed=0)
    assert UniformRandomPolicy(env.full_action_spec, seed=0)(_td(5))["action"].shape == (5,)
    assert UniformRandomPolicy(env.action_spec, seed=0)(_td(5))["action"].shape == (5,)
    # An unbatched spec is broadcast to any tensordict batch.
    unbatched = UniformRandomPolicy(Categorical(4), seed=0)
    assert unbatched(TensorDict({}, batch_size=[3, 7]))["action"].shape == (3, 7)
    cenv = ContinuousMaintenanceEnv(batch_size=5, seed=0)
    assert EpsilonDoNothingPolicy(cenv.full_action_spec, seed=0)(_td(5))["action"].shape == (5, 1)
    cont = UniformRandomPolicy(Bounded(0.0, 1.0, shape=(1,)), seed=0)
    assert cont(TensorDict({}, batch_size=[6]))["action"].shape == (6, 1)
    with pytest.raises(ValueError, match="no key"):
        UniformRandomPolicy(Composite(other=Categorical(2)))


def test_seeding():
    spec = Categorical(4, shape=(100,))
    a = UniformRandomPolicy(spec, seed=3)(_td(100))["action"]
    b = UniformRandomPolicy(spec, seed=3)(_td(100))["action"]
    c = UniformRandomPolicy(spec, seed=4)(_td(100))["action"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    e1 = EpsilonDoNothingPolicy(spec, generator=g1)(_td(100))["action"]
    e2 = EpsilonDoNothingPolicy(spec, generator=g2)(_td(100))["action"]
    assert torch.equal(e1, e2)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="epsilon"):
        EpsilonDoNothingPolicy(Categorical(4), epsilon=1.5)
    with pytest.raises(ValueError, match="do_nothing"):
        EpsilonDoNothingPolicy(Categorical(4), do_nothing=4)
    with pytest.raises(ValueError, match="do_nothing"):
        EpsilonDoNothingPolicy(Bounded(0.0, 1.0, shape=(1,)), do_nothing=2.0)


def test_usable_by_collector_and_rollout():
    env = BridgeMaintenanceEnv(batch_size=4, seed=0)
    policy = EpsilonDoNothingPolicy(env.action_spec, seed=0)
    collector = Collector(env, policy, frames_per_batch=400, total_frames=800,
                          auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and batches[0]["action"].shape == (4, 100)
    cenv = ContinuousMaintenanceEnv(batch_size=4, seed=0)
    td = cenv.rollout(10, UniformRandomPolicy(cenv.action_spec, seed=0))
    assert td["action"].shape == (4, 10, 1)
