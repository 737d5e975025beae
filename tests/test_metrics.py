"""Metrics against independent computations (numpy loops, scipy, brute force, closed form)."""
import itertools
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.stats
import torch

from dbmm_rl.benchmarks import metrics
def _random_beliefs(n, s, seed=0):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(n, s, generator=g) * 2
    belief = logits.softmax(-1)
    state = torch.randint(0, s, (n,), generator=g)
    return belief, state


def test_paper_ce_is_softmax_of_probabilities():
    belief, state = _random_beliefs(200, 5)
    b = belief.double().numpy()
    expected = np.mean([-(b[i, state[i]] - np.log(np.exp(b[i]).sum())) for i in range(len(b))])
    assert metrics.paper_ce(belief, state).item() == pytest.approx(expected, rel=1e-10)
    # the figure's anchor: a uniform belief over 5 states scores log 5
    uniform = torch.full((7, 5), 0.2)
    assert metrics.paper_ce(uniform, torch.zeros(7, dtype=torch.long)).item() == pytest.approx(math.log(5))


def test_proper_ce_and_floor():
    belief, state = _random_beliefs(300, 4, seed=1)
    b = belief.double().numpy()
    expected = np.mean([-np.log(b[i, state[i]]) for i in range(len(b))])
    reshaped = metrics.proper_ce(belief.reshape(3, 100, 4), state.reshape(3, 100)).item()
    assert reshaped == pytest.approx(expected, rel=1e-10)
    zero = torch.tensor([[0.0, 1.0]])
    value = metrics.proper_ce(zero, torch.tensor([0]))
    assert torch.isfinite(value) and value.item() == pytest.approx(-math.log(metrics.PROB_FLOOR))


def test_kl_categorical_matches_scipy_and_handles_zeros():
    p, _ = _random_beliefs(50, 5, seed=2)
    q, _ = _random_beliefs(50, 5, seed=3)
    p[0] = torch.tensor([0.0, 0.5, 0.5, 0.0, 0.0])
    expected = np.mean([scipy.stats.entropy(p[i].double().numpy(), q[i].double().numpy()) for i in range(50)])
    # scipy renormalises the float32 inputs, hence 1e-6
    assert metrics.kl_categorical(p, q).item() == pytest.approx(expected, rel=1e-6)
    assert metrics.kl_categorical(p, p).item() == pytest.approx(0.0, abs=1e-12)


def test_align_states_brute_force_and_accuracy():
    g = torch.Generator().manual_seed(4)
    n_states = 4
    true = torch.randint(0, n_states, (2000,), generator=g)
    hidden_perm = torch.tensor([2, 0, 3, 1])
    # learned label = hidden_perm[true] most of the time, noise otherwise
    noise = torch.randint(0, n_states, (2000,), generator=g)
    keep = torch.rand(2000, generator=g) < 0.7
    pred = torch.where(keep, hidden_perm[true], noise)
    perm = metrics.align_states(true, pred, n_states)
    # brute force: the relabelling with the most agreements
    best = max(itertools.permutations(range(n_states)),
               key=lambda pm: int((torch.tensor(pm)[pred] == true).sum()))
    assert perm.tolist() == list(best)
    assert (perm[hidden_perm] == torch.arange(n_states)).all()
    aligned = perm[pred]
    mca = metrics.multiclass_accuracy(true, aligned, n_states)
    for k in range(n_states):
        sel = true == k
        assert mca[k].item() == pytest.approx((aligned[sel] == k).double().mean().item())


def test_permute_belief_moves_columns_with_perm():
    belief, _ = _random_beliefs(10, 4, seed=5)
    perm = torch.tensor([2, 0, 3, 1])
    out = metrics.permute_belief(belief, perm)
    for k in range(4):
        assert torch.equal(out[:, perm[k]], belief[:, k])
    # argmax of the aligned belief equals the aligned argmax
    assert torch.equal(out.argmax(-1), perm[belief.argmax(-1)])


