"""The DBMM's variational lower bound (paper eq. vlb_bdmm) as a torchrl ``LossModule``.

Per step, with posterior b_t = Q_ψ(b̃_t, o_t), KL prior p_t and κ's log-likelihood::

    elbo_t = E_{s ~ b_t}[log p_κ(o_t | s)] − KL(b_t ‖ p_t)

Estimators (``estimator``):

- ``"enumerate"`` (categorical beliefs): the exact expectation ``Σ_s b_t(s) log κ(o_t | s)`` and
  the analytic categorical KL; no sampling, no score-function gradients.
- ``"mc"``: the paper's Monte-Carlo estimator with ``n_samples`` draws ``s_t ~ b_t``. Categorical
  beliefs: score-function gradients as the authors' Pyro ``Trace_ELBO`` (the sample's cost times
  ``∇ log b_t(s_t)``, no baseline), and the single-sample KL ``log b_t(s) − log p_t(s)``.
  ``score_cost="sequence"`` uses the whole sequence's estimate as each sample's cost (Pyro's
  Trace_ELBO); ``"local"`` only the step's own term — also unbiased, since the belief chain is
  deterministic given the data and s_t enters only the t-th term. Gaussian beliefs: reparameterised
  samples and the closed-form Gaussian KL (``analytic_kl``, default for Gaussians).

KL prior (``prior``):

- ``"filtering"``: ``p_t = T_ω(b_{t-1}, a_{t-1})``, the filter's own prior: the bound's optimum
  over posteriors is the Bayes posterior and its value ``log Σ_s p_t(s) κ(o_t | s)``, the one-step
  predictive log-likelihood (REFERENCE.md, "Which prior in the KL term").
- ``"open_loop"``: the paper's chain ``b̃_ω,t = T_ω(b̃_ω,t-1, a_{t-1})`` propagated without
  observations (as eq. vlb_bdmm is printed).

Default choice: filtering prior, enumerated estimator, measured with
``experiments/compare_priors.py`` (bridge, 500 training trials × 100 steps, ε = 0.2 policy; held-out
500 trials on which the exact model scores log-likelihood −0.410 per step, proper CE 0.326,
paper-CE 1.0635). Adam 3e-3, batch 50, 90 s per variant on a 2-core machine shared with other jobs
(100–260 steps only, so these are early-training numbers)::

    prior      arch         ELBO    CE     paper-CE  argmax = exact
    filtering  mlp         −0.481   0.93   1.110     0.831
    open_loop  mlp         −0.871   1.33   1.542     0.876
    filtering  gated       −0.495   0.74   1.108     0.836
    open_loop  gated       −0.879   1.44   1.572     0.868
    filtering  bayes       −0.474   1.33   1.116     0.822
    open_loop  bayes       −0.699   1.09   1.205     0.783
    filtering  bayes_kappa −0.424   0.76   1.084     0.881
    open_loop  bayes_kappa −0.664   1.08   1.174     0.799

(ELBO: the enumerated bound with the filtering prior, comparable across variants.) The
open-loop prior is worse for every architecture, as the derivation in REFERENCE.md predicts: its
optimal posterior ignores past observations. Longer runs of ``bayes_kappa`` (filtering prior):
batch 50, lr 3e-3, ~950 steps: ELBO −0.4133, paper-CE 1.079, CE 0.95; batch 250, lr 1e-2,
1500 steps: ELBO −0.4118 (0.4 % from exact). Started *at* the true model the held-out ELBO drifts
from −0.4100 to −0.4117 in 600 steps (the residual networks fit the 500 training trials), so the
remaining gap is as much finite data as local optimum. Proper CE stays 2–3× exact: the learned
hidden states are a different, almost equally likely HMM (label mixing: two learned states both
emitting mostly o = 0, say). Also measured (batch 250, lr 1e-2, 150–300 s): ``bayes`` −0.4128 /
paper-CE 1.0725 / CE 0.83 after 270 steps; ``matrix_init="deteriorating"`` + ``obs_init="ordinal"``
−0.4123 / 1.126 / 0.73 (better CE, worse paper-CE); ``residual=False`` slower (−0.4138 after 355
steps); KL annealing 0 → 1 over 300 steps hurts with the filtering prior (−0.473, CE 2.34 at
272 steps: with a small KL weight the posterior collapses onto the likeliest state). The paper's
gated networks do not survive lr 1e-2 (stuck at −0.880); they need the smaller lr 3e-3.

Railway (``compare_priors.py --env railway``: 500 + 500 trials × 50 steps, uniform policy,
truncated Student-t autoregressive κ, Adam 3e-3, batch 50, 200 s; exact: log-likelihood 1.2636
per step, proper CE 0.294, per-class accuracy [0.940, 0.870, 0.747, 0.892]): filtering prior with
``bayes_kappa``, 1627 steps: ELBO 1.2526, CE 0.305 (1.04× exact), per-class accuracy
[0.946, 0.848, 0.746, 0.917], KL(exact ‖ DBMM) 0.011; the paper's ``gated``, 1083 steps: ELBO 1.102,
CE 1.058 (3.6×), per-class accuracy [0.968, 0.374, 0.029, 0.000]; ``bayes`` (g_ψ must learn log κ
itself) collapses (3326 steps: ELBO 1.095, CE 15.3, accuracy [1.0, 0.02, 0.00, 0.04]); the open-loop
prior with ``bayes_kappa``: ELBO 1.138, CE 2.03.

Outputs (``TensorDict`` with batch size ``[]``): ``loss_nll`` and ``loss_kl`` (``kl_weight`` ×
KL; the trainer sums ``loss_*``), and detached ``elbo``, ``nll``, ``kl``: per step, the mean over
unmasked steps. ``kl_weight`` is a plain attribute (KL annealing: set it between steps).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import LossModule

from dbmm_rl.beliefs import CategoricalBelief, GaussianBelief
from dbmm_rl.dbmm import DBMM

__all__ = ["DBMMLoss", "elbo_terms"]


def _expected_loglik(belief: Tensor, obs_loglik: Tensor) -> Tensor:
    """``Σ_s b(s) log κ(o | s)`` ``[...]``; states with ``b(s) = 0`` contribute 0 even if κ is 0."""
    safe = torch.where(belief > 0, obs_loglik, torch.zeros_like(obs_loglik))
    return (belief * safe).sum(-1)


def elbo_terms(filtered: TensorDictBase, prior: str = "filtering") -> tuple[Tensor, Tensor]:
    """Enumerated ``(expected log-likelihood, KL)`` ``[B, L]`` from a categorical ``DBMM.filter`` output."""
    key = "log_prior_belief" if prior == "filtering" else "log_open_loop_prior"
    log_post = filtered["log_posterior_belief"]
    exp_ll = _expected_loglik(filtered["posterior_belief"], filtered["obs_loglik"])
    observed = filtered.get("observed", None)
    if observed is not None:
        # a missing observation has no likelihood term (and KL(prior ‖ prior) = 0)
        exp_ll = torch.where(observed, exp_ll, torch.zeros_like(exp_ll))
    kl = CategoricalBelief.kl_log(log_post, filtered[key])
    return exp_ll, kl


class DBMMLoss(LossModule):
    """Negative ELBO of a :class:`~dbmm_rl.dbmm.DBMM` on sequences ``[B, L]``.

    Args:
        dbmm: the model.
        estimator: ``"enumerate"`` (categorical beliefs only) or ``"mc"``. Default: enumerate
            for categorical beliefs, mc for Gaussian beliefs.
        prior: ``"filtering"`` or ``"open_loop"``.
        kl_weight: KL annealing factor.
        n_samples: Monte-Carlo draws per step (``"mc"``).
        score_cost: ``"sequence"`` or ``"local"`` (categorical ``"mc"``; see the module docstring).
        analytic_kl: use the closed-form KL with ``"mc"`` (default: Gaussian yes, categorical no).
        generator: optional ``torch.Generator`` for the Monte-Carlo draws.

    Input keys (``set_keys``): ``observation`` ``[B, L, ...]``, ``action`` ``[B, L, ...]``, ``mask``
    ``[B, L]`` (optional, False on padding), ``initial_prior`` ``[B, P]`` (optional, for slices that
    start mid-trial), ``prev_observation`` / ``prev_action`` ``[B, ...]`` (optional: o_{-1}, a_{-1}
    of such slices for autoregressive models; their presence means t = 0 is not a trial's first step).
    """

    @dataclass
    class _AcceptedKeys:
        observation: NestedKey = "observation"
        action: NestedKey = "action"
        mask: NestedKey = "mask"
        initial_prior: NestedKey = "initial_prior"
        prev_observation: NestedKey = "prev_observation"
        prev_action: NestedKey = "prev_action"
        observed: NestedKey = "observed"

    default_keys = _AcceptedKeys
    # The MC estimator must really sample (LossModule.forward otherwise runs deterministically).
    deterministic_sampling_mode = ExplorationType.RANDOM

    def __init__(self, dbmm: DBMM, *, estimator: str | None = None, prior: str = "filtering",
                 kl_weight: float = 1.0, n_samples: int = 1, score_cost: str = "sequence",
                 analytic_kl: bool | None = None, generator: torch.Generator | None = None):
        super().__init__()
        categorical = isinstance(dbmm.family, CategoricalBelief)
        estimator = estimator or ("enumerate" if categorical else "mc")
        if estimator not in ("enumerate", "mc"):
            raise ValueError(f"estimator: expected 'enumerate' or 'mc', got {estimator!r}")
        if estimator == "enumerate" and not categorical:
            raise ValueError("estimator: 'enumerate' needs a categorical belief; use 'mc'")
        if prior not in ("filtering", "open_loop"):
            raise ValueError(f"prior: expected 'filtering' or 'open_loop', got {prior!r}")
        if score_cost not in ("sequence", "local"):
            raise ValueError(f"score_cost: expected 'sequence' or 'local', got {score_cost!r}")
        if n_samples < 1:
            raise ValueError(f"n_samples: expected >= 1, got {n_samples}")
        self.dbmm = dbmm
        self.estimator = estimator
        self.prior = prior
        self.kl_weight = float(kl_weight)
        self.n_samples = n_samples
        self.score_cost = score_cost
        self.analytic_kl = (not categorical) if analytic_kl is None else analytic_kl
        self.generator = generator

    def _get(self, tensordict: TensorDictBase, name: str, required: bool = True):
        key = getattr(self.tensor_keys, name)
        value = tensordict.get(key, None)
        if value is None and required:
            raise ValueError(f"{key!r}: missing from the input tensordict (DBMMLoss needs it)")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        observation = self._get(tensordict, "observation")
        action = self._get(tensordict, "action")
        mask = self._get(tensordict, "mask", required=False)
        initial_prior = self._get(tensordict, "initial_prior", required=False)
        prev_observation = self._get(tensordict, "prev_observation", required=False)
        prev_action = self._get(tensordict, "prev_action", required=False)
        observed = self._get(tensordict, "observed", required=False)
        filtered = self.dbmm.filter(observation, action, mask=mask, initial_prior=initial_prior,
                                    open_loop=self.prior == "open_loop", prev_observation=prev_observation,
                                    prev_action=prev_action, observed=observed)
        # the mean runs over the steps that carry an observation: neither padding nor missing
        keep = filtered["observed"] if mask is None else filtered["observed"] & mask
        weights = keep.to(filtered["prior_belief"].dtype)
        n_steps = weights.sum().clamp_min(1.0)
        if self.estimator == "enumerate":
            exp_ll, kl = elbo_terms(filtered, self.prior)
            nll_value, kl_value = -exp_ll, kl
            loss_nll_steps, loss_kl_steps = nll_value, kl_value
        elif isinstance(self.dbmm.family, CategoricalBelief):
            nll_value, kl_value, loss_nll_steps, loss_kl_steps = self._mc_categorical(filtered, weights)
        else:
            keep = filtered["observed"] if mask is None else filtered["observed"] & mask
            observation = self.dbmm._fill_padding(observation, keep)
            nll_value, kl_value, loss_nll_steps, loss_kl_steps = self._mc_gaussian(filtered, observation)

        def mean(x: Tensor) -> Tensor:
            return (x * weights).sum() / n_steps

        nll, kl = mean(nll_value).detach(), mean(kl_value).detach()
        return TensorDict({"loss_nll": mean(loss_nll_steps), "loss_kl": self.kl_weight * mean(loss_kl_steps),
                           "elbo": -(nll + kl), "nll": nll, "kl": kl}, batch_size=[])

    # ------------------------------------------------------------------ estimators
    def _mc_categorical(self, filtered: TensorDictBase, weights: Tensor):
        """Score-function estimator; returns per-step values and surrogate losses ``[B, L]``."""
        post, log_post = filtered["posterior_belief"], filtered["log_posterior_belief"]
        log_p = filtered["log_prior_belief" if self.prior == "filtering" else "log_open_loop_prior"]
        obs_ll = filtered["obs_loglik"]
        k = post.shape[-1]
        flat = post.detach().reshape(-1, k)
        samples = torch.multinomial(flat, self.n_samples, replacement=True, generator=self.generator)
        samples = samples.reshape(*post.shape[:-1], self.n_samples)  # [B, L, N]
        log_k = obs_ll.gather(-1, samples)
        log_k = torch.where(filtered["observed"].unsqueeze(-1), log_k, torch.zeros_like(log_k))
        log_q = log_post.gather(-1, samples)
        if self.analytic_kl:
            kl_sample = CategoricalBelief.kl_log(log_post, log_p).unsqueeze(-1).expand_as(log_q)
        else:
            kl_sample = log_q - log_p.gather(-1, samples)
        w = weights.unsqueeze(-1)
        if self.score_cost == "sequence":
            cost_nll = (log_k * w).sum(1, keepdim=True).detach()
            cost_kl = (kl_sample * w).sum(1, keepdim=True).detach()
        else:
            cost_nll, cost_kl = log_k.detach(), kl_sample.detach()
        surrogate_nll = -(log_k + log_q * cost_nll)
        surrogate_kl = kl_sample if self.analytic_kl else kl_sample + log_q * cost_kl
        return (-log_k.mean(-1)).detach(), kl_sample.mean(-1).detach(), surrogate_nll.mean(-1), surrogate_kl.mean(-1)

    def _mc_gaussian(self, filtered: TensorDictBase, observation: Tensor):
        fam: GaussianBelief = self.dbmm.family
        post = filtered["posterior_belief"]
        prior = filtered["prior_belief" if self.prior == "filtering" else "open_loop_prior"]
        expanded = post.unsqueeze(0).expand(self.n_samples, *post.shape)
        states = fam.rsample(expanded, self.generator)  # [N, B, L, D]
        obs = observation.unsqueeze(0).expand(self.n_samples, *observation.shape)
        log_k = self.dbmm._kappa.loglik(obs, states).mean(0)
        log_k = torch.where(filtered["observed"], log_k, torch.zeros_like(log_k))
        if self.analytic_kl:
            kl = fam.kl(post, prior)
        else:
            kl = (fam.log_prob(expanded, states) - fam.log_prob(prior.unsqueeze(0).expand_as(expanded), states)).mean(0)
        return (-log_k).detach(), kl.detach(), -log_k, kl
