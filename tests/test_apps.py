"""Every command-line app: a user error is one line on stderr and exit status 2; a bug keeps its
traceback; each app has its own ``--help``; runs leave no files outside the paths they are given."""
import contextlib
import io
import logging
import os
import subprocess
import sys
import traceback
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
APPS = {"dbmm-train": "dbmm_rl.training.train", "dbmm-fit": "dbmm_rl.records.fit",
        "dbmm-filter": "dbmm_rl.records.filter_app", "dbmm-solve": "dbmm_rl.decisions.solve",
        "dbmm-rl": "dbmm_rl.decisions.rl"}


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    env.update(PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""), OMP_NUM_THREADS="1", **extra)
    return env


def _subprocess(app, *args, cwd, **env):
    return subprocess.run([sys.executable, "-m", APPS[app], *args], cwd=cwd, env=_env(**env), capture_output=True,
                          text=True, timeout=300)


def _run(app, *args, cwd, **env):
    """``app`` with ``args`` in this process (a subprocess costs seconds of imports): its exit
    status, stdout and stderr; the root logger's handlers (Hydra adds its own) are restored."""
    import importlib

    module = importlib.import_module(APPS[app])
    saved_argv, saved_cwd, saved_env = sys.argv, os.getcwd(), dict(os.environ)
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    out, err = io.StringIO(), io.StringIO()
    code = 0
    sys.argv = [app, *args]
    os.environ.pop("HYDRA_FULL_ERROR", None)
    os.environ.update(env)
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            module.main()
    except SystemExit as stop:
        code = stop.code
    except Exception:  # Hydra re-raises instead of reporting when a tracer runs (coverage, debugger)
        code = 1
        err.write(traceback.format_exc())
    finally:
        sys.argv = saved_argv
        os.chdir(saved_cwd)
        os.environ.clear()
        os.environ.update(saved_env)
        for handler in root.handlers:
            if handler not in handlers:
                handler.close()
        root.handlers[:] = handlers
        root.setLevel(level)
    return subprocess.CompletedProcess([app, *args], code, out.getvalue(), err.getvalue())


def _assert_one_line(result, app, *fragments):
    assert result.returncode == 2, result.stderr[-3000:]
    assert "Traceback" not in result.stderr + result.stdout
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"{app}: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def _records(path: Path, rows: list[str]) -> Path:
    path.write_text("trial,t,action,observation\n" + "\n".join(rows) + "\n")
    return path


GOOD = ["a,0,0,1", "a,1,1,2", "a,2,0,0", "b,0,0,1", "b,1,0,0", "b,2,1,1"]


@pytest.mark.parametrize("rows, args, fragments", [
    # a non-numeric cell: file, line, trial, t, column and the value
    (["a,0,0,1", "a,1,high,2", "a,2,0,0"], [],
     ["records 'r.csv', line 3 (trial 'a', t=1), column 'action': 'high' is not a number"]),
    # a duplicated (trial, t)
    (["a,0,0,1", "a,1,0,2", "a,1,1,0"], [], ["(trial 'a', t=1), column 't': duplicate t=1 in trial 'a'"]),
    # an action outside the declared range
    (["a,0,0,1", "a,1,3,2", "a,2,0,0"], ["n_actions=2"], ["line 3 (trial 'a', t=1), column 'action': 3 is outside"]),
    # a fractional category is shown as the plain number
    (["a,0,0,1", "a,1,0,2.5", "a,2,0,0"], ["observations=discrete"],
     ["column 'observation': 2.5 is not an integer category"]),
])
def test_fit_bad_records_are_one_line(tmp_path, rows, args, fragments):
    _records(tmp_path / "r.csv", rows)
    line = _assert_one_line(_run("dbmm-fit", "data=r.csv", *args, f"hydra.run.dir={tmp_path / 'run'}",
                                 cwd=tmp_path), "dbmm-fit", *fragments)
    assert "np." not in line


