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
  predictive log-likelihood (docs/training.md).
- ``"open_loop"``: the paper's chain ``b̃_ω,t = T_ω(b̃_ω,t-1, a_{t-1})`` propagated without
  observations (as eq. vlb_bdmm is printed).

Default: filtering prior, enumerated estimator (why: docs/training.md for the derivation,
docs/EXPERIMENTS.md "Prior in the KL term" for the measurements).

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

from dbmm_rl.model.beliefs import CategoricalBelief, has_values
from dbmm_rl.model.dbmm import DBMM

__all__ = ["DBMMLoss", "elbo_terms", "ESTIMATORS", "PRIORS"]

ESTIMATORS = ("enumerate", "mc")
PRIORS = ("filtering", "open_loop")


def _expected_loglik(belief: Tensor, obs_loglik: Tensor) -> Tensor:
    """``Σ_s b(s) log κ(o | s)`` ``[...]``; states with ``b(s) = 0`` contribute 0 even if κ is 0."""
    safe = torch.where(belief > 0, obs_loglik, torch.zeros_like(obs_loglik))
    return (belief * safe).sum(-1)


def elbo_terms(filtered: TensorDictBase, prior: str = "filtering") -> tuple[Tensor, Tensor]:
    """Enumerated ``(expected log-likelihood, KL)`` ``[B, L]`` from a categorical ``DBMM.filter`` output.

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> model = build_dbmm(belief="categorical", n_states=2, n_actions=1, observation="categorical",
    ...                    n_observations=2, architecture="bayes_kappa", hidden=4)
    >>> exp_ll, kl = elbo_terms(model.filter(torch.tensor([[0, 1]]), torch.tensor([[0, 0]])))
    >>> exp_ll.shape, bool((kl >= 0).all())
    (torch.Size([1, 2]), True)
    """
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
    """Negative ELBO of a :class:`~dbmm_rl.model.dbmm.DBMM` on sequences ``[B, L]``.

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
    of such slices for autoregressive models; their presence means t = 0 is not a trial's first step),
    ``observed`` ``[B, L]`` (optional bool, False where the observation is missing: no likelihood
    term there, and the per-step means run over observed, unpadded steps only).

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> model = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
    ...                    n_observations=2, architecture="bayes_kappa", hidden=4)
    >>> loss = DBMMLoss(model)
    >>> td = TensorDict({"observation": torch.tensor([[0, 1, 1]]), "action": torch.tensor([[1, 0, 0]])}, [1, 3])
    >>> out = loss(td)
    >>> sorted(out.keys()) == sorted(loss.out_keys), bool(out["elbo"] < 0)
    (True, True)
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
        categorical = dbmm.family.enumerable
        estimator = estimator or ("enumerate" if categorical else "mc")
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator: expected 'enumerate' or 'mc', got {estimator!r}")
        if estimator == "enumerate" and not categorical:
            raise ValueError("estimator: 'enumerate' needs a categorical belief; use 'mc'")
        if prior not in PRIORS:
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
        self.analytic_kl = (not categorical and dbmm.family.has_analytic_kl) if analytic_kl is None else analytic_kl
        self.generator = generator

    @property
    def in_keys(self) -> list[NestedKey]:
        """The keys :meth:`forward` reads (``observation``, ``action`` required; the rest optional)."""
        keys = self.tensor_keys
        return [keys.observation, keys.action, keys.mask, keys.observed, keys.initial_prior,
                keys.prev_observation, keys.prev_action]

    @property
    def out_keys(self) -> list[str]:
        """The keys of the returned ``TensorDict`` (the ``loss_*`` entries are summed by the trainer)."""
        return ["loss_nll", "loss_kl", "elbo", "nll", "kl"]

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(family={self.dbmm.family}, estimator={self.estimator!r}, "
                f"prior={self.prior!r}, kl_weight={self.kl_weight}, n_samples={self.n_samples}, "
                f"analytic_kl={self.analytic_kl}, in_keys={self.in_keys}, out_keys={self.out_keys})")

    def _get(self, tensordict: TensorDictBase, name: str, required: bool = True):
        key = getattr(self.tensor_keys, name)
        value = tensordict.get(key, None)
        if value is None and required:
            raise ValueError(f"{key!r}: missing from the input tensordict (DBMMLoss needs it)")
        return value

    def filter_inputs(self, tensordict: TensorDictBase) -> dict:
        """The keyword arguments of ``DBMM.filter`` that :meth:`forward` reads from ``tensordict``."""
        return {"observation": self._get(tensordict, "observation"), "action": self._get(tensordict, "action"),
                **{name: self._get(tensordict, name, required=False)
                   for name in ("mask", "initial_prior", "prev_observation", "prev_action", "observed")}}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        filtered = self.dbmm.filter(**self.filter_inputs(tensordict), open_loop=self.prior == "open_loop")
        return self.from_filtered(tensordict, filtered)

    def from_filtered(self, tensordict: TensorDictBase, filtered: TensorDictBase) -> TensorDict:
        """:meth:`forward` given ``filtered = dbmm.filter(**filter_inputs(tensordict))`` (e.g. one
        member's share of :func:`~dbmm_rl.model.dbmm.filter_population`)."""
        observation = self._get(tensordict, "observation")
        mask = self._get(tensordict, "mask", required=False)
        # the mean runs over the steps that carry an observation: neither padding nor missing
        keep = filtered["observed"] if mask is None else filtered["observed"] & mask
        weights = keep.to(filtered["prior_belief"].dtype)
        if has_values(keep) and not keep.any():
            what = "mask" if mask is not None and not mask.any() else "observed"
            key = getattr(self.tensor_keys, what)
            raise ValueError(f"{key!r}: no step to score (all False); expected at least one unpadded, "
                             f"observed step in the batch")
        n_steps = weights.sum().clamp_min(1.0)
        if self.estimator == "enumerate":
            exp_ll, kl = elbo_terms(filtered, self.prior)
            nll_value, kl_value = -exp_ll, kl
            loss_nll_steps, loss_kl_steps = nll_value, kl_value
        elif self.dbmm.family.enumerable:
            nll_value, kl_value, loss_nll_steps, loss_kl_steps = self._mc_categorical(filtered, weights)
        else:
            observation = self.dbmm._fill_padding(observation, keep)
            nll_value, kl_value, loss_nll_steps, loss_kl_steps = self._mc_continuous(filtered, observation)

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

    def _mc_continuous(self, filtered: TensorDictBase, observation: Tensor):
        """Reparameterised estimator: the family's draws ``s`` (and, for a mixture, component
        weights summed exactly); ``E_q[log κ(o | s)]`` is evaluated on the samples."""
        fam = self.dbmm.family
        post = filtered["posterior_belief"]
        prior = filtered["prior_belief" if self.prior == "filtering" else "open_loop_prior"]
        states, weights = fam.mc_states(post, self.n_samples, self.generator)  # [N, B, L, C, D], [B, L, C]
        log_k = self.dbmm.expected_obs_loglik(observation, (states, weights))
        log_k = torch.where(filtered["observed"], log_k, torch.zeros_like(log_k))
        if self.analytic_kl:
            kl = fam.kl(post, prior)
        else:
            q, p = post.unsqueeze(-2), prior.unsqueeze(-2)
            kl = ((fam.log_prob(q, states) - fam.log_prob(p, states)).mean(0) * weights).sum(-1)
        return (-log_k).detach(), kl.detach(), -log_k, kl
