"""Railway env: physics against SciPy, exact belief against brute-force enumeration, API.

The references here are independent of the code under test: likelihoods come from
``scipy.stats.t`` with manual renormalisation (not ``envs.distributions``), the exact
belief from a NumPy sum over all state paths (not ``envs.inference``).
"""
from __future__ import annotations

import dataclasses
import importlib.util
import itertools
import pathlib

import numpy as np
import pytest
import torch
from scipy import stats
from hypothesis import given, settings
from hypothesis import strategies as hs
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from envs.inference import bayes_update, forward_loglik
from dbmm_rl.training.policies import UniformRandomPolicy
from dbmm_rl.benchmarks.reference_filters import ExactBayesFilter
from envs.railway import RailwayMaintenanceEnv, RailwayModel, RailwayParams

PARAMS = RailwayParams()
P = np.array(PARAMS.transition)  # [A, S, S]
N_STATES, N_ACTIONS = 4, 3


def _load_calibration():
    path = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "calibrate_railway.py"
    spec = importlib.util.spec_from_file_location("calibrate_railway", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def ref_logpdf(x, df, loc, scale, high):
    """log density of TS(loc, scale, df, ub=high) by SciPy with manual renormalisation."""
    return stats.t.logpdf(x, df, loc, scale) - stats.t.logcdf(high, df, loc, scale)


def ref_cdf(x, df, loc, scale, high):
    return np.exp(stats.t.logcdf(np.minimum(x, high), df, loc, scale) - stats.t.logcdf(high, df, loc, scale))


def ref_obs_loglik(z, z_prev, prev_action, first, p=PARAMS):
    """``[S]`` log p(z | s, a_prev, z_prev) for one scalar observation."""
    out = np.empty(N_STATES)
    for s in range(N_STATES):
        if first:
            out[s] = ref_logpdf(z, p.initial_df[s], p.initial_loc[s], p.initial_scale[s], 0.0)
        elif prev_action == 0:
            inc = min(z - z_prev, -z_prev)
            out[s] = ref_logpdf(inc, p.deterioration_df[s], p.deterioration_loc[s], p.deterioration_scale[s], -z_prev)
        else:
            loc = p.repair_gain[prev_action] * z_prev + p.repair_loc[s]
            out[s] = ref_logpdf(z, p.repair_df[s], loc, p.repair_scale[s], 0.0)
    return out


def _rollout(batch, steps, seed=0):
    env = RailwayMaintenanceEnv(batch_size=batch, seed=seed, ground_truth=True)
    policy = UniformRandomPolicy(env.action_spec, seed=seed + 1)
    return env, env.rollout(steps, policy, break_when_any_done=False)


@pytest.fixture(scope="module")
def long_rollout():
    return _rollout(600, 50)[1]


# ------------------------------------------------------------------ API and specs
def test_check_env_specs_and_keys():
    env = RailwayMaintenanceEnv(batch_size=4, seed=0, ground_truth=True)
    check_env_specs(env)
    assert env.n_states == 4 and env.n_actions == 3 and env.horizon == 50
    assert set(env.ground_truth_keys) == {"state", "exact_belief"}
    td = env.reset()
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (4, 1)
    assert td["state"].dtype == torch.int64 and td["state"].shape == (4,)
    assert td["exact_belief"].dtype == torch.float32 and td["exact_belief"].shape == (4, 4)
    assert env.action_spec.dtype == torch.int64 and env.action_spec.space.n == 3


def test_horizon_truncates_and_rewards_match_table(long_rollout):
    td = long_rollout
    assert td["next", "truncated"][:, -1].all() and not td["next", "truncated"][:, :-1].any()
    assert not td["next", "terminated"].any()
    table = np.array(PARAMS.action_state_reward)
    want = table[td["action"].numpy(), td["state"].numpy()]
    np.testing.assert_array_equal(td["next", "reward"][..., 0].numpy(), want.astype(np.float32))


def test_observations_never_positive(long_rollout):
    obs = torch.cat([long_rollout["observation"], long_rollout["next", "observation"]], 1)
    assert torch.isfinite(obs).all()
    assert (obs <= 0).all()


# ------------------------------------------------------------------ physics
def test_initial_states_and_transitions_match_matrices(long_rollout):
    s0 = long_rollout["state"][:, 0].numpy()
    counts0 = np.bincount(s0, minlength=N_STATES)
    assert stats.chisquare(counts0, 600 * np.array(PARAMS.initial_belief)).pvalue > 1e-3
    s, a, s2 = (long_rollout[k].reshape(-1).numpy() for k in ("state", "action", ("next", "state")))
    stat, dof = 0.0, 0
    for act in range(N_ACTIONS):
        for st in range(N_STATES):
            rows = (a == act) & (s == st)
            counts = np.bincount(s2[rows], minlength=N_STATES)
            probs = P[act, st]
            assert counts[probs == 0].sum() == 0, f"impossible transition sampled from {st} under {act}"
            if rows.sum() < 100:
                continue
            support = probs > 0
            expected = rows.sum() * probs[support]
            stat += ((counts[support] - expected) ** 2 / expected).sum()
            dof += support.sum() - 1
    assert dof > 10
    assert stats.chi2.sf(stat, dof) > 1e-3


def test_first_step_law_matches_truncated_student_t():
    env = RailwayMaintenanceEnv(batch_size=6000, seed=3, ground_truth=True)
    td = env.reset()
    z, s = td["observation"][:, 0].double().numpy(), td["state"].numpy()
    for k in range(N_STATES):
        x = z[s == k]
        assert len(x) > 300
        cdf = lambda v: ref_cdf(v, PARAMS.initial_df[k], PARAMS.initial_loc[k], PARAMS.initial_scale[k], 0.0)  # noqa: E731
        assert stats.kstest(x, cdf).pvalue > 1e-3, k


def test_autoregressive_laws_match_truncated_student_t(long_rollout):
    """PIT of every conditional draw under the SciPy reference law must be uniform (KS)."""
    z_prev = long_rollout["observation"][..., 0].reshape(-1).double().numpy()
    z = long_rollout["next", "observation"][..., 0].reshape(-1).double().numpy()
    a = long_rollout["action"].reshape(-1).numpy()
    s = long_rollout["next", "state"].reshape(-1).numpy()
    checked = 0
    for k in range(N_STATES):
        rows = (a == 0) & (s == k)
        inc, bound = z[rows] - z_prev[rows], -z_prev[rows]
        pit = ref_cdf(inc, PARAMS.deterioration_df[k], PARAMS.deterioration_loc[k],
                      PARAMS.deterioration_scale[k], bound)
        if rows.sum() > 200:
            assert stats.kstest(pit, "uniform").pvalue > 1e-3, ("deterioration", k)
            checked += 1
        for act in (1, 2):
            rows = (a == act) & (s == k)
            loc = PARAMS.repair_gain[act] * z_prev[rows] + PARAMS.repair_loc[k]
            pit = ref_cdf(z[rows], PARAMS.repair_df[k], loc, PARAMS.repair_scale[k], 0.0)
            if rows.sum() > 200:
                assert stats.kstest(pit, "uniform").pvalue > 1e-3, ("repair", act, k)
                checked += 1
    assert checked >= 10


def test_model_obs_loglik_matches_scipy():
    model = RailwayModel()
    rng = np.random.default_rng(0)
    z_prev = -rng.uniform(0.0, 3.0, 30)
    z = np.minimum(z_prev + rng.normal(-0.1, 0.2, 30), 0.0)
    z[:3] = [0.0, -1e-7, -40.0]  # at the bound, just below it, far in the tail
    prev_action = rng.integers(0, 3, 30)
    first = rng.random(30) < 0.3
    got = model.obs_loglik(torch.tensor(z, dtype=torch.float64).unsqueeze(-1),
                           torch.tensor(z_prev, dtype=torch.float64).unsqueeze(-1),
                           torch.tensor(prev_action), torch.tensor(first)).numpy()
    want = np.stack([ref_obs_loglik(*args) for args in zip(z, z_prev, prev_action, first)])
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-8)


