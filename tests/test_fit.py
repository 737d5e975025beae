"""dbmm-fit end to end on small synthetic records: it learns, its outputs are consistent with an
independent recomputation, seeded runs reproduce; dbmm-filter against the exact Bayes filter."""
import csv
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from hydra import compose, initialize_config_dir

from envs.inference import forward_loglik
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.records.fit import elbo_sums, fit
from dbmm_rl.records.io import load_model
from dbmm_rl.records.format import filter_records, load_records, records_from_dataframe
from envs.models import DiscretePOMDP

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


class TinyHMM(DiscretePOMDP):
    """2 states, 2 actions, 3 observations; action 1 resets to state 0."""
    transition = torch.tensor([[[0.9, 0.1], [0.0, 1.0]], [[1.0, 0.0], [1.0, 0.0]]])
    observation_matrix = torch.tensor([[0.8, 0.15, 0.05], [0.05, 0.15, 0.8]])
    initial_belief = torch.tensor([0.9, 0.1])
    n_observations = 3

    def obs_loglik(self, observation, prev_observation=None, prev_action=None, is_first=None):
        return torch.log(self.observation_matrix).T[observation]

    def sample_observation(self, state, prev_observation=None, prev_action=None, is_first=None, generator=None):
        return torch.multinomial(self.observation_matrix[state], 1, generator=generator)[..., 0]


