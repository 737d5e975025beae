"""The training loop end to end on short configs: outputs, semantics, reproducibility, resume."""
import collections
import json
import math
import os
import shlex
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from dbmm_rl.common.checkpoint import FAULT_ENV, CheckpointError, load_checkpoint, save_checkpoint
from dbmm_rl.training.data import make_replay_buffer, trajectories_to_sequences
from dbmm_rl.training.train import TIMING_COLUMNS, TrainingInterrupted, build_parts, collect, metric_columns, run, update
from _csvfile import read_csv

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


def _without_timing(header, rows):
    keep = [i for i, c in enumerate(header) if c not in TIMING_COLUMNS]
    return [[r[i] for i in keep] for r in rows]


_REFERENCE_RUNS: dict = {}


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """``reference_run(env)``: the run directory of an uninterrupted 3-loop run (made once)."""
    def get(env):
        if env not in _REFERENCE_RUNS:
            out = tmp_path_factory.mktemp(env)
            run(_cfg(env, "loop.evaluations=3"), out)
            _REFERENCE_RUNS[env] = out
        return _REFERENCE_RUNS[env]
    return get


@pytest.fixture(scope="module")
def bridge_run(reference_run):
    return reference_run("bridge")


@pytest.mark.parametrize("env", ["bridge", "continuous", "railway"])
def test_end_to_end_writes_metrics(env, reference_run):
    _check_outputs(_cfg(env, "loop.evaluations=3"), reference_run(env))


def _check_outputs(cfg, run_dir):
    header, rows = read_csv(run_dir / "metrics.csv")
    n_states = {"bridge": 5, "railway": 4}.get(cfg.env.name)
    assert header == metric_columns(cfg.env.name, n_states, population=cfg.loop.population.size > 1)
    assert len(rows) == cfg.loop.evaluations
    for r in rows:
        for name, value in zip(header, r):
            value = float(value)
            if name.startswith("mca_"):
                # a class that never occurs in 16 short trials has no accuracy (NaN), otherwise in [0, 1]
                assert math.isnan(value) or 0.0 <= value <= 1.0, (name, value)
            elif name.startswith("population_elbo_"):  # NaN once one member is left
                assert math.isnan(value) or value < 10.0, (name, value)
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
    # summary.json: the quality of the last loops, from the rows (an independent computation here)
    last = json.loads((run_dir / "summary.json").read_text())["last_loops"]
    assert [e["loop"] for e in last] == col["loop"][-5:]
    for e, i in zip(last, range(len(rows))[-5:]):
        if "ce_exact" in col:
            assert e["ce_ratio"] == pytest.approx(col["ce_dbmm"][i] / col["ce_exact"][i], rel=1e-9)
            assert e["elbo_gap_pct"] == pytest.approx(col["elbo_gap_pct"][i], rel=1e-12)
            ratios = [col[f"mca_dbmm_{k}"][i] / col[f"mca_exact_{k}"][i] for k in range(n_states)
                      if col[f"mca_exact_{k}"][i] >= 0.3]
            assert e["mca_ratio_min"] == pytest.approx(min(ratios), rel=1e-12)
        else:
            assert [e["mse_ratio_pf"], e["kl_dbmm"], e["pit_ks_dbmm"]] == \
                [col["mse_ratio_pf"][i], col["kl_dbmm"][i], col["pit_ks_dbmm"][i]]
    figures = sorted(p.name for p in (run_dir / "figures").glob("*.png"))
    assert "reliability.png" in figures and ("ce.png" in figures or "mse.png" in figures)


def test_same_seed_same_metrics_different_seed_differs(bridge_run, tmp_path):
    run(_cfg("bridge", "loop.evaluations=3", "loop.figures=false"), tmp_path / "again")
    run(_cfg("bridge", "loop.evaluations=3", "seed=1", "loop.figures=false"), tmp_path / "other")
    header, first = read_csv(bridge_run / "metrics.csv")
    _, again = read_csv(tmp_path / "again" / "metrics.csv")
    _, other = read_csv(tmp_path / "other" / "metrics.csv")
    assert _without_timing(header, first) == _without_timing(header, again)
    assert _without_timing(header, first) != _without_timing(header, other)
    # the replay buffers hold the same trials too
    a = load_checkpoint(bridge_run / "checkpoint.pt")["buffer"]["trials"]
    b = load_checkpoint(tmp_path / "again" / "checkpoint.pt")["buffer"]["trials"]
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["action"], b["action"])


def _overrides(env, run_dir, *extra):
    return [f"env={env}", f"env.horizon={HORIZON[env]}", *SHORT, "loop.evaluations=3",
            f"hydra.run.dir={run_dir}", *_ENV_EXTRA.get(env, []), *extra]


