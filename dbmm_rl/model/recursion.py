"""The fast paths of the filter: recursions with a hand-written backward through time.

Two of them: :func:`fused_bayes_filter` (Bayes-structured categorical networks, below) and
:func:`fused_moment_filter` (the moment-matched Gaussian filter of ``architecture="moment"``,
its docstring gives the per-step computation). Both take an optional leading member dimension on
every weight, so that a population of models runs as one recursion (``filter_population`` in
:mod:`dbmm_rl.model.dbmm`).

A DBMM whose T_ω is :class:`~dbmm_rl.model.transition.BayesTransition` and whose Q_ψ is
:class:`~dbmm_rl.model.inference.BayesInference` (depth 1 each) filters with the recursion below.
:meth:`DBMM.filter <dbmm_rl.model.dbmm.DBMM.filter>` keeps the generic autograd loop as the reference;
this module is the same computation with the backward pass through time written by hand,
because autograd would record ~35 nodes per step and that bookkeeping dominates the tiny
per-step tensors. The recursion is written once, over an array backend:

- ``"numpy"`` for CPU tensors (NumPy's per-call overhead is a fraction of torch's dispatcher,
  and the loop is nothing but small calls);
- ``"torch"`` for every other device (and on CPU on request): the same operations on tensors;
- ``"numba"`` (the default on CPU): the Bayes recursion's two time loops compiled
  (:mod:`~dbmm_rl.model.recursion_compiled`, the same steps written as plain loops, which then
  pay no per-call overhead; populations too); set-up, weight gradients and the moment filter as
  ``"numpy"``.

Per step (time-major, ``[B, ·]``)::

    b      = exp(log_post[t-1])
    pred   = gather(b @ M, idx[t-1])                      # Markov-chain prediction
    hT     = relu(encT[t-1] + b @ W1T);  z = log(pred) + hT @ W2T + b2T
    log_prior[t] = log_softmax(z)                           # (log_prior[0] = input)
    p      = exp(log_prior[t])
    hQ     = relu(encQ[t] + p @ W1Q);    y = log_prior[t] + hQ @ W2Q + b2Q (+ ll[t])
    log_post[t] = log_softmax(y)          # = log_prior[t] where the observation is missing

The backward runs the same recursion in reverse; weight gradients are accumulated once, as one
matmul over all stacked steps, after the loop (:func:`weight_gradients`).

>>> import torch
>>> from dbmm_rl.model.dbmm import build_dbmm
>>> model = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
...                    n_observations=2, architecture="bayes_kappa", hidden=4)
>>> obs, act = torch.tensor([[0, 1, 1]]), torch.tensor([[1, 0, 0]])
>>> model.fused = "numpy"; fast = model.filter(obs, act)["posterior_belief"]
>>> model.fused = False; reference = model.filter(obs, act)["posterior_belief"]
>>> torch.allclose(fast, reference, atol=1e-6)
True
"""
from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["BACKENDS", "backend_for", "fused_bayes_filter", "fused_moment_filter", "weight_gradients"]

BACKENDS = ("numba", "numpy", "torch")


def backend_for(requested: str | bool, device: torch.device) -> str:
    """The backend that runs for a model on ``device``: ``"numba"`` (the compiled loops of
    :mod:`~dbmm_rl.model.recursion_compiled`) and ``"numpy"`` only for CPU tensors; ``"numba"``
    becomes ``"numpy"`` where numba is not installed. ``True`` asks for the fastest.

    >>> backend_for("numpy", torch.device("cpu")), backend_for("numba", torch.device("meta"))
    ('numpy', 'torch')
    """
    if requested not in ("numba", "numpy", "torch", True):
        raise ValueError(f"fused: expected 'numba', 'numpy', 'torch' or False, got {requested!r}")
    if requested == "torch" or torch.device(device).type != "cpu":
        return "torch"
    if requested == "numpy":
        return "numpy"
    from dbmm_rl.model import recursion_compiled

    return "numba" if recursion_compiled.available() else "numpy"


class _NumpyOps:
    """Array primitives of the recursion on NumPy arrays (views of CPU tensors)."""

    @staticmethod
    def array(x: Tensor) -> np.ndarray:
        return x.detach().contiguous().numpy()

    tensor = staticmethod(torch.from_numpy)

    @staticmethod
    def empty(shape, like):
        return np.empty(shape, like.dtype)

    @staticmethod
    def zeros(shape, like):
        return np.zeros(shape, like.dtype)

    @staticmethod
    def take(x, index):
        """``x.flat[index]`` (``index`` into the flattened contiguous ``x``)."""
        return np.take(x, index)

    @staticmethod
    def put(dst, index, values):
        """``dst.flat[index] = values`` in place (``dst`` contiguous)."""
        np.put(dst, index, values)

    @staticmethod
    def matmul(a, b, out):
        if a.ndim == 2 and b.ndim == 2:  # np.dot: the same BLAS product with less call overhead
            return np.dot(a, b, out=out)
        return np.matmul(a, b, out=out)

    @staticmethod
    def relu_(x):
        # torch's kernel on the same memory: several times faster than np.maximum, same values
        torch.from_numpy(x).relu_()
        return x

    @staticmethod
    def mm(a, b):
        """``a @ b``; NumPy's matmul with an inner size of 1 is ~25× slower than torch's, and
        ``np.dot`` does the same BLAS product of 2-D arrays with ~1 µs less call overhead."""
        if a.shape[-1] == 1:
            return (torch.from_numpy(a) @ torch.from_numpy(b)).numpy()
        if a.ndim == 2 and b.ndim == 2:
            return np.dot(a, b)
        return a @ b

    @staticmethod
    def sum_nodes(x):
        """Sum over axis -2; for wide arrays by torch's reduction (~4× faster than NumPy's there,
        slower for narrow ones)."""
        if x.shape[-1] < 32:
            return x.sum(-2)
        return torch.from_numpy(np.ascontiguousarray(x)).sum(-2).numpy()

    @staticmethod
    def swap(x):
        return np.swapaxes(x, -1, -2)

    array_copy = staticmethod(np.ascontiguousarray)

    @staticmethod
    def addcmul(add, a, b):
        """``add + a * b`` (broadcast) in one pass."""
        return torch.addcmul(torch.from_numpy(add), torch.from_numpy(a), torch.from_numpy(b)).numpy()

    @staticmethod
    def log(x):
        with np.errstate(divide="ignore"):  # log 0 = −inf: an impossible transition
            return np.log(x)

    exp = staticmethod(np.exp)

    @staticmethod
    def quiet():
        """The context in which :meth:`log_quiet` may meet zeros (one ``errstate`` for a whole loop)."""
        return np.errstate(divide="ignore")

    log_quiet = staticmethod(np.log)

    @staticmethod
    def exp_into(x, out):
        np.exp(x, out=out)

    @staticmethod
    def sum_keep(x):
        return x.sum(-1, keepdims=True)

    @staticmethod
    def max_keep(x):
        return x.max(-1, keepdims=True)

    @staticmethod
    def subtract(a, b, out):
        return np.subtract(a, b, out=out)

    @staticmethod
    def transpose(x):
        return np.ascontiguousarray(np.swapaxes(x, -1, -2))

    where = staticmethod(np.where)
    sqrt = staticmethod(np.sqrt)
    log1p = staticmethod(np.log1p)
    minimum = staticmethod(np.minimum)
    maximum = staticmethod(np.maximum)
    ones_like = staticmethod(np.ones_like)
    zeros_like = staticmethod(np.zeros_like)


