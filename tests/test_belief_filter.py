"""BeliefFilter: plumbing against the exact Bayes filter, partial resets, batched envs, bad input.

The key test drives the transform with a DBMM whose Bayes-structured networks hold the true
bridge matrices (``architecture="bayes_kappa"`` with r = g = 0 computes the exact Bayes update);
its beliefs must reproduce the env's independently computed ``exact_belief``.
"""
from __future__ import annotations

from functools import partial

import pytest
import torch
from torchrl.envs import Compose, ParallelEnv, SerialEnv, Transform, TransformedEnv
from torchrl.envs.utils import step_mdp

from envs.inference import predict
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.model.filter import BeliefFilter
from dbmm_rl.training.policies import EpsilonDoNothingPolicy, UniformRandomPolicy
from envs.bridge import BridgeMaintenanceEnv, BridgeModel, BridgeParams
from envs.continuous import ContinuousMaintenanceEnv, ContinuousParams

TOL = 1e-5


def exact_bridge_dbmm(model: BridgeModel | None = None, hidden: int = 8):
    """A DBMM that computes the exact bridge Bayes filter: true P in T_ω, true O in κ, r = g = 0."""
    model = BridgeModel() if model is None else model
    k, n_obs = model.n_states, model.n_observations
    dbmm = build_dbmm(belief="categorical", n_states=k, n_actions=model.n_actions, observation="categorical",
                      n_observations=n_obs, architecture="bayes_kappa", hidden=hidden)
    with torch.no_grad():
        dbmm.transition.module.set_matrices(model.transition)
        kappa = dbmm.observation.module
        # κ's logits for state s are out(relu(w_state[s] + b_in)): one-hot hidden units pick
        # column s of out.weight = log O[s, :] (−1e4 for impossible observations: exp underflows
        # to exactly 0, and −1e4 · 0 stays finite where −inf · 0 would be NaN).
        kappa.w_state.zero_()
        kappa.w_state[:, :k] = torch.eye(k)
        kappa.b_in.zero_()
        kappa.out.weight.zero_()
        kappa.out.weight[:, :k] = torch.log(model.observation_matrix).clamp_min(-1e4).T
        kappa.out.bias.zero_()
    dbmm.set_initial_prior(model.initial_belief)
    return dbmm


def bridge_env(n: int = 4, horizon: int = 8, seed: int = 0) -> BridgeMaintenanceEnv:
    return BridgeMaintenanceEnv(BridgeParams(horizon=horizon), batch_size=n, seed=seed, ground_truth=True)


def test_exact_dbmm_reproduces_exact_belief_over_rollout_with_resets():
    env = bridge_env(n=16, horizon=12)
    dbmm = exact_bridge_dbmm(env.model)
    tenv = TransformedEnv(env, BeliefFilter(dbmm))
    policy = EpsilonDoNothingPolicy(tenv.action_spec, epsilon=0.5, seed=1)
    # 30 steps over a horizon of 12: two auto-resets inside the rollout.
    td = tenv.rollout(30, policy, break_when_any_done=False)
    assert td.batch_size == (16, 30)
    assert (td["step_count"][:, 12].squeeze(-1) == 0).all()
    for root in ((), ("next",)):
        post = td.get((*root, "posterior_belief"))
        exact = td.get((*root, "exact_belief"))
        assert post.shape == (16, 30, 5)
        assert torch.isfinite(post).all()
        assert (post - exact).abs().max() < TOL
    # Prior at t > 0 within a trial = P[a]ᵀ b_{t-1}, computed here from the exact beliefs.
    exact = td["exact_belief"]
    prior = td["next", "prior_belief"]
    expected = predict(exact, env.model.transition, td["action"])
    assert (prior - expected).abs().max() < TOL
    # At reset rows the prior is the initial belief b̃_0 = [1, 0, 0, 0, 0].
    reset_rows = td["step_count"].squeeze(-1) == 0
    assert (td["prior_belief"][reset_rows] - env.model.initial_belief).abs().max() < TOL


