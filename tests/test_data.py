"""Data: whole-trial collectors, rollout → sequence alignment, the trial replay buffer."""
from __future__ import annotations

from functools import partial

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical
from torchrl.envs import TransformedEnv

from dbmm_rl.training.data import make_collector, make_replay_buffer, trajectories_to_sequences
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.model.filter import BeliefFilter
from dbmm_rl.training.policies import UniformRandomPolicy
from envs.bridge import BridgeMaintenanceEnv, BridgeParams

try:  # pytest imports test modules by file name (tests/ has no __init__.py)
    from test_belief_filter import exact_bridge_dbmm
except ImportError:  # pragma: no cover - if tests/ becomes a package
    from tests.test_belief_filter import exact_bridge_dbmm

TOL = 1e-5
N_ENVS, HORIZON = 3, 5


def filtered_bridge_env(n: int = N_ENVS, horizon: int = HORIZON, exact: bool = True, seed: int = 0):
    """Top-level (picklable) factory: bridge env with a BeliefFilter."""
    if exact:
        dbmm = exact_bridge_dbmm()
    else:
        torch.manual_seed(seed)
        dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                          n_observations=3, architecture="gated", hidden=16)
    return TransformedEnv(BridgeMaintenanceEnv(BridgeParams(horizon=horizon), batch_size=n, ground_truth=True), BeliefFilter(dbmm))


def bridge_policy(seed: int, n: int = N_ENVS):
    """Top-level (picklable) policy factory."""
    return UniformRandomPolicy(Categorical(4, shape=(n,), dtype=torch.int64), seed=seed)


def collect(seed: int, batches: int = 2, env=None):
    env = filtered_bridge_env() if env is None else env
    frames = N_ENVS * HORIZON
    collector = make_collector(env, None, frames_per_batch=frames, total_frames=batches * frames,
                               seed=seed, policy_factory=bridge_policy)
    out = [batch.clone() for batch in collector]
    collector.shutdown()
    return out


def test_collector_yields_whole_trials_with_exact_beliefs():
    batches = collect(seed=0)
    assert len(batches) == 2
    for batch in batches:
        assert batch.batch_size == (N_ENVS, HORIZON)
        assert (batch["step_count"].squeeze(-1) == torch.arange(HORIZON)).all()
        assert batch["next", "truncated"][:, -1].all() and not batch["next", "done"][:, :-1].any()
        for root in ((), ("next",)):
            diff = batch.get((*root, "posterior_belief")) - batch.get((*root, "exact_belief"))
            assert diff.abs().max() < TOL
    assert not torch.equal(batches[0]["observation"], batches[1]["observation"]) or \
        not torch.equal(batches[0]["action"], batches[1]["action"])
    # Same seed, same data.
    again = collect(seed=0)
    for a, b in zip(batches, again):
        assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["action"], b["action"])


def test_collector_rejects_partial_trials():
    for frames in (N_ENVS * HORIZON + N_ENVS, 2 * N_ENVS * HORIZON):
        with pytest.raises(ValueError, match="whole trial"):
            make_collector(filtered_bridge_env(), bridge_policy(0), frames_per_batch=frames, total_frames=frames)
    with pytest.raises(ValueError, match="kind"):
        make_collector(filtered_bridge_env(), bridge_policy(0), 15, 15, kind="async")
    with pytest.raises(ValueError, match="multiple"):
        make_collector(filtered_bridge_env(), bridge_policy(0), 15, 20)


def test_multi_sync_collector_equals_single_collectors_with_worker_seeds():
    frames = 2 * N_ENVS * HORIZON
    collector = make_collector(partial(filtered_bridge_env, N_ENVS, HORIZON), None, frames_per_batch=frames,
                               total_frames=2 * frames, kind="multi", num_workers=2, seed=10,
                               policy_factory=bridge_policy)
    try:
        multi = [batch.clone() for batch in collector]
    finally:
        collector.shutdown()
    worker0, worker1 = collect(seed=10), collect(seed=11)
    assert len(multi) == 2
    for k, batch in enumerate(multi):
        assert batch.batch_size == (2 * N_ENVS, HORIZON)
        for key in ("observation", "action", "state", ("next", "observation"), "posterior_belief"):
            expected = torch.cat([worker0[k].get(key), worker1[k].get(key)], 0)
            assert torch.equal(batch.get(key), expected), key
    assert not torch.equal(worker0[0]["observation"], worker1[0]["observation"])


