"""The time loops of :func:`~dbmm_rl.model.recursion.fused_bayes_filter`, compiled with numba.

The same per-step computation as the loop of :class:`~dbmm_rl.model.recursion._FusedBayesFilter`
(its module docstring gives it), forward and hand-written backward, as one compiled function
each: the NumPy loop spends most of its time in the ~30 calls per step (a few µs each on
``[50, 5]`` and ``[50, 100]`` arrays), which compiled code does not pay. The products with the
weight matrices stay BLAS calls (``np.dot``); the element-wise work runs as plain loops, the
softmax sums accumulate in float64. The caller allocates every buffer and computes the weight
gradients afterwards, as for the other backends; only the single-model case (no member
dimension) is compiled, a population runs the NumPy loop.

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
        length, rows, k = log_prior.shape
        for t in range(length):
            if t > 0:
                b = post[t - 1]
                bm = np.dot(b, m)
                h = h_t[t - 1]
                np.dot(b, w1t, h)
                relu_add_(h, enc_t[t - 1])
                z = log_prior[t]
                np.dot(h, w2t, z)
                for i in range(rows):
                    for j in range(k):
                        p = bm[i, index[t - 1, i, j]]
                        pred[t - 1, i, j] = p
                        z[i, j] += b2t[j]
                        z[i, j] += np.log(p)
                log_softmax_into(z, prior[t])
            h = h_q[t]
            np.dot(prior[t], w1q, h)
            relu_add_(h, enc_q[t])
            y = log_post[t]
            np.dot(h, w2q, y)
            for i in range(rows):
                for j in range(k):
                    y[i, j] += bias[t, i, j]
                    y[i, j] += log_prior[t, i, j]
            log_softmax_into(y, post[t])
            if has_observed:
                for i in range(rows):
                    if observed[t, i, 0] <= 0:  # missing: the posterior is the prior
                        for j in range(k):
                            log_post[t, i, j] = log_prior[t, i, j]
                            post[t, i, j] = prior[t, i, j]

    @njit(cache=True)
    def backward(m, index, w1t_t, w2t_t, w1q_t, w2q_t, observed, has_observed, prior, post, h_q, h_t, pred,
                 g_prior, g_post, gy_all, ghq, gz_all, ght, gbm, g_lp0):
        length, rows, k = prior.shape
        carry = np.zeros((rows, k), prior.dtype)
        gq = np.empty((rows, k), prior.dtype)
        glp = np.empty((rows, k), prior.dtype)
        for t in range(length - 1, -1, -1):
            gy = gy_all[t]
            for i in range(rows):
                total = 0.0
                for j in range(k):
                    v = g_post[t, i, j] + carry[i, j]
                    gq[i, j] = v
                    total += v
                seen = observed[t, i, 0] if has_observed else 1.0
                for j in range(k):
                    gy[i, j] = (gq[i, j] - post[t, i, j] * total) * seen
            g_h = ghq[t]
            np.dot(gy, w2q_t, g_h)
            relu_grad_(g_h, h_q[t])
            back = np.dot(g_h, w1q_t)
            for i in range(rows):
                seen = observed[t, i, 0] if has_observed else 1.0
                for j in range(k):
                    glp[i, j] = g_prior[t, i, j] + gy[i, j] + back[i, j] * prior[t, i, j] + gq[i, j] * (1.0 - seen)
            if t == 0:
                g_lp0[:, :] = glp
                break
            gz = gz_all[t - 1]
            for i in range(rows):
                total = 0.0
                for j in range(k):
                    total += glp[i, j]
                for j in range(k):
                    gz[i, j] = glp[i, j] - prior[t, i, j] * total
            g_h = ght[t - 1]
            np.dot(gz, w2t_t, g_h)
            relu_grad_(g_h, h_t[t - 1])
            gb = np.dot(g_h, w1t_t)
            for i in range(rows):
                for j in range(k):
                    column = index[t - 1, i, j]
                    v = gz[i, j] / pred[t - 1, i, j]
                    gbm[t - 1, i, column] = v
                    for s in range(k):
                        gb[i, s] += v * m[s, column]
                for s in range(k):
                    carry[i, s] = gb[i, s] * post[t - 1, i, s]



def _observed(observed, like):
    return (observed, True) if observed is not None else (np.ones((1, 1, 1), like.dtype), False)


def bayes_forward(m, index, enc_t, w1t, w2t, b2t, enc_q, w1q, w2q, bias, observed,
                  log_prior, log_post, prior, post, h_q, h_t, pred) -> None:
    """Fill the forward buffers (``log_prior[0]`` and ``prior[0]`` given) for steps ``0..L-1``.

    Arrays as in ``_FusedBayesFilter.forward`` (NumPy, C-contiguous, one dtype): ``m [K, A·K]``,
    ``index`` int64 ``[L-1, B, K]`` (columns of ``m``'s product), ``enc_t [L-1, B, Ht]``,
    ``w1t [K, Ht]``, ``w2t [Ht, K]``, ``b2t [K]``, ``enc_q [L, B, Hq]``, ``w1q``, ``w2q``,
    ``bias [L, B, K]``, ``observed [L, B, 1]`` or None; outputs ``[L, B, ·]`` (``pred`` ``[L-1, B, K]``).
    """
    obs, has = _observed(observed, log_prior)
    forward(m, index, enc_t, w1t, w2t, b2t, enc_q, w1q, w2q, bias, obs, has, log_prior, log_post, prior, post,
            h_q, h_t, pred)


def bayes_backward(m, index, w1t_t, w2t_t, w1q_t, w2q_t, observed, prior, post, h_q, h_t, pred,
                   g_prior, g_post, gy_all, ghq, gz_all, ght, gbm, g_lp0) -> None:
    """Fill the per-step gradient buffers (``gbm`` zeroed by the caller) and ``g_lp0 [B, K]``;
    the transposed weights ``w·_t`` are C-contiguous."""
    obs, has = _observed(observed, prior)
    backward(m, index, w1t_t, w2t_t, w1q_t, w2q_t, obs, has, prior, post, h_q, h_t, pred, g_prior, g_post, gy_all,
             ghq, gz_all, ght, gbm, g_lp0)