class _TorchOps:
    """The same primitives on (detached) tensors, for any device."""

    @staticmethod
    def array(x: Tensor) -> Tensor:
        return x.detach().contiguous()

    @staticmethod
    def tensor(x: Tensor) -> Tensor:
        return x

    @staticmethod
    def empty(shape, like):
        return like.new_empty(shape)

    @staticmethod
    def zeros(shape, like):
        return like.new_zeros(shape)

    @staticmethod
    def take(x, index):
        return torch.take(x, index)

    @staticmethod
    def put(dst, index, values):
        dst.put_(index, values)

    @staticmethod
    def matmul(a, b, out):
        return torch.matmul(a, b, out=out)

    @staticmethod
    def relu_(x):
        return x.relu_()

    log = staticmethod(torch.log)
    exp = staticmethod(torch.exp)
    log_quiet = staticmethod(torch.log)
    quiet = staticmethod(contextlib.nullcontext)

    @staticmethod
    def exp_into(x, out):
        torch.exp(x, out=out)

    @staticmethod
    def sum_keep(x):
        return x.sum(-1, keepdim=True)

    @staticmethod
    def max_keep(x):
        return x.amax(-1, keepdim=True)

    @staticmethod
    def subtract(a, b, out):
        return torch.sub(a, b, out=out)

    @staticmethod
    def transpose(x):
        return x.transpose(-1, -2).contiguous()

    where = staticmethod(torch.where)
    sqrt = staticmethod(torch.sqrt)
    log1p = staticmethod(torch.log1p)
    ones_like = staticmethod(torch.ones_like)
    zeros_like = staticmethod(torch.zeros_like)

    addcmul = staticmethod(torch.addcmul)

    @staticmethod
    def mm(a, b):
        return a @ b

    @staticmethod
    def sum_nodes(x):
        return x.sum(-2)

    @staticmethod
    def swap(x):
        return x.transpose(-1, -2)

    @staticmethod
    def array_copy(x):
        return x.contiguous()

    @staticmethod
    def minimum(x, value):
        return torch.clamp_max(x, value)

    @staticmethod
    def maximum(x, value):
        return torch.clamp_min(x, value)


_OPS = {"numba": _NumpyOps, "numpy": _NumpyOps, "torch": _TorchOps}  # numba: NumPy arrays, compiled loops


def _log_softmax_into(ops, z, probs):
    """``z ← log_softmax(z)`` in place and ``probs ← softmax(z)``, over the last axis, written into
    the caller's buffers (the sum after subtracting the maximum is ≥ 1: its log never meets 0)."""
    z -= ops.max_keep(z)
    ops.exp_into(z, probs)
    s = ops.sum_keep(probs)
    z -= ops.log_quiet(s)
    probs /= s


def _log_softmax_(ops, z):
    """``(log_softmax(z), softmax(z))`` over the last axis, in place on ``z``."""
    probs = ops.empty(tuple(z.shape), z)
    _log_softmax_into(ops, z, probs)
    return z, probs


def _flat_index(index: Tensor, width: int) -> Tensor:
    """The columns ``index [L-1, ..., K]`` of each row's ``[..., width]`` block (``width = A·K``)
    as indices into the flattened block: one flat gather per step instead of a gather along an axis."""
    lead = index.shape[1:-1]
    rows = torch.arange(math.prod(lead), device=index.device).reshape(*lead, 1)
    return index + rows * width