def test_trajectories_to_sequences_alignment():
    batch = collect(seed=1, batches=1)[0]
    seq = trajectories_to_sequences(batch)
    assert seq.batch_size == (N_ENVS, HORIZON + 1)
    assert seq["mask"].dtype == torch.bool and seq["mask"].all()
    assert torch.equal(seq["observation"][:, :HORIZON], batch["observation"])
    assert torch.equal(seq["observation"][:, HORIZON], batch["next", "observation"][:, -1])
    assert torch.equal(seq["observation"][:, 1:], batch["next", "observation"])
    assert torch.equal(seq["action"][:, :HORIZON], batch["action"])
    assert (seq["action"][:, HORIZON] == 0).all()
    for key in ("posterior_belief", "prior_belief", "exact_belief", "state"):
        assert torch.equal(seq[key][:, 1:], batch["next", key]), key
        assert torch.equal(seq[key][:, 0], batch[key][:, 0]), key
    assert torch.equal(seq["reward"][:, :HORIZON], batch["next", "reward"])
    # Filtering the sequence with the same DBMM reproduces the online beliefs at every t = 0..T.
    dbmm = exact_bridge_dbmm()
    with torch.no_grad():
        out = dbmm.filter(seq["observation"], seq["action"], seq["mask"])
    assert (out["posterior_belief"] - seq["exact_belief"]).abs().max() < TOL


def test_trajectories_to_sequences_rejects_partial_trials():
    env = filtered_bridge_env()
    td = env.rollout(2 * HORIZON, bridge_policy(0), break_when_any_done=False)
    with pytest.raises(ValueError, match="done"):
        trajectories_to_sequences(td)
    with pytest.raises(ValueError, match="step_count"):
        trajectories_to_sequences(td[:, 1:HORIZON])
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        trajectories_to_sequences(td[0])


def synthetic_sequences(b: int, length: int = 4, start_id: int = 0, float_obs: bool = False) -> TensorDict:
    obs = torch.randint(3, (b, length))
    return TensorDict({
        "observation": obs.float().unsqueeze(-1) if float_obs else obs,
        "action": torch.randint(4, (b, length)),
        "mask": torch.ones(b, length, dtype=torch.bool),
        "prior_belief": torch.full((b, length, 5), 0.2),
        "trial_id": torch.arange(start_id, start_id + b).unsqueeze(-1).expand(b, length).clone(),
    }, batch_size=[b, length])


def test_epoch_covers_each_trial_once_and_is_seeded():
    rb = make_replay_buffer(50, seed=3)
    rb.new_loop()
    rb.extend(synthetic_sequences(13))
    rb.new_loop()
    rb.extend(synthetic_sequences(10, start_id=13))
    assert len(rb) == 23
    orders = []
    for _ in range(2):
        ids = [batch["trial_id"][:, 0] for batch in rb.epoch(5)]
        assert [len(i) for i in ids] == [5, 5, 5, 5, 3]
        ids = torch.cat(ids)
        assert sorted(ids.tolist()) == list(range(23))
        orders.append(ids)
    assert not torch.equal(orders[0], orders[1])  # reshuffled every epoch
    other = make_replay_buffer(50, seed=3)
    other.extend(rb.all())
    assert torch.equal(torch.cat([b["trial_id"][:, 0] for b in other.epoch(5)]), orders[0])
    assert [b.batch_size[0] for b in rb.epoch(5, drop_last=True)] == [5, 5, 5, 5]


def test_latest_mode_keeps_only_newest_loop():
    rb = make_replay_buffer(20, buffer_mode="latest")
    rb.new_loop()
    rb.extend(synthetic_sequences(6))
    rb.new_loop()
    rb.extend(synthetic_sequences(4, start_id=100))
    assert sorted(rb.all()["trial_id"][:, 0].tolist()) == [100, 101, 102, 103]
    keep_all = make_replay_buffer(20, buffer_mode="all")
    for start, b in ((0, 6), (100, 4)):
        keep_all.new_loop()
        keep_all.extend(synthetic_sequences(b, start_id=start))
    assert len(keep_all) == 10