def test_matches_exact_bayes_reference_filter():
    from dbmm_rl.benchmarks.reference_filters import ExactBayesFilter

    env = bridge_env(n=8, horizon=10, seed=3)
    dbmm = exact_bridge_dbmm(env.model)
    tenv = TransformedEnv(env, Compose(BeliefFilter(dbmm), ExactBayesFilter(env.model)))
    td = tenv.rollout(25, UniformRandomPolicy(tenv.action_spec, seed=2), break_when_any_done=False)
    assert (td["posterior_belief"] - td["bayes_belief"]).abs().max() < TOL
    assert (td["next", "posterior_belief"] - td["next", "bayes_belief"]).abs().max() < TOL


def test_partial_reset_only_resets_masked_rows():
    env = bridge_env(n=4, horizon=50, seed=5)
    dbmm = exact_bridge_dbmm(env.model)
    tenv = TransformedEnv(env, BeliefFilter(dbmm))
    policy = UniformRandomPolicy(tenv.action_spec, seed=0)
    td = tenv.reset()
    for _ in range(4):
        td = step_mdp(tenv.step(policy(td)))
    before = td["posterior_belief"].clone()
    before_prior = td["prior_belief"].clone()
    assert (before - td["exact_belief"]).abs().max() < TOL
    rows = torch.tensor([True, False, True, False])
    td.set("_reset", rows.unsqueeze(-1))
    td = tenv.reset(td)
    assert (td["step_count"].squeeze(-1) == torch.tensor([0, 4, 0, 4])).all()
    # Kept rows: beliefs untouched. Reset rows: b̃_0 and its posterior.
    assert torch.equal(td["posterior_belief"][~rows], before[~rows])
    assert torch.equal(td["prior_belief"][~rows], before_prior[~rows])
    assert (td["prior_belief"][rows] - env.model.initial_belief).abs().max() < TOL
    assert (td["posterior_belief"] - td["exact_belief"]).abs().max() < TOL
    # Filtering continues correctly on both kinds of rows.
    for _ in range(5):
        td = step_mdp(tenv.step(policy(td)))
        assert (td["posterior_belief"] - td["exact_belief"]).abs().max() < TOL


def test_partial_reset_ignores_placeholders_of_rows_not_reset():
    # A batched env may return anything for rows it does not reset; only reset rows are read.
    env = bridge_env(n=3)
    filt = BeliefFilter(exact_bridge_dbmm(env.model))
    tenv = TransformedEnv(env, filt)
    previous = tenv.reset()
    previous.set("posterior_belief", torch.full((3, 5), 0.2))
    rows = torch.tensor([False, True, False])
    reset_td = previous.select("observation").clone()
    reset_td["observation"] = torch.tensor([99, 1, -5])  # rows 0, 2: out-of-range placeholders
    inputs = previous.select("posterior_belief").set("_reset", rows.unsqueeze(-1))
    out = filt._reset(inputs, reset_td)
    # Kept rows: the caller's beliefs. Reset row: b̃_0 = δ_0, and δ_0 stays after o_0 = 1.
    assert torch.equal(out["posterior_belief"][~rows], torch.full((2, 5), 0.2))
    assert torch.allclose(out["posterior_belief"][1], torch.tensor([1.0, 0, 0, 0, 0]), atol=TOL)
    assert torch.allclose(out["prior_belief"][1], torch.tensor([1.0, 0, 0, 0, 0]), atol=TOL)
    with pytest.raises(ValueError, match="'observation'.*outside"):
        filt._reset(previous.select("posterior_belief").set("_reset", torch.ones(3, 1, dtype=torch.bool)), reset_td)