def _start(env, fault, run_dir, *extra):
    """``dbmm-train`` in a subprocess that ``DBMM_RL_FAULT=fault`` interrupts at an exact point."""
    overrides = _overrides(env, run_dir, *extra)
    environ = {**os.environ, FAULT_ENV: fault}
    return subprocess.run([sys.executable, "-m", "dbmm_rl.training.train", *overrides], cwd=ROOT, env=environ,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=300)


_ENV_EXTRA = {"continuous": ["env.reference_filters.pf.particles=300", "env.reference_filters.enkf.members=100"]}


def _assert_resume_reproduces(env, run_dir, reference, *extra):
    run(_cfg(env, "loop.evaluations=3", "resume=true", *extra), run_dir)
    header, expected = read_csv(reference / "metrics.csv")
    _, resumed = read_csv(run_dir / "metrics.csv")
    assert _without_timing(header, resumed) == _without_timing(header, expected)
    # no lost or duplicated trials: the buffer equals the uninterrupted run's, trial by trial
    a = load_checkpoint(reference / "checkpoint.pt")
    b = load_checkpoint(run_dir / "checkpoint.pt")
    assert b["buffer"]["n_trials"] == a["buffer"]["n_trials"]
    for key in ("observation", "action"):
        assert torch.equal(a["buffer"]["trials"][key], b["buffer"]["trials"][key])
    for name, value in a["model"].items():
        assert torch.equal(value, b["model"][name]), name


@pytest.mark.parametrize("env, fault, loops_in_checkpoint, rows_in_metrics", [
    ("bridge", "after_checkpoint:2:KILL", 2, 2),      # right after loop 1's checkpoint
    ("railway", "checkpoint_write:2:KILL", 1, 2),     # inside loop 1's checkpoint write
    ("continuous", "after_checkpoint:1:KILL", 1, 1),
])
def test_sigkill_then_resume_matches_uninterrupted(env, fault, loops_in_checkpoint, rows_in_metrics,
                                                   reference_run, tmp_path):
    reference = reference_run(env)
    run_dir = tmp_path / "killed"
    figures = ["loop.figures=true"] if env == "bridge" else ["loop.figures=false"]
    proc = _start(env, fault, run_dir, *figures)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    # killed before the run finished: no summary, the checkpoint and metrics.csv of the loops done
    assert not (run_dir / "summary.json").exists()
    state_at_kill = load_checkpoint(run_dir / "checkpoint.pt")  # the checkpoint on disk is always complete
    assert state_at_kill["loop"] == loops_in_checkpoint
    assert len(read_csv(run_dir / "metrics.csv")[1]) == rows_in_metrics  # never behind the checkpoint
    stale = list(run_dir.glob(".checkpoint.pt.*.tmp"))
    assert len(stale) == (1 if fault.startswith("checkpoint_write") else 0)
    if env == "bridge":  # figures are written after every loop, not only at the end
        assert {"elbo.png", "ce.png", "confusion.png", "reliability.png"} <= \
            {p.name for p in (run_dir / "figures").glob("*.png")}
    _assert_resume_reproduces(env, run_dir, reference, *figures)
    assert not list(run_dir.glob(".checkpoint.pt.*.tmp"))


def test_sigint_inside_the_checkpoint_write_finishes_it_and_exits_130(tmp_path, bridge_run):
    run_dir = tmp_path / "int"
    proc = _start("bridge", "checkpoint_write:2:INT", run_dir, "loop.figures=true")
    assert proc.returncode == 130, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    # the literal command that resumes this run: its own overrides, resume=true, its run directory
    overrides = [o for o in _overrides("bridge", run_dir, "loop.figures=true") if not o.startswith("hydra.run.dir=")]
    command = shlex.join(["dbmm-train", *overrides, "resume=true", f"hydra.run.dir={run_dir}"])
    assert last == f"SIGINT: stopped after 2 of 3 loops (outputs written to {run_dir}); resume with: {command}"
    assert "Traceback" not in proc.stderr
    # the write in progress was completed: loop 1's checkpoint and metrics, no temporary file
    assert load_checkpoint(run_dir / "checkpoint.pt")["loop"] == 2
    assert len(read_csv(run_dir / "metrics.csv")[1]) == 2
    assert not list(run_dir.glob(".checkpoint.pt.*.tmp"))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["loops"] == 2 and summary["interrupted"] == "SIGINT"
    assert {"elbo.png", "ce.png"} <= {p.name for p in (run_dir / "figures").glob("*.png")}
    # the printed command, run as printed, finishes the run as the uninterrupted one
    argv = shlex.split(command)
    assert argv[0] == "dbmm-train"
    subprocess.run([sys.executable, "-m", "dbmm_rl.training.train", *argv[1:]], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
    header, expected = read_csv(bridge_run / "metrics.csv")
    assert _without_timing(header, read_csv(run_dir / "metrics.csv")[1]) == _without_timing(header, expected)


def test_sigterm_during_an_update_drops_that_loop(tmp_path, monkeypatch):
    # In process: run() raises TrainingInterrupted after writing the outputs of the loops done.
    monkeypatch.setenv(FAULT_ENV, "update:2:TERM")  # inside loop 1's update
    monkeypatch.setattr("dbmm_rl.common.checkpoint._fault_hits", collections.Counter())
    handler = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingInterrupted, match="SIGTERM: stopped after 1 of 2 loops") as err:
        run(_cfg("bridge", "loop.figures=false"), tmp_path)
    assert err.value.loops_done == 1 and err.value.signal_name == "SIGTERM"
    assert load_checkpoint(tmp_path / "checkpoint.pt")["loop"] == 1
    assert len(read_csv(tmp_path / "metrics.csv")[1]) == 1
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["loops"] == 1 and summary["interrupted"] == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) is handler  # the caller's handler is restored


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


