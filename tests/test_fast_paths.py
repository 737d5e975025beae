"""The measured fast paths (BENCHMARKS.md proposals 1-4) against the straightforward computation.

Each fast path must give the same outputs and gradients as the textbook formula it replaces:
the one-hot projection with the bias folded into the table, the no-grad row gather, the
block-diagonal gated second layer, and the min/max range check of Categorical specs.
"""
import pytest
import torch
import torch.nn.functional as F
from torchrl.data import Categorical

from dbmm_rl.model.beliefs import CategoricalBelief, GaussianBelief
from dbmm_rl.model.filter import _check_tensor
from dbmm_rl.model.inference import InferenceConfig, make_inference
from dbmm_rl.model.transition import DiscreteInput, TransitionConfig, make_transition

TOL = 1e-6


def _params(n, h, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(n, h, generator=g, dtype=torch.float64).requires_grad_()
    b = torch.randn(h, generator=g, dtype=torch.float64).requires_grad_()
    return w, b


def test_folded_bias_projection_matches_one_hot_matmul_plus_bias():
    n, h = 4, 7
    x = torch.randint(0, n, (3, 5), generator=torch.Generator().manual_seed(1))
    upstream = torch.randn(3, 5, h, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    inp = DiscreteInput(n, "action")

    w, b = _params(n, h)
    fast = inp.project(x, w, b)
    (fast * upstream).sum().backward()
    fast_gw, fast_gb = w.grad.clone(), b.grad.clone()

    w2, b2 = _params(n, h)
    ref = F.one_hot(x, n).to(w2.dtype) @ w2 + b2
    (ref * upstream).sum().backward()

    assert fast.shape == (3, 5, h)
    assert torch.allclose(fast, ref, atol=TOL, rtol=0)
    # independent closed forms: row lookup, per-row scatter-sum of the upstream gradient, total sum
    assert torch.allclose(fast, w.detach()[x] + b.detach(), atol=TOL, rtol=0)
    assert torch.allclose(fast_gw, w2.grad, atol=TOL, rtol=0)
    manual_gw = torch.stack([upstream[x == i].sum(0) for i in range(n)])
    assert torch.allclose(fast_gw, manual_gw, atol=TOL, rtol=0)
    assert torch.allclose(fast_gb, b2.grad, atol=TOL, rtol=0)
    assert torch.allclose(fast_gb, upstream.sum((0, 1)), atol=TOL, rtol=0)


@pytest.mark.parametrize("shape", [(6,), (2, 3), ()])
def test_no_grad_index_select_matches_one_hot_matmul(shape):
    n, h = 3, 5
    x = torch.randint(0, n, shape, generator=torch.Generator().manual_seed(3))
    w, b = _params(n, h, seed=4)
    inp = DiscreteInput(n, "observation")
    with torch.no_grad():
        fast = inp.project(x, w, b)
        fast_nobias = inp.project(x, w)
        ref = F.one_hot(x, n).to(w.dtype) @ w + b
        ref_nobias = F.one_hot(x, n).to(w.dtype) @ w
    assert fast.shape == (*shape, h)
    assert not fast.requires_grad
    assert torch.allclose(fast, ref, atol=TOL, rtol=0)
    assert torch.allclose(fast_nobias, ref_nobias, atol=TOL, rtol=0)


def test_transition_and_inference_encodings_match_unfolded_formula():
    torch.manual_seed(5)
    n_actions, n_obs, k, hidden = 3, 4, 5, 8
    family = CategoricalBelief(k)
    action = torch.randint(0, n_actions, (2, 6))
    obs = torch.randint(0, n_obs, (2, 6))
    for arch in ("mlp", "gated", "bayes"):
        net = make_transition(family, n_actions=n_actions,
                              config=TransitionConfig(architecture=arch, hidden=hidden)).module
        if arch == "mlp":
            w, b = net.trunk.w_context, net.trunk.b_in
        elif arch == "gated":
            w, b = net.w_context, net.b_in
        else:
            w, b = net.residual.w_context, net.residual.b_in
        enc = net.encode(action)[-1]
        ref = F.one_hot(action, n_actions).float() @ w + b
        assert torch.allclose(enc, ref, atol=TOL, rtol=0), arch
        (g_fast,) = torch.autograd.grad(enc.square().sum(), b)
        (g_ref,) = torch.autograd.grad(ref.square().sum(), b)
        assert torch.allclose(g_fast, g_ref, atol=1e-5, rtol=1e-6), arch
    q = make_inference(family, n_observations=n_obs, config=InferenceConfig(architecture="mlp", hidden=hidden)).module
    enc = q.encode(obs)[0]
    assert torch.allclose(enc, F.one_hot(obs, n_obs).float() @ q.w_obs + q.trunk.b_in, atol=TOL, rtol=0)


def _gated_reference(net, belief, encoded):
    """The gated step written with two separate second layers on slices (the pre-fusion code)."""
    h_ = net.hidden
    z = torch.addmm(encoded, belief, net.w_belief)
    h = torch.relu(z[:, : 2 * h_])
    linear = z[:, 2 * h_:]
    gate = torch.sigmoid(h[:, :h_] @ net.w_gate + net.b_gate)
    proposal = h[:, h_:] @ net.w_prop + net.b_prop
    mixed = (1 - gate) * linear + gate * proposal
    if isinstance(net.family, CategoricalBelief):
        log_p = torch.log_softmax(mixed, -1)
        return log_p.exp()
    scale = F.softplus(torch.relu(proposal) @ net.w_scale + net.b_scale) + net.min_scale
    return torch.cat([mixed, scale], -1)


@pytest.mark.parametrize("kind", ["categorical", "gaussian"])
def test_gated_block_diagonal_matches_separate_layers(kind):
    torch.manual_seed(6)
    if kind == "categorical":
        family = CategoricalBelief(4)
        net = make_transition(family, n_actions=3, config=TransitionConfig(architecture="gated", hidden=6)).module
        belief = torch.softmax(torch.randn(5, 4), -1)
        action = torch.randint(0, 3, (5,))
    else:
        family = GaussianBelief(2)
        net = make_transition(family, action_dim=1, config=TransitionConfig(architecture="gated", hidden=6)).module
        belief = torch.cat([torch.randn(5, 2), torch.rand(5, 2) + 0.5], -1)
        action = torch.randn(5, 1)
    net = net.double()
    belief = belief.double()
    if action.is_floating_point():
        action = action.double()
    params = [p for p in net.parameters()]

    fast = net(belief, action)
    g_fast = torch.autograd.grad(fast.sin().sum(), params)
    ref = _gated_reference(net, belief, net.encode(action)[0])
    g_ref = torch.autograd.grad(ref.sin().sum(), params)

    assert torch.allclose(fast, ref, atol=TOL, rtol=0)
    for (name, _), a, b in zip(net.named_parameters(), g_fast, g_ref):
        assert torch.allclose(a, b, atol=TOL, rtol=0), name
    # the block-diagonal layer really is the two layers side by side
    w2, b2 = net.prepare()
    assert torch.equal(w2[: net.hidden, : net.out], net.w_gate)
    assert torch.equal(w2[net.hidden:, net.out:], net.w_prop)
    assert not w2[: net.hidden, net.out:].any() and not w2[net.hidden:, : net.out].any()
    assert torch.equal(b2, torch.cat([net.b_gate, net.b_prop]))


def test_categorical_range_check_agrees_with_spec_is_in():
    batch = torch.Size([6])
    spec = Categorical(4, shape=batch, dtype=torch.int64)
    g = torch.Generator().manual_seed(7)
    for _ in range(50):
        value = torch.randint(-2, 7, batch, generator=g)
        expected_ok = bool(spec.is_in(value))
        try:
            _check_tensor("action", value, spec, batch, None, allow_nan=False)
            ok = True
        except ValueError as err:
            ok = False
            assert "'action'" in str(err) and "outside its spec" in str(err)
        assert ok == expected_ok, value
    # boundaries: n - 1 is inside, n and -1 are not; unselected rows are not checked
    _check_tensor("action", torch.tensor([0, 3, 3, 0, 1, 2]), spec, batch, None, allow_nan=False)
    for bad in (4, -1):
        value = torch.tensor([0, 1, 2, 3, 0, bad])
        with pytest.raises(ValueError, match=r"'action'.*outside its spec.*Categorical"):
            _check_tensor("action", value, spec, batch, None, allow_nan=False)
        rows = torch.tensor([True] * 5 + [False])
        _check_tensor("action", value, spec, batch, rows, allow_nan=False)