def weight_gradients(prior: Tensor, post: Tensor, h_q: Tensor, gy: Tensor, ghq: Tensor, h_t: Tensor,
                     gz: Tensor | None, ght: Tensor, gbm: Tensor, w1t: Tensor, w2t: Tensor,
                     m_stacked: Tensor) -> tuple[Tensor, ...]:
    """Parameter gradients of the fused filter from its per-step gradients.

    ``prior``/``post`` ``[L, B, K]``; ``h_q``/``ghq`` ``[L, B, Hq]`` and ``gy`` ``[L, B, K]`` of Q_ψ;
    ``h_t``/``ght`` ``[L-1, B, Ht]``, ``gz`` ``[L-1, B, K]`` (None when L = 1) and ``gbm`` of T_ω.
    Returns ``(g_m, g_w1t, g_w2t, g_b2t, g_w1q, g_w2q, g_b2q)``.

    >>> z = torch.zeros
    >>> g = weight_gradients(z(1, 2, 3), z(1, 2, 3), z(1, 2, 4), z(1, 2, 3), z(1, 2, 4), z(0, 2, 4), None,
    ...                      z(0, 2, 4), z(0, 2, 6), z(3, 4), z(4, 3), z(3, 6))
    >>> [tuple(x.shape) for x in g]
    [(3, 6), (3, 4), (4, 3), (3,), (3, 4), (4, 3), (3,)]
    """
    k = prior.shape[-1]
    # [H, K] products as (g^T h)^T: the skinny-output orientation h^T g runs ~4× slower on CPU
    g_w2q = (gy.reshape(-1, k).t() @ h_q.reshape(-1, h_q.shape[-1])).t().contiguous()
    g_w1q = prior.reshape(-1, k).t() @ ghq.reshape(-1, ghq.shape[-1])
    g_b2q = gy.sum((0, 1))
    if gz is None:
        return (torch.zeros_like(m_stacked), torch.zeros_like(w1t), torch.zeros_like(w2t), w2t.new_zeros(k),
                g_w1q, g_w2q, g_b2q)
    prev_post = post[:-1].reshape(-1, k)
    g_w2t = (gz.reshape(-1, k).t() @ h_t.reshape(-1, h_t.shape[-1])).t().contiguous()
    g_w1t = prev_post.t() @ ght.reshape(-1, ght.shape[-1])
    g_b2t = gz.sum((0, 1))
    g_m = prev_post.t() @ gbm.reshape(-1, m_stacked.shape[1])
    return g_m, g_w1t, g_w2t, g_b2t, g_w1q, g_w2q, g_b2q


def _compiled(backend: str):
    """:mod:`~dbmm_rl.model.recursion_compiled` when its loops run this call (``"numba"``, numba
    installed), else None (the loops on the backend's arrays)."""
    if backend != "numba":
        return None
    from dbmm_rl.model import recursion_compiled

    return recursion_compiled if recursion_compiled.available() else None


def _bayes_forward_loop(ops, length, m, i_, et, w1t_, w2t_, b2t_, eq, w1q_, w2q_, bias, obs_,
                        log_prior, log_post, prior, post, h_q, h_t, pred) -> None:
    """The forward time loop on ``ops``' arrays, filling the buffers (``log_prior[0]``, ``prior[0]`` given)."""
    with ops.quiet():  # log 0 = −inf (an impossible transition) without a warning; set once for the loop
        for t in range(length):
            if t > 0:
                b = post[t - 1]
                pr = ops.take(ops.mm(b, m), i_[t - 1])
                pred[t - 1] = pr
                h = ops.matmul(b, w1t_, out=h_t[t - 1])
                h += et[t - 1]
                ops.relu_(h)
                z = ops.matmul(h, w2t_, out=log_prior[t])  # the logits, then log_softmax in place
                z += b2t_
                z += ops.log_quiet(pr)
                _log_softmax_into(ops, z, prior[t])
            h = ops.matmul(prior[t], w1q_, out=h_q[t])
            h += eq[t]
            ops.relu_(h)
            y = ops.matmul(h, w2q_, out=log_post[t])
            y += bias[t]
            y += log_prior[t]
            _log_softmax_into(ops, y, post[t])
            if obs_ is not None:  # a missing observation: the posterior is the prior
                seen = obs_[t] > 0
                log_post[t] = ops.where(seen, log_post[t], log_prior[t])
                post[t] = ops.where(seen, post[t], prior[t])


def _bayes_backward_loop(ops, length, m_t, idx, w1t_t, w2t_t, w1q_t, w2q_t, obs_, prior, post, h_q, h_t, pred,
                         gp, gq_all, gy_all, ghq, gz_all, ght, gbm, g_lp0) -> None:
    """The backward time loop on ``ops``' arrays, filling the per-step gradients and ``g_lp0``."""
    carry = None
    for t in range(length - 1, -1, -1):
        gq = gq_all[t] if carry is None else gq_all[t] + carry
        gy = gy_all[t]
        ops.subtract(gq, post[t] * ops.sum_keep(gq), out=gy)
        if obs_ is not None:
            # a missing observation: log_post[t] = log_prior[t], Q_ψ's branch is cut off
            gy *= obs_[t]
        g_h = ops.matmul(gy, w2q_t, out=ghq[t])
        g_h *= h_q[t] > 0
        glp = gp[t] + gy
        glp += ops.mm(g_h, w1q_t) * prior[t]
        if obs_ is not None:
            glp += gq * (1 - obs_[t])
        if t == 0:
            g_lp0[...] = glp
            break
        gz = gz_all[t - 1]
        ops.subtract(glp, prior[t] * ops.sum_keep(glp), out=gz)
        g_h = ops.matmul(gz, w2t_t, out=ght[t - 1])
        g_h *= h_t[t - 1] > 0
        ops.put(gbm[t - 1], idx[t - 1], gz / pred[t - 1])
        gb = ops.mm(g_h, w1t_t)
        gb += ops.mm(gbm[t - 1], m_t)
        gb *= post[t - 1]
        carry = gb


