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
    cmd = [sys.executable, "-m", "dbmm_rl.records.fit", f"data={data}", "ensemble=2", "model.n_states=2",
           "model.hidden=8", "restarts=1", "screen_steps=0", "optim.max_steps=3", "search.random=1", "search.structured=1", "search.em_iterations=3", "search.keep=1", "search.lbfgs_passes=3", "search.split_merge_rounds=0", "progress=false",
           "figures=false", f"hydra.run.dir={tmp_path / 'fit'}"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    for d in (tmp_path / "fit", tmp_path / "fit" / "members" / "0", tmp_path / "fit" / "members" / "1"):
        assert (d / "model.pt").is_file() and (d / "learned_model.json").is_file() and (d / "summary.json").is_file()
    import dbmm_rl

    assert dbmm_rl.load_model(tmp_path / "fit" / "members" / "1").spaces()["n_observations"] == 3
