"""The import graph: ``envs`` is the lower layer and never imports ``dbmm_rl``."""
from __future__ import annotations

import subprocess
import sys

_SCRIPT = """
import importlib, pkgutil, sys

class RefuseDbmmRl:
    def find_spec(self, name, path=None, target=None):
        if name == "dbmm_rl" or name.startswith("dbmm_rl."):
            raise ImportError(f"envs imported {name!r}: envs must not depend on dbmm_rl")
        return None

sys.meta_path.insert(0, RefuseDbmmRl())
import torch
import envs
for info in pkgutil.iter_modules(envs.__path__):
    importlib.import_module(f"envs.{info.name}")
from envs import BridgeMaintenanceEnv, ContinuousMaintenanceEnv, RailwayMaintenanceEnv
from envs.inference import exact_filter, sample_trajectory
for cls in (BridgeMaintenanceEnv, ContinuousMaintenanceEnv, RailwayMaintenanceEnv):
    env = cls(batch_size=(2,), seed=0, ground_truth=True)
    env.rollout(3)
model = RailwayMaintenanceEnv(batch_size=(1,)).model
uniform = lambda obs, t, g: torch.randint(0, 3, (2,), generator=g)
traj = sample_trajectory(model, uniform, torch.Generator().manual_seed(0), n=2, length=4)
exact_filter(model, traj["observation"], traj["action"])
import gymnasium
gymnasium.make("dbmm/RailwayMaintenance-v0").reset(seed=0)
assert not any(m == "dbmm_rl" or m.startswith("dbmm_rl.") for m in sys.modules)
print("ok")
"""


def test_envs_never_imports_dbmm_rl():
    out = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


def test_the_public_api_exports_the_envs_numerics():
    import envs.distributions
    import envs.inference

    import dbmm_rl

    assert dbmm_rl.bayes_update is envs.inference.bayes_update
    assert dbmm_rl.forward_loglik is envs.inference.forward_loglik
    assert dbmm_rl.TruncatedStudentT is envs.distributions.TruncatedStudentT