# ------------------------------------------------------------------ exact belief
def test_exact_belief_matches_brute_force_enumeration():
    steps = 4  # observations o_0..o_4: 4**5 state paths
    env, td = _rollout(6, steps, seed=11)
    obs = torch.cat([td["observation"][:, :1], td["next", "observation"]], 1)[..., 0].double().numpy()
    beliefs = torch.cat([td["exact_belief"][:, :1], td["next", "exact_belief"]], 1).numpy()
    actions = td["action"].numpy()
    b0 = np.array(PARAMS.initial_belief)
    # The forward algorithm of envs.inference on the same model: per-step log p(o_t | o_<t, a_<t).
    fwd = forward_loglik(env.model, torch.tensor(obs).unsqueeze(-1), td["action"]).numpy()
    for row in range(6):
        loglik = [ref_obs_loglik(obs[row, 0], None, None, True)]
        loglik += [ref_obs_loglik(obs[row, t], obs[row, t - 1], actions[row, t - 1], False) for t in range(1, steps + 1)]
        for t in range(steps + 1):
            joint = np.zeros(N_STATES)
            for path in itertools.product(range(N_STATES), repeat=t + 1):
                p = b0[path[0]] * np.prod([P[actions[row, i], path[i], path[i + 1]] for i in range(t)])
                if p == 0.0:
                    continue
                joint[path[-1]] += p * np.exp(sum(loglik[i][path[i]] for i in range(t + 1)))
            np.testing.assert_allclose(beliefs[row, t], joint / joint.sum(), atol=2e-5)
            # float32 transition matrices in the forward pass: agreement to ~1e-7.
            np.testing.assert_allclose(fwd[row, : t + 1].sum(), np.log(joint.sum()), rtol=0, atol=1e-5)


