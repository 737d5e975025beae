"""The fast path of the Bayes-structured filter: one recursion with a hand-written backward.

A DBMM whose T_ω is :class:`~dbmm_rl.model.transition.BayesTransition` and whose Q_ψ is
:class:`~dbmm_rl.model.inference.BayesInference` (depth 1 each) filters with the recursion below.
:meth:`DBMM.filter <dbmm_rl.model.dbmm.DBMM.filter>` keeps the generic autograd loop as the reference;
this module is the same computation with the backward pass through time written by hand,
because autograd would record ~35 nodes per step and that bookkeeping dominates the tiny
per-step tensors. The recursion is written once, over an array backend:

- ``"numpy"`` for CPU tensors (NumPy's per-call overhead is a fraction of torch's dispatcher,
  and the loop is nothing but small calls);
- ``"torch"`` for every other device (and on CPU on request): the same operations on tensors.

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

import numpy as np
import torch
from torch import Tensor

__all__ = ["BACKENDS", "backend_for", "fused_bayes_filter", "weight_gradients"]

BACKENDS = ("numpy", "torch")


def backend_for(requested: str | bool, device: torch.device) -> str:
    """The backend that runs for a model on ``device``: NumPy only for CPU tensors.

    >>> backend_for("numpy", torch.device("cpu")), backend_for("numpy", torch.device("meta"))
    ('numpy', 'torch')
    """
    if requested not in ("numpy", "torch", True):
        raise ValueError(f"fused: expected 'numpy', 'torch' or False, got {requested!r}")
    if requested == "torch" or torch.device(device).type != "cpu":
        return "torch"
    return "numpy"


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
        return np.take_along_axis(x, index, -1)

    @staticmethod
    def put(dst, index, values):
        np.put_along_axis(dst, index, values, -1)

    @staticmethod
    def matmul(a, b, out):
        return np.matmul(a, b, out=out)

    @staticmethod
    def relu_(x):
        return np.maximum(x, 0, out=x)

    @staticmethod
    def log(x):
        with np.errstate(divide="ignore"):  # log 0 = −inf: an impossible transition
            return np.log(x)

    exp = staticmethod(np.exp)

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
        return torch.gather(x, -1, index)

    @staticmethod
    def put(dst, index, values):
        dst.scatter_(-1, index, values)

    @staticmethod
    def matmul(a, b, out):
        return torch.matmul(a, b, out=out)

    @staticmethod
    def relu_(x):
        return x.relu_()

    log = staticmethod(torch.log)
    exp = staticmethod(torch.exp)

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


_OPS = {"numpy": _NumpyOps, "torch": _TorchOps}


def _log_softmax_(ops, z):
    """``(log_softmax(z), softmax(z))`` over the last axis, in place on ``z``."""
    z -= ops.max_keep(z)
    e = ops.exp(z)
    s = ops.sum_keep(e)
    z -= ops.log(s)
    e /= s
    return z, e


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
    g_w2q = h_q.reshape(-1, h_q.shape[-1]).t() @ gy.reshape(-1, k)
    g_w1q = prior.reshape(-1, k).t() @ ghq.reshape(-1, ghq.shape[-1])
    g_b2q = gy.sum((0, 1))
    if gz is None:
        return (torch.zeros_like(m_stacked), torch.zeros_like(w1t), torch.zeros_like(w2t), w2t.new_zeros(k),
                g_w1q, g_w2q, g_b2q)
    prev_post = post[:-1].reshape(-1, k)
    g_w2t = h_t.reshape(-1, h_t.shape[-1]).t() @ gz.reshape(-1, k)
    g_w1t = prev_post.t() @ ght.reshape(-1, ght.shape[-1])
    g_b2t = gz.sum((0, 1))
    g_m = prev_post.t() @ gbm.reshape(-1, m_stacked.shape[1])
    return g_m, g_w1t, g_w2t, g_b2t, g_w1q, g_w2q, g_b2q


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
        m, i_, et, eq = ops.array(m_stacked), ops.array(index), ops.array(enc_t), ops.array(enc_q)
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
        for t in range(length):
            if t > 0:
                b = post[t - 1]
                pr = ops.take(b @ m, i_[t - 1])
                pred[t - 1] = pr
                h = ops.matmul(b, w1t_, out=h_t[t - 1])
                h += et[t - 1]
                ops.relu_(h)
                z = h @ w2t_
                z += b2t_
                z += ops.log(pr)
                lp, p = _log_softmax_(ops, z)
                log_prior[t] = lp
                prior[t] = p
            h = ops.matmul(prior[t], w1q_, out=h_q[t])
            h += eq[t]
            ops.relu_(h)
            y = h @ w2q_
            y += bias[t]
            y += log_prior[t]
            lq, q = _log_softmax_(ops, y)
            if obs_ is not None:
                seen = obs_[t] > 0
                lq, q = ops.where(seen, lq, log_prior[t]), ops.where(seen, q, prior[t])
            log_post[t] = lq
            post[t] = q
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
        m_t = ops.transpose(ops.array(m_stacked))
        idx = ops.array(index)
        gy_all = ops.empty(tuple(post.shape), post)
        ghq = ops.empty(tuple(h_q.shape), h_q)
        gz_all = ops.empty((max(length - 1, 0), *lead, k), prior)
        ght = ops.empty(tuple(h_t.shape), h_t)
        gbm = ops.zeros((max(length - 1, 0), *lead, m_stacked.shape[-1]), prior)
        carry = None
        g_lp0 = None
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
            glp += (g_h @ w1q_t) * prior[t]
            if obs_ is not None:
                glp += gq * (1 - obs_[t])
            if t == 0:
                g_lp0 = glp
                break
            gz = gz_all[t - 1]
            ops.subtract(glp, prior[t] * ops.sum_keep(glp), out=gz)
            g_h = ops.matmul(gz, w2t_t, out=ght[t - 1])
            g_h *= h_t[t - 1] > 0
            ops.put(gbm[t - 1], idx[t - 1], gz / pred[t - 1])
            gb = g_h @ w1t_t
            gb += gbm[t - 1] @ m_t
            gb *= post[t - 1]
            carry = gb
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
