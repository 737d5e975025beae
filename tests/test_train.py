"""The training loop end to end on short configs: outputs, semantics, reproducibility, resume."""
import csv
import math
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from dbmm_rl.checkpoint import CheckpointError, load_checkpoint
from dbmm_rl.train import TIMING_COLUMNS, metric_columns, run

ROOT = Path(__file__).parents[1]
CONF_DIR = str((ROOT / "conf").resolve())
SHORT = ["loop.evaluations=2", "loop.trials=16", "loop.updates=3", "loop.batch_size=8", "loop.progress=false",
         "loop.simulator_trials=16"]
HORIZON = {"bridge": 30, "continuous": 20, "railway": 20}


def _cfg(env="bridge", *extra):
    overrides = [f"env={env}", f"env.horizon={HORIZON[env]}", *SHORT]
    if env == "continuous":
        overrides += ["env.reference_filters.pf.particles=300", "env.reference_filters.enkf.members=100"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose("config", overrides=overrides + list(extra))


def _read(path):
    with open(path) as handle:
        rows = list(csv.reader(handle))
    return rows[0], rows[1:]


def _without_timing(header, rows):
    keep = [i for i, c in enumerate(header) if c not in TIMING_COLUMNS]
    return [[r[i] for i in keep] for r in rows]


@pytest.fixture(scope="module")
def bridge_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bridge")
    run(_cfg("bridge", "loop.evaluations=3"), out)
    return out


@pytest.mark.parametrize("env", ["continuous", "railway"])
def test_end_to_end_writes_metrics(env, tmp_path):
    cfg = _cfg(env)
    run(cfg, tmp_path)
    _check_outputs(cfg, tmp_path)


def test_end_to_end_bridge(bridge_run):
    _check_outputs(_cfg("bridge", "loop.evaluations=3"), bridge_run)


def _check_outputs(cfg, run_dir):
    header, rows = _read(run_dir / "metrics.csv")
    n_states = {"bridge": 5, "railway": 4}.get(cfg.env.name)
    assert header == metric_columns(cfg.env.name, n_states)
    assert len(rows) == cfg.loop.evaluations
    for r in rows:
        for name, value in zip(header, r):
            value = float(value)
            if name.startswith("mca_"):
                # a class that never occurs in 16 short trials has no accuracy (NaN), otherwise in [0, 1]
                assert math.isnan(value) or 0.0 <= value <= 1.0, (name, value)
            else:
                assert math.isfinite(value), (name, value)
    col = {name: [float(r[i]) for r in rows] for i, name in enumerate(header)}
    trials = cfg.loop.trials
    assert col["loop"] == list(range(cfg.loop.evaluations))
    if cfg.loop.epochs is None:
        steps = [cfg.loop.updates] * len(rows)
    else:  # each epoch visits every stored trial once
        steps = [cfg.loop.epochs * math.ceil(n / cfg.loop.batch_size) for n in col["buffer_trials"]]
    assert col["update_steps"] == steps
    if cfg.loop.buffer == "all":
        assert col["buffer_trials"] == [trials * (i + 1) for i in range(len(rows))]
    else:
        assert col["buffer_trials"] == [trials] * len(rows)
    # lr decays per step; KL weight annealed to 1 over the first update
    for i, lr in enumerate(col["lr"]):
        assert lr == pytest.approx(cfg.optim.lr * cfg.optim.lr_decay ** sum(steps[: i + 1]), rel=1e-9)
    assert col["kl_weight"][-1] == 1.0
    if cfg.env.name in ("bridge", "railway"):
        # softmax of probabilities over S states: between one-hot right and one-hot wrong
        low, high = math.log(1 + (n_states - 1) / math.e), math.log(math.e + n_states - 1)
        for key in ("paper_ce_dbmm", "paper_ce_exact"):
            assert all(low - 1e-9 <= v <= high + 1e-9 for v in col[key]), key
        # the exact belief beats the uniform one; log-likelihoods of observations are negative
        # (bridge: categorical observations)
        assert all(v < math.log(n_states) for v in col["ce_exact"])
        if cfg.env.name == "bridge":
            assert all(v < 0 for v in col["loglik_exact"]) and all(v < 0 for v in col["elbo"])
        assert all(v >= -1e-9 for v in col["kl_exact_dbmm"])
    else:
        # 16 trials: the particle filter beats the raw observation as an estimate of the state
        assert all(pf < obs for pf, obs in zip(col["mse_pf"], col["mse_obs"]))
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    assert ckpt["loop"] == cfg.loop.evaluations and ckpt["buffer"]["n_trials"] == col["buffer_trials"][-1]
    assert (run_dir / "summary.json").exists()
    figures = sorted(p.name for p in (run_dir / "figures").glob("*.png"))
    assert "reliability.png" in figures and ("ce.png" in figures or "mse.png" in figures)


def test_same_seed_same_metrics_different_seed_differs(bridge_run, tmp_path):
    run(_cfg("bridge", "loop.evaluations=3", "loop.figures=false"), tmp_path / "again")
    run(_cfg("bridge", "loop.evaluations=3", "seed=1", "loop.figures=false"), tmp_path / "other")
    header, first = _read(bridge_run / "metrics.csv")
    _, again = _read(tmp_path / "again" / "metrics.csv")
    _, other = _read(tmp_path / "other" / "metrics.csv")
    assert _without_timing(header, first) == _without_timing(header, again)
    assert _without_timing(header, first) != _without_timing(header, other)
    # the replay buffers hold the same trials too
    a = load_checkpoint(bridge_run / "checkpoint.pt")["buffer"]["trials"]
    b = load_checkpoint(tmp_path / "again" / "checkpoint.pt")["buffer"]["trials"]
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["action"], b["action"])


