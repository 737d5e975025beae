"""envs.hmm (forward, forward–backward, Viterbi) against enumeration of every state path."""
import itertools
import math

import pytest
import torch

from torch import Tensor

from envs.hmm import hmm_filter, hmm_smoother, hmm_viterbi, predict, update


def _model(k=3, a=2, m=3, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    initial = torch.softmax(torch.randn(k, generator=g, dtype=dtype), -1)
    transition = torch.softmax(1.5 * torch.randn(a, k, k, generator=g, dtype=dtype), -1)
    table = torch.softmax(1.5 * torch.randn(k, m, generator=g, dtype=dtype), -1)
    return initial, transition, table


def _data(n=6, length=5, a=2, m=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, m, (n, length), generator=g)
    act = torch.randint(0, a, (n, length), generator=g)
    observed = torch.rand(n, length, generator=g) < 0.7
    observed[0] = torch.tensor([False, True, False, True, True][:length])  # a missing first step
    ends = torch.randint(2, length + 1, (n,), generator=g)
    ends[1] = length
    mask = torch.arange(length) < ends.unsqueeze(-1)
    return obs, act, observed, mask


def _enumerate(initial, transition, table, obs, act, observed, end, length):
    """Every quantity by summing over all state paths of one trial (Python floats)."""
    k = initial.shape[0]
    weights = {}
    for path in itertools.product(range(k), repeat=length):
        p = float(initial[path[0]])
        for t in range(length):
            if t > 0:
                p *= float(transition[act[t - 1], path[t - 1], path[t]])
            if t < end and observed[t]:
                p *= float(table[path[t], obs[t]])
        weights[path] = p
    z = sum(weights.values())
    smoothed = torch.zeros(length, k, dtype=torch.float64)
    pairwise = torch.zeros(transition.shape, dtype=torch.float64)
    for path, p in weights.items():
        for t in range(length):
            smoothed[t, path[t]] += p / z
        for t in range(end - 1):
            pairwise[act[t], path[t], path[t + 1]] += p / z
    filtered = torch.zeros(length, k, dtype=torch.float64)
    for t in range(length):  # p(s_t | o_<=t): only the likelihood terms up to t
        w = torch.zeros(k, dtype=torch.float64)
        for path in itertools.product(range(k), repeat=t + 1):
            p = float(initial[path[0]])
            for u in range(t + 1):
                if u > 0:
                    p *= float(transition[act[u - 1], path[u - 1], path[u]])
                if u < end and observed[u]:
                    p *= float(table[path[u], obs[u]])
            w[path[t]] += p
        filtered[t] = w / w.sum()
    # Viterbi: the best path over the trial's own steps (the prefix of length `end`).
    best, best_p = None, -1.0
    for path in itertools.product(range(k), repeat=end):
        p = float(initial[path[0]]) * (float(table[path[0], obs[0]]) if observed[0] else 1.0)
        for t in range(1, end):
            p *= float(transition[act[t - 1], path[t - 1], path[t]])
            if observed[t]:
                p *= float(table[path[t], obs[t]])
        if p > best_p:
            best, best_p = path, p
    return math.log(z), filtered, smoothed, pairwise, list(best) + [-1] * (length - end), math.log(best_p)


@pytest.mark.parametrize("k,length,seed", [(2, 5, 0), (3, 5, 1), (3, 4, 2)])
def test_everything_matches_enumeration_with_gaps_and_padding(k, length, seed):
    initial, transition, table = _model(k=k, seed=seed)
    obs, act, observed, mask = _data(length=length, seed=seed + 10)
    ll = table.log().T[obs]  # [N, L, K]
    # Values at absent steps are never used: poison them.
    ll = torch.where((observed & mask).unsqueeze(-1), ll, torch.full_like(ll, float("nan")))
    filt = hmm_filter(initial, transition, ll, act, observed=observed, mask=mask)
    post = hmm_smoother(initial, transition, ll, act, observed=observed, mask=mask, pairwise=True)
    path, log_joint = hmm_viterbi(initial, transition, ll, act, observed=observed, mask=mask)
    total_pairwise = torch.zeros_like(transition)
    for n in range(obs.shape[0]):
        end = int(mask[n].sum())
        z, filtered, smoothed, pairwise, best, best_log = _enumerate(
            initial, transition, table, obs[n].tolist(), act[n].tolist(), observed[n].tolist(), end, length)
        total_pairwise += pairwise
        assert filt.log_likelihood[n].item() == pytest.approx(z, abs=1e-12)
        assert post.log_likelihood[n].item() == pytest.approx(z, abs=1e-12)
        torch.testing.assert_close(filt.filtered[n], filtered, rtol=0, atol=1e-12)
        torch.testing.assert_close(post.filtered[n], filtered, rtol=0, atol=1e-12)
        torch.testing.assert_close(post.smoothed[n], smoothed, rtol=0, atol=1e-12)
        assert path[n].tolist() == best
        assert log_joint[n].item() == pytest.approx(best_log, abs=1e-12)
    torch.testing.assert_close(post.pairwise, total_pairwise, rtol=0, atol=1e-12)
    absent = ~(observed & mask)
    assert bool((filt.log_evidence[absent] == 0).all())
    assert torch.equal(filt.filtered[absent], filt.predicted[absent])
    torch.testing.assert_close(filt.predicted[:, 0], initial.expand(obs.shape[0], -1))


def test_batch_of_models_equals_one_at_a_time_and_dtype_is_kept():
    models = [_model(seed=s) for s in (3, 4)]
    obs, act, observed, mask = _data(seed=5)
    initial = torch.stack([m[0] for m in models])
    transition = torch.stack([m[1] for m in models])
    ll = torch.stack([m[2].log().T[obs] for m in models])  # [2, N, L, K]
    post = hmm_smoother(initial, transition, ll, act, observed=observed, mask=mask, pairwise=True)
    path, _ = hmm_viterbi(initial, transition, ll, act, observed=observed, mask=mask)
    for r, (i0, t0, e0) in enumerate(models):
        one = hmm_smoother(i0, t0, e0.log().T[obs], act, observed=observed, mask=mask, pairwise=True)
        torch.testing.assert_close(post.smoothed[r], one.smoothed, rtol=0, atol=1e-14)
        torch.testing.assert_close(post.pairwise[r], one.pairwise, rtol=0, atol=1e-13)
        assert torch.equal(path[r], hmm_viterbi(i0, t0, e0.log().T[obs], act, observed=observed, mask=mask)[0])
    i32, t32, e32 = (x.float() for x in models[0])
    out = hmm_smoother(i32, t32, e32.log().T[obs], act, observed=observed, mask=mask)
    assert out.smoothed.dtype == torch.float32
    torch.testing.assert_close(out.smoothed.double(), post.smoothed[0], rtol=0, atol=1e-5)


def test_large_log_likelihoods_do_not_underflow():
    initial, transition, table = _model(k=2, a=1, seed=6)
    obs = torch.tensor([[0, 1, 1, 0]])
    ll = table.log().T[obs]
    shifted = ll - 1000.0  # e.g. a density in tiny units: every state's log-lik far below zero
    a = hmm_smoother(initial, transition, ll)
    b = hmm_smoother(initial, transition, shifted)
    torch.testing.assert_close(b.smoothed, a.smoothed, rtol=0, atol=1e-13)
    assert b.log_likelihood.item() == pytest.approx(a.log_likelihood.item() - 4000.0, abs=1e-9)


def test_primitives_and_bad_input():
    belief = torch.tensor([[0.3, 0.7]], dtype=torch.float64)
    T = torch.tensor([[[0.9, 0.1], [0.4, 0.6]], [[0.5, 0.5], [0.0, 1.0]]], dtype=torch.float64)
    torch.testing.assert_close(predict(belief, T, torch.tensor([1])), belief @ T[1])
    post, ev = update(belief, torch.tensor([[0.2, 0.6]], dtype=torch.float64).log())
    torch.testing.assert_close(post, torch.tensor([[0.06, 0.42]], dtype=torch.float64) / 0.48)
    assert ev.item() == pytest.approx(math.log(0.48))
    initial = torch.tensor([0.5, 0.5], dtype=torch.float64)
    ll = torch.zeros(1, 3, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="'action' is required"):
        hmm_filter(initial, T, ll)
    with pytest.raises(ValueError, match=r"'action' must be in \[0, 2\)"):
        hmm_filter(initial, T, ll, torch.tensor([[0, 2, 0]]))
    with pytest.raises(ValueError, match="'mask' must be True up to a trial's end"):
        hmm_filter(initial, T, ll, torch.zeros(1, 3, dtype=torch.int64), mask=torch.tensor([[True, False, True]]))
    with pytest.raises(ValueError, match="'obs_loglik'"):
        hmm_filter(initial, T, ll[..., :1], torch.zeros(1, 3, dtype=torch.int64))


# ---------------------------------------------------------------------------------------------
# The basin search's forward–backward (training.global_init) runs on envs.hmm: the same numbers as
# the scaled forward–backward it had before, copied here verbatim as the reference.
def _old_forward_backward(params, observation, action, mask,
                      need_counts: bool = True, return_filter: bool = False):
    """Scaled forward–backward for all restarts at once.

    Returns ``(loglik [R, N], counts)`` with ``counts = (initial [R, K], transition [R, A, K, K],
    emission [R, K, M])`` expected sufficient statistics (None if ``need_counts`` is False).
    """
    r, k = params.initial.shape
    n, length = observation.shape
    a_count, m_count = params.transition.shape[1], params.emission.shape[2]
    dtype = params.initial.dtype
    maskf = mask.to(dtype)
    emission_t = params.emission.transpose(1, 2)  # [R, M, K]
    one = torch.ones((), dtype=dtype)

    def lik(t: int) -> Tensor:  # p(o_t | s) [R, N, K]; 1 on padding (no evidence there)
        return torch.where(mask[:, t].view(1, n, 1), emission_t[:, observation[:, t]], one)

    # All actions' matrices side by side: [R, K, A*K]; a step multiplies once, then gathers.
    stacked = params.transition.permute(0, 2, 1, 3).reshape(r, k, a_count * k)
    gather_index = (action.unsqueeze(-1) * k + torch.arange(k)).unsqueeze(0).expand(r, n, length, k)
    alpha = torch.empty(r, n, length, k, dtype=dtype)
    log_c = torch.empty(r, n, length, dtype=dtype)
    a = params.initial.unsqueeze(1) * lik(0)
    for t in range(length):
        if t > 0:
            a = torch.gather(torch.bmm(alpha[:, :, t - 1], stacked), 2, gather_index[:, :, t - 1]) * lik(t)
        c = a.sum(-1, keepdim=True).clamp_min(1e-300)
        a = a / c
        alpha[:, :, t] = a
        log_c[:, :, t] = torch.log(c.squeeze(-1))
    loglik = log_c.sum(-1)
    if return_filter:
        return loglik, alpha
    if not need_counts:
        return loglik, None
    transposed = params.transition.transpose(2, 3).permute(0, 2, 1, 3).reshape(r, k, a_count * k)
    obs_onehot = torch.nn.functional.one_hot(observation, m_count).to(dtype) * maskf.unsqueeze(-1)
    beta = torch.ones(r, n, k, dtype=dtype)
    xi_outer = torch.zeros(r, a_count, k, k, dtype=dtype)
    em_counts = torch.zeros(r, k, m_count, dtype=dtype)
    for t in range(length - 1, -1, -1):
        gamma = alpha[:, :, t] * beta  # ∝ p(s_t | all), already normalised by construction
        em_counts += torch.bmm(gamma.transpose(1, 2), obs_onehot[:, t].expand(r, n, m_count))
        if t == 0:
            init_counts = gamma.sum(1)
            break
        # w_t(j) = p(o_t | j) β_t(j) / c_t: ξ_{t-1}(i, j) = α_{t-1}(i) T[a](i, j) w_t(j)
        w_full = lik(t) * beta / torch.exp(log_c[:, :, t]).unsqueeze(-1)
        w = w_full * maskf[:, t].view(1, n, 1)
        # α_{t-1} placed in its action's block [R, N, A·K], then one bmm sums over the trials
        placed = torch.zeros(r, n, a_count * k, dtype=dtype).scatter_(2, gather_index[:, :, t - 1], alpha[:, :, t - 1])
        xi_outer += torch.bmm(placed.transpose(1, 2), w).view(r, a_count, k, k)
        # β_{t-1}(i) = Σ_j T[a](i, j) w_t(j) (padding: w = 1/c·β with lik 1, T rows sum to 1)
        beta = torch.gather(torch.bmm(w_full, transposed), 2, gather_index[:, :, t - 1])
    return loglik, (init_counts, xi_outer * params.transition, em_counts)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_global_init_forward_backward_equals_the_previous_implementation(dtype):
    from dbmm_rl.training.global_init import HMMParams, _forward_backward, hmm_filter as gi_filter, hmm_loglik, random_hmm

    g = torch.Generator().manual_seed(7)
    params = random_hmm(3, 4, 3, 5, g, concentration=0.7, dtype=dtype)
    obs = torch.randint(0, 5, (40, 12), generator=g)
    act = torch.randint(0, 3, (40, 12), generator=g)
    mask = torch.arange(12) < torch.randint(1, 13, (40, 1), generator=g)  # padding at the ends
    tol = 1e-10 if dtype == torch.float64 else 2e-4
    old_ll, old_counts = _old_forward_backward(params, obs, act, mask)
    new_ll, new_counts = _forward_backward(params, obs, act, mask)
    torch.testing.assert_close(new_ll, old_ll, rtol=0, atol=tol * 40)
    for name, new, old in zip(("initial", "transition", "emission"), new_counts, old_counts):
        torch.testing.assert_close(new, old, rtol=0, atol=tol * 40, msg=name)
    old_filter = _old_forward_backward(params, obs, act, mask, return_filter=True)[1]
    torch.testing.assert_close(gi_filter(params, obs, act, mask), old_filter, rtol=0, atol=tol)
    torch.testing.assert_close(hmm_loglik(params, obs, act, mask), old_ll, rtol=0, atol=tol * 40)
    assert isinstance(params, HMMParams)


def test_global_init_missing_observations_match_enumeration():
    """A missing step inside a trial: no likelihood, no emission count, its transitions counted."""
    from dbmm_rl.training.global_init import HMMParams, _forward_backward

    initial, transition, table = _model(k=3, seed=8)
    obs, act, observed, mask = _data(seed=9)
    params = HMMParams(initial[None], transition[None], table[None])
    ll, (init_c, trans_c, emit_c) = _forward_backward(params, obs, act, mask, observed=observed)
    want_trans = torch.zeros_like(transition)
    want_emit = torch.zeros_like(table)
    want_init = torch.zeros_like(initial)
    for n in range(obs.shape[0]):
        end = int(mask[n].sum())
        z, _, smoothed, pairwise, _, _ = _enumerate(initial, transition, table, obs[n].tolist(), act[n].tolist(),
                                                    observed[n].tolist(), end, obs.shape[1])
        assert ll[0, n].item() == pytest.approx(z, abs=1e-12)
        want_trans += pairwise
        want_init += smoothed[0]
        for t in range(end):
            if observed[n, t]:
                want_emit[:, obs[n, t]] += smoothed[t]
    torch.testing.assert_close(trans_c[0], want_trans, rtol=0, atol=1e-12)
    torch.testing.assert_close(emit_c[0], want_emit, rtol=0, atol=1e-12)
    torch.testing.assert_close(init_c[0], want_init, rtol=0, atol=1e-12)