class _FusedBayesFilter(torch.autograd.Function):
    """The recursion of the module docstring with its hand-written backward through time."""

    @staticmethod
    def forward(ctx, backend, observed, log_prior0, m_stacked, index, enc_t, w1t, w2t, b2t, enc_q, w1q, w2q,
                b2q, ll):
        ops = _OPS[backend]
        length, lead, hq = enc_q.shape[0], tuple(enc_q.shape[1:-1]), enc_q.shape[-1]  # lead: (B,) or (M, B)
        k = log_prior0.shape[-1]
        members = w1t.dim() == 3  # a population: every weight has a leading member dimension
        if members:  # biases [M, K] broadcast over the batch as [M, 1, K]
            b2q, b2t = b2q.unsqueeze(-2), b2t.unsqueeze(-2)
        bias = (ll + b2q) if ll is not None else b2q.expand(length, *lead, k)
        m, et, eq = ops.array(m_stacked), ops.array(enc_t), ops.array(enc_q)
        w1t_, w2t_, b2t_, w1q_, w2q_ = (ops.array(x) for x in (w1t, w2t, b2t, w1q, w2q))
        bias = ops.array(bias)
        # [L, (1,) B, 1] "is this step observed" (None: all are); masked rows keep posterior = prior
        obs_ = None
        if observed is not None:
            obs_ = observed.t().unsqueeze(-1).to(enc_q.dtype)
            obs_ = ops.array(obs_.unsqueeze(1) if members else obs_)
        # Everything per step is written in place into preallocated [L, (M,) B, ·] buffers:
        # stacking per-step results afterwards costs a copy as large as the buffers.
        log_prior = ops.empty((length, *lead, k), eq)
        log_post = ops.empty((length, *lead, k), eq)
        prior = ops.empty((length, *lead, k), eq)
        post = ops.empty((length, *lead, k), eq)
        h_q = ops.empty((length, *lead, hq), eq)
        h_t = ops.empty(tuple(et.shape), eq)
        pred = ops.empty((max(length - 1, 0), *lead, k), eq)
        log_prior[0] = ops.array(log_prior0)
        prior[0] = ops.exp(log_prior[0])
        compiled = _compiled(backend)
        if compiled is not None:
            compiled.bayes_forward(m, ops.array(index), et, w1t_, w2t_, b2t_, eq, w1q_, w2q_, bias, obs_,
                                   log_prior, log_post, prior, post, h_q, h_t, pred)
        else:
            i_ = ops.array(_flat_index(index, m_stacked.shape[-1]))
            _bayes_forward_loop(ops, length, m, i_, et, w1t_, w2t_, b2t_, eq, w1q_, w2q_, bias, obs_,
                                log_prior, log_post, prior, post, h_q, h_t, pred)
        tensors = [ops.tensor(a) for a in (prior, post, h_q, h_t, pred)]
        ctx.save_for_backward(m_stacked, index, w1t, w2t, w1q, w2q, *tensors)
        ctx.has_ll = ll is not None
        ctx.backend = backend
        ctx.observed = obs_
        return ops.tensor(log_prior), ops.tensor(log_post)

    @staticmethod
    def backward(ctx, g_prior, g_post):
        ops = _OPS[ctx.backend]
        obs_ = ctx.observed
        m_stacked, index, w1t, w2t, w1q, w2q, prior_t, post_t, h_q_t, h_t_t, pred_t = ctx.saved_tensors
        prior, post, h_q, h_t, pred = (ops.array(x) for x in (prior_t, post_t, h_q_t, h_t_t, pred_t))
        length, lead, k = prior.shape[0], tuple(prior.shape[1:-1]), prior.shape[-1]
        gp = ops.zeros(tuple(prior.shape), prior) if g_prior is None else ops.array(g_prior)
        gq_all = ops.zeros(tuple(post.shape), post) if g_post is None else ops.array(g_post)
        w2q_t, w1q_t = ops.transpose(ops.array(w2q)), ops.transpose(ops.array(w1q))
        w2t_t, w1t_t = ops.transpose(ops.array(w2t)), ops.transpose(ops.array(w1t))
        gy_all = ops.empty(tuple(post.shape), post)
        ghq = ops.empty(tuple(h_q.shape), h_q)
        gz_all = ops.empty((max(length - 1, 0), *lead, k), prior)
        ght = ops.empty(tuple(h_t.shape), h_t)
        gbm = ops.zeros((max(length - 1, 0), *lead, m_stacked.shape[-1]), prior)
        g_lp0 = ops.empty((*lead, k), prior)
        compiled = _compiled(ctx.backend)
        if compiled is not None:
            compiled.bayes_backward(ops.array(m_stacked), ops.array(index), w1t_t, w2t_t, w1q_t, w2q_t, obs_, prior,
                                    post, h_q, h_t, pred, gp, gq_all, gy_all, ghq, gz_all, ght, gbm, g_lp0)
        else:
            m_t = ops.transpose(ops.array(m_stacked))
            idx = ops.array(_flat_index(index, m_stacked.shape[-1]))
            _bayes_backward_loop(ops, length, m_t, idx, w1t_t, w2t_t, w1q_t, w2q_t, obs_, prior, post, h_q, h_t,
                                 pred, gp, gq_all, gy_all, ghq, gz_all, ght, gbm, g_lp0)
        gy, ghq_, ght_ = ops.tensor(gy_all), ops.tensor(ghq), ops.tensor(ght)
        gz = ops.tensor(gz_all) if length > 1 else None
        per_step = (prior_t, post_t, h_q_t, gy, ghq_, h_t_t, gz, ght_, ops.tensor(gbm))
        if w1t.dim() == 3:
            # a population: each member's weight gradients from its own slices, as without one
            grads = [weight_gradients(*(None if x is None else x[:, i].contiguous() for x in per_step), w1t[i], w2t[i],
                                      m_stacked[i]) for i in range(w1t.shape[0])]
            g_m, g_w1t, g_w2t, g_b2t, g_w1q, g_w2q, g_b2q = (torch.stack(g) for g in zip(*grads))
        else:
            g_m, g_w1t, g_w2t, g_b2t, g_w1q, g_w2q, g_b2q = weight_gradients(*per_step, w1t, w2t, m_stacked)
        return (None, None, ops.tensor(g_lp0), g_m, None, ght_, g_w1t, g_w2t, g_b2t, ghq_, g_w1q, g_w2q, g_b2q,
                gy if ctx.has_ll else None)


