"""Smoothing and decoding of records (dbmm_rl.records.smoothing) through a DBMM, against
enumeration of every state path."""
import itertools
import math

import numpy as np
import pandas as pd
import pytest
import torch

from dbmm_rl.common.errors import UserError
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.records.format import filter_records
from dbmm_rl.records.smoothing import hmm_structure, smooth_records

K, A, M = 3, 2, 3


def known_model(seed=0):
    """A bayes_kappa categorical DBMM whose matrices, κ table and b̃_0 are set to known values."""
    g = torch.Generator().manual_seed(seed)
    m = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical", n_observations=M,
                   architecture="bayes_kappa", hidden=8, residual=False)
    transition = torch.softmax(1.5 * torch.randn(A, K, K, generator=g), -1)
    table = torch.softmax(1.5 * torch.randn(K, M, generator=g), -1)
    initial = torch.softmax(torch.randn(K, generator=g), -1)
    with torch.no_grad():
        m.transition_net.set_matrices(transition)
        m.kappa.set_table(table.log())
        m.initial_prior_raw.copy_(initial.log())
    return m


def model_tables(m):
    """The model's own float64 arrays (what the enumeration uses)."""
    with torch.no_grad():
        return (m.initial_prior(()).double(), m.transition_net.matrices().double(),
                m.kappa.enumerated_loglik(torch.arange(M)).T.exp().double())


def records_frame(seed=1, n=5, max_len=5):
    g = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        length = int(g.integers(2, max_len + 1))
        for t in range(length):
            obs = int(g.integers(0, M)) if (g.random() < 0.7 or t == 1) else None
            if i == 0 and t == 1:
                obs = None  # a gap in the first trial for sure
            act = int(g.integers(0, A)) if t < length - 1 else None
            rows.append({"trial": f"tr{i}", "t": t, "action": act, "observation": obs})
    return pd.DataFrame(rows)


def enumerate_trial(initial, transition, table, obs, act):
    """Smoothed marginals, the best path and the filtered belief by enumeration (obs None = missing)."""
    length = len(obs)
    weights = {}
    for path in itertools.product(range(K), repeat=length):
        p = float(initial[path[0]])
        for t in range(length):
            if t > 0:
                p *= float(transition[act[t - 1], path[t - 1], path[t]])
            if obs[t] is not None:
                p *= float(table[path[t], obs[t]])
        weights[path] = p
    z = sum(weights.values())
    smoothed = np.zeros((length, K))
    for path, p in weights.items():
        for t in range(length):
            smoothed[t, path[t]] += p / z
    filtered = np.zeros((length, K))
    for t in range(length):
        w = np.zeros(K)
        for path in weights:
            p = float(initial[path[0]])
            for u in range(t + 1):
                if u > 0:
                    p *= float(transition[act[u - 1], path[u - 1], path[u]])
                if obs[u] is not None:
                    p *= float(table[path[u], obs[u]])
            w[path[t]] += p  # every full path is counted K^(L-t-1) times: same factor for all states
        filtered[t] = w / w.sum()
    best = max(weights, key=weights.get)
    return smoothed, list(best), filtered, math.log(z)


def _trials(df):
    for name, part in df.groupby("trial", sort=False):
        obs = [None if pd.isna(o) else int(o) for o in part["observation"]]
        act = [None if pd.isna(a) else int(a) for a in part["action"]]
        yield name, obs, act


@pytest.mark.parametrize("order", [None, [2, 0, 1]])
def test_smoothed_and_viterbi_match_enumeration_with_gaps(order):
    m = known_model()
    if order is not None:
        m.meta = {"state_order": order}
    initial, transition, table = model_tables(m)
    df = records_frame()
    out = smooth_records(m, df)
    filt = filter_records(m, df)
    assert list(out.columns) == ["trial", "t"] + [f"smoothed_{k}" for k in range(K)] + ["viterbi"]
    assert out[["trial", "t"]].equals(filt[["trial", "t"]])
    perm = list(range(K)) if order is None else order
    rank = np.argsort(perm)
    for name, obs, act in _trials(df):
        smoothed, best, filtered, _ = enumerate_trial(initial, transition, table, obs, act)
        rows = out[out["trial"] == name]
        got = rows[[f"smoothed_{k}" for k in range(K)]].to_numpy()
        np.testing.assert_allclose(got, smoothed[:, perm], atol=1e-6, rtol=0)
        assert rows["viterbi"].tolist() == [int(rank[s]) for s in best]
        # the DBMM's own filtered beliefs are those of the same HMM (b_k in the same order)
        b = filt[filt["trial"] == name][[f"b_{k}" for k in range(K)]].to_numpy()
        np.testing.assert_allclose(b, filtered[:, perm], atol=1e-5, rtol=0)


def test_models_without_an_hmm_structure_are_refused_with_the_reason():
    df = records_frame()
    residual = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical",
                          n_observations=M, architecture="bayes_kappa", hidden=8)
    assert hmm_structure(residual) is None  # zero-initialised residual networks: still an HMM
    with torch.no_grad():
        residual.transition_net.residual.b_out.add_(0.1)
    with pytest.raises(UserError, match="non-zero residual network"):
        smooth_records(residual, df)
    with torch.no_grad():
        residual.transition_net.residual.b_out.zero_()
        residual.inference_net.trunk.b_out.add_(0.1)
    with pytest.raises(UserError, match="non-zero correction"):
        smooth_records(residual, df)
    gated = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical",
                       n_observations=M, architecture="gated", hidden=8)
    with pytest.raises(UserError, match="GatedTransition"):
        smooth_records(gated, df)
    bayes = build_dbmm(belief="categorical", n_states=K, n_actions=A, observation="categorical",
                       n_observations=M, architecture="bayes", hidden=8)
    with pytest.raises(UserError, match="without κ's likelihood"):
        smooth_records(bayes, df)
    gaussian = build_dbmm(belief="gaussian", n_states=1, n_actions=A, observation="gaussian", architecture="mlp",
                          hidden=8)
    with pytest.raises(UserError, match="not categorical"):
        smooth_records(gaussian, pd.DataFrame({"trial": [0, 0], "t": [0, 1], "action": [0, None],
                                               "observation": [0.5, 1.0]}))


def test_dbmm_filter_smooth_true_adds_the_columns(tmp_path):
    from dbmm_rl.records.filter_app import run_filter
    from dbmm_rl.records.io import save_model

    m = known_model(seed=3)
    save_model(m, tmp_path, meta={"state_order": [1, 2, 0]})
    df = records_frame(seed=4)
    df.to_csv(tmp_path / "records.csv", index=False)
    out = run_filter(str(tmp_path), str(tmp_path / "records.csv"), str(tmp_path / "beliefs.csv"), smooth=True)
    written = pd.read_csv(tmp_path / "beliefs.csv")
    assert list(written.columns) == (["trial", "t"] + [f"b_{k}" for k in range(K)] + ["predictive_loglik"]
                                     + [f"smoothed_{k}" for k in range(K)] + ["viterbi"])
    m.meta = {"state_order": [1, 2, 0]}
    expected = smooth_records(m, df)
    np.testing.assert_allclose(written[[f"smoothed_{k}" for k in range(K)]].to_numpy(),
                               expected[[f"smoothed_{k}" for k in range(K)]].to_numpy(), atol=1e-9)
    assert written["viterbi"].tolist() == expected["viterbi"].tolist() == out["viterbi"].tolist()
    plain = run_filter(str(tmp_path), str(tmp_path / "records.csv"), str(tmp_path / "b2.csv"))
    assert "viterbi" not in plain.columns