def test_exact_bayes_filter_transform_reproduces_exact_belief():
    env = TransformedEnv(RailwayMaintenanceEnv(batch_size=16, seed=8, ground_truth=True), ExactBayesFilter(RailwayModel()))
    td = env.rollout(60, UniformRandomPolicy(env.action_spec, seed=9), break_when_any_done=False)
    torch.testing.assert_close(td["bayes_belief"], td["exact_belief"], atol=1e-5, rtol=0)


# ------------------------------------------------------------------ seeding, partial reset
def test_same_seed_same_trajectories_different_seed_differs():
    _, a = _rollout(5, 20, seed=4)
    _, b = _rollout(5, 20, seed=4)
    _, c = _rollout(5, 20, seed=5)
    for key in ("observation", "state", "exact_belief", "action"):
        assert torch.equal(a[key], b[key])
    assert not torch.equal(a["observation"], c["observation"])


def test_partial_reset_redraws_only_masked_rows():
    env = RailwayMaintenanceEnv(batch_size=4, seed=2, ground_truth=True)
    policy = UniformRandomPolicy(env.action_spec, seed=3)
    td = env.reset()
    for _ in range(5):
        td = env.step(policy(td))["next"].exclude("reward")
    mask = torch.tensor([True, False, True, False]).unsqueeze(-1)
    before = td.clone()
    # TorchRL fills the rows that are not reset from the input, as in a collector.
    after = env.reset(before.clone().set("_reset", mask))
    keep = ~mask[:, 0]
    for key in ("observation", "state", "exact_belief", "step_count"):
        assert torch.equal(after[key][keep], before[key][keep]), key
    assert (after["step_count"][mask[:, 0]] == 0).all()
    # A reset row's belief is the first-step posterior of its new observation.
    for row in (0, 2):
        ll = ref_obs_loglik(float(after["observation"][row, 0]), None, None, True)
        post = np.array(PARAMS.initial_belief) * np.exp(ll)
        np.testing.assert_allclose(after["exact_belief"][row].numpy(), post / post.sum(), atol=1e-5)
    nxt = env.step(policy(after))["next"]
    assert (nxt["step_count"][:, 0] == torch.tensor([1, 6, 1, 6])).all()
    assert (nxt["observation"] <= 0).all()