def fused_bayes_filter(log_prior0: Tensor, m_stacked: Tensor, index: Tensor, enc_t: Tensor, w1t: Tensor,
                       w2t: Tensor, b2t: Tensor, enc_q: Tensor, w1q: Tensor, w2q: Tensor, b2q: Tensor,
                       ll: Tensor | None, *, observed: Tensor | None = None,
                       backend: str = "numpy") -> tuple[Tensor, Tensor]:
    """Run the Bayes-structured recursion; differentiable through the hand-written backward.

    Args:
        log_prior0: ``[B, K]`` log b̃ at t = 0.
        m_stacked: ``[K, A·K]`` the per-action stochastic matrices side by side; ``index``
            int64 ``[L-1, B, K]`` the columns of the action taken.
        enc_t: ``[L-1, B, Ht]`` action encodings of T_ω's residual; ``w1t [K, Ht]``,
            ``w2t [Ht, K]``, ``b2t [K]`` its weights.
        enc_q: ``[L, B, Hq]`` observation encodings of g_ψ; ``w1q [K, Hq]``, ``w2q [Hq, K]``,
            ``b2q [K]`` its weights; ``ll`` ``[L, B, K]`` κ's log-likelihood (``bayes_kappa``) or None.
        observed: bool ``[B, L]``; where False the posterior is the prior.
        backend: ``"numpy"`` (CPU tensors only) or ``"torch"``.

    A population of M models with the same shapes runs as one recursion: every weight then has a
    leading member dimension (``m_stacked [M, K, A·K]``, ``w1t [M, K, Ht]``, ``b2t [M, K]``, ...),
    every per-step input one after time (``log_prior0 [M, B, K]``, ``index``/``enc_t``
    ``[L-1, M, B, ·]``, ``enc_q``/``ll`` ``[L, M, B, ·]``; ``observed`` stays ``[B, L]``, shared).
    Member i's outputs and gradients are those of its own call (the per-member slices go through
    the same operations).

    Returns:
        ``(log_prior, log_post)``, each ``[L, B, K]`` (time-major; ``[L, M, B, K]`` for a population).

    >>> k, b, h, length = 2, 1, 3, 2
    >>> z = torch.zeros
    >>> lp0 = torch.log(torch.full((b, k), 0.5))
    >>> m = torch.eye(k)                                  # one action: stay
    >>> index = torch.arange(k).expand(length - 1, b, k)
    >>> log_prior, log_post = fused_bayes_filter(lp0, m, index, z(length - 1, b, h), z(k, h), z(h, k), z(k),
    ...                                          z(length, b, h), z(k, h), z(h, k), z(k), None)
    >>> log_post.exp()                                    # no likelihood: the belief stays uniform
    tensor([[[0.5000, 0.5000]],
    <BLANKLINE>
            [[0.5000, 0.5000]]])
    """
    if backend not in _OPS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "numpy" and log_prior0.device.type != "cpu":
        raise ValueError(f"backend: 'numpy' runs on CPU tensors only, got device {log_prior0.device}")
    members = w1t.dim() == 3
    if members and (log_prior0.dim() != 3 or log_prior0.shape[0] != w1t.shape[0]):
        raise ValueError(f"log_prior0: expected [M, B, K] for {w1t.shape[0]} members, got "
                         f"{tuple(log_prior0.shape)}")
    if observed is not None and observed.device.type != "meta" and bool(observed.all()):
        observed = None  # the same numbers, without the masking work
    return _FusedBayesFilter.apply(backend, observed, log_prior0, m_stacked, index, enc_t, w1t, w2t, b2t,
                                   enc_q, w1q, w2q, b2q, ll)


# ----------------------------------------------------------------------------- Gaussian beliefs
def _softplus(ops, x):
    """torch's ``softplus`` (threshold 20: ``x`` itself above it)."""
    return ops.where(x > 20, x, ops.log1p(ops.exp(ops.minimum(x, 20.0))))


def _softplus_grad(ops, x):
    """``d softplus / dx`` as torch computes it: ``e^x / (e^x + 1)``, 1 above the threshold."""
    e = ops.exp(ops.minimum(x, 20.0))
    return ops.where(x > 20, ops.ones_like(x), e / (e + 1))


def _mm_nodes(ops, x, w):
    """``x [..., B, G, I] @ w [..., I, O]`` → ``[..., B, G, O]`` as one matmul over the B·G rows."""
    s = x.shape
    return ops.mm(x.reshape(*s[:-3], s[-3] * s[-2], s[-1]), w).reshape(*s[:-1], w.shape[-1])


def _affine(ops, x, w, add, members: bool):
    """``x @ w + add`` for ``x [..., I]``, ``w [(M,) I, O]``, broadcast over x's node axis; with
    ``I = 1`` (one state dimension) a broadcast multiply-add, which is one pass instead of a
    matmul with inner size 1 and an add."""
    if w.shape[-2] != 1:
        return (_mm_nodes(ops, x, w) if x.ndim > w.ndim else x @ w) + add
    if members and x.ndim > w.ndim:
        w = w[:, None]  # [M, 1, 1, O]: over the batch and node axes
    return ops.addcmul(add, x, w)


def _accumulate(ops, acc, g, a, members: bool):
    """``acc += Σ_rows g^T a`` per member: ``g [..., O]``, ``a [..., I]`` over their batch (and node)
    rows → ``acc [(M,) O, I]``; one small product per step, while both arrays are in cache."""
    lead = 1 if members else 0
    g2 = g.reshape(*g.shape[:lead], -1, g.shape[-1])
    a2 = a.reshape(*a.shape[:lead], -1, a.shape[-1])
    acc += ops.swap(g2) @ a2