def test_kl_gaussian_by_numerical_integration():
    mp, sp, mq, sq = 0.3, 0.2, -0.1, 0.5
    p = scipy.stats.norm(mp, sp)
    q = scipy.stats.norm(mq, sq)
    expected, _ = scipy.integrate.quad(lambda x: p.pdf(x) * (p.logpdf(x) - q.logpdf(x)), -5, 5)
    value = metrics.kl_gaussian(torch.tensor(mp), torch.tensor(sp), torch.tensor(mq), torch.tensor(sq))
    assert value.item() == pytest.approx(expected, rel=1e-7)


def test_mse_and_pit():
    g = torch.Generator().manual_seed(6)
    x = torch.randn(100, generator=g)
    y = torch.randn(100, generator=g)
    assert metrics.mse(x, y).item() == pytest.approx(float(np.mean((x.numpy() - y.numpy()) ** 2)), rel=1e-6)
    pit = metrics.gaussian_pit(x, torch.tensor(0.1), torch.tensor(1.3))
    assert np.allclose(pit.numpy(), scipy.stats.norm(0.1, 1.3).cdf(x.numpy()))


def test_pit_ks_matches_scipy():
    g = torch.Generator().manual_seed(7)
    u = torch.rand(500, generator=g) ** 1.3
    expected = scipy.stats.kstest(u.numpy(), "uniform").statistic
    assert metrics.pit_ks(u).item() == pytest.approx(expected, rel=1e-6)


def test_gen_tv_matches_loop():
    g = torch.Generator().manual_seed(8)
    a = torch.randint(0, 3, (40, 6), generator=g)
    b = torch.randint(0, 3, (25, 6), generator=g)
    per_step = []
    for t in range(6):
        ha = np.bincount(a[:, t].numpy(), minlength=3) / 40
        hb = np.bincount(b[:, t].numpy(), minlength=3) / 25
        per_step.append(0.5 * np.abs(ha - hb).sum())
    assert metrics.gen_tv(a, b, 3).item() == pytest.approx(np.mean(per_step), rel=1e-10)
    assert metrics.gen_tv(a, a, 3).item() == 0.0


def test_gen_w1_matches_scipy():
    g = torch.Generator().manual_seed(9)
    a = torch.randn(37, 5, 1, generator=g)
    b = torch.randn(23, 5, 1, generator=g) * 1.5 + 0.3
    expected = np.mean([scipy.stats.wasserstein_distance(a[:, t, 0].numpy(), b[:, t, 0].numpy()) for t in range(5)])
    assert metrics.gen_w1(a, b).item() == pytest.approx(expected, rel=1e-6)


def test_bad_inputs_raise():
    belief, state = _random_beliefs(5, 3)
    with pytest.raises(ValueError, match="state"):
        metrics.proper_ce(belief, state[:4])
    with pytest.raises(ValueError, match="non-finite"):
        metrics.paper_ce(torch.full((2, 3), float("nan")), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="std_q"):
        metrics.kl_gaussian(torch.zeros(1), torch.ones(1), torch.zeros(1), torch.zeros(1))


def test_reference_figures_of_the_exact_bridge_belief():
    """docs/benchmarks.md: under the ε=0.2 policy the exact belief over 500 trials × 100 steps scores
    paper-CE 1.066, proper CE 0.331, MCA [0.963, 0.367, 0.435, 0.079, 0.990] (one sample of
    500 trials; tolerances cover the seed-to-seed spread, measured ≈ 0.003 / 0.005 / ≤ 0.07).
    Simulated straight from the model description (no env plumbing), beliefs b_1..b_100."""
    from envs.inference import bayes_update, predict
    from envs.bridge import BridgeModel

    model = BridgeModel()
    g = torch.Generator().manual_seed(0)
    n = 500
    state = model.sample_initial_state((n,), g)
    log_b, _ = bayes_update(torch.log(model.initial_belief).expand(n, -1),
                            model.obs_loglik(model.sample_observation(state, generator=g)))
    beliefs, states = [], []
    for _ in range(100):
        explore = torch.rand(n, generator=g) < 0.2
        action = torch.where(explore, torch.randint(0, 4, (n,), generator=g), torch.zeros(n, dtype=torch.long))
        state = model.sample_transition(state, action, g)
        obs = model.sample_observation(state, generator=g)
        log_b, _ = bayes_update(torch.log(predict(log_b.exp(), model.transition, action)), model.obs_loglik(obs))
        beliefs.append(log_b.exp())
        states.append(state)
    belief, state = torch.stack(beliefs, 1), torch.stack(states, 1)
    assert metrics.paper_ce(belief, state).item() == pytest.approx(1.066, abs=0.012)
    assert metrics.proper_ce(belief, state).item() == pytest.approx(0.331, abs=0.02)
    mca = metrics.multiclass_accuracy(state, belief.argmax(-1), 5)
    assert np.allclose(mca.numpy(), [0.963, 0.367, 0.435, 0.079, 0.990], atol=0.08)
    # the uniform belief is the other anchor of the paper's figure
    assert metrics.paper_ce(torch.full_like(belief, 0.2), state).item() == pytest.approx(math.log(5))


