"""The time loops of :func:`~dbmm_rl.model.recursion.fused_bayes_filter`, compiled with numba.

The same per-step computation as the loop of :class:`~dbmm_rl.model.recursion._FusedBayesFilter`
(its module docstring gives it), forward and hand-written backward, as one compiled function
each: the NumPy loop spends most of its time in the ~30 calls per step (a few µs each on
``[50, 5]`` and ``[50, 100]`` arrays), which compiled code does not pay. The products with the
weight matrices stay BLAS calls (``np.dot``); the element-wise work runs as plain loops, the
softmax sums accumulate in float64. The caller allocates every buffer and computes the weight
gradients afterwards, as for the other backends. A population runs in the same compiled call,
with a member axis (member u's steps are those of the model alone).

numba compiles each function on its first call per dtype (a few seconds) and keeps the machine
code in its cache (``__pycache__`` beside this file, or numba's user cache dir), so later
processes load it in well under a second. :func:`available` says whether numba can be imported;
without it the ``"numba"`` backend runs the NumPy loop instead
(:func:`~dbmm_rl.model.recursion.backend_for`).
"""
from __future__ import annotations

import numpy as np

try:
    from numba import njit
except ImportError:  # the "numba" backend then runs the NumPy loop
    njit = None

__all__ = ["available", "bayes_forward", "bayes_backward"]


def available() -> bool:
    """True if numba imports."""
    return njit is not None


if njit is not None:
    @njit(cache=True)
    def log_softmax_into(z, probs):
        # z ← log_softmax(z) over the last axis, probs ← softmax(z)
        rows, k = z.shape
        for i in range(rows):
            top = z[i, 0]
            for j in range(1, k):
                if z[i, j] > top:
                    top = z[i, j]
            total = 0.0
            for j in range(k):
                z[i, j] -= top
                e = np.exp(z[i, j])
                probs[i, j] = e
                total += e
            log_total = np.log(total)
            for j in range(k):
                z[i, j] -= log_total
                probs[i, j] /= total

    @njit(cache=True)
    def relu_add_(h, add):
        # h ← relu(h + add)
        rows, width = h.shape
        for i in range(rows):
            for j in range(width):
                v = h[i, j] + add[i, j]
                h[i, j] = v if v > 0 else 0.0

    @njit(cache=True)
    def relu_grad_(g, h):
        # g ← g · [h > 0]
        rows, width = g.shape
        for i in range(rows):
            for j in range(width):
                if h[i, j] <= 0:
                    g[i, j] = 0.0

    @njit(cache=True)
    def forward(m, index, enc_t, w1t, w2t, b2t, enc_q, w1q, w2q, bias, observed, has_observed,
                log_prior, log_post, prior, post, h_q, h_t, pred):
        # every array has a member axis after time (weights: first); member u's steps are those
        # of a model alone
        length, members, rows, k = log_prior.shape
        for t in range(length):
            for u in range(members):
                if t > 0:
                    b = post[t - 1, u]
                    bm = np.dot(b, m[u])
                    h = h_t[t - 1, u]
                    np.dot(b, w1t[u], h)
                    relu_add_(h, enc_t[t - 1, u])
                    z = log_prior[t, u]
                    np.dot(h, w2t[u], z)
                    for i in range(rows):
                        for j in range(k):
                            p = bm[i, index[t - 1, u, i, j]]
                            pred[t - 1, u, i, j] = p
                            z[i, j] += b2t[u, 0, j]
                            z[i, j] += np.log(p)
                    log_softmax_into(z, prior[t, u])
                h = h_q[t, u]
                np.dot(prior[t, u], w1q[u], h)
                relu_add_(h, enc_q[t, u])
                y = log_post[t, u]
                np.dot(h, w2q[u], y)
                for i in range(rows):
                    for j in range(k):
                        y[i, j] += bias[t, u, i, j]
                        y[i, j] += log_prior[t, u, i, j]
                log_softmax_into(y, post[t, u])
                if has_observed:
                    for i in range(rows):
                        if observed[t, 0, i, 0] <= 0:  # missing: the posterior is the prior
                            for j in range(k):
                                log_post[t, u, i, j] = log_prior[t, u, i, j]
                                post[t, u, i, j] = prior[t, u, i, j]

    @njit(cache=True)
    def backward(m, index, w1t_t, w2t_t, w1q_t, w2q_t, observed, has_observed, prior, post, h_q, h_t, pred,
                 g_prior, g_post, gy_all, ghq, gz_all, ght, gbm, g_lp0):
        length, members, rows, k = prior.shape
        carry = np.zeros((members, rows, k), prior.dtype)
        gq = np.empty((rows, k), prior.dtype)
        glp = np.empty((rows, k), prior.dtype)
        for t in range(length - 1, -1, -1):
            for u in range(members):
                gy = gy_all[t, u]
                for i in range(rows):
                    total = 0.0
                    for j in range(k):
                        v = g_post[t, u, i, j] + carry[u, i, j]
                        gq[i, j] = v
                        total += v
                    seen = observed[t, 0, i, 0] if has_observed else 1.0
                    for j in range(k):
                        gy[i, j] = (gq[i, j] - post[t, u, i, j] * total) * seen
                g_h = ghq[t, u]
                np.dot(gy, w2q_t[u], g_h)
                relu_grad_(g_h, h_q[t, u])
                back = np.dot(g_h, w1q_t[u])
                for i in range(rows):
                    seen = observed[t, 0, i, 0] if has_observed else 1.0
                    for j in range(k):
                        glp[i, j] = (g_prior[t, u, i, j] + gy[i, j] + back[i, j] * prior[t, u, i, j]
                                     + gq[i, j] * (1.0 - seen))
                if t == 0:
                    g_lp0[u] = glp
                    continue
                gz = gz_all[t - 1, u]
                for i in range(rows):
                    total = 0.0
                    for j in range(k):
                        total += glp[i, j]
                    for j in range(k):
                        gz[i, j] = glp[i, j] - prior[t, u, i, j] * total
                g_h = ght[t - 1, u]
                np.dot(gz, w2t_t[u], g_h)
                relu_grad_(g_h, h_t[t - 1, u])
                gb = np.dot(g_h, w1t_t[u])
                for i in range(rows):
                    for j in range(k):
                        column = index[t - 1, u, i, j]
                        v = gz[i, j] / pred[t - 1, u, i, j]
                        gbm[t - 1, u, i, column] = v
                        for s in range(k):
                            gb[i, s] += v * m[u, s, column]
                    for s in range(k):
                        carry[u, i, s] = gb[i, s] * post[t - 1, u, i, s]


