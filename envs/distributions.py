"""Upper-truncated Normal and Student-t distributions (support ``(-inf, high]``).

The railway benchmark's observation law (paper section 4.3, eq. obs-model) is an
autoregressive *upper-truncated* Student-t; the paper's DBMM used an upper-truncated Normal
because Pyro had no truncated Student-t. Both are here, batched, as
:class:`torch.distributions.Distribution` subclasses, with gradients for ``loc``, ``scale``,
``df`` and ``high`` so that the DBMM observation model can learn them.

Numerics. Everything is evaluated in float64 and returned in the parameters' dtype. The
truncation normaliser ``log F((high - loc) / scale)`` is computed in log-space:
``torch.special.log_ndtr`` for the Normal; for the Student-t (torch has no regularised
incomplete beta) a custom autograd function evaluates ``log F`` with SciPy's ``stdtr`` in the
body and, in the far left tail where ``stdtr`` underflows, with the hypergeometric series of
the incomplete beta function (DLMF 8.17.8), ``I_x(a, b) = x^a (1-x)^b / (a B(a, b))
2F1(a+b, 1; a+1; x)`` with ``x = df / (df + z^2) < 1/4``, summed in log-space. Its gradient is
the reversed hazard ``pdf / F`` for ``z`` (exact) and a central finite difference for ``df``
(relative step 1e-4, error ~1e-8 relative). The Student-t normaliser is therefore
differentiable once (no double backward) and runs on the CPU (tensors on another device are
moved there and back).

Arguments and ``log_prob`` values are validated (``ValueError``) unless ``validate_args=False``
is passed, whatever torch's global default (torchrl switches it off); with
``validate_args=False`` a value above ``high`` has log-density ``-inf``.

Sampling is by inverse CDF on the truncated range, in log-space: ``log p = log u + log F(zh)``;
for ``p < 1/2`` invert the lower tail, otherwise use the symmetry of both laws and invert
``q = 1 - p`` (computed as ``-expm1(log p)``) so that neither tail loses precision. ``rsample``
adds implicit-reparameterisation gradients: with ``G(z; θ) = F(z) / F(zh)`` held at ``u``,
``dz/dθ = -(∂ log F(z)/∂θ - ∂ log F(zh)/∂θ) / (∂ log F(z)/∂z)``.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.special as sps
import torch
from torch import Tensor
from torch.distributions import Distribution, constraints
from torch.distributions.utils import broadcast_all

__all__ = ["TruncatedNormal", "TruncatedStudentT", "student_t_log_cdf"]

_LOG_HALF = math.log(0.5)
_LOG_QUARTER = math.log(0.25)
_SERIES_TERMS = 40  # terms of the 2F1 series; each is at most x < 1/4 times the previous one
_DF_REL_STEP = 1e-4  # relative step of the finite difference in df
_MAX_LOG_ABS = 709.0  # log of the largest finite float64, about 1.8e308
_TINY_UNIFORM = 1e-300  # u = 0 from torch.rand would map to -inf


# ---------------------------------------------------------------------------------- Student-t
def _t_log_pdf_np(z: np.ndarray, df: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        log_den = np.logaddexp(np.log(df), 2.0 * np.log(np.abs(z)))  # log(df + z^2), no overflow
    return (sps.gammaln(0.5 * (df + 1.0)) - sps.gammaln(0.5 * df) - 0.5 * np.log(df * math.pi)
            - 0.5 * (df + 1.0) * (log_den - np.log(df)))


def _t_log_cdf_np(z: np.ndarray, df: np.ndarray) -> np.ndarray:
    """``log F(z; df)`` of the standard Student-t, float64, finite for every finite ``z``."""
    z, df = np.broadcast_arrays(np.asarray(z, dtype=np.float64), np.asarray(df, dtype=np.float64))
    out = np.empty(z.shape, dtype=np.float64)
    with np.errstate(divide="ignore"):
        log_abs = np.log(np.abs(z))
    log_df = np.log(df)
    log_den = np.logaddexp(log_df, 2.0 * log_abs)
    log_x = log_df - log_den  # x = df / (df + z^2)
    tail = (z < 0) & (log_x < _LOG_QUARTER)
    if tail.any():
        a, lx = 0.5 * df[tail], log_x[tail]
        x = np.exp(lx)
        term = np.ones_like(x)
        total = np.ones_like(x)
        for n in range(_SERIES_TERMS):
            term = term * (a + 0.5 + n) / (a + 1.0 + n) * x
            total = total + term
        # log(1 - x) = -log1p(df / z^2): exact 0 (not inf - inf) at z = -inf.
        log_1mx = -np.log1p(np.exp(log_df[tail] - 2.0 * log_abs[tail]))
        out[tail] = (_LOG_HALF + a * lx + 0.5 * log_1mx - np.log(a) - sps.betaln(a, 0.5)
                     + np.log(total))
    body = (z < 0) & ~tail
    if body.any():
        out[body] = np.log(sps.stdtr(df[body], z[body]))
    upper = z >= 0
    if upper.any():
        out[upper] = np.log1p(-sps.stdtr(df[upper], -z[upper]))
    return out


def _t_icdf_lower_np(log_p: np.ndarray, df: np.ndarray) -> np.ndarray:
    """Standard Student-t quantile for ``log p <= log(1/2)`` (``z <= 0``), accurate for tiny p."""
    log_p, df = np.broadcast_arrays(np.asarray(log_p, dtype=np.float64), np.asarray(df, dtype=np.float64))
    out = np.empty(log_p.shape, dtype=np.float64)
    # stdtrit is accurate while |z| stays moderate; below p = 1e-30 it can return inf.
    body = log_p > math.log(1e-30)
    if body.any():
        out[body] = sps.stdtrit(df[body], np.exp(log_p[body]))
    tail = ~body
    if tail.any():
        d, lp = df[tail], log_p[tail]
        # Leading term of the series above: log F ≈ c(df) - df log|z|.
        c = _LOG_HALF + 0.5 * d * np.log(d) - np.log(0.5 * d) - sps.betaln(0.5 * d, 0.5)
        finite = np.isfinite(lp)
        # w = log|z|, capped so that z stays a finite float64.
        w = np.minimum((c - np.where(finite, lp, 0.0)) / d, _MAX_LOG_ABS)
        for _ in range(4):  # Newton in log|z|, where log F is almost linear
            z = -np.exp(w)
            log_cdf = _t_log_cdf_np(z, d)
            slope = -np.exp(_t_log_pdf_np(z, d) - log_cdf) * np.abs(z)
            w = np.minimum(w - (log_cdf - lp) / slope, _MAX_LOG_ABS)
        out[tail] = np.where(finite, -np.exp(w), -np.inf)
    return out


def _to_torch(array) -> Tensor:
    # NumPy reductions of 0-d arrays return scalars; as_tensor copes with both.
    return torch.as_tensor(np.asarray(array, dtype=np.float64))


class _StudentTLogCDF(torch.autograd.Function):
    """``log F(z; df)`` of the standard Student-t with gradients for ``z`` and ``df``."""

    @staticmethod
    def forward(ctx, z: Tensor, df: Tensor) -> Tensor:
        z_np = z.detach().cpu().numpy()
        df_np = df.detach().cpu().numpy()
        out = _t_log_cdf_np(z_np, df_np)
        with np.errstate(invalid="ignore"):
            # Reversed hazard pdf/F; it tends to df/|z| -> 0 at z = -inf (where the ratio is nan).
            grad_z = np.where(np.isneginf(z_np), 0.0, np.exp(_t_log_pdf_np(z_np, df_np) - out))
        if ctx.needs_input_grad[1]:
            step = _DF_REL_STEP * df_np
            grad_df = (_t_log_cdf_np(z_np, df_np + step) - _t_log_cdf_np(z_np, df_np - step)) / (2.0 * step)
        else:
            grad_df = np.zeros_like(out)
        ctx.save_for_backward(_to_torch(grad_z).to(z.device), _to_torch(grad_df).to(z.device))
        return _to_torch(out).to(z.device)

    @staticmethod
    def backward(ctx, grad_output: Tensor):
        grad_z, grad_df = ctx.saved_tensors
        return (grad_output * grad_z if ctx.needs_input_grad[0] else None,
                grad_output * grad_df if ctx.needs_input_grad[1] else None)


def student_t_log_cdf(z: Tensor, df: Tensor) -> Tensor:
    """``log F(z; df)`` of the standard Student-t, float64, broadcast; differentiable once.

    Args:
        z: ``[...]`` standardised values.
        df: ``[...]`` degrees of freedom (> 0), broadcastable against ``z``.

    >>> out = student_t_log_cdf(torch.tensor([0.0, -1e200], dtype=torch.float64), torch.tensor(3.0))
    >>> [round(v, 2) for v in out.tolist()]  # log 1/2, and finite far in the tail
    [-0.69, -1381.45]
    """
    z, df = torch.broadcast_tensors(z.to(torch.float64), df.to(torch.float64))
    return _StudentTLogCDF.apply(z, df)


def _t_log_pdf_torch(z: Tensor, df: Tensor) -> Tensor:
    # log1p(z^2/df) overflows for |z| > 1e154; past 1e100 use 2 log|z| - log df (exact to 1e-200).
    big = z.abs() > 1e100
    z_small = torch.where(big, torch.zeros_like(z), z)
    z_big = torch.where(big, z.abs(), torch.ones_like(z))
    log_term = torch.where(big, 2.0 * torch.log(z_big) - torch.log(df), torch.log1p(z_small ** 2 / df))
    return (torch.lgamma(0.5 * (df + 1.0)) - torch.lgamma(0.5 * df) - 0.5 * torch.log(df * math.pi)
            - 0.5 * (df + 1.0) * log_term)


# ---------------------------------------------------------------------------------- Normal
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def _normal_log_pdf_torch(z: Tensor) -> Tensor:
    return -0.5 * z ** 2 - _LOG_SQRT_2PI


# ---------------------------------------------------------------------------------- base
class _LessEqual(constraints.Constraint):
    """The closed half line ``(-inf, upper_bound]`` (torch's ``less_than`` is open: the bound
    itself is a legitimate observation here)."""

    def __init__(self, upper_bound):
        self.upper_bound = upper_bound
        super().__init__()

    def check(self, value):
        return value <= self.upper_bound

    def __repr__(self):
        return f"LessEqual(upper_bound={self.upper_bound})"


class _UpperTruncated(Distribution):
    """Location-scale law truncated to ``(-inf, high]``; subclasses give the standard law."""

    has_rsample = True

    def __init__(self, loc, scale, high, extra: tuple = (), validate_args=None):
        # Validate unless told otherwise: torchrl switches torch's global default off, and a
        # negative scale or a value above the bound must raise, not turn into NaN or -inf.
        if validate_args is None:
            validate_args = True
        params = broadcast_all(loc, scale, high, *extra)
        self.loc, self.scale, self.high = params[:3]
        self._extra = params[3:]
        super().__init__(batch_shape=self.loc.shape, validate_args=validate_args)

    # Standard law (float64 tensors in, float64 out); overridden by subclasses.
    def _std_log_pdf(self, z: Tensor) -> Tensor:
        raise NotImplementedError

    def _std_log_cdf(self, z: Tensor) -> Tensor:
        raise NotImplementedError

    def _std_icdf_lower(self, log_p: Tensor) -> Tensor:
        """Quantile for ``log p <= log 1/2`` (no gradient), float64."""
        raise NotImplementedError

    @constraints.dependent_property(is_discrete=False, event_dim=0)
    def support(self):
        return _LessEqual(self.high)

    @property
    def _dtype(self) -> torch.dtype:
        return self.loc.dtype

    def _f64(self):
        return self.loc.double(), self.scale.double(), self.high.double()

    def _z_high(self) -> Tensor:
        loc, scale, high = self._f64()
        return (high - loc) / scale

    def log_normaliser(self) -> Tensor:
        """``log F((high - loc) / scale)``: log-probability mass kept by the truncation ``[batch]``."""
        return self._std_log_cdf(self._z_high()).to(self._dtype)

    def log_prob(self, value: Tensor) -> Tensor:
        """``[sample..., batch]`` log-density; ``-inf`` above ``high`` (when not validating)."""
        if self._validate_args:
            self._validate_sample(value)
        loc, scale, high = self._f64()
        value64 = torch.as_tensor(value, device=loc.device).double()
        z = (value64 - loc) / scale
        lp = self._std_log_pdf(z) - torch.log(scale) - self._std_log_cdf((high - loc) / scale)
        lp = torch.where(value64 <= high, lp, torch.full_like(lp, -math.inf))
        return lp.to(torch.promote_types(self._dtype, torch.as_tensor(value).dtype))

    def log_cdf(self, value: Tensor) -> Tensor:
        """``log P(X <= value)`` of the truncated law, ``[sample..., batch]``."""
        loc, scale, high = self._f64()
        value64 = torch.as_tensor(value, device=loc.device).double()
        z_high = (high - loc) / scale
        z = torch.minimum((value64 - loc) / scale, z_high)
        out = self._std_log_cdf(z) - self._std_log_cdf(z_high)
        out = torch.clamp(out, max=0.0)
        return out.to(torch.promote_types(self._dtype, torch.as_tensor(value).dtype))

    def cdf(self, value: Tensor) -> Tensor:
        """``P(X <= value)`` of the truncated law, ``[sample..., batch]``."""
        return self.log_cdf(value).exp()

    def icdf(self, value: Tensor) -> Tensor:
        """Quantile of the truncated law for probabilities ``value`` in (0, 1), no gradient."""
        with torch.no_grad():
            u = torch.as_tensor(value, device=self.loc.device).double()
            if not bool(((u >= 0) & (u <= 1)).all()):
                raise ValueError(f"icdf: value must be probabilities in [0, 1], got range "
                                 f"[{u.min().item()}, {u.max().item()}]")
            return self._quantile_std(u).mul(self.scale.double()).add(self.loc.double()).to(self._dtype)

    def _quantile_std(self, u: Tensor) -> Tensor:
        """Standardised truncated quantile of ``u`` ``[sample..., batch]`` (float64, no grad)."""
        z_high = self._z_high().detach()
        log_p = torch.log(u.clamp_min(_TINY_UNIFORM)) + self._std_log_cdf(z_high)
        lower = log_p <= _LOG_HALF
        # The upper half goes through the symmetric lower tail of q = 1 - p.
        log_q = torch.log(-torch.expm1(torch.clamp(log_p, max=0.0)))
        target = torch.where(lower, log_p, log_q)
        z = self._std_icdf_lower(target)
        z = torch.where(lower, z, -z)
        return torch.minimum(z, z_high)

    def rsample(self, sample_shape: torch.Size = torch.Size(), generator: torch.Generator | None = None) -> Tensor:
        """Samples ``[*sample_shape, *batch_shape]`` with implicit-reparameterisation gradients."""
        shape = self._extended_shape(sample_shape)
        u = torch.rand(shape, generator=generator, dtype=torch.float64, device=self.loc.device)
        with torch.no_grad():
            z = self._quantile_std(u)
        loc, scale, high = self._f64()
        if torch.is_grad_enabled() and any(t.requires_grad for t in (self.loc, self.scale, self.high, *self._extra)):
            z_high = (high - loc) / scale
            log_g = self._std_log_cdf(z) - self._std_log_cdf(z_high)  # log G(z; θ) = log u
            hazard = torch.exp(self._std_log_pdf(z) - self._std_log_cdf(z)).detach()
            z = z - (log_g - log_g.detach()) / hazard
        x = loc + scale * z
        # Rounding of loc + scale * z may step over the bound by an ulp.
        x = torch.minimum(x, high.detach())
        return x.to(self._dtype)

    def sample(self, sample_shape: torch.Size = torch.Size(), generator: torch.Generator | None = None) -> Tensor:
        """Samples ``[*sample_shape, *batch_shape]`` (no gradient), all ``<= high``."""
        with torch.no_grad():
            return self.rsample(sample_shape, generator=generator)


class TruncatedNormal(_UpperTruncated):
    """Normal(loc, scale) truncated to ``(-inf, high]``.

    Args:
        loc, scale, high: broadcastable tensors (``[batch]``); ``scale > 0``.

    >>> law = TruncatedNormal(torch.tensor(0.0), torch.tensor(1.0), torch.tensor(0.0))
    >>> round(law.log_prob(torch.tensor(-1.0)).item(), 4)  # log(2 φ(-1))
    -0.7258
    >>> bool((law.sample((5,), generator=torch.Generator().manual_seed(0)) <= 0).all())
    True
    """

    arg_constraints = {"loc": constraints.real, "scale": constraints.positive, "high": constraints.real}

    def __init__(self, loc, scale, high, validate_args=None):
        super().__init__(loc, scale, high, validate_args=validate_args)

    def _std_log_pdf(self, z):
        return _normal_log_pdf_torch(z)

    def _std_log_cdf(self, z):
        return torch.special.log_ndtr(z)

    def _std_icdf_lower(self, log_p):
        return _to_torch(sps.ndtri_exp(log_p.detach().cpu().numpy())).to(log_p.device)

    @property
    def mean(self) -> Tensor:
        loc, scale, _ = self._f64()
        z_high = self._z_high()
        return (loc - scale * torch.exp(_normal_log_pdf_torch(z_high) - torch.special.log_ndtr(z_high))).to(self._dtype)

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        return TruncatedNormal(self.loc.expand(batch_shape), self.scale.expand(batch_shape),
                               self.high.expand(batch_shape), validate_args=False)


class TruncatedStudentT(_UpperTruncated):
    """Student-t(df, loc, scale) truncated to ``(-inf, high]``.

    Args:
        df, loc, scale, high: broadcastable tensors (``[batch]``); ``df > 0``, ``scale > 0``.

    >>> law = TruncatedStudentT(torch.tensor(4.0), torch.tensor(-1.0), torch.tensor(0.1), torch.tensor(0.0),
    ...                         validate_args=False)
    >>> round(law.cdf(torch.tensor(0.0)).item(), 6), law.log_prob(torch.tensor(0.5)).item()
    (1.0, -inf)
    """

    arg_constraints = {"df": constraints.positive, "loc": constraints.real,
                       "scale": constraints.positive, "high": constraints.real}

    def __init__(self, df, loc, scale, high, validate_args=None):
        super().__init__(loc, scale, high, extra=(df,), validate_args=validate_args)

    @property
    def df(self) -> Tensor:
        return self._extra[0]

    def _std_log_pdf(self, z):
        return _t_log_pdf_torch(z, self.df.double())

    def _std_log_cdf(self, z):
        return student_t_log_cdf(z, self.df)

    def _std_icdf_lower(self, log_p):
        df = torch.broadcast_tensors(log_p, self.df.detach().double())[1]
        out = _t_icdf_lower_np(log_p.detach().cpu().numpy(), df.cpu().numpy())
        return _to_torch(out).to(log_p.device)

    @property
    def mean(self) -> Tensor:
        """``loc - scale (df + zh^2)/(df - 1) pdf(zh)/F(zh)`` for ``df > 1``; ``-inf`` otherwise."""
        loc, scale, _ = self._f64()
        df = self.df.double()
        z_high = self._z_high()
        ratio = torch.exp(self._std_log_pdf(z_high) - self._std_log_cdf(z_high))
        safe_df = torch.where(df > 1, df, torch.full_like(df, 2.0))
        mean = loc - scale * (safe_df + z_high ** 2) / (safe_df - 1.0) * ratio
        return torch.where(df > 1, mean, torch.full_like(mean, -math.inf)).to(self._dtype)

    def expand(self, batch_shape, _instance=None):
        batch_shape = torch.Size(batch_shape)
        return TruncatedStudentT(self.df.expand(batch_shape), self.loc.expand(batch_shape),
                                 self.scale.expand(batch_shape), self.high.expand(batch_shape),
                                 validate_args=False)
