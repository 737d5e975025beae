"""Upper-truncated Normal and Student-t against SciPy, quadrature and mpmath references."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate as integrate
import scipy.stats as st
import torch
from hypothesis import given, settings
from hypothesis import strategies as hs

import mpmath

from envs.distributions import TruncatedNormal, TruncatedStudentT, student_t_log_cdf

T_CASES = [  # df, loc, scale, high
    (3.0, 0.0, 1.0, 0.0),
    (0.7, -1.0, 2.0, -1e3),   # bound far in the left tail, heavy tails
    (30.0, 2.0, 0.5, 1.0),
    (5.0, -0.3, 0.2, 4.0),    # truncation almost irrelevant
    (1.5, 4.0, 0.1, 0.0),     # bound 40 scales below the location
]
N_CASES = [  # loc, scale, high
    (0.0, 1.0, 0.0),
    (5.0, 1.0, 0.0),
    (-2.0, 0.3, 1.0),
    (3.0, 0.1, 0.0),          # bound 30 scales below the location
]


def t_dist(df, loc, scale, high):
    return TruncatedStudentT(torch.tensor(df, dtype=torch.float64), torch.tensor(loc, dtype=torch.float64),
                             torch.tensor(scale, dtype=torch.float64), torch.tensor(high, dtype=torch.float64))


def n_dist(loc, scale, high):
    return TruncatedNormal(torch.tensor(loc, dtype=torch.float64), torch.tensor(scale, dtype=torch.float64),
                           torch.tensor(high, dtype=torch.float64))


def mp_t_log_cdf(z, df):
    """High-precision log F(z; df) of the standard Student-t (independent reference)."""
    mpmath.mp.dps = 50
    z, df = mpmath.mpf(z), mpmath.mpf(df)
    x = df / (df + z ** 2)
    tail = mpmath.betainc(df / 2, mpmath.mpf(1) / 2, 0, x, regularized=True) / 2
    return float(mpmath.log(tail if z < 0 else 1 - tail))


def mp_t_log_prob(value, df, loc, scale, high):
    """High-precision log-density of the upper-truncated Student-t."""
    mpmath.mp.dps = 50
    v, df, loc, scale = (mpmath.mpf(x) for x in (value, df, loc, scale))
    z = (v - loc) / scale
    log_pdf = (mpmath.loggamma((df + 1) / 2) - mpmath.loggamma(df / 2) - mpmath.log(df * mpmath.pi) / 2
               - (df + 1) / 2 * mpmath.log(1 + z ** 2 / df))
    return float(log_pdf - mpmath.log(scale) - mp_t_log_cdf((mpmath.mpf(high) - loc) / scale, float(df)))


def mp_normal_log_prob(value, loc, scale, high):
    mpmath.mp.dps = 50
    v, loc, scale = (mpmath.mpf(x) for x in (value, loc, scale))
    z, zh = (v - loc) / scale, (mpmath.mpf(high) - loc) / scale
    return float(-z ** 2 / 2 - mpmath.log(2 * mpmath.pi) / 2 - mpmath.log(scale) - mpmath.log(mpmath.ncdf(zh)))


# ------------------------------------------------------------------ far tails against mpmath
@pytest.mark.parametrize("value", [-1e99, -3e100, -1e101, -1e150, -1e200, -1e300])
@pytest.mark.parametrize("df", [0.7, 3.0, 50.0])
def test_student_t_far_tail_log_prob_matches_mpmath(value, df):
    """Both sides of the |z| > 1e100 branch of the density, and a normaliser far in the tail."""
    for loc, scale, high in ((0.0, 1.0, 0.0), (2.0, 0.5, -1e120)):
        if value > high:
            continue
        got = t_dist(df, loc, scale, high).log_prob(torch.tensor(value, dtype=torch.float64)).item()
        assert got == pytest.approx(mp_t_log_prob(value, df, loc, scale, high), rel=1e-12)


@pytest.mark.parametrize("value, loc, scale, high", [(-1e6, 0.0, 1.0, 0.0), (-1e100, 0.0, 1.0, 0.0),
                                                     (-1e150, 3.0, 2.0, -1e140), (-40.0, 3.0, 0.1, 0.0)])
def test_normal_far_tail_log_prob_matches_mpmath(value, loc, scale, high):
    got = n_dist(loc, scale, high).log_prob(torch.tensor(value, dtype=torch.float64)).item()
    assert got == pytest.approx(mp_normal_log_prob(value, loc, scale, high), rel=1e-12)


def test_far_tail_extremes_match_mpmath_in_float32():
    """The railway's float32 path: values and bounds far out stay finite *and* right."""
    d = TruncatedStudentT(torch.tensor([3.0, 1.0, 4.0, 0.5]), torch.tensor([0.0, 0.0, 10.0, -1.0]),
                          torch.tensor([1.0, 0.01, 1e-3, 5.0]), torch.zeros(4))
    value = torch.tensor([-1e6, 0.0, -1e3, -1e8])
    got = d.log_prob(value)
    want = [mp_t_log_prob(v, df, loc, sc, 0.0) for v, df, loc, sc in
            zip(value.tolist(), [3.0, 1.0, 4.0, 0.5], [0.0, 0.0, 10.0, -1.0], [1.0, 0.01, 1e-3, 5.0])]
    np.testing.assert_allclose(got.double().numpy(), want, rtol=1e-6)