def test_rollout_auto_resets_after_horizon_with_first_step_law():
    env = RailwayMaintenanceEnv(batch_size=3, seed=6, ground_truth=True)
    td = env.rollout(55, UniformRandomPolicy(env.action_spec, seed=7), break_when_any_done=False)
    assert torch.equal(td["step_count"][0, :, 0], torch.cat([torch.arange(50), torch.arange(5)]))
    for row in range(3):  # row 50 starts a new trial: belief from the t = 0 law and b̃_0 only
        ll = ref_obs_loglik(float(td["observation"][row, 50, 0]), None, None, True)
        post = np.array(PARAMS.initial_belief) * np.exp(ll)
        np.testing.assert_allclose(td["exact_belief"][row, 50].numpy(), post / post.sum(), atol=1e-5)


# ------------------------------------------------------------------ bad input
def test_bad_action_raises():
    env = RailwayMaintenanceEnv(batch_size=2, seed=0, ground_truth=True)
    td = env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(td.set("action", torch.tensor([0, 3])))
    with pytest.raises(ValueError, match="action"):
        env.step(td.set("action", torch.tensor([0.0, 1.0])))


def test_bad_observation_and_params_raise():
    model = RailwayModel()
    with pytest.raises(ValueError, match="observation"):
        model.obs_loglik(torch.tensor([[0.5]]), None, None, torch.tensor([True]))
    with pytest.raises(ValueError, match="observation"):
        model.obs_loglik(torch.tensor([[float("nan")]]), None, None, torch.tensor([True]))
    with pytest.raises(ValueError, match="observation"):
        model.obs_loglik(torch.tensor([-0.5, -0.2]), None, None, torch.tensor([True]))  # missing event dim
    with pytest.raises(ValueError, match="is_first"):
        model.obs_loglik(torch.tensor([[-0.5], [-0.2]]), None, None, torch.tensor([True, True, True]))
    with pytest.raises(ValueError, match="prev_observation"):
        model.obs_loglik(torch.tensor([[-0.5]]), None, torch.tensor([0]), torch.tensor([False]))
    with pytest.raises(ValueError, match="prev_action"):
        model.obs_loglik(torch.tensor([[-0.5]]), torch.tensor([[-0.4]]), torch.tensor([5]), torch.tensor([False]))
    with pytest.raises(ValueError, match="prev_observation"):
        model.obs_loglik(torch.tensor([[-0.5], [-0.1]]), torch.tensor([[-0.4], [-0.3], [-0.2]]),
                         torch.tensor([0, 0, 0]), torch.tensor([False, False]))
    with pytest.raises(ValueError, match="deterioration_scale"):
        RailwayParams(deterioration_scale=(0.1, 0.1, -0.1, 0.1))
    with pytest.raises(ValueError, match="repair_loc"):
        RailwayParams(repair_loc=(0.0, 0.0, 0.0))
    bad = tuple(tuple(tuple(r) for r in m) for m in P.tolist())
    bad = (((0.5, 0.4, 0.0, 0.0),) + bad[0][1:],) + bad[1:]
    with pytest.raises(ValueError, match="transition"):
        RailwayModel(dataclasses.replace(PARAMS, transition=bad))


# ------------------------------------------------------------------ numerical safety
nonpositive = hs.one_of(hs.just(0.0), hs.just(-1e-30), hs.floats(-1e6, 0.0), hs.floats(-1e-3, 0.0))


