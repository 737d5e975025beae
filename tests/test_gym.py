"""Gymnasium versions: registration, env checker, reset/step, ground truth in info, and that
they run the very same model code as the batched envs (identical trajectories)."""
from __future__ import annotations

import subprocess
import sys

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict

from envs.bridge import BridgeMaintenanceEnv, BridgeParams
from envs.continuous import ContinuousMaintenanceEnv, ContinuousParams
from envs.gym import GYM_IDS, MAX_EPISODE_STEPS, POMDPGymEnv, register_envs
from envs.railway import RailwayMaintenanceEnv, RailwayParams

register_envs()


def test_register_is_idempotent_and_lazy():
    register_envs()
    register_envs()
    for gym_id in GYM_IDS:
        assert gym_id in gymnasium.registry
    assert gymnasium.registry["dbmm/RailwayMaintenance-v0"].kwargs["env_class"] == "envs.railway:RailwayMaintenanceEnv"


_FRESH_MAKE = """
import sys, gymnasium
from importlib.metadata import entry_points
assert "envs" not in sys.modules
{load}
for gym_id in {gym_ids!r}:
    env = gymnasium.make({prefix!r} + gym_id)
    obs, info = env.reset(seed=0)
    print(gym_id, env.spec.max_episode_steps, "step_count" in info)
"""


@pytest.mark.parametrize("mode", ["module_prefix", "entry_point"])
def test_make_in_a_fresh_process_without_importing_envs(mode):
    """Gymnasium's module prefix works with nothing imported; the declared entry point
    (``gymnasium.envs`` group, which gymnasium < 1.0 loads itself) registers every id."""
    load = "for ep in entry_points(group='gymnasium.envs'):\n    ep.load()()" if mode == "entry_point" else ""
    script = _FRESH_MAKE.format(load=load, gym_ids=list(GYM_IDS), prefix="envs:" if mode == "module_prefix" else "")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:3] == [f"{gym_id} {MAX_EPISODE_STEPS[gym_id]} True" for gym_id in GYM_IDS]


def test_max_episode_steps_is_the_horizon():
    horizons = {"dbmm/BridgeMaintenance-v0": BridgeParams().horizon,
                "dbmm/ContinuousMaintenance-v0": ContinuousParams().horizon,
                "dbmm/RailwayMaintenance-v0": RailwayParams().horizon}
    assert MAX_EPISODE_STEPS == horizons
    for gym_id, horizon in horizons.items():
        assert gymnasium.spec(gym_id).max_episode_steps == horizon
        assert gymnasium.make(gym_id).unwrapped.horizon == horizon