@pytest.mark.parametrize("args, fragments", [
    (["validation=2.0"], ["config key 'validation' = 2.0"]),
    (["no_such_key=1"], ["config error", "no_such_key"]),  # refused by Hydra while composing
    (["restarts=many"], ["config error", "'restarts'"]),
    # the shared schema walker: ranges and choices of nested keys, named in full
    (["search.keep=-1"], ["config key 'search.keep' = -1 must be >= 0"]),
    (["optim.lr=0"], ["config key 'optim.lr' = 0.0 must be > 0.0"]),
    (["validation_scheme=folds"], ["config key 'validation_scheme' = 'folds' is not allowed", "blocks"]),
])
def test_fit_bad_keys_are_one_line(tmp_path, args, fragments):
    _records(tmp_path / "r.csv", GOOD)
    _assert_one_line(_run("dbmm-fit", "data=r.csv", *args, f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path),
                     "dbmm-fit", *fragments)


def test_fit_unset_mandatory_key_is_one_line(tmp_path):
    _assert_one_line(_run("dbmm-fit", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path), "dbmm-fit",
                     "config key 'data' is missing")


def test_filter_solve_rl_user_errors_are_one_line(tmp_path):
    _records(tmp_path / "r.csv", GOOD)
    _assert_one_line(_run("dbmm-filter", f"run={tmp_path / 'nowhere'}", "data=r.csv", cwd=tmp_path),
                     "dbmm-filter", "nowhere", "no such file or directory")
    _assert_one_line(_run("dbmm-solve", "env=railway", f"hydra.run.dir={tmp_path / 's'}", cwd=tmp_path),
                     "dbmm-solve", "env", "'railway'")
    _assert_one_line(_run("dbmm-rl", "belief=psychic", f"hydra.run.dir={tmp_path / 'r'}", cwd=tmp_path),
                     "dbmm-rl", "belief", "'psychic'")


