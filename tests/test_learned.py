"""learned_model.json is the model; one state order everywhere (dbmm_rl.records.learned,
DBMM.permute_states)."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from hydra import compose, initialize_config_dir

from dbmm_rl.common.errors import UserError
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.records.format import filter_records
from dbmm_rl.records.learned import learned_model, model_arrays
from envs.hmm import hmm_filter

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")
K, A, M = 3, 2, 3


def _perturb(m, seed=0, scale=0.3):
    """Random non-zero weights everywhere (residual networks and corrections included)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return m


def _data(n=6, length=7, seed=1, continuous=False):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, length, 1, generator=g) if continuous else torch.randint(0, M, (n, length), generator=g)
    act = torch.randint(0, A, (n, length), generator=g)
    observed = torch.rand(n, length, generator=g) < 0.75
    mask = torch.arange(length) < torch.randint(3, length + 1, (n, 1), generator=g)
    return obs, act, mask, observed


@pytest.mark.parametrize("observation,autoregressive", [("categorical", False), ("categorical", True),
                                                         ("gaussian", False), ("gaussian", True)])
def test_permute_states_permutes_the_beliefs(observation, autoregressive):
    kw = {"n_observations": M} if observation == "categorical" else {}
    m = _perturb(build_dbmm(belief="categorical", n_states=K, n_actions=A, observation=observation,
                            architecture="bayes_kappa", hidden=8, autoregressive_obs=autoregressive, **kw))
    obs, act, mask, observed = _data(continuous=observation != "categorical")
    with torch.no_grad():
        before = m.filter(obs, act, mask=mask, observed=observed)
        order = [2, 0, 1]
        m.permute_states(order)
        after = m.filter(obs, act, mask=mask, observed=observed)
    for key in ("posterior_belief", "prior_belief", "obs_loglik"):
        torch.testing.assert_close(after[key], before[key][..., order], rtol=0, atol=2e-6)
    # ... and the change is real: the beliefs are not symmetric in the states
    assert (after["posterior_belief"] - before["posterior_belief"]).abs().max() > 1e-2


def test_permute_states_refuses_other_networks():
    m = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="gated", hidden=8)
    with pytest.raises(ValueError, match="Bayes-structured"):
        m.permute_states([1, 0, 2])
    m = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="bayes_kappa", hidden=8)
    with pytest.raises(ValueError, match="not a permutation"):
        m.permute_states([0, 0, 1])


def _hmm_model(observation="categorical", seed=0):
    kw = {"n_observations": M} if observation == "categorical" else {}
    m = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation=observation,
                   architecture="bayes_kappa", hidden=8, residual=False, **kw)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        m.transition_net.matrix_logits.copy_(1.5 * torch.randn(A, K, K, generator=g))
        m.initial_prior_raw.copy_(torch.randn(K, generator=g))
        for p in m.kappa.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=g))
    return m


def _records_frame(obs, act, mask, observed):
    rows = []
    for b in range(obs.shape[0]):
        end = int(mask[b].sum())
        for t in range(end):
            o = obs[b, t].item() if observed[b, t] else None
            rows.append({"trial": f"tr{b}", "t": t, "action": int(act[b, t]) if t < end - 1 else None,
                         "observation": o})
    return pd.DataFrame(rows)


def _filter_from_json(learned, obs, act, mask, observed):
    """The filter recomputed from learned_model.json alone (envs.hmm)."""
    initial = torch.tensor(learned["initial_belief"], dtype=torch.float64)
    transition = torch.tensor(learned["transition"], dtype=torch.float64)
    o = learned["observation"]
    if o["kind"] == "categorical":
        table = torch.tensor(o["probabilities"], dtype=torch.float64)  # [K, M]
        loglik = table.log().T[torch.where(observed, obs, 0)]
    else:
        loc = torch.tensor(o["loc"], dtype=torch.float64)[:, 0]
        scale = torch.tensor(o["scale"], dtype=torch.float64)[:, 0]
        loglik = torch.distributions.Normal(loc, scale).log_prob(torch.nan_to_num(obs.double()))
    return hmm_filter(initial, transition, loglik, act, observed=observed & mask, mask=mask).filtered


@pytest.mark.parametrize("observation", ["categorical", "gaussian"])
@pytest.mark.parametrize("order", [None, [1, 2, 0]])
def test_learned_model_json_reproduces_the_filter(observation, order):
    m = _hmm_model(observation)
    obs, act, mask, observed = _data(continuous=observation != "categorical")
    if order is not None:  # a saved model that carries its order in meta (older fits)
        m.meta = {"state_order": order}
    learned = json.loads(json.dumps(learned_model(m, order)))
    assert learned["hmm"] is True
    beliefs = filter_records(m, _records_frame(obs, act, mask, observed))
    from_json = _filter_from_json(learned, obs, act, mask, observed)
    b, t = np.nonzero(mask.numpy())
    np.testing.assert_allclose(beliefs[[f"b_{k}" for k in range(K)]].to_numpy(), from_json.numpy()[b, t],
                               atol=1e-5, rtol=0)