# ------------------------------------------------------------------ against SciPy
@pytest.mark.parametrize("df,loc,scale,high", T_CASES)
def test_student_t_cdf_and_density_match_scipy(df, loc, scale, high):
    d = t_dist(df, loc, scale, high)
    ref = st.t(df, loc, scale)
    xs = high - scale * np.array([0.0, 0.01, 0.5, 1.0, 3.0, 10.0, 100.0])
    log_mass = ref.logcdf(high)
    if not np.isfinite(log_mass) or log_mass < -600:
        log_mass = mp_t_log_cdf((high - loc) / scale, df)
    got_cdf = d.cdf(torch.tensor(xs)).numpy()
    want_cdf = np.exp(ref.logcdf(xs) - log_mass)
    np.testing.assert_allclose(got_cdf, want_cdf, rtol=1e-9, atol=1e-300)
    got_lp = d.log_prob(torch.tensor(xs)).numpy()
    np.testing.assert_allclose(got_lp, ref.logpdf(xs) - log_mass, rtol=1e-9)


@pytest.mark.parametrize("loc,scale,high", N_CASES)
def test_normal_cdf_and_density_match_truncnorm(loc, scale, high):
    d = n_dist(loc, scale, high)
    ref = st.truncnorm(-np.inf, (high - loc) / scale, loc=loc, scale=scale)
    xs = high - scale * np.array([0.0, 0.01, 0.5, 1.0, 3.0, 10.0])
    np.testing.assert_allclose(d.log_prob(torch.tensor(xs)).numpy(), ref.logpdf(xs), rtol=1e-8)
    np.testing.assert_allclose(d.cdf(torch.tensor(xs)).numpy(), ref.cdf(xs), rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(float(d.mean), ref.mean(), rtol=1e-7)


@pytest.mark.parametrize("df,loc,scale,high", [c for c in T_CASES if c[0] > 1])
def test_student_t_mean_matches_quadrature(df, loc, scale, high):
    d = t_dist(df, loc, scale, high)
    mean, _ = integrate.quad(lambda x: x * math.exp(float(d.log_prob(torch.tensor(x)))), -np.inf, high, limit=400)
    assert float(d.mean) == pytest.approx(mean, rel=1e-6, abs=1e-8)


@pytest.mark.parametrize("case", T_CASES + [(None,) + c for c in N_CASES])
def test_density_integrates_to_one(case):
    d = n_dist(*case[1:]) if case[0] is None else t_dist(*case)
    high, scale = float(d.high), float(d.scale)

    def pdf(x):
        return math.exp(float(d.log_prob(torch.tensor(x, dtype=torch.float64))))

    # Split at a few scales below the bound so quad sees where the mass is.
    near, _ = integrate.quad(pdf, high - 20 * scale, high, limit=400)
    far, _ = integrate.quad(pdf, -np.inf, high - 20 * scale, limit=400)
    assert near + far == pytest.approx(1.0, abs=1e-6)


# ------------------------------------------------------------------ far tails, bound, extremes
@pytest.mark.parametrize("z,df", [(-1e3, 3.0), (-1e30, 3.0), (-1e150, 0.7), (-1e200, 50.0), (-5.0, 200.0),
                                  (-1.7, 3.0), (-1.8, 3.0), (0.3, 2.0), (40.0, 1.0), (-2e4, 30.0)])
def test_student_t_log_cdf_matches_mpmath(z, df):
    got = float(student_t_log_cdf(torch.tensor(z, dtype=torch.float64), torch.tensor(df, dtype=torch.float64)))
    want = mp_t_log_cdf(z, df)
    assert got == pytest.approx(want, rel=1e-10, abs=1e-14)


def test_extremes_are_finite_with_finite_gradients():
    # Observation far below, right at the bound, and a bound far in the left tail.
    for make in (lambda p: TruncatedStudentT(p[3], p[0], p[1], p[2]), lambda p: TruncatedNormal(p[0], p[1], p[2])):
        loc = torch.tensor([0.0, 0.0, 10.0, -1.0], requires_grad=True)
        scale = torch.tensor([1.0, 0.01, 1e-3, 5.0], requires_grad=True)
        high = torch.tensor([0.0, 0.0, 0.0, 0.0])
        df = torch.tensor([3.0, 1.0, 4.0, 0.5], requires_grad=True)
        d = make((loc, scale, high, df))
        value = torch.tensor([-1e6, 0.0, -1e3, -1e8])
        lp = d.log_prob(value)
        assert torch.isfinite(lp).all(), lp
        lp.sum().backward()
        for p in (loc, scale):
            assert torch.isfinite(p.grad).all(), p.grad
        if isinstance(d, TruncatedStudentT):
            assert torch.isfinite(df.grad).all(), df.grad
        cdf = d.cdf(value)
        assert torch.isfinite(cdf).all() and (cdf >= 0).all() and (cdf <= 1).all()
        x = d.sample((200,), generator=torch.Generator().manual_seed(1))
        assert torch.isfinite(x).all() and (x <= high).all()


def test_minus_infinity_has_zero_density_and_cdf():
    for d in (TruncatedStudentT(torch.tensor(3.0), torch.tensor(0.0), torch.tensor(1.0), torch.tensor(0.0)),
              TruncatedNormal(torch.tensor(0.0), torch.tensor(1.0), torch.tensor(0.0))):
        assert d.log_prob(torch.tensor(-math.inf)).item() == -math.inf
        assert d.cdf(torch.tensor(-math.inf)).item() == 0.0
        with pytest.raises(ValueError, match="icdf"):
            d.icdf(torch.tensor(1.5))


def test_above_bound_raises_or_is_minus_inf():
    d = TruncatedStudentT(torch.tensor(3.0), torch.tensor(0.0), torch.tensor(1.0), torch.tensor(0.0))
    with pytest.raises(ValueError):
        d.log_prob(torch.tensor(0.1))
    d = TruncatedStudentT(torch.tensor(3.0), torch.tensor(0.0), torch.tensor(1.0), torch.tensor(0.0), validate_args=False)
    assert d.log_prob(torch.tensor(0.1)).item() == -math.inf
    with pytest.raises(ValueError, match="scale"):
        TruncatedNormal(torch.tensor(0.0), torch.tensor(-1.0), torch.tensor(0.0))
    with pytest.raises(ValueError, match="df"):
        TruncatedStudentT(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(1.0), torch.tensor(0.0))


# ------------------------------------------------------------------ sampling
@pytest.mark.parametrize("case", T_CASES + [(None,) + c for c in N_CASES])
def test_samples_respect_bound_and_match_cdf(case):
    d = n_dist(*case[1:]) if case[0] is None else t_dist(*case)
    x = d.sample((4000,), generator=torch.Generator().manual_seed(0))
    assert x.shape == (4000,)
    assert (x <= d.high).all()
    # The CDF under test is checked against SciPy above, so it is a valid KS reference here.
    res = st.kstest(x.numpy(), lambda v: d.cdf(torch.tensor(v)).numpy())
    assert res.pvalue > 1e-3, res


def test_sampling_is_seeded_and_batched():
    d = TruncatedStudentT(torch.tensor([2.0, 5.0]), torch.zeros(2), torch.ones(2), torch.tensor([0.0, -3.0]))
    a = d.sample((3,), generator=torch.Generator().manual_seed(7))
    b = d.sample((3,), generator=torch.Generator().manual_seed(7))
    assert a.shape == (3, 2) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert (a[:, 1] <= -3.0).all()


# ------------------------------------------------------------------ gradients
def test_gradcheck_log_prob():
    kw = dict(dtype=torch.float64, requires_grad=True)
    df = torch.tensor([3.0, 0.8, 12.0], **kw)
    loc = torch.tensor([0.2, -1.0, 3.0], **kw)
    scale = torch.tensor([1.0, 0.5, 0.7], **kw)
    high = torch.tensor([0.0, -4.0, 0.0], **kw)
    value = torch.tensor([-0.5, -6.0, -30.0], dtype=torch.float64)
    torch.autograd.gradcheck(lambda *p: TruncatedStudentT(*p).log_prob(value), (df, loc, scale, high),
                             eps=1e-6, atol=1e-5)
    torch.autograd.gradcheck(lambda *p: TruncatedNormal(*p).log_prob(value), (loc, scale, high), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("family", ["t", "normal"])
def test_rsample_gradient_is_the_quantile_derivative(family):
    # At a fixed uniform draw u, d x / d θ must equal the derivative of the quantile x(u; θ).
    names = ("df", "loc", "scale", "high") if family == "t" else ("loc", "scale", "high")
    cls = TruncatedStudentT if family == "t" else TruncatedNormal
    params = dict(df=3.0, loc=0.5, scale=1.3, high=0.0)
    u = torch.rand((5,), generator=torch.Generator().manual_seed(3), dtype=torch.float64)

    def make(values, grad_name=None):
        return cls(*(torch.tensor(values[k], dtype=torch.float64, requires_grad=(k == grad_name)) for k in names))

    for name in names:
        d = make(params, name)
        x = d.rsample((5,), generator=torch.Generator().manual_seed(3))
        assert torch.allclose(x, d.icdf(u))
        leaf = {"df": getattr(d, "_extra", (None,))[0] if family == "t" else None,
                "loc": d.loc, "scale": d.scale, "high": d.high}[name]
        grad = torch.autograd.grad(x.sum(), leaf)[0]
        h = 1e-6
        fd = (make(dict(params, **{name: params[name] + h})).icdf(u)
              - make(dict(params, **{name: params[name] - h})).icdf(u)) / (2 * h)
        assert float(grad) == pytest.approx(float(fd.sum()), rel=1e-4, abs=1e-6), name


# ------------------------------------------------------------------ property-based
finite_params = dict(
    df=hs.floats(0.3, 200.0), loc=hs.floats(-50.0, 50.0), scale=hs.floats(1e-3, 50.0), high=hs.floats(-50.0, 50.0),
    offset=hs.floats(0.0, 1e7),
)


@settings(max_examples=60, deadline=None)
@given(**finite_params)
def test_property_finite_log_prob_cdf_and_grad(df, loc, scale, high, offset):
    p = {k: torch.tensor(v, dtype=torch.float64, requires_grad=True) for k, v in
         dict(df=df, loc=loc, scale=scale).items()}
    value = torch.tensor(high - offset, dtype=torch.float64)
    for d in (TruncatedStudentT(p["df"], p["loc"], p["scale"], torch.tensor(high, dtype=torch.float64)),
              TruncatedNormal(p["loc"], p["scale"], torch.tensor(high, dtype=torch.float64))):
        lp = d.log_prob(value)
        assert math.isfinite(lp.item())
        grads = torch.autograd.grad(lp, [p["loc"], p["scale"]] + ([p["df"]] if d.__class__ is TruncatedStudentT else []))
        assert all(math.isfinite(g.item()) for g in grads)
        c = d.cdf(value).item()
        assert 0.0 <= c <= 1.0
        x = d.sample((8,), generator=torch.Generator().manual_seed(0))
        assert torch.isfinite(x).all() and (x <= high).all()


@settings(max_examples=60, deadline=None)
@given(df=hs.floats(0.3, 200.0), z=hs.floats(-1e6, 1e3))
def test_property_student_t_log_cdf_matches_scipy_where_scipy_is_exact(df, z):
    got = float(student_t_log_cdf(torch.tensor(z, dtype=torch.float64), torch.tensor(df, dtype=torch.float64)))
    want = st.t.logcdf(z, df)
    if np.isfinite(want) and want > -700:  # scipy's logcdf = log(cdf) underflows below that
        assert got == pytest.approx(want, rel=1e-8, abs=1e-12)
    else:
        assert got == pytest.approx(mp_t_log_cdf(z, df), rel=1e-10)