def test_filter_holds_the_trainers_module_not_a_copy():
    env = bridge_env(n=3, horizon=20, seed=7)
    dbmm = exact_bridge_dbmm(env.model)
    filt = BeliefFilter(dbmm)
    assert filt.dbmm is dbmm
    tenv = TransformedEnv(env, filt)
    td = tenv.reset()
    td.set("action", torch.tensor([0, 1, 2]))
    exact_step = tenv.step(td.clone())["next", "posterior_belief"]
    # The trainer updates parameters in place (as an optimiser does) ...
    with torch.no_grad():
        # state 0 now explains observation 1 better: b changes wherever o = 1 is possible
        dbmm.observation.module.out.weight[:, 0] += torch.tensor([-2.0, 2.0, 0.0])
    tenv.set_seed(7)
    td = tenv.reset()
    td.set("action", torch.tensor([0, 1, 2]))
    nxt = tenv.step(td.clone())["next"]
    # ... and the very next step uses the new parameters.
    expected_prior, expected_post = dbmm.step(td["posterior_belief"], td["action"], nxt["observation"])
    assert torch.allclose(nxt["posterior_belief"], expected_post, atol=1e-6)
    assert (nxt["posterior_belief"] - exact_step).abs().max() > 1e-2


def test_no_gradients_during_collection():
    env = bridge_env(n=2, horizon=5)
    dbmm = exact_bridge_dbmm(env.model)
    assert any(p.requires_grad for p in dbmm.parameters())
    tenv = TransformedEnv(env, BeliefFilter(dbmm))
    td = tenv.rollout(4, UniformRandomPolicy(tenv.action_spec, seed=0))
    for key in ("prior_belief", "posterior_belief", ("next", "prior_belief"), ("next", "posterior_belief")):
        assert not td.get(key).requires_grad


def test_observation_spec_extended():
    env = bridge_env(n=3)
    tenv = TransformedEnv(env, BeliefFilter(exact_bridge_dbmm(env.model), posterior_key="b", prior_key="b_tilde"))
    spec = tenv.observation_spec
    for key in ("b", "b_tilde"):
        assert spec[key].shape == (3, 5)
        assert spec[key].dtype == torch.float32
    td = tenv.rollout(3, UniformRandomPolicy(tenv.action_spec, seed=0))
    assert td["b"].shape == (3, 3, 5) and "posterior_belief" not in td.keys()
    assert spec.is_in(tenv.reset().select(*spec.keys(True, True)))


@pytest.mark.parametrize("batched_cls", [SerialEnv, ParallelEnv])
def test_serial_and_parallel_env(batched_cls):
    # Picklable, and importing only envs.bridge in ParallelEnv's spawned workers.
    factory = partial(BridgeMaintenanceEnv, BridgeParams(horizon=4), batch_size=2, ground_truth=True)
    # fork: no re-import of torch in the workers (spawn pickling is covered by the MultiSyncCollector test)
    base = batched_cls(2, factory, **({"mp_start_method": "fork"} if batched_cls is ParallelEnv else {}))
    dbmm = exact_bridge_dbmm()
    tenv = TransformedEnv(base, BeliefFilter(dbmm))
    tenv.set_seed(11)
    try:
        policy = UniformRandomPolicy(tenv.full_action_spec, seed=4)
        td = tenv.rollout(9, policy, break_when_any_done=False)
        # Partial reset across workers: only (worker 0, env 1) and (worker 1, env 0).
        last = step_mdp(td[..., -1].clone())
        rows = torch.tensor([[False, True], [True, False]])
        last.set("_reset", rows.unsqueeze(-1))
        after = tenv.reset(last.clone())
    finally:
        tenv.close()
    assert torch.equal(after["posterior_belief"][~rows], last["posterior_belief"][~rows])
    assert (after["step_count"][rows] == 0).all() and (after["step_count"][~rows] > 0).all()
    assert (after["prior_belief"][rows] - torch.tensor([1.0, 0, 0, 0, 0])).abs().max() < TOL
    assert (after["posterior_belief"] - after["exact_belief"]).abs().max() < TOL
    assert td.batch_size == (2, 2, 9)
    for root in ((), ("next",)):
        diff = td.get((*root, "posterior_belief")) - td.get((*root, "exact_belief"))
        assert diff.abs().max() < TOL
    assert (td["step_count"][..., 4, 0] == 0).all()  # auto-reset inside the rollout