def test_model_arrays_are_the_json_and_refuse_non_hmms():
    m = _hmm_model()
    initial, transition, table = model_arrays(m)
    learned = learned_model(m)
    np.testing.assert_allclose(initial.numpy(), learned["initial_belief"], atol=1e-12)
    np.testing.assert_allclose(transition.numpy(), learned["transition"], atol=1e-12)
    np.testing.assert_allclose(table.numpy(), learned["observation"]["probabilities"], atol=1e-7)
    with pytest.raises(UserError, match="not a categorical table"):
        model_arrays(_hmm_model("gaussian"))
    with pytest.raises(UserError, match="non-zero residual"):
        model_arrays(_perturb(build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical",
                                         n_observations=M, architecture="bayes_kappa", hidden=8)))


def test_dbmm_fit_publishes_its_order_in_the_network(tmp_path):
    """After dbmm-fit the network's own state k is state k of learned_model.json and of b_k, and
    the JSON alone reproduces dbmm-filter's beliefs."""
    from dbmm_rl.records.fit import fit
    from dbmm_rl.records.io import load_model

    g = torch.Generator().manual_seed(3)
    obs, act, mask, observed = _data(n=40, length=12, seed=4)
    mask[:] = True
    df = _records_frame(obs, act, mask, observed)
    df.to_csv(tmp_path / "records.csv", index=False)
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("fit", overrides=[f"data={tmp_path / 'records.csv'}", "model.n_states=3", "model.hidden=8",
                                        "restarts=1", "screen_steps=0", "optim.max_steps=3", "progress=false",
                                        "figures=false", f"seed={int(torch.randint(0, 100, (1,), generator=g))}"])
    fit(cfg, tmp_path / "run")
    learned = json.loads((tmp_path / "run" / "learned_model.json").read_text())
    model = load_model(tmp_path / "run")
    assert learned["state_order"] == list(range(3)) and model.meta["state_order"] == list(range(3))
    initial, transition, table = model_arrays(model)
    np.testing.assert_allclose(transition.numpy(), learned["transition"], atol=1e-12)
    beliefs = filter_records(model, df)
    from_json = _filter_from_json(learned, obs, act, mask, observed)
    b, t = np.nonzero(mask.numpy())
    np.testing.assert_allclose(beliefs[[f"b_{k}" for k in range(3)]].to_numpy(), from_json.numpy()[b, t],
                               atol=1e-5, rtol=0)
    # state 0 is the most frequent most-likely state at t = 0 (the published order's definition)
    first = beliefs[beliefs["t"] == 0][[f"b_{k}" for k in range(3)]].to_numpy().argmax(1)
    counts = np.bincount(first, minlength=3)
    assert counts[0] == counts.max()


# ------------------------------------------------------------------------------ initial distribution
def test_stationary_distribution_solves_pi_p_equals_pi():
    from dbmm_rl.model.dbmm import stationary_distribution

    g = torch.Generator().manual_seed(5)
    p = torch.softmax(torch.randn(4, 4, generator=g, dtype=torch.float64), -1)
    pi = stationary_distribution(p)
    torch.testing.assert_close(pi @ p, pi, rtol=0, atol=1e-12)
    assert abs(pi.sum().item() - 1) < 1e-12 and bool((pi > 0).all())
    absorbing = torch.tensor([[0.8, 0.2, 0.0], [0.0, 0.7, 0.3], [0.0, 0.0, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(stationary_distribution(absorbing), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    two_classes = torch.eye(2, dtype=torch.float64)  # singular system: the long-run average from uniform
    torch.testing.assert_close(stationary_distribution(two_classes), torch.tensor([0.5, 0.5], dtype=torch.float64))


def test_initial_stationary_follows_the_matrices_and_is_differentiable():
    from dbmm_rl.model.dbmm import stationary_distribution

    m = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="bayes_kappa", hidden=8, residual=False, initial="stationary")
    assert not m.initial_prior_raw.requires_grad
    with torch.no_grad():
        m.transition_net.matrix_logits.copy_(torch.randn(A, K, K, generator=torch.Generator().manual_seed(6)))
    expected = stationary_distribution(m.transition_net.matrices()[0].detach().double())
    torch.testing.assert_close(m.initial_prior(()).double(), expected, rtol=0, atol=1e-6)
    obs, act, mask, observed = _data()
    td = m.filter(obs, act, mask=mask, observed=observed)
    torch.testing.assert_close(td["prior_belief"][:, 0].double(), expected.expand(obs.shape[0], -1),
                               rtol=0, atol=1e-6)
    td["log_posterior_belief"][:, 0, 0].sum().backward()
    assert m.transition_net.matrix_logits.grad[0].abs().sum() > 0  # b̃_0 depends on T[0]


def test_initial_fixed_is_kept_and_saved(tmp_path):
    from dbmm_rl.records.io import load_model, save_model

    probs = [0.7, 0.2, 0.1]
    m = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="bayes_kappa", hidden=8, initial="fixed", initial_probs=probs)
    assert "initial_prior_raw" not in dict(m.named_parameters())
    torch.testing.assert_close(m.initial_prior(()), torch.tensor(probs))
    torch.testing.assert_close(load_model(save_model(m, tmp_path)).initial_prior(()), torch.tensor(probs))
    with pytest.raises(ValueError, match="initial_probs"):
        build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="bayes_kappa", initial="fixed", initial_probs=[0.5, 0.5])
    with pytest.raises(ValueError, match="initial_probs"):
        build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="bayes_kappa", initial="fixed")
    with pytest.raises(ValueError, match="'stationary' needs the Bayes-structured transition"):
        build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="gated", initial="stationary")
    with pytest.raises(ValueError, match="initial: expected"):
        build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="bayes_kappa", initial="ergodic")