def test_the_derived_batch_size_is_logged(tmp_path, caplog):
    overrides = ["env.horizon=10", "loop.evaluations=1", "loop.trials=6", "loop.updates=1", "loop.progress=false",
                 "loop.figures=false", "loop.simulator_trials=6"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("config", overrides=overrides)
    with caplog.at_level("INFO", logger="dbmm_rl.training.train"):
        run(cfg, tmp_path)
    assert "loop.batch_size = 6 (the default ${min:250,${loop.trials}} with loop.trials = 6)" in caplog.text


@pytest.mark.parametrize("entry", ["average", "population"])
def test_resume_needs_every_hook_entry(entry, reference_run, tmp_path):
    # the continuous default averages its weights and trains a population: both are checkpoint entries
    state = load_checkpoint(reference_run("continuous") / "checkpoint.pt")
    assert state[entry] is not None and state["search"] is None
    del state[entry]
    save_checkpoint(tmp_path / "checkpoint.pt", state)
    with pytest.raises(CheckpointError, match=f"has no '{entry}' entry"):
        run(_cfg("continuous", "loop.evaluations=3", "resume=true"), tmp_path)


def test_bad_config_stops_before_work(tmp_path):
    with pytest.raises(ValueError, match="loop.trials"):
        run(_cfg("bridge", "loop.trials=0"), tmp_path)
    assert not any(tmp_path.iterdir())


def test_slice_training_mode(tmp_path):
    run(_cfg("bridge", "loop.slice_len=10", "loop.figures=false"), tmp_path)
    header, rows = read_csv(tmp_path / "metrics.csv")
    assert len(rows) == 2 and all(math.isfinite(float(v)) for v in rows[-1][:4])
    with pytest.raises(ValueError, match="loop.slice_len"):
        run(_cfg("railway", "loop.slice_len=10"), tmp_path / "railway")


def test_training_improves_the_elbo_and_changes_the_parameters():
    # Same data before and after: one loop's trials, the ELBO of the initial and of the trained DBMM.
    cfg = _cfg("bridge", "loop.updates=40", "loop.batch_size=16")
    torch.manual_seed(0)
    parts = build_parts(cfg)
    parts.dbmm.eval()
    rollout = collect(cfg, parts.env, parts.policy, parts.dbmm, loop=0, horizon=parts.horizon)
    sequences = trajectories_to_sequences(rollout)
    initial = {k: v.clone() for k, v in parts.dbmm.state_dict().items()}

    def elbo():
        parts.loss_module.kl_weight = 1.0
        with torch.no_grad():
            return parts.loss_module(sequences)["elbo"].item()

    before = elbo()
    buffer = make_replay_buffer(16, seed=0)
    buffer.extend(sequences)
    parts.dbmm.train()
    step, train_loss, steps = update(cfg, parts.loss_module, parts.optimizer, parts.scheduler, buffer, 0, 0)
    assert step == steps == 40 and math.isfinite(train_loss)
    after = elbo()
    # a uniform-belief start scores about -1.1 nats per step; 40 Adam steps gain well over 0.1
    assert after > before + 0.1, (before, after)
    changed = [k for k, v in parts.dbmm.state_dict().items() if not torch.equal(v, initial[k])]
    assert len(changed) >= len(initial) // 2, changed


def test_checkpoint_mode_size_and_buffer_false(bridge_run, tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    mode = stat.S_IMODE((bridge_run / "checkpoint.pt").stat().st_mode)
    assert mode == 0o666 & ~umask == stat.S_IMODE((bridge_run / "metrics.csv").stat().st_mode)
    run(_cfg("bridge", "checkpoint.buffer=false", "loop.figures=false"), tmp_path)
    small = load_checkpoint(tmp_path / "checkpoint.pt")
    assert small["buffer"] is None and small["loop"] == 2 and len(small["rows"]) == 2
    assert (tmp_path / "checkpoint.pt").stat().st_size < (bridge_run / "checkpoint.pt").stat().st_size / 2
    with pytest.raises(ValueError, match="checkpoint.buffer=false"):
        run(_cfg("bridge", "loop.evaluations=3", "resume=true", "checkpoint.buffer=false"), tmp_path)