# --------------------------------------------------------------------------- bad input
class CorruptObservation(Transform):
    """Test helper: writes ``value`` into ``("next", "observation")`` of ``row`` at step ``at``."""

    def __init__(self, row: int, at: int, value: float):
        super().__init__()
        self.row, self.at, self.value = row, at, value

    def _step(self, tensordict, next_tensordict):
        if int(next_tensordict["step_count"][self.row]) == self.at:
            obs = next_tensordict["observation"].clone()
            obs[self.row] = self.value
            next_tensordict.set("observation", obs)
        return next_tensordict


def continuous_dbmm(seed: int = 0):
    torch.manual_seed(seed)
    return build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian",
                      architecture="gated", hidden=16)


def continuous_env(n=3, horizon=10, seed=0):
    return ContinuousMaintenanceEnv(ContinuousParams(horizon=horizon), batch_size=n, seed=seed)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_nan_or_inf_observation_raises(value):
    env = continuous_env()
    tenv = TransformedEnv(env, Compose(CorruptObservation(row=1, at=3, value=value), BeliefFilter(continuous_dbmm())))
    with pytest.raises(ValueError, match="observation"):
        tenv.rollout(6, UniformRandomPolicy(tenv.action_spec, seed=0))


def test_missing_skip_posterior_equals_prior():
    env = continuous_env(n=3, horizon=10, seed=2)
    dbmm = continuous_dbmm()
    tenv = TransformedEnv(env, Compose(CorruptObservation(row=1, at=3, value=float("nan")),
                                       BeliefFilter(dbmm, missing="skip")))
    td = tenv.rollout(6, UniformRandomPolicy(tenv.action_spec, seed=0))
    nxt = td["next"]
    assert torch.isfinite(nxt["posterior_belief"]).all() and torch.isfinite(nxt["prior_belief"]).all()
    # Step index 2 produced step_count 3: the missing o_3 of row 1.
    assert torch.isnan(nxt["observation"][1, 2]).all()
    assert torch.equal(nxt["posterior_belief"][1, 2], nxt["prior_belief"][1, 2])
    # Independent replay with DBMM.step: the missing step keeps the prior, the others update.
    with torch.no_grad():
        prior, post = dbmm.initial_posterior(td["observation"][:, 0])
        assert torch.allclose(post, td["posterior_belief"][:, 0], atol=1e-6)
        for t in range(6):
            obs = nxt["observation"][:, t]
            missing = torch.isnan(obs).any(-1)
            prior, new_post = dbmm.step(post, td["action"][:, t], torch.nan_to_num(obs))
            post = torch.where(missing.unsqueeze(-1), prior, new_post)
            assert torch.allclose(post, nxt["posterior_belief"][:, t], atol=1e-5)
            assert torch.allclose(prior, nxt["prior_belief"][:, t], atol=1e-5)
    # Rows without missing data are unaffected: equal to filtering their whole sequence.
    obs_seq = torch.cat([td["observation"][[0, 2]], nxt["observation"][[0, 2], -1:]], 1)
    act_seq = torch.cat([td["action"][[0, 2]], td["action"][[0, 2], -1:]], 1)
    with torch.no_grad():
        full = dbmm.filter(obs_seq, act_seq)
    assert torch.allclose(full["posterior_belief"][:, 1:], nxt["posterior_belief"][[0, 2]], atol=1e-5)


def test_missing_first_observation_keeps_initial_prior():
    env = continuous_env(n=3)
    dbmm = continuous_dbmm()
    filt = BeliefFilter(dbmm, missing="skip")
    tenv = TransformedEnv(env, filt)
    reset = env.reset()
    reset["observation"][2] = float("nan")
    out = filt._reset(reset.empty(), reset.clone())
    prior, post = out["prior_belief"], out["posterior_belief"]
    assert torch.equal(post[2], prior[2]) and torch.isfinite(post).all()
    with torch.no_grad():
        _, expected = dbmm.initial_posterior(reset["observation"][:2])
    assert torch.allclose(post[:2], expected, atol=1e-6)
    strict = TransformedEnv(continuous_env(n=3), BeliefFilter(dbmm)).transform
    with pytest.raises(ValueError, match="'observation'.*NaN"):
        strict._reset(reset.empty(), reset.clone())


