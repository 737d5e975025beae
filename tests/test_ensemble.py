"""dbmm-fit ensemble=N: bootstrap resamples of the trials and member fit dirs."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dbmm_rl.common.errors import UserError
from dbmm_rl.records.ensemble import bootstrap_trials, fit_ensemble


def _df(n=30, length=5, seed=0):
    rng = np.random.default_rng(seed)
    rows = [{"trial": f"tr{i}", "t": t, "action": None if t == length - 1 else int(rng.integers(0, 2)),
             "observation": int(rng.integers(0, 3))} for i in range(n) for t in range(length - (i % 2))]
    return pd.DataFrame(rows)


def test_bootstrap_resamples_whole_trials_with_replacement():
    df = _df()
    out = bootstrap_trials(df, seed=4)
    source = out["trial"].str.rsplit("#", n=1).str[0]
    # as many trials as the records; each drawn trial is copied whole, row for row
    assert out["trial"].nunique() == df["trial"].nunique()
    for new_id, rows in out.groupby("trial"):
        orig = df[df["trial"] == new_id.rsplit("#", 1)[0]]
        np.testing.assert_array_equal(rows.drop(columns="trial").to_numpy(), orig.drop(columns="trial").to_numpy())
    # with replacement: some trials twice or more, some not at all (P(no repeat) ~ 30!/30^30)
    counts = source.groupby(out["trial"]).first().value_counts()
    assert counts.max() >= 2 and source.nunique() < df["trial"].nunique()
    # the counts match numpy's draw for that seed, and the seed reproduces
    draws = np.random.default_rng(4).integers(0, 30, 30)
    assert sorted(counts.to_dict().items()) == sorted(
        pd.Series([f"tr{j}" for j in draws]).value_counts().to_dict().items())
    pd.testing.assert_frame_equal(out, bootstrap_trials(df, seed=4))
    assert not bootstrap_trials(df, seed=5).equals(out)
    with pytest.raises(UserError, match="1 trial"):
        bootstrap_trials(df[df["trial"] == "tr0"], seed=0)


def test_fit_ensemble_calls_fit_per_member(tmp_path):
    from omegaconf import OmegaConf

    from dbmm_rl.records.fit import FitConfig

    data = tmp_path / "r.csv"
    df = _df()
    df.to_csv(data, index=False)
    cfg = OmegaConf.structured(FitConfig)
    cfg.data, cfg.ensemble, cfg.seed = str(data), 3, 7
    seen = []

    def fake_fit(member_cfg, member_dir):
        seen.append((OmegaConf.to_container(member_cfg), Path(member_dir)))
        return {"n_states": 2, "val_elbo": -1.0}

    members = fit_ensemble(cfg, tmp_path / "run", fake_fit)
    assert [m["seed"] for m in members] == [8, 9, 10]
    for i, (member_cfg, member_dir) in enumerate(seen):
        assert member_dir == tmp_path / "run" / "members" / str(i)
        assert member_cfg["ensemble"] == 0 and member_cfg["seed"] == 8 + i
        assert (member_cfg["n_actions"], member_cfg["n_observations"]) == (2, 3)
        pd.testing.assert_frame_equal(pd.read_csv(member_cfg["data"]), bootstrap_trials(df, 8 + i))
    listed = json.loads((tmp_path / "run" / "ensemble.json").read_text())
    assert listed["n_members"] == 3 and len(listed["members"]) == 3
    cfg.ensemble = -1
    with pytest.raises(UserError, match="'ensemble' = -1"):
        fit_ensemble(cfg, tmp_path / "bad", fake_fit)


def test_dbmm_fit_ensemble_command(tmp_path):
    data = tmp_path / "r.csv"
    _df(n=20, length=6).to_csv(data, index=False)
    cmd = [sys.executable, "-m", "dbmm_rl.records.fit", f"data={data}", "ensemble=2", "ensemble_kind=bootstrap",
           "model.n_states=2",
           "model.hidden=8", "restarts=1", "screen_steps=0", "optim.max_steps=3", "search.random=1", "search.structured=1", "search.em_iterations=3", "search.keep=1", "search.lbfgs_passes=3", "search.split_merge_rounds=0", "progress=false",
           "figures=false", f"hydra.run.dir={tmp_path / 'fit'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    for d in (tmp_path / "fit", tmp_path / "fit" / "members" / "0", tmp_path / "fit" / "members" / "1"):
        assert (d / "model.pt").is_file() and (d / "learned_model.json").is_file() and (d / "summary.json").is_file()
    import dbmm_rl

    assert dbmm_rl.load_model(tmp_path / "fit" / "members" / "1").spaces()["n_observations"] == 3


# ---------------------------------------------------------------- posterior draws (ensemble_kind=posterior)
def _tiny_hmm():
    import torch

    from dbmm_rl.training.global_init import HMMParams

    return HMMParams(torch.tensor([[0.7, 0.3]], dtype=torch.float64),
                     torch.tensor([[[[0.8, 0.2], [0.1, 0.9]], [[0.5, 0.5], [0.6, 0.4]]]], dtype=torch.float64),
                     torch.tensor([[[0.9, 0.1], [0.25, 0.75]]], dtype=torch.float64))


def _brute_counts(p, obs, act, observed, extra):
    """Expected counts by summing over every state path of every trial (independent of the smoother)."""
    import itertools

    n0, nt, ne = np.zeros(2), np.zeros((2, 2, 2)), np.zeros((2, 2))
    for i in range(obs.shape[0]):
        paths, weights = [], []
        for s in itertools.product(range(2), repeat=obs.shape[1]):
            w = float(p.initial[0, s[0]])
            for t in range(obs.shape[1]):
                if t:
                    w *= float(p.transition[0, act[i, t - 1], s[t - 1], s[t]])
                if observed[i, t]:
                    w *= float(p.emission[0, s[t], obs[i, t]])
                w *= float(np.exp(extra[i, t, s[t]]))
            paths.append(s)
            weights.append(w)
        weights = np.array(weights) / sum(weights)
        for s, w in zip(paths, weights):
            n0[s[0]] += w
            for t in range(obs.shape[1]):
                if t:
                    nt[act[i, t - 1], s[t - 1], s[t]] += w
                if observed[i, t]:
                    ne[s[t], obs[i, t]] += w
    return n0, nt, ne


def test_expected_counts_equal_the_sum_over_state_paths():
    import torch

    from dbmm_rl.training.global_init import expected_counts

    rng = np.random.default_rng(3)
    obs = torch.tensor(rng.integers(0, 2, (4, 5)))
    act = torch.tensor(rng.integers(0, 2, (4, 5)))
    observed = torch.ones(4, 5, dtype=torch.bool)
    observed[0, 2] = observed[3, 0] = observed[2, 4] = False  # missing inspections
    mask = torch.ones(4, 5, dtype=torch.bool)
    extra = torch.tensor(rng.normal(0, 1, (4, 5, 2)))  # a second emission's log-likelihood (the rewards)
    p = _tiny_hmm()
    for second in (None, extra):
        counts = expected_counts(p, obs, act, mask, observed=observed,
                                 extra_loglik=None if second is None else second[None])
        brute = _brute_counts(p, obs.numpy(), act.numpy(), observed.numpy(),
                              np.zeros((4, 5, 2)) if second is None else second.numpy())
        for got, want in zip(counts, brute):
            np.testing.assert_allclose(got[0].numpy(), want, rtol=1e-10, atol=1e-12)
    assert float(counts[1].sum()) == pytest.approx(4 * 4) and float(counts[2].sum()) == pytest.approx(20 - 3)


def test_posterior_draws_follow_the_dirichlet_posterior():
    import torch

    from dbmm_rl.records.ensemble import posterior_draws
    from dbmm_rl.training.global_init import HMMParams

    counts = HMMParams(torch.tensor([[30.0, 10.0]]), torch.tensor([[[[8.0, 2.0, 0.0], [0.0, 1.0, 40.0]]]]),
                       torch.tensor([[[5.0, 5.0], [1.0, 9.0]]]))
    counts = HMMParams(counts.initial[:, :2], torch.tensor([[[[8.0, 2.0], [1.0, 40.0]]]]), counts.emission)
    draws = posterior_draws(counts, 3000, prior=1.0, seed=11)
    rows = torch.stack([d.transition[0, 0] for d in draws]).numpy()  # [3000, 2, 2]
    alpha = counts.transition[0, 0].numpy() + 1.0
    a0 = alpha.sum(-1, keepdims=True)
    mean, var = alpha / a0, alpha * (a0 - alpha) / (a0 ** 2 * (a0 + 1))  # Dirichlet moments
    np.testing.assert_allclose(rows.mean(0), mean, atol=4 * np.sqrt(var.max() / 3000))
    np.testing.assert_allclose(rows.var(0), var, rtol=0.15)
    emit = torch.stack([d.emission[0] for d in draws]).numpy()
    np.testing.assert_allclose(emit.mean(0), (counts.emission[0].numpy() + 1) / 12, atol=0.01)
    # seeded: member i is the same draw whatever the number of members
    again = posterior_draws(counts, 2, prior=1.0, seed=11)
    assert torch.equal(again[1].transition, draws[1].transition) and not torch.equal(draws[0].initial, draws[1].initial)
    with pytest.raises(UserError, match="ensemble_prior"):
        posterior_draws(counts, 2, prior=0.0, seed=0)


def _hmm_records(tmp_path, n=60, length=12, seed=0):
    """Records of a 2-state hidden Markov model with a reward per (action, state)."""
    p = _tiny_hmm()
    rng = np.random.default_rng(seed)
    reward = np.array([[0.0, -5.0], [-2.0, -3.0]])
    rows = []
    for i in range(n):
        s = int(rng.random() < float(p.initial[0, 1]))
        for t in range(length):
            a = int(rng.integers(0, 2)) if t < length - 1 else None
            o = int(rng.random() < float(p.emission[0, s, 1]))
            rows.append({"trial": i, "t": t, "observation": o, "action": a,
                         "reward": None if a is None else reward[a, s]})
            if a is not None:
                s = int(rng.random() < float(p.transition[0, a, s, 1]))
    path = tmp_path / "records.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


FAST_FIT = ["model.n_states=2", "restarts=1", "screen_steps=0", "optim.max_steps=3", "search.random=2",
            "search.structured=1", "search.em_iterations=30", "search.keep=1", "search.lbfgs_passes=20",
            "search.split_merge_rounds=0", "reward_em.random=2", "reward_em.structured=2", "progress=false",
            "figures=false"]


def test_dbmm_fit_posterior_ensemble_draws_around_the_fit(tmp_path):

    import dbmm_rl
    from dbmm_rl.records.ensemble import posterior_counts
    from dbmm_rl.records.format import load_records

    data = _hmm_records(tmp_path)
    cmd = [sys.executable, "-m", "dbmm_rl.records.fit", f"data={data}", "ensemble=40",  # auto: posterior here
           *FAST_FIT, f"hydra.run.dir={tmp_path / 'fit'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    fit = dbmm_rl.load_model(tmp_path / "fit")
    fit_json = json.loads((tmp_path / "fit" / "learned_model.json").read_text())
    counts = posterior_counts(fit, load_records(data))
    trans = []
    for i in range(40):
        d = tmp_path / "fit" / "members" / str(i)
        member = dbmm_rl.load_model(d)
        learned = json.loads((d / "learned_model.json").read_text())
        # the member's files describe its own draw; states, networks and reward model are the fit's
        assert learned["reward_model"] == fit_json["reward_model"]
        assert member.meta["reward_model"]["table"] == fit.meta["reward_model"]["table"]
        assert json.loads((d / "summary.json").read_text())["kind"] == "posterior"
        trans.append(np.array(learned["transition"]))
        np.testing.assert_allclose(member.transition.module.matrices().detach().double().numpy(), trans[-1], atol=1e-6)
    trans = np.stack(trans)
    assert np.abs(trans - trans[0]).max() > 1e-3  # draws, not copies
    # their mean is the posterior mean (n + 1) / (N + K) of the fit's expected counts
    alpha = counts.transition[0].numpy() + 1.0
    post_mean = alpha / alpha.sum(-1, keepdims=True)
    post_sd = np.sqrt(post_mean * (1 - post_mean) / (alpha.sum(-1, keepdims=True) + 1))
    assert (np.abs(trans.mean(0) - post_mean) < 4 * post_sd / np.sqrt(40) + 1e-6).all()
    listed = json.loads((tmp_path / "fit" / "ensemble.json").read_text())
    assert listed["kind"] == "posterior" and listed["n_members"] == 40
    # the counts are the fit's own (logged rewards included): the fit is a fixed point of EM's M-step on them
    from dbmm_rl.training.global_init import _m_step, dbmm_hmm

    again, own = _m_step((counts.initial, counts.transition, counts.emission), 1e-3), dbmm_hmm(fit)
    for a, b in ((again.initial, own.initial), (again.transition, own.transition), (again.emission, own.emission)):
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-4)
    # posterior_mean/: every row (n + 1) / (N + L)
    mean_model = json.loads((tmp_path / "fit" / "posterior_mean" / "learned_model.json").read_text())
    np.testing.assert_allclose(np.array(mean_model["transition"]), post_mean, atol=1e-6)
    # a new fit in the same dir removes the ensemble of the old one
    cmd = [c for c in cmd if not c.startswith("ensemble=")] + ["seed=1"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert not any((tmp_path / "fit" / name).exists() for name in ("members", "posterior_mean", "ensemble.json"))


def test_posterior_ensemble_refuses_a_model_that_is_not_a_hidden_markov_model(tmp_path):
    data = _hmm_records(tmp_path, n=20, length=6)
    cmd = [sys.executable, "-m", "dbmm_rl.records.fit", f"data={data}", "ensemble=2", "ensemble_kind=posterior",
           "model.residual=true", "model.hidden=8", *FAST_FIT, "reward_model=least_squares",
           f"hydra.run.dir={tmp_path / 'fit'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode != 0
    assert "ensemble_kind=posterior" in done.stderr and "ensemble_kind=bootstrap" in done.stderr
    assert not (tmp_path / "fit" / "model.pt").exists()  # refused before the fit spent its time


def test_auto_kind_is_posterior_for_hidden_markov_models_only(tmp_path):
    from dbmm_rl.model.dbmm import build_dbmm
    from dbmm_rl.records.ensemble import resolve_kind
    from dbmm_rl.records.io import save_model

    kw = dict(belief="categorical", n_states=2, n_actions=2, observation="categorical", n_observations=3,
              architecture="bayes_kappa", hidden=4)
    save_model(build_dbmm(**kw, residual=False), tmp_path / "hmm" / "model.pt", meta={})
    save_model(build_dbmm(**kw, residual=True), tmp_path / "res" / "model.pt", meta={})
    assert resolve_kind("auto", tmp_path / "hmm") == "posterior"
    assert resolve_kind("auto", tmp_path / "res") == "bootstrap"
    assert resolve_kind("bootstrap", tmp_path / "hmm") == "bootstrap"