def _accumulate_bias(ops, acc, g, members: bool):
    lead = 1 if members else 0
    acc += ops.sum_nodes(g.reshape(*g.shape[:lead], -1, g.shape[-1]))


class _FusedMomentFilter(torch.autograd.Function):
    """The moment-matched Gaussian filter (``"moment"`` T_ω and Q_ψ) with its backward by hand;
    see :func:`fused_moment_filter`."""

    @staticmethod
    def forward(ctx, backend, observed, scales, save, prior0, enc_t, w1t, w2t, b2t, wk, bk, wo, bo, obs, nodes_t,
                weights_t, nodes_q, weights_q):
        ops = _OPS[backend]
        min_t, min_k, min_q = scales
        members = w1t.dim() == 3
        length, lead, d = obs.shape[0], tuple(prior0.shape[:-1]), prior0.shape[-1] // 2
        A = ops.array

        def bias(b, extra):  # [.., n] → broadcastable over the batch (and node) axes of a member
            return A(b.reshape(b.shape[0], *(1,) * extra, b.shape[-1]) if members else b)

        zt, wt = A(nodes_t), A(weights_t.unsqueeze(-1))  # [Gt, D], [Gt, 1]
        zq = A(nodes_q)
        cq = A(torch.log(weights_q) + 0.5 * (nodes_q**2).sum(-1))  # [Gq]
        W1, W2, WK = A(w1t), A(w2t), A(wk)
        WOT = ops.transpose(A(wo))  # κ's output layer: raw = h @ wo^T + bo
        B2g, BK, BKg, BO, BOg = bias(b2t, 2), bias(bk, 1), bias(bk, 2), bias(bo, 1), bias(bo, 2)
        E, Y = A(enc_t), A(obs)
        obs_ = None if observed is None else A(observed.t().unsqueeze(-1).to(prior0.dtype))  # [L, B, 1]
        gt, gq, hid = zt.shape[0], zq.shape[0], W1.shape[-1]
        like = A(prior0)

        def buf(*shape):
            return ops.empty(shape, like)

        prior, post = buf(length, *lead, 2 * d), buf(length, *lead, 2 * d)
        n1 = max(length - 1, 0) if save else 0  # save: keep what the backward reads (False: no gradient)
        length_s = length if save else 0
        s = {"x_t": buf(n1, *lead, gt, d), "h_t": buf(n1, *lead, gt, hid), "o2": buf(n1, *lead, gt, d),
             "std": buf(n1, *lead, gt, d), "dev": buf(n1, *lead, gt, d),
             "h_0": buf(length_s, *lead, hid), "r0": buf(length_s, *lead, d), "noise": buf(length_s, *lead, d),
             "gain": buf(length_s, *lead, d), "qs_raw": buf(length_s, *lead, d),
             "x_q": buf(length_s, *lead, gq, d), "h_q": buf(length_s, *lead, gq, hid),
             "rq": buf(length_s, *lead, gq, d),
             "r": buf(length_s, *lead, gq, d), "zp": buf(length_s, *lead, gq, d), "zo": buf(length_s, *lead, gq, d),
             "w": buf(length_s, *lead, gq), "dx": buf(length_s, *lead, gq, d), "psc": buf(length_s, *lead, d)}
        prior[0] = like
        for t in range(length):
            if t > 0:
                b = post[t - 1]
                x = b[..., None, :d] + b[..., None, d:] * zt                      # [.., Gt, D]
                h = _affine(ops, x, W1, E[t - 1][..., None, :], members)
                ops.relu_(h)
                o = _mm_nodes(ops, h, W2) + B2g                                       # [.., Gt, 2D]
                mean = x + o[..., :d]
                std = _softplus(ops, o[..., d:]) + min_t
                pm = (wt * mean).sum(-2)
                dev = mean - pm[..., None, :]
                pv = (wt * (std**2 + dev**2)).sum(-2)
                prior[t][..., :d] = pm
                prior[t][..., d:] = ops.sqrt(pv)
                if save:
                    s["x_t"][t - 1], s["h_t"][t - 1], s["o2"][t - 1] = x, h, o[..., d:]
                    s["std"][t - 1], s["dev"][t - 1] = std, dev
            loc, scale, y = prior[t][..., :d], prior[t][..., d:], Y[t]
            h0 = _affine(ops, loc, WK, BK, members)
            ops.relu_(h0)
            r0 = h0 @ WOT + BO
            noise = _softplus(ops, r0) + min_k
            var = scale**2
            gain = var / (var + noise**2)
            q_loc = loc + gain * (y - loc)
            qs_raw = ops.sqrt(var * (1 - gain))
            qs = ops.maximum(qs_raw, 1e-12)
            xq = q_loc[..., None, :] + qs[..., None, :] * zq                      # [.., Gq, D]
            hq = _affine(ops, xq, WK, BKg, members)
            ops.relu_(hq)
            rq = _mm_nodes(ops, hq, WOT) + BOg
            r = _softplus(ops, rq) + min_k
            zp = (xq - loc[..., None, :]) / scale[..., None, :]
            zo = (y[..., None, :] - xq) / r
            lw = cq - 0.5 * (zp**2 + zo**2).sum(-1) - ops.log(r).sum(-1)          # [.., Gq]
            _, w = _log_softmax_(ops, lw)
            pl = (w[..., None] * xq).sum(-2)
            dx = xq - pl[..., None, :]
            psc = ops.sqrt((w[..., None] * dx**2).sum(-2) + min_q**2)
            post[t][..., :d] = pl
            post[t][..., d:] = psc
            if obs_ is not None:
                post[t] = ops.where(obs_[t] > 0, post[t], prior[t])
            if save:
                for key, value in (("h_0", h0), ("r0", r0), ("noise", noise), ("gain", gain), ("qs_raw", qs_raw),
                                   ("x_q", xq), ("h_q", hq), ("rq", rq), ("r", r), ("zp", zp), ("zo", zo),
                                   ("w", w), ("dx", dx), ("psc", psc)):
                    s[key][t] = value
        keys = sorted(s)
        ctx.keys = keys
        ctx.backend, ctx.obs_, ctx.scales, ctx.members = backend, obs_, scales, members
        ctx.save_for_backward(prior0, w1t, w2t, wk, wo, obs, nodes_t, weights_t, nodes_q,
                              ops.tensor(prior), ops.tensor(post), *(ops.tensor(s[k]) for k in keys))
        return ops.tensor(prior), ops.tensor(post)

    @staticmethod
    def backward(ctx, g_prior_all, g_post_all):
        ops = _OPS[ctx.backend]
        A = ops.array
        prior0, w1t, w2t, wk, wo, obs, nodes_t, weights_t, nodes_q, prior_t, post_t, *rest = ctx.saved_tensors
        s_t = dict(zip(ctx.keys, rest))
        s = {k: A(v) for k, v in s_t.items()}
        prior, post, Y = A(prior_t), A(post_t), A(obs)
        length, lead, d = prior.shape[0], tuple(prior.shape[1:-1]), prior.shape[-1] // 2
        obs_ = ctx.obs_
        zt, wt, zq = A(nodes_t), A(weights_t.unsqueeze(-1)), A(nodes_q)
        W1T, W2T, WKT, WO = ops.transpose(A(w1t)), ops.transpose(A(w2t)), ops.transpose(A(wk)), A(wo)
        gp_all = ops.zeros(tuple(prior.shape), prior) if g_prior_all is None else A(g_prior_all)
        gq_all = ops.zeros(tuple(post.shape), post) if g_post_all is None else A(g_post_all)
        gt, hid = zt.shape[0], W1T.shape[-2]
        members = ctx.members
        m_ = tuple(prior.shape[1:2]) if members else ()
        # weight gradients, accumulated step by step (transposed: [(M,) out, in] for w1t, w2t, wk)
        acc = {"w1t": ops.zeros((*m_, hid, d), prior), "w2t": ops.zeros((*m_, 2 * d, hid), prior),
               "b2t": ops.zeros((*m_, 2 * d), prior), "wk": ops.zeros((*m_, hid, d), prior),
               "bk": ops.zeros((*m_, hid), prior), "wo": ops.zeros((*m_, d, hid), prior),
               "bo": ops.zeros((*m_, d), prior)}
        g_o = ops.empty((*lead, gt, 2 * d), prior)
        g_enc = ops.empty((max(length - 1, 0), *lead, hid), prior)
        carry = None
        g_prior0 = None
        for t in range(length - 1, -1, -1):
            g_post = gq_all[t] if carry is None else gq_all[t] + carry
            g_prior = gp_all[t] + 0  # a copy: it is accumulated into below
            if obs_ is not None:
                g_prior += g_post * (1 - obs_[t])
                g_post = g_post * obs_[t]
            loc, scale, y = prior[t][..., :d], prior[t][..., d:], Y[t]
            w, xq, dx, zp, zo, r = s["w"][t], s["x_q"][t], s["dx"][t], s["zp"][t], s["zo"][t], s["r"][t]
            # posterior moments of the weighted nodes
            g_pl, g_pvq = g_post[..., :d], g_post[..., d:] / (2 * s["psc"][t])
            g_w = (g_pl[..., None, :] * xq + g_pvq[..., None, :] * dx**2).sum(-1)                 # [.., Gq]
            # (the variance's own dependence on the mean vanishes: Σ_g w_g dx_g = 0)
            g_x = w[..., None] * (g_pl[..., None, :] + 2 * dx * g_pvq[..., None, :])
            g_lw = w * (g_w - ops.sum_keep(w * g_w))
            g_zp = -zp * g_lw[..., None]
            g_zo = -zo * g_lw[..., None]
            g_r = -g_lw[..., None] / r - g_zo * zo / r
            g_x += g_zp / scale[..., None, :] - g_zo / r
            g_loc = -(g_zp / scale[..., None, :]).sum(-2)
            g_scale = -(g_zp * zp / scale[..., None, :]).sum(-2)
            # κ's noise at the nodes
            g_rq = g_r * _softplus_grad(ops, s["rq"][t])
            g_aq = _mm_nodes(ops, g_rq, WO)
            g_aq *= s["h_q"][t] > 0
            g_x += _mm_nodes(ops, g_aq, WKT)
            _accumulate(ops, acc["wk"], g_aq, xq, members)
            _accumulate_bias(ops, acc["bk"], g_aq, members)
            _accumulate(ops, acc["wo"], g_rq, s["h_q"][t], members)
            _accumulate_bias(ops, acc["bo"], g_rq, members)
            # the Kalman proposal
            g_qloc, g_qs = g_x.sum(-2), (g_x * zq).sum(-2)
            qs_raw, gain, noise = s["qs_raw"][t], s["gain"][t], s["noise"][t]
            var = scale**2
            g_qv = ops.where(qs_raw >= 1e-12, g_qs / (2 * qs_raw), ops.zeros_like(qs_raw))
            g_var = g_qv * (1 - gain)
            g_gain = -g_qv * var + g_qloc * (y - loc)
            g_loc += g_qloc * (1 - gain)
            g_den = -g_gain * gain / (var + noise**2)
            g_var += g_gain / (var + noise**2) + g_den
            g_r0 = 2 * noise * g_den * _softplus_grad(ops, s["r0"][t])
            g_a0 = ops.mm(g_r0, WO)
            g_a0 *= s["h_0"][t] > 0
            g_loc += g_a0 @ WKT
            _accumulate(ops, acc["wk"], g_a0, loc, members)
            _accumulate_bias(ops, acc["bk"], g_a0, members)
            _accumulate(ops, acc["wo"], g_r0, s["h_0"][t], members)
            _accumulate_bias(ops, acc["bo"], g_r0, members)
            g_scale += 2 * scale * g_var
            g_prior[..., :d] += g_loc
            g_prior[..., d:] += g_scale
            if t == 0:
                g_prior0 = g_prior
                break
            # T_ω: moments of the transition law at the nodes of the previous posterior
            std, dev = s["std"][t - 1], s["dev"][t - 1]
            g_pm, g_pv = g_prior[..., :d], g_prior[..., d:] / (2 * scale)  # (Σ_g w_g dev_g = 0, as above)
            g_mean = wt * (g_pm[..., None, :] + 2 * dev * g_pv[..., None, :])
            g_o[..., :d] = g_mean
            g_o[..., d:] = wt * 2 * std * g_pv[..., None, :] * _softplus_grad(ops, s["o2"][t - 1])
            g_a = _mm_nodes(ops, g_o, W2T)
            g_a *= s["h_t"][t - 1] > 0
            _accumulate(ops, acc["w2t"], g_o, s["h_t"][t - 1], members)
            _accumulate_bias(ops, acc["b2t"], g_o, members)
            _accumulate(ops, acc["w1t"], g_a, s["x_t"][t - 1], members)
            g_enc[t - 1] = ops.sum_nodes(g_a)
            g_x = g_mean + _mm_nodes(ops, g_a, W1T)
            carry = ops.zeros(tuple(prior.shape[1:]), prior)
            carry[..., :d] = g_x.sum(-2)
            carry[..., d:] = (g_x * zt).sum(-2)
        T = ops.swap
        weight_grads = tuple(ops.tensor(ops.array_copy(x)) for x in (
            T(acc["w1t"]), T(acc["w2t"]), acc["b2t"], T(acc["wk"]), acc["bk"], acc["wo"], acc["bo"]))
        return (None, None, None, None, ops.tensor(g_prior0), ops.tensor(g_enc), *weight_grads, None, None, None,
                None, None)