def test_out_of_range_observation_raises():
    env = bridge_env(n=3)
    tenv = TransformedEnv(env, Compose(CorruptObservation(row=0, at=2, value=7), BeliefFilter(exact_bridge_dbmm())))
    with pytest.raises(ValueError, match="'observation'.*outside"):
        tenv.rollout(5, UniformRandomPolicy(tenv.action_spec, seed=0))


def _reset_and_next(tenv, action):
    td = tenv.reset()
    td.set("action", action)
    nxt = tenv.base_env._step(td.clone())  # a valid next tensordict from the env itself
    return td, nxt


def test_bad_action_and_observation_dtype_shape_raise():
    env = bridge_env(n=3)
    filt = BeliefFilter(exact_bridge_dbmm())
    tenv = TransformedEnv(env, filt)
    td, nxt = _reset_and_next(tenv, torch.tensor([0, 1, 2]))
    good = filt._step(td.clone(), nxt.clone())
    assert torch.isfinite(good["posterior_belief"]).all()
    cases = [
        ("action", td.clone().set("action", torch.tensor([0, 4, 1])), nxt, "'action'.*outside"),
        ("action", td.clone().set("action", torch.tensor([0.0, 1.0, 1.0])), nxt, "'action'.*dtype"),
        ("observation", td, nxt.clone().set("observation", torch.tensor([0, 1, 1], dtype=torch.int32)),
         "'observation'.*dtype"),
        ("observation", td, nxt.clone().set("observation", torch.tensor([0, -1, 1])), "'observation'.*outside"),
        ("observation", td, nxt.clone().set("observation", torch.zeros(3, 1, dtype=torch.int64)),
         "'observation'.*shape"),
    ]
    for _, root, nxt_td, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            filt._step(root, nxt_td.clone())
    # Step before reset: no previous posterior.
    with pytest.raises(ValueError, match="posterior_belief"):
        filt._step(td.clone().exclude("posterior_belief"), nxt.clone())


def test_non_finite_continuous_action_raises():
    env = continuous_env(n=2)
    filt = BeliefFilter(continuous_dbmm())
    tenv = TransformedEnv(env, filt)
    td, nxt = _reset_and_next(tenv, torch.full((2, 1), 0.5))
    assert torch.isfinite(filt._step(td.clone(), nxt.clone())["posterior_belief"]).all()
    with pytest.raises(ValueError, match="'action'.*NaN"):
        filt._step(td.clone().set("action", torch.tensor([[0.5], [float("nan")]])), nxt.clone())
    with pytest.raises(ValueError, match="'action'.*outside"):
        filt._step(td.clone().set("action", torch.tensor([[0.5], [1.5]])), nxt.clone())


def test_non_finite_belief_from_the_model_raises():
    env = bridge_env(n=2)
    dbmm = exact_bridge_dbmm(env.model)
    with torch.no_grad():
        dbmm.observation.module.out.bias.fill_(float("nan"))
    tenv = TransformedEnv(env, BeliefFilter(dbmm))
    with pytest.raises(ValueError, match="non-finite"):
        tenv.reset()


def test_skip_accepted_for_autoregressive_models_and_bad_mode_refused():
    dbmm = exact_bridge_dbmm()
    assert BeliefFilter(dbmm, missing="skip", autoregressive=True).missing == "skip"
    with pytest.raises(ValueError, match="missing"):
        BeliefFilter(dbmm, missing="ignore")


def test_forward_outside_env_points_to_dbmm_filter():
    filt = BeliefFilter(exact_bridge_dbmm())
    with pytest.raises(NotImplementedError, match="DBMM.filter"):
        filt(bridge_env(n=1).reset())