def test_slices_with_stored_prior_continue_the_online_filter():
    # A learned (non-exact) DBMM: the slice must reproduce *its* online beliefs.
    env = filtered_bridge_env(n=N_ENVS, horizon=12, exact=False, seed=4)
    dbmm = env.transform.dbmm
    collector = make_collector(env, None, frames_per_batch=N_ENVS * 12, total_frames=N_ENVS * 12 * 2,
                               seed=5, policy_factory=bridge_policy)
    rb = make_replay_buffer(100, seed=0)
    for batch in collector:
        rb.extend_rollout(batch)
    collector.shutdown()
    # Whole sequences: DBMM.filter (the training path) equals the online BeliefFilter.
    every = rb.all()
    with torch.no_grad():
        full = dbmm.filter(every["observation"], every["action"], every["mask"])
    assert (full["posterior_belief"] - every["posterior_belief"]).abs().max() < TOL
    batch = rb.sample_slices(16, 5)
    slices, initial_prior = batch.sequences, batch.initial_prior
    assert slices.batch_size == (16, 5) and initial_prior.shape == (16, 5)
    assert (slices["trial_step"][:, 0] > 0).any()
    assert torch.equal(batch.is_first, slices["trial_step"][:, 0] == 0)
    mid = ~batch.is_first
    start = slices["trial_step"][:, 0]
    assert torch.equal(initial_prior, every["prior_belief"][batch.trial, start])
    assert torch.equal(batch.prev_observation[mid], every["observation"][batch.trial, start - 1][mid])
    assert torch.equal(batch.prev_action[mid], every["action"][batch.trial, start - 1][mid])
    assert (batch.prev_observation[batch.is_first] == 0).all()
    with torch.no_grad():
        out = dbmm.filter(slices["observation"], slices["action"], slices["mask"], initial_prior=initial_prior)
        from_start = dbmm.filter(slices["observation"], slices["action"], slices["mask"])
    assert (out["posterior_belief"] - slices["posterior_belief"]).abs().max() < TOL
    assert (out["prior_belief"] - slices["prior_belief"]).abs().max() < TOL
    # Without the stored prior, mid-trial slices would restart from b̃_0: different beliefs.
    assert (from_start["posterior_belief"][mid] - slices["posterior_belief"][mid]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="slice_len"):
        rb.sample_slices(2, 14)
    late = rb.sample_slices(8, 4, min_start=1)
    assert (late.sequences["trial_step"][:, 0] >= 1).all() and not late.is_first.any()


def test_autoregressive_slices_continue_the_online_filter():
    # Railway: κ and Q_ψ read o_{t-1}; a mid-trial window needs it (and a_{t-1}) besides the prior.
    from envs.railway import RailwayMaintenanceEnv, RailwayParams

    torch.manual_seed(1)
    dbmm = build_dbmm(belief="categorical", n_states=4, n_actions=3, observation="truncated_student_t",
                      obs_upper_bound=0.0, architecture="gated", hidden=16, autoregressive_obs=True)
    env = TransformedEnv(RailwayMaintenanceEnv(RailwayParams(horizon=12), batch_size=4, ground_truth=True), BeliefFilter(dbmm))
    collector = make_collector(env, UniformRandomPolicy(env.action_spec, seed=0), frames_per_batch=48,
                               total_frames=48, seed=3)
    rb = make_replay_buffer(10, seed=2)
    rb.extend_rollout(next(iter(collector)))
    collector.shutdown()
    batch = rb.sample_slices(8, 5, min_start=1)
    seq = batch.sequences
    with torch.no_grad():
        out = dbmm.filter(seq["observation"], seq["action"], seq["mask"], initial_prior=batch.initial_prior,
                          prev_observation=batch.prev_observation, prev_action=batch.prev_action)
        blind = dbmm.filter(seq["observation"], seq["action"], seq["mask"], initial_prior=batch.initial_prior)
    assert (out["posterior_belief"] - seq["posterior_belief"]).abs().max() < TOL
    assert (blind["posterior_belief"] - seq["posterior_belief"]).abs().max() > 1e-4