def fused_moment_filter(prior0: Tensor, enc_t: Tensor, w1t: Tensor, w2t: Tensor, b2t: Tensor, wk: Tensor,
                        bk: Tensor, wo: Tensor, bo: Tensor, obs: Tensor, quadrature_t: tuple[Tensor, Tensor],
                        quadrature_q: tuple[Tensor, Tensor], scales: tuple[float, float, float], *,
                        observed: Tensor | None = None, backend: str = "numpy") -> tuple[Tensor, Tensor]:
    """The moment-matched Gaussian filter (``architecture="moment"``) with a hand-written backward.

    Per step, for the posterior ``b = (m, s)`` (``[B, D]`` each) — the computation of
    :class:`~dbmm_rl.model.transition.MomentTransition` and
    :class:`~dbmm_rl.model.inference.MomentInference`, depth 1::

        x_g  = m + s·z_g                                   # T_ω's Gauss–Hermite nodes
        o_g  = relu(x_g @ w1t + enc_t[t-1]) @ w2t + b2t
        mean = x_g + o_g[:D],  std = softplus(o_g[D:]) + min_t
        prior_t = (Σ w_g mean_g,  sqrt(Σ w_g (std_g² + (mean_g − m̃)²)))
        σκ(x) = softplus(relu(x @ wk + bk) @ wo^T + bo) + min_k       # κ's noise std
        Kalman proposal at the prior mean, nodes X_g, self-normalised weights of
        prior · κ / proposal, posterior_t = (Σ w X, sqrt(Σ w (X − m)² + min_q²))

    Args:
        prior0: ``[B, 2D]`` b̃ at t = 0 (``cat(loc, scale)``).
        enc_t: ``[L-1, B, H]`` T_ω's action encodings (``a @ w_context + b_in``).
        w1t ``[D, H]``, w2t ``[H, 2D]``, b2t ``[2D]``: T_ω's trunk; wk ``[D, H]``, bk ``[H]``,
            wo ``[D, H]``, bo ``[D]``: κ's noise network (``nn.Linear`` layout for ``wo``).
        obs: ``[L, B, D]`` observations (no gradient).
        quadrature_t, quadrature_q: ``(nodes [G, D], weights [G])`` of T_ω and Q_ψ.
        scales: ``(min_t, min_k, min_q)``: the minimum stds of T_ω, κ and Q_ψ.
        observed: bool ``[B, L]``; where False the posterior is the prior.
        backend: ``"numpy"`` (CPU tensors only) or ``"torch"``.

    A population stacks its members as :func:`fused_bayes_filter` does: weights ``[M, ...]``,
    ``prior0 [M, B, 2D]``, ``enc_t [L-1, M, B, H]``; ``obs`` stays ``[L, B, D]``.

    Returns:
        ``(prior, posterior)``, each ``[L, B, 2D]`` (time-major; ``[L, M, B, 2D]`` for a population).
    """
    if backend not in _OPS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if backend == "numpy" and prior0.device.type != "cpu":
        raise ValueError(f"backend: 'numpy' runs on CPU tensors only, got device {prior0.device}")
    if observed is not None and observed.device.type != "meta" and bool(observed.all()):
        observed = None
    params = (prior0, enc_t, w1t, w2t, b2t, wk, bk, wo, bo)
    save = torch.is_grad_enabled() and any(x.requires_grad for x in params)
    return _FusedMomentFilter.apply(backend, observed, tuple(float(x) for x in scales), save, *params, obs.detach(),
                                    *quadrature_t, *quadrature_q)
