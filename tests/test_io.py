"""load_model / save_model: round trips, dbmm-train checkpoints without building an env, bad paths."""
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from dbmm_rl.training import config as C
from dbmm_rl.common.checkpoint import save_checkpoint
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.records.io import MODEL_FORMAT, load_model, save_model

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


def _small(**kw):
    args = dict(belief="categorical", n_states=3, n_actions=2, observation="categorical", n_observations=4,
                architecture="bayes_kappa", hidden=8)
    args.update(kw)
    m = build_dbmm(**args)
    if getattr(m, "build_kwargs", None) is None:
        m.build_kwargs = args
    return m


def _same_filter(a, b, obs, act):
    with torch.no_grad():
        fa, fb = a.filter(obs, act), b.filter(obs, act)
    return torch.allclose(fa["posterior_belief"], fb["posterior_belief"], atol=0, rtol=0)


def test_model_file_round_trip(tmp_path):
    torch.manual_seed(0)
    m = _small()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.3 * torch.randn_like(p))  # not the initial values: the state must really be loaded
    path = save_model(m, tmp_path, meta={"k": 3})
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == MODEL_FORMAT and payload["version"] == 1 and payload["meta"] == {"k": 3}
    torch.manual_seed(1)
    for source in (tmp_path, path):
        loaded = load_model(source)
        assert loaded.meta == {"k": 3}
        obs = torch.randint(4, (5, 7))
        act = torch.randint(2, (5, 7))
        assert _same_filter(m, loaded, obs, act)
        assert not loaded.training


def test_gaussian_round_trip(tmp_path):
    torch.manual_seed(0)
    m = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", obs_dim=1,
                   architecture="mlp", hidden=8, obs_mean="identity")
    m.build_kwargs = dict(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", obs_dim=1,
                          architecture="mlp", hidden=8, obs_mean="identity")
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.3 * torch.randn_like(p))
    loaded = load_model(save_model(m, tmp_path / "g.pt"))
    obs, act = torch.randn(3, 6, 1), torch.rand(3, 6, 1)
    assert _same_filter(m, loaded, obs, act)


@pytest.mark.parametrize("env", ["bridge", "railway"])
def test_train_checkpoint_without_env(tmp_path, env, monkeypatch):
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("config", overrides=[f"env={env}", "model.hidden=8"])
    probe = C.build_env(cfg, batch_size=1, seed=0)
    torch.manual_seed(0)
    m = C.build_dbmm_from_config(cfg, probe)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.3 * torch.randn_like(p))
    save_checkpoint(tmp_path / "checkpoint.pt", {"format": 1, "config": OmegaConf.to_container(cfg, resolve=True),
                                                 "loop": 3, "model": m.state_dict()})
    # Loading must not build any env: make every env constructor fail.
    from envs._base import BatchedPOMDPEnv

    def boom(*a, **k):
        raise AssertionError("load_model built an env")

    monkeypatch.setattr(BatchedPOMDPEnv, "__init__", boom)
    loaded = load_model(tmp_path)
    assert loaded.meta["loop"] == 3
    t = probe.horizon
    act = torch.randint(probe.n_actions, (4, t))
    if env == "bridge":
        obs = torch.randint(3, (4, t))
    else:
        obs = -torch.rand(4, t, 1) * 3
    assert _same_filter(m, loaded, obs, act)


def test_config_builder_name():
    assert not hasattr(C, "build_dbmm")  # the config builder has its own name: no clash
    import dbmm_rl

    assert dbmm_rl.build_dbmm is build_dbmm


def test_bad_paths(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        load_model(tmp_path / "nope.pt")
    with pytest.raises(ValueError, match="neither model.pt"):
        load_model(tmp_path)
    torch.save({"format": "other"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="format 'other'"):
        load_model(tmp_path / "x.pt")
    (tmp_path / "checkpoint.pt").write_bytes(b"DBMMCKPT\x01" + b"\0" * 10)
    with pytest.raises(ValueError, match="truncated"):
        load_model(tmp_path / "checkpoint.pt")
    m = _small()
    del m.build_kwargs
    if getattr(m, "build_kwargs", None) is None:
        with pytest.raises(ValueError, match="build_kwargs"):
            save_model(m, tmp_path / "m.pt")
