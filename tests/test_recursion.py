"""The fused recursions of ``dbmm_rl.model.recursion`` against the generic autograd loop of
``DBMM.filter`` (values and every parameter's gradient, float64), torch's gradcheck, and the
member dimension of a population against its members filtering alone."""
import pytest
import torch

from dbmm_rl.model.dbmm import build_dbmm, filter_population
from dbmm_rl.model.recursion import fused_bayes_filter, fused_moment_filter

DT = torch.float64


def _moment_model(seed, hidden=6):
    torch.manual_seed(seed)
    model = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", architecture="moment",
                       hidden=hidden, obs_mean="identity").to(DT)
    with torch.no_grad():  # away from the initialisation, so that every weight matters
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return model


def _moment_data(batch=4, length=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, length, 1, generator=g, dtype=DT), torch.rand(batch, length, 1, generator=g, dtype=DT),
            torch.rand(batch, length, generator=g) > 0.3)


def _outputs_and_grads(model, obs, act, observed):
    model.zero_grad(set_to_none=True)
    td = model.filter(obs, act, observed=observed)
    g = torch.Generator().manual_seed(1)
    w_prior = torch.randn(td["prior_belief"].shape, generator=g, dtype=DT)
    w_post = torch.randn(td["posterior_belief"].shape, generator=g, dtype=DT)
    ((td["prior_belief"] * w_prior).sum() + (td["posterior_belief"] ** 2 * w_post).sum()).backward()
    return td, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("backend", ["numba", "numpy", "torch"])
@pytest.mark.parametrize("gaps", [False, True])
def test_fused_moment_filter_matches_generic_loop(backend, gaps):
    model = _moment_model(0)
    obs, act, observed = _moment_data()
    observed = observed if gaps else None
    model.fused = False
    ref, ref_grads = _outputs_and_grads(model, obs, act, observed)
    model.fused = backend
    assert model._fused_kind() == "moment"
    fast, fast_grads = _outputs_and_grads(model, obs, act, observed)
    for key in ("prior_belief", "posterior_belief"):
        torch.testing.assert_close(fast[key], ref[key], rtol=0, atol=1e-12)
    assert set(fast_grads) == set(ref_grads) and len(ref_grads) >= 9
    for name, grad in ref_grads.items():
        assert grad.abs().sum() > 0, name
        torch.testing.assert_close(fast_grads[name], grad, rtol=0, atol=1e-10, msg=name)


@pytest.mark.parametrize("backend", ["numba", "numpy", "torch"])
def test_fused_moment_filter_gradcheck(backend):
    model = _moment_model(1, hidden=3)
    obs, act, observed = _moment_data(batch=2, length=3)
    args = list(model._moment_inputs(model.initial_prior((2,)).detach(), act, obs))
    args[1] = args[1].detach()
    differentiable = [a.detach().clone().requires_grad_() for a in args[:9]]

    def run(*xs):
        return fused_moment_filter(*xs, *args[9:], observed=observed, backend=backend)

    assert torch.autograd.gradcheck(run, differentiable, eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("backend", ["numba", "numpy", "torch"])
def test_population_moment_filter_matches_members_alone(backend):
    models = [_moment_model(seed) for seed in range(3)]
    obs, act, observed = _moment_data()
    for m in models:
        m.fused = backend
    together = filter_population(models, obs, act, observed=observed)
    sum((td["posterior_belief"] ** 2).sum() + td["prior_belief"].sum() for td in together).backward()
    grads = [{n: p.grad.clone() for n, p in m.named_parameters()} for m in models]
    for m, td, grad in zip(models, together, grads):
        m.zero_grad(set_to_none=True)
        alone = m.filter(obs, act, observed=observed)
        ((alone["posterior_belief"] ** 2).sum() + alone["prior_belief"].sum()).backward()
        torch.testing.assert_close(td["posterior_belief"], alone["posterior_belief"], rtol=0, atol=1e-12)
        for name, p in m.named_parameters():
            torch.testing.assert_close(grad[name], p.grad, rtol=0, atol=1e-10, msg=name)


@pytest.mark.parametrize("backend", ["numba", "numpy", "torch"])
def test_fused_bayes_filter_member_dimension_matches_members_alone(backend):
    """Stacked members == one call per member, outputs and gradients of every input, bit for bit."""
    torch.manual_seed(0)
    n_members, batch, length, k, n_actions, hidden = 3, 4, 6, 3, 2, 5

    def member():
        m = torch.softmax(torch.randn(k, n_actions, k, dtype=DT), -1).reshape(k, n_actions * k)
        return [torch.log_softmax(torch.randn(batch, k, dtype=DT), -1), m, None,
                torch.randn(length - 1, batch, hidden, dtype=DT), torch.randn(k, hidden, dtype=DT),
                torch.randn(hidden, k, dtype=DT), torch.randn(k, dtype=DT), torch.randn(length, batch, hidden, dtype=DT),
                torch.randn(k, hidden, dtype=DT), torch.randn(hidden, k, dtype=DT), torch.randn(k, dtype=DT),
                torch.randn(length, batch, k, dtype=DT)]

    index = torch.randint(0, n_actions, (length - 1, batch)).unsqueeze(-1) * k + torch.arange(k)
    members = [member() for _ in range(n_members)]
    for args in members:
        args[2] = index
    observed = torch.rand(batch, length) > 0.3
    dims = (0, 0, 1, 1, 0, 0, 0, 1, 0, 0, 0, 1)
    stacked = [torch.stack([a[j] for a in members], d) for j, d in enumerate(dims)]
    stacked = [x.requires_grad_() if x.is_floating_point() else x for x in stacked]
    weights = torch.randn(2, length, n_members, batch, k, dtype=DT)
    log_prior, log_post = fused_bayes_filter(*stacked, observed=observed, backend=backend)
    ((log_prior * weights[0]).sum() + (log_post * weights[1]).sum()).backward()
    for i, args in enumerate(members):
        alone = [x.clone().requires_grad_() if x.is_floating_point() else x for x in args]
        lp, lq = fused_bayes_filter(*alone, observed=observed, backend=backend)
        ((lp * weights[0, :, i]).sum() + (lq * weights[1, :, i]).sum()).backward()
        assert torch.equal(lp, log_prior[:, i].detach()) and torch.equal(lq, log_post[:, i].detach())
        for j, (x, d) in enumerate(zip(stacked, dims)):
            if alone[j].is_floating_point():
                assert torch.equal(x.grad.select(d, i), alone[j].grad), j


def test_the_numba_backend_runs_the_compiled_loops(monkeypatch):
    from dbmm_rl.model import recursion_compiled
    from dbmm_rl.model.recursion import backend_for

    assert recursion_compiled.available()  # numba is a dependency: the default CPU path is compiled
    assert backend_for(True, torch.device("cpu")) == backend_for("numba", torch.device("cpu")) == "numba"
    calls = []
    for name in ("bayes_forward", "bayes_backward"):
        real = getattr(recursion_compiled, name)
        monkeypatch.setattr(recursion_compiled, name, lambda *a, _real=real, _name=name: calls.append(_name) or _real(*a))
    model = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical", n_observations=2,
                       architecture="bayes_kappa", hidden=4)
    obs, act = torch.tensor([[0, 1, 1]]), torch.tensor([[1, 0, 0]])
    model.filter(obs, act)["log_posterior_belief"].sum().backward()
    assert calls == ["bayes_forward", "bayes_backward"]
    monkeypatch.setattr(recursion_compiled, "available", lambda: False)  # without numba: NumPy's loops
    assert backend_for("numba", torch.device("cpu")) == "numpy"