def test_memmap_storage_round_trip(tmp_path):
    rb = make_replay_buffer(10, storage="memmap", scratch_dir=tmp_path / "rb")
    data = synthetic_sequences(7, float_obs=True)
    rb.extend(data[:4])
    rb.extend(data[4:])
    assert len(rb) == 7
    assert (rb.all() == data).all()
    assert any((tmp_path / "rb").rglob("*.memmap"))
    state = rb.state_dict()
    for storage, scratch in (("memory", None), ("memmap", tmp_path / "rb2")):
        restored = make_replay_buffer(10, storage=storage, scratch_dir=scratch)
        restored.load_state_dict(state)
        assert (restored.all() == data).all()
    with pytest.raises(ValueError, match="scratch_dir"):
        make_replay_buffer(10, storage="memmap")


def test_state_dict_restores_without_lost_or_duplicated_trials(tmp_path):
    rb = make_replay_buffer(40, seed=1)
    rb.new_loop()
    rb.extend(synthetic_sequences(9))
    rb.new_loop()
    rb.extend(synthetic_sequences(6, start_id=9))
    next(iter(rb.epoch(4)))  # advance the sampling generator
    path = tmp_path / "rb.pt"
    torch.save(rb.state_dict(), path)
    restored = make_replay_buffer(40, seed=999)
    restored.load_state_dict(torch.load(path, weights_only=True))
    ids = restored.all()["trial_id"][:, 0].tolist()
    assert sorted(ids) == list(range(15)) and ids == rb.all()["trial_id"][:, 0].tolist()
    assert restored.loops_added == 2
    # Same minibatch stream after the restore, and the next loop appends as before.
    for a, b in zip(rb.epoch(4), restored.epoch(4)):
        assert torch.equal(a["trial_id"], b["trial_id"])
    for buffer in (rb, restored):
        buffer.new_loop()
        buffer.extend(synthetic_sequences(3, start_id=15))
    assert restored.all()["trial_id"][:, 0].tolist() == rb.all()["trial_id"][:, 0].tolist()
    assert len(restored) == 18
    with pytest.raises(ValueError, match="buffer_mode"):
        make_replay_buffer(40, buffer_mode="latest").load_state_dict(rb.state_dict())


def test_extend_rejects_bad_data_and_keeps_contents():
    empty = make_replay_buffer(10)
    bad = synthetic_sequences(2, float_obs=True)
    bad["observation"][1, 2] = float("nan")
    with pytest.raises(ValueError, match="'observation'.*NaN"):
        empty.extend(bad)
    bad["observation"][1, 2] = float("inf")
    with pytest.raises(ValueError, match="'observation'.*inf"):
        empty.extend(bad)
    assert len(empty) == 0

    rb = make_replay_buffer(10)
    good = synthetic_sequences(4)
    rb.extend(good)
    cases = {
        "dtype": synthetic_sequences(2).set("observation", torch.zeros(2, 4, dtype=torch.int32)),
        "shape": synthetic_sequences(2, length=5),
        "missing": synthetic_sequences(2).exclude("prior_belief"),
        "not in the buffer": synthetic_sequences(2).set("extra", torch.zeros(2, 4)),
        "bool": synthetic_sequences(2).set("mask", torch.ones(2, 4)),
        "capacity": synthetic_sequences(7),
        "batch": synthetic_sequences(2)[0],
        "'action' is missing": synthetic_sequences(2).exclude("action"),
    }
    for pattern, data in cases.items():
        with pytest.raises(ValueError, match=pattern):
            rb.extend(data)
        assert len(rb) == 4
        assert (rb.all() == good).all()
    # NaN on padding (mask False) is allowed: padded steps are never read.
    padded = synthetic_sequences(2, float_obs=True)
    padded["observation"][0, 3] = float("nan")
    padded["mask"][0, 3] = False
    make_replay_buffer(5).extend(padded)


def test_epoch_and_sample_follow_a_seeded_permutation_without_replacement():
    # Independent computation: the first epoch is torch.randperm with the buffer's seed, the next
    # epoch the next permutation of that generator.
    rb = make_replay_buffer(50, seed=11)
    rb.extend(synthetic_sequences(13))
    g = torch.Generator().manual_seed(11)
    for _ in range(2):
        expected = torch.randperm(13, generator=g)
        got = torch.cat([b["trial_id"][:, 0] for b in rb.epoch(5)])
        assert torch.equal(got, expected)
    # sample(): every call is the head of a fresh permutation (independent uniform subsets).
    rb.seed(5)
    g.manual_seed(5)
    for _ in range(4):
        assert torch.equal(rb.sample(4)["trial_id"][:, 0], torch.randperm(13, generator=g)[:4])
    assert "index" not in rb.sample(4).keys()