def test_autoregressive_model_gets_previous_observation():
    # An autoregressive κ/Q_ψ (railway-style, here on bridge data): the online filter must feed
    # o_{t-1} from the root tensordict, so it agrees with DBMM.filter on the whole sequence.
    torch.manual_seed(0)
    dbmm = build_dbmm(belief="categorical", n_states=4, n_actions=4, observation="categorical", n_observations=3,
                      architecture="gated", hidden=16, autoregressive_obs=True)
    assert dbmm.autoregressive
    env = bridge_env(n=4, horizon=7, seed=2)
    tenv = TransformedEnv(env, BeliefFilter(dbmm))
    assert tenv.transform.autoregressive
    td = tenv.rollout(7, UniformRandomPolicy(tenv.action_spec, seed=3))
    obs = torch.cat([td["observation"], td["next", "observation"][:, -1:]], 1)
    act = torch.cat([td["action"], td["action"][:, -1:]], 1)
    with torch.no_grad():
        full = dbmm.filter(obs, act)
    assert (full["posterior_belief"][:, :-1] - td["posterior_belief"]).abs().max() < TOL
    assert (full["posterior_belief"][:, 1:] - td["next", "posterior_belief"]).abs().max() < TOL
    # Without o_{t-1} the beliefs differ: the test can tell.
    with torch.no_grad():
        _, wrong = dbmm.step(td["posterior_belief"][:, 2], td["action"][:, 2], td["next", "observation"][:, 2],
                             prev_observation=torch.zeros_like(td["observation"][:, 2]))
    assert (wrong - td["next", "posterior_belief"][:, 2]).abs().max() > 1e-4


def test_autoregressive_skip_online_equals_filter_with_gaps():
    # railway: κ reads o_{t-1}; a NaN observation is missing, the next step has no o_{t-1}
    from envs import RailwayMaintenanceEnv
    env = RailwayMaintenanceEnv(batch_size=(3,), seed=1)
    torch.manual_seed(0)
    dbmm = build_dbmm(belief="categorical", n_states=4, n_actions=3, observation="truncated_student_t",
                      obs_upper_bound=0.0, autoregressive_obs=True, architecture="bayes_kappa", hidden=8)
    tenv = TransformedEnv(env, Compose(CorruptObservation(row=1, at=3, value=float("nan")),
                                       BeliefFilter(dbmm, missing="skip")))
    td = tenv.rollout(6, UniformRandomPolicy(tenv.action_spec, seed=0))
    obs = torch.cat([td["observation"], td["next", "observation"][:, -1:]], 1)
    act = torch.cat([td["action"], td["action"][:, -1:]], 1)
    observed = ~torch.isnan(obs).any(-1)
    assert not observed[1, 3] and observed.sum() == observed.numel() - 1
    with torch.no_grad():
        full = dbmm.filter(obs, act, observed=observed)
    torch.testing.assert_close(full["posterior_belief"][:, 1:], td["next", "posterior_belief"], atol=1e-5, rtol=1e-5)
    assert torch.equal(td["next", "posterior_belief"][1, 2], td["next", "prior_belief"][1, 2])


@pytest.mark.parametrize("case", ["bridge_on_continuous", "actions_3_on_4", "observations_5_on_3", "float64"])
def test_dbmm_checked_against_env_specs_when_appended(case):
    if case == "bridge_on_continuous":
        env, dbmm, match = continuous_env(), exact_bridge_dbmm(), "'observation'.*int64.*float32"
    else:
        env = bridge_env(n=2)
        kw = dict(belief="categorical", n_states=4, n_actions=4, observation="categorical", n_observations=3,
                  architecture="gated", hidden=8)
        if case == "actions_3_on_4":
            kw["n_actions"], match = 3, r"'action'.*\[0, 3\).*n=4"
        elif case == "observations_5_on_3":
            kw["n_observations"], match = 5, r"'observation'.*\[0, 5\).*n=3"
        else:
            env, match = continuous_env(), "'observation'.*float64.*float32"
            kw = dict(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", architecture="mlp", hidden=8)
        dbmm = build_dbmm(**kw)
        if case == "float64":
            dbmm = dbmm.double()
    with pytest.raises(ValueError, match=match):
        TransformedEnv(env, BeliefFilter(dbmm))


def test_matching_dbmm_accepted_and_outputs_carry_no_gradient():
    tenv = TransformedEnv(continuous_env(n=2), BeliefFilter(continuous_dbmm()))
    td = tenv.rollout(3, UniformRandomPolicy(tenv.action_spec, seed=0))
    assert not td["next", "posterior_belief"].requires_grad
