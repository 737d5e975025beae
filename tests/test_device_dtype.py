"""Device and dtype genericity: a model creates its tensors on its own device and in its dtype."""
import pytest
import torch
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode

from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.model.loss import DBMMLoss

MODELS = {
    "bridge": dict(belief="categorical", n_states=4, n_actions=3, observation="categorical", n_observations=3,
                   architecture="bayes_kappa", hidden=8),
    "bridge_gated": dict(belief="categorical", n_states=4, n_actions=3, observation="categorical",
                         n_observations=3, architecture="gated", hidden=8),
    "railway": dict(belief="categorical", n_states=3, n_actions=2, observation="truncated_student_t",
                    obs_upper_bound=2.0, autoregressive_obs=True, architecture="bayes_kappa", hidden=8),
    "continuous": dict(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", architecture="mlp",
                       obs_mean="identity", inference_architecture="kalman", hidden=8),
}


class _Recorder(TorchDispatchMode):
    """Records (op, dtype, device) of every tensor an aten op returns."""

    def __init__(self):
        super().__init__()
        self.created = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for o in (out if isinstance(out, (tuple, list)) else (out,)):
            if isinstance(o, torch.Tensor):
                self.created.append((str(func), o.dtype, o.device.type))
        return out


def data(name, batch=3, length=5, dtype=torch.float64, device="cpu"):
    g = torch.Generator().manual_seed(0)
    if name.startswith("bridge"):
        obs, act = torch.randint(0, 3, (batch, length), generator=g), torch.randint(0, 3, (batch, length), generator=g)
    elif name == "railway":
        obs, act = 2.0 - 2 * torch.rand(batch, length, 1, generator=g, dtype=dtype), torch.randint(0, 2, (batch, length), generator=g)
    else:
        obs, act = torch.randn(batch, length, 1, generator=g, dtype=dtype), torch.rand(batch, length, 1, generator=g, dtype=dtype)
    return obs.to(device), act.to(device)


@pytest.mark.parametrize("fused", ["numba", "numpy", "torch", False])
@pytest.mark.parametrize("name", sorted(MODELS))
def test_float64_model_creates_no_float32_tensor(name, fused):
    model = build_dbmm(**MODELS[name]).double()
    model.fused = fused
    obs, act = data(name)
    mask = torch.ones(obs.shape[:2], dtype=torch.bool)
    mask[0, -1] = False
    loss = DBMMLoss(model, generator=torch.Generator().manual_seed(0))
    td = TensorDict({"observation": obs, "action": act, "mask": mask}, batch_size=obs.shape[:2])
    with _Recorder() as rec:
        filtered = model.filter(obs, act, mask)
        out = loss(td)
        (out["loss_nll"] + out["loss_kl"]).backward()
        prior, post = model.initial_posterior(obs[:, 0])
        model.step(post, act[:, 0], obs[:, 1], prev_observation=obs[:, 0] if model.autoregressive else None)
        if not model.autoregressive:
            model.generate(act, torch.Generator().manual_seed(0))
    assert filtered["posterior_belief"].dtype == torch.float64
    float32 = [r for r in rec.created if r[1] == torch.float32]
    assert not float32, float32[:5]
    assert rec.created  # the recorder saw the ops


def test_float64_belief_filter_transform_creates_no_float32_tensor():
    from envs import BridgeMaintenanceEnv
    from torchrl.envs import TransformedEnv
    from dbmm_rl.model.filter import BeliefFilter

    rec = _Recorder()

    class Recorded(BeliefFilter):
        # record only what the transform itself does (the env's own outputs are float32)
        def _reset(self, tensordict, tensordict_reset):
            with rec:
                return super()._reset(tensordict, tensordict_reset)

        def _step(self, tensordict, next_tensordict):
            with rec:
                return super()._step(tensordict, next_tensordict)

    env = BridgeMaintenanceEnv(batch_size=(2,), seed=0)
    model = build_dbmm(belief="categorical", n_states=env.n_states, n_actions=env.n_actions,
                       observation="categorical", n_observations=env.model.n_observations,
                       architecture="bayes_kappa", hidden=8).double()
    td = TransformedEnv(env, Recorded(model)).rollout(4)
    assert td["next", "posterior_belief"].dtype == torch.float64
    assert rec.created
    float32 = [r for r in rec.created if r[1] == torch.float32]
    assert not float32, float32[:5]


# railway is left out: the truncated Student-t CDF is evaluated by SciPy, on CPU
@pytest.mark.parametrize("name", ["bridge", "bridge_gated", "continuous"])
def test_meta_device_filter_creates_no_cpu_tensor(name):
    model = build_dbmm(**MODELS[name]).to("meta")
    assert model.device.type == "meta"
    obs, act = data(name, dtype=torch.float32, device="meta")
    with _Recorder() as rec:
        td = model.filter(obs, act)
    assert td["posterior_belief"].device.type == "meta"
    cpu = [r for r in rec.created if r[2] == "cpu"]
    assert not cpu, cpu[:5]