def test_reliability_bins_match_loop():
    belief, state = _random_beliefs(400, 3, seed=10)
    mean_p, freq, count = metrics.reliability_bins(belief, state, n_bins=4)
    b = belief.double().numpy()
    for k in range(4):
        ps, hits = [], []
        for i in range(400):
            for c in range(3):
                if min(int(b[i, c] * 4), 3) == k:
                    ps.append(b[i, c])
                    hits.append(float(state[i] == c))
        assert count[k].item() == len(ps)
        assert mean_p[k].item() == pytest.approx(np.mean(ps))
        assert freq[k].item() == pytest.approx(np.mean(hits))


# ------------------------------------------------------------------ metric suites
def _rollout(env, filters, steps=8):
    from torchrl.envs import Compose, TransformedEnv

    from dbmm_rl.training.data import trajectories_to_sequences
    from dbmm_rl.training.policies import UniformRandomPolicy

    tenv = TransformedEnv(env, Compose(*filters))
    rollout = tenv.rollout(steps, UniformRandomPolicy(env.action_spec, seed=0), break_when_any_done=False)
    return rollout, trajectories_to_sequences(rollout)


def test_discrete_suite_scores_a_relabelled_exact_belief_as_exact():
    from envs import BridgeMaintenanceEnv

    from dbmm_rl.benchmarks.reference_filters import ExactBayesFilter

    env = BridgeMaintenanceEnv(batch_size=(40,), seed=0, ground_truth=True)
    rollout, sequences = _rollout(env, [ExactBayesFilter(env.model)])
    exact = rollout["next", "bayes_belief"]
    # the "learned" belief is the exact one with its states relabelled: alignment must undo it
    perm = torch.tensor([2, 0, 4, 1, 3])
    rollout["next", "posterior_belief"] = exact[..., perm]
    suite = metrics.DiscreteBeliefMetrics(metrics.ObservationTV())
    row, diagnostics = suite.score_beliefs(rollout, sequences, None, env.model)
    assert sorted(row) == sorted(suite.belief_columns(5))
    assert row["ce_dbmm"] == pytest.approx(row["ce_exact"], rel=1e-6)
    assert row["paper_ce_dbmm"] == pytest.approx(row["paper_ce_exact"], rel=1e-6)
    assert row["kl_exact_dbmm"] == pytest.approx(0.0, abs=1e-9)
    assert row["accuracy_dbmm"] == row["accuracy_exact"]
    assert row["ce_exact"] < math.log(5)  # the exact filter beats a uniform belief
    assert diagnostics["confusion"]["exact"] == diagnostics["confusion"]["DBMM (aligned)"]
    with pytest.raises(ValueError, match="must equal the env's 5 states"):
        rollout["next", "posterior_belief"] = exact[..., :3]
        suite.score_beliefs(rollout, sequences, None, env.model)