def test_train_run_errors_are_one_line(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    _assert_one_line(_run("dbmm-train", "env.horizon=5", "loop.evaluations=1", "loop.trials=4",
                          "loop.batch_size=2", "loop.simulator_trials=2", f"hydra.run.dir={run}", cwd=tmp_path),
                     "dbmm-train", "checkpoint.pt' exists", "resume=true")
    _assert_one_line(_run("dbmm-train", "env.horizon=5", "loop.evaluations=1", "loop.trials=4",
                          "loop.batch_size=2", "loop.simulator_trials=2", "resume=true", f"hydra.run.dir={run}",
                          cwd=tmp_path),
                     "dbmm-train", "checkpoint", "is truncated")
    _assert_one_line(_run("dbmm-train", "loop.foo=1", cwd=tmp_path), "dbmm-train", "config error", "loop.foo")


def test_train_resume_mismatch_is_one_line(tmp_path):
    tiny = ["env.horizon=4", "loop.evaluations=1", "loop.trials=4", "loop.batch_size=2", "loop.updates=1",
            "loop.simulator_trials=2", "loop.progress=false", "loop.figures=false", f"hydra.run.dir={tmp_path / 'run'}"]
    first = _run("dbmm-train", *tiny, cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    _assert_one_line(_run("dbmm-train", *tiny, "resume=true", "seed=1", cwd=tmp_path), "dbmm-train",
                     "resume=true: the config differs", "seed: checkpoint 0 vs now 1")


def test_a_bug_keeps_its_traceback_and_full_error_shows_user_errors(tmp_path, monkeypatch):
    """Only user errors are shortened: any other exception is reported by Hydra with its traceback
    (exit 1), and HYDRA_FULL_ERROR=1 shows a user error's traceback too."""
    import dbmm_rl.records.fit as fit_app

    _records(tmp_path / "r.csv", GOOD)

    def broken(cfg, run_dir):
        raise ValueError("a bug, not a user error")

    monkeypatch.setattr(fit_app, "fit", broken)
    bug = _run("dbmm-fit", "data=r.csv", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    assert bug.returncode == 1 and "Traceback" in bug.stderr and "a bug, not a user error" in bug.stderr
    monkeypatch.undo()
    full = _run("dbmm-fit", "data=r.csv", "validation=2.0", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path,
                HYDRA_FULL_ERROR="1")
    assert full.returncode == 1 and "Traceback" in full.stderr and "'validation' = 2.0" in full.stderr


def test_the_process_exit_status_is_2(tmp_path):
    """The same through a real process (the console scripts run ``main()`` so)."""
    _records(tmp_path / "r.csv", ["a,0,0,1", "a,1,high,2"])
    _assert_one_line(_subprocess("dbmm-fit", "data=r.csv", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path),
                     "dbmm-fit", "column 'action': 'high' is not a number")


def test_one_line_joins_hydra_messages():
    from dbmm_rl.common.app import one_line

    assert one_line("Could not override 'x'.\nTo append to your config use +x=1\nKey 'x' not in 'C'\n"
                    "    full_key: x") == "Could not override 'x'. To append to your config use +x=1; Key 'x' not in 'C'; full_key: x"


# ------------------------------------------------------------------ help
@pytest.mark.parametrize("app, words", [
    ("dbmm-fit", ["data=PATH", "model.n_states=5", "model.pt", "learned_model.json", "metrics.csv"]),
    ("dbmm-filter", ["run=DIR", "out=beliefs.csv", "log=null", "predictive_loglik"]),
    ("dbmm-solve", ["gamma=0.95", "pbvi.max_beliefs=300", "solution.json", "policy.pt"]),
    ("dbmm-rl", ["belief=exact", "dbmm_path=DIR", "metrics.csv", "policy_best.pt"]),
])
def test_each_app_has_its_own_help(tmp_path, app, words):
    result = _run(app, "--help", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert out.startswith(f"{app}: ") and f"Usage: {app} " in out and f"Example: {app} " in out
    for word in words:
        assert word in out, word
    # not the trainer's groups, not Hydra's generic text
    assert "collector" not in out and "powered by Hydra" not in out and "$APP_CONFIG_GROUPS" not in out
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ files written
def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def test_fit_and_filter_write_only_where_asked(tmp_path):
    """A fit writes only into its run dir; a filter run writes only ``out=`` and ``log=``:
    no outputs/, .hydra/ or log file in the working directory."""
    rows = [f"{trial},{t},{(trial + t) % 2},{(trial * t) % 3}" for trial in range(6) for t in range(4)]
    _records(tmp_path / "r.csv", rows)
    before = _tree(tmp_path)
    fit = _run("dbmm-fit", "data=r.csv", "model.n_states=2", "restarts=1", "screen_steps=0", "optim.max_steps=2",
               "optim.batch_size=4", "figures=false", "progress=false", f"hydra.run.dir={tmp_path / 'fit1'}",
               cwd=tmp_path)
    assert fit.returncode == 0, fit.stderr[-3000:]
    new = _tree(tmp_path) - before
    assert {p.split("/")[0] for p in new} == {"fit1"} and {"fit1/model.pt", "fit1/.hydra"} <= new
    before = _tree(tmp_path)
    filtered = _run("dbmm-filter", "run=fit1", "data=r.csv", "out=out/beliefs.csv", cwd=tmp_path)
    assert filtered.returncode == 0, filtered.stderr[-3000:]
    assert _tree(tmp_path) - before == {"out", "out/beliefs.csv"}
    before = _tree(tmp_path)
    logged = _run("dbmm-filter", "run=fit1", "data=r.csv", "out=out/b2.parquet", "log=out/b2.log", cwd=tmp_path)
    assert logged.returncode == 0, logged.stderr[-3000:]
    assert _tree(tmp_path) - before == {"out/b2.parquet", "out/b2.log"}
    assert "24 rows" in (tmp_path / "out" / "b2.log").read_text()


def test_solve_and_rl_configs_go_through_the_schema_walker(tmp_path):
    _assert_one_line(_run("dbmm-solve", "gamma=1.5", f"hydra.run.dir={tmp_path / 's'}", cwd=tmp_path),
                     "dbmm-solve", "config key 'gamma' = 1.5 must be < 1.0")
    _assert_one_line(_run("dbmm-solve", "seed=-1", f"hydra.run.dir={tmp_path / 's'}", cwd=tmp_path),
                     "dbmm-solve", "config key 'seed' = -1 must be >= 0")
    # a key added on the command line (+key=...) that no schema has
    _assert_one_line(_run("dbmm-rl", "+foo=1", f"hydra.run.dir={tmp_path / 'r'}", cwd=tmp_path),
                     "dbmm-rl", "config key 'foo' is not a key of 'the config'")
    assert not (tmp_path / "s" / "solution.json").exists() and not (tmp_path / "r" / "metrics.csv").exists()