def _with_members(members: bool, *arrays):
    """The arrays with their member axis: as they are for a population, else a size-1 axis
    (after time for per-step arrays ``[L, B, ·]``, first for weights) — views, no copies."""
    return arrays if members else tuple(a[None] if a.ndim <= 2 else a[:, None] for a in arrays)


def _observed(observed, like):
    # [L, 1, B, 1] (shared by the members), or a placeholder when every step is observed
    if observed is None:
        return np.ones((1, 1, 1, 1), like.dtype), False
    return (observed if observed.ndim == 4 else observed[:, None]), True


def bayes_forward(m, index, enc_t, w1t, w2t, b2t, enc_q, w1q, w2q, bias, observed,
                  log_prior, log_post, prior, post, h_q, h_t, pred) -> None:
    """Fill the forward buffers (``log_prior[0]`` and ``prior[0]`` given) for steps ``0..L-1``.

    Arrays as in ``_FusedBayesFilter.forward`` (NumPy, C-contiguous, one dtype), for one model:
    ``m [K, A·K]``, ``index`` int64 ``[L-1, B, K]`` (columns of ``m``'s product),
    ``enc_t [L-1, B, Ht]``, ``w1t [K, Ht]``, ``w2t [Ht, K]``, ``b2t [K]``, ``enc_q [L, B, Hq]``,
    ``w1q``, ``w2q``, ``bias [L, B, K]``, ``observed [L, B, 1]`` or None; outputs ``[L, B, ·]``
    (``pred`` ``[L-1, B, K]``). A population: a member axis after time on every per-step array,
    first on every weight (``b2t [M, 1, K]``), ``observed [L, 1, B, 1]``.
    """
    members = w1t.ndim == 3
    obs, has = _observed(observed, log_prior)
    m, w1t, w2t, w1q, w2q = _with_members(members, m, w1t, w2t, w1q, w2q)
    b2t = b2t if members else b2t[None, None]
    index, enc_t, enc_q, bias, log_prior, log_post, prior, post, h_q, h_t, pred = _with_members(
        members, index, enc_t, enc_q, bias, log_prior, log_post, prior, post, h_q, h_t, pred)
    forward(m, index, enc_t, w1t, w2t, b2t, enc_q, w1q, w2q, bias, obs, has, log_prior, log_post, prior, post,
            h_q, h_t, pred)


def bayes_backward(m, index, w1t_t, w2t_t, w1q_t, w2q_t, observed, prior, post, h_q, h_t, pred,
                   g_prior, g_post, gy_all, ghq, gz_all, ght, gbm, g_lp0) -> None:
    """Fill the per-step gradient buffers (``gbm`` zeroed by the caller) and ``g_lp0 [(M,) B, K]``;
    the transposed weights ``w·_t`` are C-contiguous; shapes as in :func:`bayes_forward`."""
    members = w1t_t.ndim == 3
    obs, has = _observed(observed, prior)
    m, w1t_t, w2t_t, w1q_t, w2q_t, g_lp0 = _with_members(members, m, w1t_t, w2t_t, w1q_t, w2q_t, g_lp0)
    index, prior, post, h_q, h_t, pred, g_prior, g_post, gy_all, ghq, gz_all, ght, gbm = _with_members(
        members, index, prior, post, h_q, h_t, pred, g_prior, g_post, gy_all, ghq, gz_all, ght, gbm)
    backward(m, index, w1t_t, w2t_t, w1q_t, w2q_t, obs, has, prior, post, h_q, h_t, pred, g_prior, g_post, gy_all,
             ghq, gz_all, ght, gbm, g_lp0)