def test_sigkill_then_resume_matches_uninterrupted(bridge_run, tmp_path):
    run_dir = tmp_path / "killed"
    overrides = [f"env.horizon={HORIZON['bridge']}", *SHORT, "loop.evaluations=3", "loop.figures=false",
                 f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen([sys.executable, "-m", "dbmm_rl.train", *overrides], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ckpt = run_dir / "checkpoint.pt"
    deadline = time.time() + 240
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert ckpt.exists(), proc.stderr.read().decode()[-2000:] if proc.poll() is not None else "timeout"
    # a random point after the first checkpoint: mid-collection, -update or -checkpoint write
    time.sleep(random.uniform(0.0, 0.8))
    killed = proc.poll() is None
    if killed:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    state_at_kill = load_checkpoint(ckpt)  # the checkpoint on disk is always complete
    assert 1 <= state_at_kill["loop"] <= 3
    run(_cfg("bridge", "loop.evaluations=3", "resume=true", "loop.figures=false"), run_dir)
    header, expected = _read(bridge_run / "metrics.csv")
    _, resumed = _read(run_dir / "metrics.csv")
    assert _without_timing(header, resumed) == _without_timing(header, expected)
    # no lost or duplicated trials: the buffer equals the uninterrupted run's, trial by trial
    a = load_checkpoint(bridge_run / "checkpoint.pt")
    b = load_checkpoint(ckpt)
    assert b["buffer"]["n_trials"] == a["buffer"]["n_trials"] == 3 * 16
    for key in ("observation", "action"):
        assert torch.equal(a["buffer"]["trials"][key], b["buffer"]["trials"][key])
    for name, value in a["model"].items():
        assert torch.equal(value, b["model"][name]), name


def test_existing_checkpoint_needs_resume_and_corrupt_checkpoint_is_clear(bridge_run, tmp_path):
    with pytest.raises(ValueError, match="resume=true"):
        run(_cfg("bridge", "loop.evaluations=3"), bridge_run)
    target = tmp_path / "corrupt"
    target.mkdir()
    data = (bridge_run / "checkpoint.pt").read_bytes()
    (target / "checkpoint.pt").write_bytes(data[: len(data) // 3])
    with pytest.raises(CheckpointError, match="truncated"):
        run(_cfg("bridge", "loop.evaluations=3", "resume=true"), target)
    (target / "checkpoint.pt").write_bytes(data)
    with pytest.raises(ValueError, match="optim.lr"):
        run(_cfg("bridge", "loop.evaluations=3", "resume=true", "optim.lr=0.1"), target)


def test_bad_config_stops_before_work(tmp_path):
    with pytest.raises(ValueError, match="loop.trials"):
        run(_cfg("bridge", "loop.trials=0"), tmp_path)
    assert not any(tmp_path.iterdir())


def test_slice_training_mode(tmp_path):
    run(_cfg("bridge", "loop.slice_len=10", "loop.figures=false"), tmp_path)
    header, rows = _read(tmp_path / "metrics.csv")
    assert len(rows) == 2 and all(math.isfinite(float(v)) for v in rows[-1][:4])
    with pytest.raises(ValueError, match="loop.slice_len"):
        run(_cfg("railway", "loop.slice_len=10"), tmp_path / "railway")
