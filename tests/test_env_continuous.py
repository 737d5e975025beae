"""Continuous maintenance env: one-step moments against the closed form (written here in
NumPy from the equations in docs/benchmarks.md), observation noise, reward, seeding, resets, API."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from dbmm_rl.training.policies import UniformRandomPolicy
from envs.continuous import ContinuousMaintenanceEnv, ContinuousMaintenanceModel
from envs.models import ContinuousPOMDP


def closed_form(s, a):
    """docs/benchmarks.md: N((1−a)·m_d(s) + 0.96a, sqrt(((1−a)σ_d(s))² + (0.02a)²)), float64."""
    s, a = np.asarray(s, np.float64), np.asarray(a, np.float64)
    m_d = np.maximum(0.0, s - 0.5 * np.exp(-5 * s) - 0.1)
    sd_d = 0.5 * (np.maximum(0.0, s) - np.maximum(0.0, m_d)) + 0.02
    return (1 - a) * m_d + 0.96 * a, np.sqrt(((1 - a) * sd_d) ** 2 + (0.02 * a) ** 2)


@pytest.fixture(scope="module")
def rollout():
    env = ContinuousMaintenanceEnv(batch_size=1024, seed=0, ground_truth=True)
    return env.rollout(100, UniformRandomPolicy(env.action_spec, seed=1), break_when_any_done=False)


def test_check_env_specs_and_keys():
    env = ContinuousMaintenanceEnv(batch_size=4, seed=0, ground_truth=True)
    check_env_specs(env)
    assert env.horizon == 100 and env.ground_truth_keys == ("state",)
    assert isinstance(env.model, ContinuousPOMDP)
    td = env.reset()
    for key in ("observation", "state"):
        assert td[key].dtype == torch.float32 and td[key].shape == (4, 1)
    assert env.action_spec.shape == (4, 1) and env.action_spec.dtype == torch.float32
    assert "exact_belief" not in td.keys()


def test_model_moments_closed_form_values():
    model = ContinuousMaintenanceModel()
    s = torch.tensor([[1.0], [0.5], [0.05], [-0.2], [1.3]])
    for a in (0.0, 0.3, 1.0):
        mean, std = model.transition_mean_std(s, torch.full_like(s, a))
        ref_mean, ref_std = closed_form(s.numpy(), a)
        np.testing.assert_allclose(mean.numpy(), ref_mean, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(std.numpy(), ref_std, rtol=1e-6, atol=1e-7)
    # Hand-checked values: s = 1, a = 0 → mean 0.9 − 0.5e⁻⁵, std 0.5·(1 − mean) + 0.02.
    mean, std = model.transition_mean_std(torch.tensor([1.0]), torch.tensor([0.0]))
    assert math.isclose(mean.item(), 0.9 - 0.5 * math.exp(-5), rel_tol=1e-6)
    assert math.isclose(std.item(), 0.5 * (0.1 + 0.5 * math.exp(-5)) + 0.02, rel_tol=1e-5)


def test_reset_distribution():
    env = ContinuousMaintenanceEnv(batch_size=20000, seed=2, ground_truth=True)
    td = env.reset()
    s0 = td["state"].double()
    assert abs(s0.mean().item() - 1.0) < 5 * 1e-5 / math.sqrt(20000)
    assert abs(s0.std().item() / 1e-5 - 1.0) < 0.05
    # o_0 ~ N(s_0, (0.05·e^{s_0})²) is emitted at reset.
    z = (td["observation"].double() - s0) / (0.05 * torch.exp(s0))
    assert abs(z.mean().item()) < 5 / math.sqrt(20000) and abs(z.std().item() - 1) < 0.03


@pytest.mark.parametrize("a", [0.0, 0.5, 1.0])
def test_one_step_mean_std_fixed_action(a):
    n = 40000
    env = ContinuousMaintenanceEnv(batch_size=n, seed=3, ground_truth=True)
    td0 = env.reset()
    nxt = env.step(TensorDict({"action": torch.full((n, 1), a)}, [n]))["next"]
    mean, std = closed_form(td0["state"].numpy(), a)
    s1 = nxt["state"].double().numpy()
    # Sample mean/std vs closed form, tolerance from their standard errors.
    assert abs(s1.mean() - mean.mean()) < 5 * std.mean() / math.sqrt(n)
    assert abs(s1.std() / std.mean() - 1) < 5 / math.sqrt(2 * n)


def test_transitions_standardise_to_normal(rollout):
    """Over all 102 400 random-action transitions: (s' − mean(s, a)) / std(s, a) ~ N(0, 1)."""
    mean, std = closed_form(rollout["state"].numpy(), rollout["action"].numpy())
    z = ((rollout["next", "state"].double().numpy() - mean) / std).ravel()
    n = z.size
    assert abs(z.mean()) < 5 / math.sqrt(n)
    assert abs(z.std() - 1) < 5 / math.sqrt(2 * n)
    assert stats.kstest(z, "norm").pvalue > 1e-4
    # Non-trivial coverage: the state visits the clamped region near zero and the repair level.
    s = rollout["state"].numpy()
    assert s.min() < 0.3 and s.max() > 0.95


def test_observation_std_is_005_exp_s(rollout):
    s = rollout["next", "state"].double().numpy().ravel()
    o = rollout["next", "observation"].double().numpy().ravel()
    z = (o - s) / (0.05 * np.exp(s))
    assert abs(z.mean()) < 5 / math.sqrt(z.size) and abs(z.std() - 1) < 5 / math.sqrt(2 * z.size)
    assert stats.kstest(z, "norm").pvalue > 1e-4
    # And state-dependent (not a constant std): per state bin the residual sd tracks 0.05·e^s.
    bins = np.quantile(s, [0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (s >= lo) & (s < hi)
        expected = np.sqrt(np.mean((0.05 * np.exp(s[sel])) ** 2))
        assert abs(np.std(o[sel] - s[sel]) / expected - 1) < 5 / math.sqrt(2 * sel.sum())


def test_obs_loglik_is_gaussian_density():
    model = ContinuousMaintenanceModel()
    s = torch.tensor([[0.2], [0.9]])
    o = torch.tensor([[0.1], [1.2]])
    expected = stats.norm.logpdf(o.numpy(), s.numpy(), 0.05 * np.exp(s.numpy()))
    np.testing.assert_allclose(model.obs_loglik(o, s).numpy(), expected, rtol=1e-5)
    np.testing.assert_allclose(model.obs_std(s).numpy(), 0.05 * np.exp(s.numpy()), rtol=1e-6)


def test_reward_values(rollout):
    s = rollout["state"].double().numpy()
    a = rollout["action"].double().numpy()
    expected = -1000 * (1 - np.clip(s, 0, 1)) - 500 * a**2
    np.testing.assert_allclose(rollout["next", "reward"].numpy(), expected, rtol=1e-5, atol=1e-3)


def test_horizon_truncates(rollout):
    truncated = rollout["next", "truncated"].squeeze(-1)
    assert truncated[:, -1].all() and not truncated[:, :-1].any()
    assert not rollout["next", "terminated"].any()


def test_seeding():
    def run(seed):
        env = ContinuousMaintenanceEnv(batch_size=32, seed=seed, ground_truth=True)
        return env.rollout(20, UniformRandomPolicy(env.action_spec, seed=0), break_when_any_done=False)

    a, b, c = run(5), run(5), run(6)
    assert (a == b).all()
    assert not torch.equal(a["next", "state"], c["next", "state"])


def test_partial_reset():
    env = ContinuousMaintenanceEnv(batch_size=4, seed=0, ground_truth=True)
    env.reset()
    for _ in range(20):
        td = env.step(TensorDict({"action": torch.zeros(4, 1)}, [4]))
    before = td["next"].clone()
    request = before.clone()
    request["_reset"] = torch.tensor([[False], [True], [False], [True]])
    after = env.reset(request)
    for key in ("state", "observation", "step_count"):
        assert torch.equal(after[key][[0, 2]], before[key][[0, 2]])
    assert torch.allclose(after["state"][[1, 3]], torch.ones(2, 1), atol=1e-4)
    assert (before["state"][[1, 3]] < 0.5).all()  # 20 do-nothing steps really did deteriorate
    assert (after["step_count"][[1, 3]] == 0).all()


@pytest.mark.parametrize(
    "action",
    [torch.full((4, 1), 1.5), torch.full((4, 1), -0.1), torch.full((4, 1), float("nan")),
     torch.zeros(4, 1, dtype=torch.float64), torch.zeros(4), torch.zeros(4, 1, dtype=torch.int64)],
)
def test_bad_actions_raise(action):
    env = ContinuousMaintenanceEnv(batch_size=4, seed=0, ground_truth=True)
    env.reset()
    with pytest.raises(ValueError, match="'action'.*expected.*Bounded"):
        env.step(TensorDict({"action": action}, [4]))


def test_device_respected():
    env = ContinuousMaintenanceEnv(batch_size=4, seed=0, device="cpu", ground_truth=True)
    td = env.rollout(3, UniformRandomPolicy(env.action_spec, seed=0))
    assert env.device == torch.device("cpu")
    assert all(v.device == torch.device("cpu") for v in td.values(True, True))