# The continuous benchmark observes the state plus Gaussian noise and the railway a Student-t
# process truncated above only, so their observation spaces are unbounded (Box(-inf, inf)) by
# nature; gymnasium's checker warns about every infinite bound, which here is the true space.
@pytest.mark.filterwarnings("ignore:.*A Box observation space (minimum|maximum) value is -?infinity:UserWarning")
@pytest.mark.parametrize("gym_id", list(GYM_IDS))
def test_env_checker_and_episode(gym_id):
    env = gymnasium.make(gym_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info == {"step_count": 0}
    horizon = MAX_EPISODE_STEPS[gym_id]
    for t in range(horizon):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and isinstance(reward, float)
        assert not terminated and truncated == (t == horizon - 1)
    assert info["step_count"] == horizon


def test_ground_truth_is_opt_in():
    """By default ``info`` holds only the step count, on reset and on every step; the hidden state
    and the exact belief come with ``ground_truth=True`` (as for the TorchRL envs)."""
    for gym_id in GYM_IDS:
        env = gymnasium.make(gym_id)
        _, info = env.reset(seed=0)
        assert info == {"step_count": 0}
        *_, info = env.step(env.action_space.sample())
        assert info == {"step_count": 1}
        assert env.unwrapped.env.ground_truth_keys == ()
        _, info = gymnasium.make(gym_id, ground_truth=True).reset(seed=0)
        assert "state" in info and ("exact_belief" in info) == (gym_id != "dbmm/ContinuousMaintenance-v0")
    with pytest.raises(ValueError, match="ground_truth"):
        POMDPGymEnv(BridgeMaintenanceEnv, ground_truth="yes")


def test_bridge_info_and_spaces():
    env = gymnasium.make("dbmm/BridgeMaintenance-v0", ground_truth=True)
    assert env.observation_space == gymnasium.spaces.Discrete(3)
    assert env.action_space == gymnasium.spaces.Discrete(4)
    obs, info = env.reset(seed=1)
    assert info["state"] == 0 and isinstance(obs, int)
    np.testing.assert_allclose(info["exact_belief"], [1, 0, 0, 0, 0])
    obs, reward, *_, info = env.step(0)
    assert reward == -4.0  # a0 in state 0 costs only the inspection
    assert info["exact_belief"].shape == (5,) and abs(info["exact_belief"].sum() - 1) < 1e-5


def test_continuous_spaces():
    env = gymnasium.make("dbmm/ContinuousMaintenance-v0")
    assert env.action_space.shape == (1,) and env.action_space.low[0] == 0 and env.action_space.high[0] == 1
    assert env.observation_space.shape == (1,) and env.observation_space.dtype == np.float32


@pytest.mark.parametrize("env_cls, gym_id", [(BridgeMaintenanceEnv, "dbmm/BridgeMaintenance-v0"),
                                             (ContinuousMaintenanceEnv, "dbmm/ContinuousMaintenance-v0"),
                                             (RailwayMaintenanceEnv, "dbmm/RailwayMaintenance-v0")])
def test_same_trajectory_as_batched_env(env_cls, gym_id):
    gym_env = gymnasium.make(gym_id, ground_truth=True)
    gym_env.action_space.seed(0)
    actions = [gym_env.action_space.sample() for _ in range(30)]
    obs, info = gym_env.reset(seed=42)
    gym_obs, gym_states, gym_rewards = [obs], [info["state"]], []
    gym_beliefs = [info.get("exact_belief")]
    for action in actions:
        obs, reward, _, _, info = gym_env.step(action)
        gym_obs.append(obs)
        gym_states.append(info["state"])
        gym_rewards.append(reward)
        gym_beliefs.append(info.get("exact_belief"))

    batched = env_cls(batch_size=1, seed=42, ground_truth=True)
    td = batched.reset()
    obs_, states_, rewards_ = [td["observation"][0]], [td["state"][0]], []
    beliefs_ = [td.get("exact_belief", None)]
    for action in actions:
        a = torch.as_tensor(np.asarray(action)).reshape(batched.action_spec.shape).to(batched.action_spec.dtype)
        nxt = batched.step(TensorDict({"action": a}, [1]))["next"]
        obs_.append(nxt["observation"][0])
        states_.append(nxt["state"][0])
        rewards_.append(float(nxt["reward"][0, 0]))
        beliefs_.append(nxt.get("exact_belief", None))
    np.testing.assert_array_equal(np.array(gym_obs, dtype=np.float64).ravel(),
                                  torch.stack(obs_).double().numpy().ravel())
    np.testing.assert_array_equal(np.array(gym_states, dtype=np.float64).ravel(),
                                  torch.stack(states_).double().numpy().ravel())
    assert gym_rewards == rewards_
    if batched.is_discrete:
        np.testing.assert_array_equal(np.stack(gym_beliefs), torch.cat(beliefs_).numpy())


def test_seeded_reset_is_reproducible():
    env = gymnasium.make("dbmm/ContinuousMaintenance-v0")
    first = [env.reset(seed=7)[0]] + [env.step(np.array([0.3], np.float32))[0] for _ in range(5)]
    second = [env.reset(seed=7)[0]] + [env.step(np.array([0.3], np.float32))[0] for _ in range(5)]
    np.testing.assert_array_equal(np.stack(first), np.stack(second))


@pytest.mark.parametrize("gym_id, action", [("dbmm/BridgeMaintenance-v0", 4), ("dbmm/BridgeMaintenance-v0", 1.0),
                                            ("dbmm/ContinuousMaintenance-v0", np.array([1.5], np.float32)),
                                            ("dbmm/ContinuousMaintenance-v0", 0.5)])
def test_bad_actions_raise(gym_id, action):
    env = gymnasium.make(gym_id).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="'action'"):
        env.step(action)


def test_batch_size_rejected():
    with pytest.raises(ValueError, match="batch_size"):
        POMDPGymEnv(BridgeMaintenanceEnv, batch_size=(4,))


def test_railway_make_and_step():
    env = gymnasium.make("dbmm/RailwayMaintenance-v0", ground_truth=True)
    obs, info = env.reset(seed=0)
    assert "state" in info and "exact_belief" in info
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
