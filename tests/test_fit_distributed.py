"""torchrun with 2 CPU processes (gloo) gives the single-process fit at the same global batch."""
import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_fit import _csv, _simulate  # noqa: E402

ARGS = ["model.n_states=2", "model.hidden=8", "restarts=2", "screen_steps=8", "optim.max_steps=24", "search.enabled=false",
        "optim.batch_size=16", "optim.lr=0.05", "progress=false", "figures=false"]


def _run(cmd, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.mark.skipif(shutil.which("torchrun") is None or shutil.which("dbmm-fit") is None,
                    reason="needs torchrun and the dbmm-fit console script")
def test_two_processes_match_one(tmp_path):
    obs, act = _simulate(n=60, length=20, seed=7)
    data = _csv(tmp_path / "r.csv", obs, act)
    _run(["dbmm-fit", f"data={data}", *ARGS, f"hydra.run.dir={tmp_path / 'one'}"], tmp_path)
    _run(["torchrun", "--standalone", "--nproc_per_node", "2", "--no-python", "dbmm-fit", f"data={data}", *ARGS,
          f"hydra.run.dir={tmp_path / 'two'}"], tmp_path)
    one = json.loads((tmp_path / "one" / "summary.json").read_text())
    two = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert one["world_size"] == 1 and two["world_size"] == 2
    assert two["val_elbo"] == pytest.approx(one["val_elbo"], abs=1e-5)
    assert two["val_elbo"] > two["initial_val_elbo"] + 0.05  # it trained
    rows1 = list(csv.DictReader(open(tmp_path / "one" / "metrics.csv")))
    rows2 = list(csv.DictReader(open(tmp_path / "two" / "metrics.csv")))
    assert len(rows1) == len(rows2)
    for a, b in zip(rows1, rows2):
        assert float(b["val_elbo"]) == pytest.approx(float(a["val_elbo"]), abs=1e-5)
        assert float(b["train_elbo"]) == pytest.approx(float(a["train_elbo"]), abs=1e-5)