def test_state_dict_mid_pass_gives_the_same_next_batches(tmp_path):
    rb = make_replay_buffer(40, seed=2)
    rb.extend(synthetic_sequences(17))
    rb.sample(5)  # half-way through a pass
    torch.save(rb.state_dict(), tmp_path / "rb.pt")
    restored = make_replay_buffer(40, seed=123)
    restored.load_state_dict(torch.load(tmp_path / "rb.pt", weights_only=True))
    for _ in range(5):
        assert torch.equal(rb.sample(5)["trial_id"], restored.sample(5)["trial_id"])
    a, b = rb.sample_slices(6, 3), restored.sample_slices(6, 3)
    assert torch.equal(a.trial, b.trial) and torch.equal(a.sequences["trial_step"], b.sequences["trial_step"])
    for x, y in zip(rb.epoch(4), restored.epoch(4)):
        assert torch.equal(x["trial_id"], y["trial_id"])


def test_slices_are_uniform_over_trials_and_starts():
    # Every (trial, start) pair with start in [min_start, length - slice_len] is equally likely.
    rb = make_replay_buffer(10, seed=0)
    data = synthetic_sequences(3, length=6)
    data["mask"][2, 4:] = False  # trial 2 has 4 valid steps
    rb.extend(data)
    batch = rb.sample_slices(6000, 2, min_start=1)
    pairs = batch.trial * 10 + batch.sequences["trial_step"][:, 0]
    counts = torch.bincount(pairs, minlength=30).double()
    allowed = {0: [1, 2, 3, 4], 1: [1, 2, 3, 4], 2: [1, 2]}
    expected = torch.zeros(30, dtype=torch.double)
    for trial, starts in allowed.items():
        for s in starts:
            expected[trial * 10 + s] = 6000 / 3 / len(starts)
    assert (counts[expected == 0] == 0).all()
    assert ((counts - expected).abs()[expected > 0] < 5 * expected[expected > 0].sqrt()).all()
    with pytest.raises(ValueError, match="shortest"):
        rb.sample_slices(2, 4, min_start=1)


def test_observed_key_is_stored_and_returned():
    rb = make_replay_buffer(10, seed=0)
    data = synthetic_sequences(4, float_obs=True)
    observed = torch.ones(4, 4, dtype=torch.bool)
    observed[1, 2] = observed[3, 0] = False
    data["observed"] = observed
    data["observation"][1, 2] = float("nan")  # a missing observation's placeholder
    rb.extend(data)
    assert torch.equal(rb.all()["observed"], observed)
    assert rb.sample(2)["observed"].shape == (2, 4)
    batch = rb.sample_slices(40, 2)
    steps, trials = batch.sequences["trial_step"], batch.trial
    assert torch.equal(batch.sequences["observed"], observed[trials.unsqueeze(-1), steps])
    start = steps[:, 0]
    expected_prev = observed[trials, (start - 1).clamp_min(0)] & (start > 0)
    assert torch.equal(batch.prev_observed, expected_prev)
    # NaN is accepted only where observed is False
    bad = synthetic_sequences(1, float_obs=True).set("observed", torch.ones(1, 4, dtype=torch.bool))
    bad["observation"][0, 1] = float("nan")
    with pytest.raises(ValueError, match="'observation'.*NaN.*observed"):
        rb.extend(bad)
    with pytest.raises(ValueError, match="'observed' must be bool"):
        rb.extend(synthetic_sequences(1, float_obs=True).set("observed", torch.ones(1, 4)))
    assert len(rb) == 4


def test_make_collector_without_policy_uses_a_random_policy():
    # torchrl's convention: policy=None → uniform random actions from the action spec.
    torch.manual_seed(0)
    collector = make_collector(filtered_bridge_env(), None, frames_per_batch=N_ENVS * HORIZON,
                               total_frames=N_ENVS * HORIZON, seed=0)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == (N_ENVS, HORIZON)
    action = batch["action"]
    assert action.dtype == torch.int64 and ((0 <= action) & (action < 4)).all()
    assert len(action.unique()) > 1  # not a constant policy
    with pytest.raises(ValueError, match="at most one"):
        make_collector(filtered_bridge_env(), bridge_policy(0), N_ENVS * HORIZON, N_ENVS * HORIZON,
                       policy_factory=bridge_policy)