def _simulate(n=80, length=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = TinyHMM()
    s = torch.multinomial(m.initial_belief, n, replacement=True, generator=g)
    obs, act = [], []
    for _ in range(length):
        obs.append(torch.multinomial(m.observation_matrix[s], 1, generator=g)[:, 0])
        a = (torch.rand(n, generator=g) < 0.15).long()
        act.append(a)
        s = torch.multinomial(m.transition[a, s], 1, generator=g)[:, 0]
    return torch.stack(obs, 1), torch.stack(act, 1)


def _csv(path, obs, act, missing=None):
    n, length = obs.shape
    rows = []
    for b in range(n):
        for t in range(length):
            o = "" if missing is not None and missing[b, t] else int(obs[b, t])
            a = "" if t == length - 1 else int(act[b, t])
            rows.append(f"tr{b},{t},{a},{o}")
    path.write_text("trial,t,action,observation\n" + "\n".join(rows) + "\n")
    return path


def _cfg(data, *extra):
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose("fit", overrides=[f"data={data}", "model.n_states=2", "model.hidden=8", "restarts=3",
                                         "+model.extra.residual=false", "screen_steps=16", "optim.max_steps=160",
                                         "optim.batch_size=16", "optim.lr=0.05", "optim.patience_steps=20",
                                         "search.random=3", "search.structured=1", "search.lbfgs_passes=30",
                                         "progress=false", "figures=false",
                                         *extra])


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    d = tmp_path_factory.mktemp("fit")
    obs, act = _simulate()
    data = _csv(d / "records.csv", obs, act)
    summary = fit(_cfg(data, "figures=true"), d / "run")
    return d, data, summary, obs, act


def test_fit_learns(fitted):
    d, data, summary, obs, act = fitted
    records = load_records(data)
    val = records.subset([records.trials.index(t) for t in summary["validation_trials"]])
    exact = forward_loglik(TinyHMM(), val.data["observation"], val.data["action"]).mean().item()
    # The initial model is far from the data; the fit ends close to the true model's likelihood.
    assert summary["val_elbo"] > summary["initial_val_elbo"] + 0.15
    assert abs(summary["val_elbo"] - exact) < 0.03 * abs(exact)


def test_outputs_consistent(fitted):
    d, data, summary, obs, act = fitted
    run = d / "run"
    for name in ("metrics.csv", "summary.json", "model.pt", "learned_model.json", "figures/elbo.png",
                 "figures/learned_model.png"):
        assert (run / name).is_file(), name
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert set(rows[0]) == {"n_states", "restart", "stage", "epoch", "train_elbo", "val_elbo", "steps", "seconds"}
    kept = [r for r in rows if int(r["restart"]) == summary["best_restart"] and r["stage"] == "search"]
    assert len(kept) == 1 and float(kept[0]["val_elbo"]) == pytest.approx(summary["val_elbo"])
    assert max(float(r["val_elbo"]) for r in rows) >= summary["val_elbo"] - 1e-12
    # The saved model (refitted on every record) reproduces the reported ELBO when recomputed from scratch.
    model = load_model(run)
    records = load_records(data)
    total, count = elbo_sums(model, records.data)
    assert summary["refit"]["all_elbo"] >= summary["refit"]["all_elbo_before"] - 1e-9
    assert total / count == pytest.approx(summary["refit"]["all_elbo"], abs=1e-6)
    learned = json.loads((run / "learned_model.json").read_text())
    trans = np.asarray(learned["transition"])
    assert trans.shape == (2, 2, 2) and np.allclose(trans.sum(-1), 1, atol=1e-5)
    # State 0 is the most frequent initial state: the initial belief favours it.
    assert learned["initial_belief"][0] >= learned["initial_belief"][1]
    emis = np.asarray(learned["observation"]["probabilities"])
    # learned emissions match the truth up to the state order (states are identifiable here)
    truth = TinyHMM.observation_matrix.numpy()
    assert min(np.abs(emis - truth).max(), np.abs(emis[::-1] - truth).max()) < 0.12


def test_seeded_reproduces(fitted, tmp_path):
    d, data, summary, obs, act = fitted
    fit(_cfg(data), tmp_path / "again")
    strip = lambda p: [r[:-1] for r in csv.reader(open(p))]  # noqa: E731 (drop the seconds column)
    assert strip(tmp_path / "again" / "metrics.csv") == strip(d / "run" / "metrics.csv")


def test_n_states_list(tmp_path):
    obs, act = _simulate(n=40, length=20, seed=1)
    data = _csv(tmp_path / "r.csv", obs, act)
    summary = fit(_cfg(data, "model.n_states=[1,2]", "restarts=1", "optim.max_steps=60"), tmp_path / "run")
    ks = [p["n_states"] for p in summary["per_k"]]
    assert ks == [1, 2]
    best = max(summary["per_k"], key=lambda p: p["val_elbo"])
    assert summary["n_states"] == best["n_states"] == 2  # one state cannot explain the switching
    for p in summary["per_k"]:
        assert p["val_elbo_bic"] < p["val_elbo"] and p["val_elbo_bic_structured"] <= p["val_elbo"]


@pytest.mark.parametrize("override,pattern", [
    ("model.n_states=0", "model.n_states"), ("model.n_states=many", "model.n_states"),
    ("restarts=0", "restarts"), ("validation=1.5", "validation"), ("optim.batch_size=0", "optim.batch_size"),
    ("actions=ordinal", "actions"),
])
def test_bad_config(tmp_path, override, pattern):
    obs, act = _simulate(n=5, length=5)
    data = _csv(tmp_path / "r.csv", obs, act)
    with pytest.raises(ValueError, match=pattern):
        fit(_cfg(data, override), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_bad_records_reported_before_work(tmp_path):
    p = tmp_path / "r.csv"
    p.write_text("trial,t,action,observation\na,0,0,1\na,2,,1\n")
    with pytest.raises(ValueError, match=r"line 3 \(trial 'a', t=2\), column 't'"):
        fit(_cfg(p), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def _true_dbmm():
    m = build_dbmm(belief="categorical", n_states=2, n_actions=2, observation="categorical", n_observations=3,
                   architecture="bayes_kappa", hidden=4)
    m.load_discrete_model(TinyHMM())
    return m


def test_elbo_of_true_model_is_loglik():
    obs, act = _simulate(n=10, length=15, seed=2)
    from tensordict import TensorDict

    td = TensorDict({"observation": obs, "action": act, "mask": torch.ones_like(obs, dtype=torch.bool),
                     "observed": torch.ones_like(obs, dtype=torch.bool)}, [10, 15])
    total, count = elbo_sums(_true_dbmm(), td)
    exact = forward_loglik(TinyHMM(), obs, act)
    assert count == 150
    assert total == pytest.approx(exact.sum().item(), rel=1e-5)


def test_filter_records_is_exact_bayes_filter():
    obs, act = _simulate(n=6, length=12, seed=3)
    rows = [{"trial": f"x{b}", "t": t, "action": (int(act[b, t]) if t < 11 else None), "observation": int(obs[b, t])}
            for b in range(6) for t in range(12)]
    df = pd.DataFrame(rows).sample(frac=1.0, random_state=0)
    out = filter_records(_true_dbmm(), df)
    assert list(out.columns) == ["trial", "t", "b_0", "b_1", "predictive_loglik"]
    assert len(out) == 72
    # exact Bayes filter by hand
    m = TinyHMM()
    ll = forward_loglik(m, obs, act)
    for b in range(6):
        belief = m.initial_belief.clone()
        sub = out[out.trial == f"x{b}"].sort_values("t")
        for t in range(12):
            if t > 0:
                belief = belief @ m.transition[act[b, t - 1]]
            belief = belief * m.observation_matrix[:, obs[b, t]]
            belief = belief / belief.sum()
            row = sub.iloc[t]
            assert row["b_0"] == pytest.approx(float(belief[0]), abs=1e-5)
            assert row["predictive_loglik"] == pytest.approx(float(ll[b, t]), abs=1e-5)


def _gapped_forward(m, obs, act, observed):
    """Forward algorithm by hand, skipping the Bayes update where the observation is missing."""
    n, length = obs.shape
    out = torch.zeros(n, length, dtype=torch.float64)
    beliefs = torch.zeros(n, length, 2, dtype=torch.float64)
    for b in range(n):
        belief = m.initial_belief.double()
        for t in range(length):
            if t > 0:
                belief = belief @ m.transition[act[b, t - 1]].double()
            if observed[b, t]:
                joint = belief * m.observation_matrix[:, obs[b, t]].double()
                out[b, t] = torch.log(joint.sum())
                belief = joint / joint.sum()
            beliefs[b, t] = belief
    return out, beliefs


def test_missing_observations_exact():
    obs, act = _simulate(n=8, length=15, seed=4)
    observed = torch.rand(8, 15, generator=torch.Generator().manual_seed(0)) > 0.3
    from tensordict import TensorDict

    td = TensorDict({"observation": obs, "action": act, "mask": torch.ones_like(observed),
                     "observed": observed}, [8, 15])
    exact, beliefs = _gapped_forward(TinyHMM(), obs, act, observed)
    total, count = elbo_sums(_true_dbmm(), td)
    assert count == int(observed.sum())
    assert total == pytest.approx(exact.sum().item(), rel=1e-5)
    rows = [{"trial": b, "t": t, "action": (int(act[b, t]) if t < 14 else None),
             "observation": (int(obs[b, t]) if observed[b, t] else None)} for b in range(8) for t in range(15)]
    out = filter_records(_true_dbmm(), pd.DataFrame(rows))
    got = torch.tensor(out[["b_0", "b_1"]].to_numpy()).reshape(8, 15, 2)
    torch.testing.assert_close(got, beliefs, atol=1e-5, rtol=0, check_dtype=False)
    ll = torch.tensor(out["predictive_loglik"].to_numpy()).reshape(8, 15)
    assert torch.isnan(ll[~observed]).all()
    torch.testing.assert_close(ll[observed], exact[observed], atol=1e-5, rtol=0, check_dtype=False)


def test_fit_with_gaps_learns(tmp_path):
    obs, act = _simulate(seed=5)
    missing = torch.rand(obs.shape, generator=torch.Generator().manual_seed(1)) < 0.15
    data = _csv(tmp_path / "r.csv", obs, act, missing=missing)
    summary = fit(_cfg(data), tmp_path / "run")
    records = load_records(data)
    assert summary["n_observed_steps"] == int((~missing).sum())
    val = records.subset([records.trials.index(t) for t in summary["validation_trials"]])
    exact, _ = _gapped_forward(TinyHMM(), val.data["observation"], val.data["action"], val.data["observed"])
    exact = exact.sum().item() / int(val.data["observed"].sum())
    assert summary["val_elbo"] > summary["initial_val_elbo"] + 0.15
    assert abs(summary["val_elbo"] - exact) < 0.03 * abs(exact)


def test_default_architecture_kwargs(tmp_path):
    from dbmm_rl.records.fit import build_kwargs_for

    obs, act = _simulate(n=3, length=4)
    rec = load_records(_csv(tmp_path / "r.csv", obs, act))
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("fit", overrides=[f"data={tmp_path / 'r.csv'}"])
        kw = build_kwargs_for(cfg, rec, 3)
        # hidden stays: κ's own network has that width too
        assert kw["residual"] is False and kw["hidden"] == 100 and kw["architecture"] == "bayes_kappa"
        assert (kw["n_actions"], kw["n_observations"], kw["belief"], kw["observation"]) == (2, 3, "categorical",
                                                                                            "categorical")
        cfg = compose("fit", overrides=[f"data={tmp_path / 'r.csv'}", "model.residual=true"])
        assert "residual" not in build_kwargs_for(cfg, rec, 3)
    cont = records_from_dataframe(pd.DataFrame({"trial": [0, 0], "t": [0, 1], "action": [0.5, None],
                                                "observation": [0.1, 0.2]}))
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("fit", overrides=["data=x", "model.architecture=mlp"])
        kw = build_kwargs_for(cfg, cont, 1)
    assert kw["belief"] == "gaussian" and kw["action_dim"] == 1 and kw["obs_dim"] == 1 and "residual" not in kw


def test_filter_uses_saved_state_order():
    obs, act = _simulate(n=3, length=6, seed=6)
    rows = [{"trial": b, "t": t, "action": (int(act[b, t]) if t < 5 else None), "observation": int(obs[b, t])}
            for b in range(3) for t in range(6)]
    m = _true_dbmm()
    plain = filter_records(m, pd.DataFrame(rows))
    m.meta = {"state_order": [1, 0]}
    swapped = filter_records(m, pd.DataFrame(rows))
    assert np.allclose(swapped["b_0"], plain["b_1"]) and np.allclose(swapped["b_1"], plain["b_0"])
    m.meta = {"state_order": [0, 0]}
    with pytest.raises(ValueError, match="state_order"):
        filter_records(m, pd.DataFrame(rows))


def test_gaussian_filter_records_against_quadrature():
    torch.manual_seed(0)
    m = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", obs_dim=1,
                   architecture="mlp", hidden=8, obs_mean="identity")
    rows = [{"trial": "c", "t": t, "action": (0.3 if t < 3 else None), "observation": o}
            for t, o in enumerate([0.2, None, -0.1, 0.4])]
    out = filter_records(m, pd.DataFrame(rows), n_samples=4000)
    assert list(out.columns) == ["trial", "t", "mean_0", "std_0", "predictive_loglik"]
    assert math.isnan(out["predictive_loglik"][1])
    # The belief at the missing step is the prior: compare with DBMM.filter's prior there.
    obs = torch.tensor([[[0.2], [0.0], [-0.1], [0.4]]])
    act = torch.full((1, 4, 1), 0.3)
    observed = torch.tensor([[True, False, True, True]])
    with torch.no_grad():
        f = m.filter(obs, act, observed=observed)
    prior = f["prior_belief"][0]
    assert out["mean_0"][1] == pytest.approx(float(prior[1, 0]), abs=1e-6)
    assert out["std_0"][1] == pytest.approx(float(prior[1, 1]), abs=1e-6)
    # predictive log-likelihood: log ∫ N(s; prior) κ(o | s) ds by quadrature on a fine grid
    for t in (0, 2, 3):
        mu, sd = float(prior[t, 0]), float(prior[t, 1])
        grid = torch.linspace(mu - 8 * sd, mu + 8 * sd, 4001).unsqueeze(-1)
        with torch.no_grad():
            ll = m.kappa.loglik(obs[0, t].expand(4001, 1), grid)
        log_prior = -0.5 * ((grid[:, 0] - mu) / sd) ** 2 - math.log(sd * math.sqrt(2 * math.pi))
        dx = float(grid[1, 0] - grid[0, 0])
        exact = torch.logsumexp(ll + log_prior, 0).item() + math.log(dx)
        assert out["predictive_loglik"][t] == pytest.approx(exact, abs=0.02)