@pytest.mark.parametrize("initial", ["stationary", "fixed"])
def test_dbmm_fit_model_initial(tmp_path, initial):
    from dbmm_rl.model.dbmm import stationary_distribution
    from dbmm_rl.records.fit import fit
    from dbmm_rl.records.io import load_model

    obs, act, mask, observed = _data(n=30, length=10, seed=7)
    mask[:] = True
    _records_frame(obs, act, mask, observed).to_csv(tmp_path / "records.csv", index=False)
    extra = ["model.initial_probs=[0.6,0.3,0.1]"] if initial == "fixed" else []
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("fit", overrides=[f"data={tmp_path / 'records.csv'}", "model.n_states=3", "model.hidden=8",
                                        "restarts=1", "screen_steps=0", "optim.max_steps=3", "progress=false",
                                        "figures=false", f"model.initial={initial}", *extra])
    fit(cfg, tmp_path / "run")
    model = load_model(tmp_path / "run")
    learned = json.loads((tmp_path / "run" / "learned_model.json").read_text())
    b0 = torch.tensor(learned["initial_belief"], dtype=torch.float64)
    if initial == "stationary":
        torch.testing.assert_close(b0, stationary_distribution(model.transition_net.matrices()[0].double()),
                                   rtol=0, atol=1e-6)
    else:  # the given vector, relabelled with the states into the published order
        assert sorted(b0.tolist()) == pytest.approx(sorted([0.6, 0.3, 0.1]), abs=1e-6)
    assert model.build_kwargs["initial"] == initial


@pytest.mark.parametrize("observation", ["categorical", "gaussian", "truncated_normal", "truncated_student_t"])
def test_autoregressive_observation_parameters_on_the_stated_grid(observation):
    kw = {"n_observations": M} if observation == "categorical" else {}
    if observation.startswith("truncated"):
        kw["obs_upper_bound"] = 0.0
    m = _perturb(build_dbmm(belief="categorical", n_states=K, n_actions=A, observation=observation,
                            architecture="bayes_kappa", hidden=8, autoregressive_obs=True, **kw), seed=2)
    o = json.loads(json.dumps(learned_model(m)))["observation"]
    grid = o["prev_observation_grid"]
    assert len(grid) == (M if observation == "categorical" else 9) and len(o["after"]) == A
    states = torch.arange(K)
    a, g = 1, len(grid) // 2
    if observation == "categorical":
        prev = torch.full((K,), int(grid[g]))
    else:
        prev = torch.full((K, 1), grid[g])
        assert observation == "gaussian" or max(grid) <= 0.0
    dist = m.kappa.state_distribution(states, prev, torch.full((K,), a), torch.zeros(K, dtype=torch.bool))
    probe = torch.tensor([0, 1, 2]) if observation == "categorical" else torch.tensor([[-0.3], [-1.0], [-0.1]])
    want = dist.log_prob(probe)  # one probe value per state
    got = o["after"][a][g]
    if observation == "categorical":
        table = torch.tensor(got["probabilities"])
        torch.testing.assert_close(table[states, probe].log(), want, atol=1e-5, rtol=0)
    else:
        loc, scale = torch.tensor(got["loc"]).reshape(K), torch.tensor(got["scale"]).reshape(K)
        if observation == "gaussian":
            ref = torch.distributions.Normal(loc, scale).log_prob(probe[:, 0])
        elif observation == "truncated_normal":
            from envs.distributions import TruncatedNormal
            ref = TruncatedNormal(loc, scale, torch.tensor(0.0)).log_prob(probe[:, 0])
        else:
            from envs.distributions import TruncatedStudentT
            ref = TruncatedStudentT(torch.tensor(got["df"]), loc, scale, torch.tensor(0.0)).log_prob(probe[:, 0])
        torch.testing.assert_close(ref.float(), want.float(), atol=1e-4, rtol=0)