@settings(max_examples=50, deadline=None)
@given(z=nonpositive, z_prev=nonpositive, action=hs.integers(0, 2), first=hs.booleans(),
       scale=hs.floats(1e-3, 2.0), df=hs.floats(0.5, 100.0), loc_shift=hs.floats(-5.0, 5.0))
def test_property_loglik_and_posterior_finite(z, z_prev, action, first, scale, df, loc_shift):
    """Any observations in R⁻ (at the bound, far in the tail) and parameter sets give finite
    log-likelihoods and a proper posterior, also from a prior with exact zeros."""
    params = dataclasses.replace(
        PARAMS, deterioration_scale=(scale,) * 4, repair_df=(df,) * 4,
        repair_loc=tuple(v + loc_shift for v in PARAMS.repair_loc),
        initial_loc=tuple(v + loc_shift for v in PARAMS.initial_loc))
    model = RailwayModel(params)
    ll = model.obs_loglik(torch.tensor([[z]]), torch.tensor([[z_prev]]), torch.tensor([action]), torch.tensor([first]))
    assert ll.shape == (1, 4) and torch.isfinite(ll).all(), ll
    log_prior = torch.log(torch.tensor([[0.0, 0.3, 0.0, 0.7]]))
    log_post, log_evidence = bayes_update(log_prior, ll)
    post = log_post.exp()
    assert torch.isfinite(log_evidence).all()
    # float32 log-likelihoods of a few hundred nats carry ~3e-5 absolute rounding.
    assert post[0, 0] == 0 and post[0, 2] == 0 and abs(float(post.sum()) - 1.0) < 1e-4
    if not first:
        x = model.sample_observation(torch.tensor([0, 1, 2, 3]), torch.full((4, 1), z_prev), torch.full((4,), action),
                                     torch.zeros(4, dtype=torch.bool), torch.Generator().manual_seed(0))
        assert torch.isfinite(x).all() and (x <= 0).all()


# ------------------------------------------------------------------ calibration
# Measured by `python experiments/calibrate_railway.py --trials 500 --seed 0` (docs/railway_parameters.md).
DOCUMENTED_MCA_500 = np.array([0.938, 0.873, 0.765, 0.894])
PAPER_MCA = np.array([0.934, 0.875, 0.760, 0.893])


def _cluster_se(state, belief):
    """Per-class accuracy and its standard error with trials as independent clusters."""
    pred = belief.argmax(-1)
    acc, se = [], []
    for k in range(N_STATES):
        n = (state == k).sum(1).double()            # [trials]
        c = ((state == k) & (pred == k)).sum(1).double()
        r = c.sum() / n.sum()
        # Ratio-estimator variance: the rows of one trial are correlated, trials are not.
        var = ((c - r * n) ** 2).sum() / n.sum() ** 2
        acc.append(float(r))
        se.append(float(var.sqrt()))
    return np.array(acc), np.array(se)


def test_exact_belief_accuracy_reproduces_calibration():
    """200 fresh trials (seed not used for calibration): per-class accuracy within sampling
    noise of the documented 500-trial figure, and within the ±0.05 band of the paper's row."""
    calib = _load_calibration()
    state, belief = calib.simulate_model(RailwayModel(), trials=200, horizon=PARAMS.horizon, seed=2024)
    acc, se = _cluster_se(state, belief)
    assert (se < 0.03).all(), se
    # The 500-trial figure has its own noise, about sqrt(200/500) of this run's; 3 standard
    # errors of the difference (at 200 trials se ≈ [0.004, 0.007, 0.013, 0.016]).
    tolerance = 3.0 * se * np.sqrt(1.0 + 200.0 / 500.0)
    assert (np.abs(acc - DOCUMENTED_MCA_500) <= tolerance).all(), (acc, se)
    assert (np.abs(acc - PAPER_MCA) <= 0.05 + 2.0 * se).all(), (acc, se)
    metrics = calib.belief_metrics(state, belief)
    np.testing.assert_allclose(metrics["mca"], acc, atol=1e-12)