def test_gaussian_suite_scores_the_particle_filter_belief_as_the_particle_filter():
    import types

    from envs import ContinuousMaintenanceEnv

    from dbmm_rl.model.beliefs import GaussianBelief
    from dbmm_rl.benchmarks.reference_filters import EnsembleKalmanFilter, ParticleFilter

    env = ContinuousMaintenanceEnv(batch_size=(30,), seed=0, ground_truth=True)
    filters = [EnsembleKalmanFilter(env.model, seed=0, members=50), ParticleFilter(env.model, seed=1, particles=200)]
    rollout, sequences = _rollout(env, filters)
    pf = rollout["next", "pf_belief"]
    rollout["next", "posterior_belief"] = torch.cat([pf[..., :1], pf[..., 1:].clamp_min(1e-6)], -1)
    dbmm = types.SimpleNamespace(family=GaussianBelief(1))
    suite = metrics.GaussianBeliefMetrics(metrics.ObservationW1())
    row, diagnostics = suite.score_beliefs(rollout, sequences, dbmm, env.model)
    assert sorted(row) == sorted(suite.belief_columns(None))
    assert row["mse_dbmm"] == pytest.approx(row["mse_pf"], rel=1e-6)
    assert row["kl_dbmm"] == pytest.approx(0.0, abs=1e-9)
    assert row["mse_pf"] < row["mse_obs"]  # filtering beats reading the noisy sensor
    assert diagnostics["pit"]["DBMM"].shape == (30 * 8,)


def test_simulator_metrics_compare_against_the_observed_sample():
    observed = torch.tensor([[0, 1, 2], [0, 1, 2]])
    shifted = torch.tensor([[1, 1, 2], [1, 1, 2]])
    model = type("M", (), {"n_observations": 3})
    assert metrics.ObservationTV()(shifted, observed, observed, model) == {"gen_tv": pytest.approx(1 / 3),
                                                                            "gen_tv_floor": 0.0}
    real = torch.zeros(5, 4, 1)
    assert metrics.ObservationW1()(real + 2.0, real - 0.5, real, None) == {"gen_w1": 2.0, "gen_w1_floor": 0.5}


def test_gaussian_suite_scores_reference_columns_on_the_filtered_trials_only():
    import types

    from envs import ContinuousMaintenanceEnv

    from dbmm_rl.model.beliefs import GaussianBelief
    from dbmm_rl.benchmarks.reference_filters import EnsembleKalmanFilter, ParticleFilter

    env = ContinuousMaintenanceEnv(batch_size=(12,), seed=1, ground_truth=True)
    filters = [EnsembleKalmanFilter(env.model, seed=0, members=50, trials=8),
               ParticleFilter(env.model, seed=1, particles=200, trials=5)]
    rollout, sequences = _rollout(env, filters)
    nxt = rollout["next"]
    # the DBMM belief: the observation with unit-ish std (any finite belief will do)
    nxt["posterior_belief"] = torch.cat([nxt["observation"], torch.full_like(nxt["observation"], 0.1)], -1)
    dbmm = types.SimpleNamespace(family=GaussianBelief(1))
    row, _ = metrics.GaussianBeliefMetrics(metrics.ObservationW1()).score_beliefs(rollout, sequences, dbmm, env.model)
    state, pf, enkf = nxt["state"], nxt["pf_belief"], nxt["enkf_belief"]
    assert torch.isnan(pf[5:]).all() and torch.isfinite(pf[:5]).all() and torch.isfinite(enkf[:8]).all()
    # independent computation: plain means over the filtered trials
    sq = lambda a, b: float(((a.double() - b.double()) ** 2).mean())  # noqa: E731
    assert row["mse_pf"] == pytest.approx(sq(pf[:5, :, :1], state[:5]), rel=1e-9)
    assert row["mse_enkf"] == pytest.approx(sq(enkf[:8, :, :1], state[:8]), rel=1e-9)
    assert row["mse_dbmm"] == pytest.approx(sq(nxt["observation"], state), rel=1e-9)
    assert row["mse_ratio_pf"] == pytest.approx(sq(nxt["observation"][:5], state[:5]) / row["mse_pf"], rel=1e-9)
    m, s = pf[:5, :, 0].double(), pf[:5, :, 1].double().clamp_min(1e-6)
    kl = (torch.log(0.1 / s) + (s**2 + (m - nxt["observation"][:5, :, 0].double()) ** 2) / (2 * 0.01) - 0.5).mean()
    assert row["kl_dbmm"] == pytest.approx(float(kl), rel=1e-5)
    for value in row.values():
        assert math.isfinite(value)
