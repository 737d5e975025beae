"""The Deep Belief Markov Model: belief transition T_ω, belief inference Q_ψ, observation model κ
and the initial prior b̃_0, composed (paper section 3).

Time convention (docs/ARCHITECTURE.md): ``observation[:, t]`` is o_t, ``action[:, t]`` is taken
after o_t, so the prior at t is ``T_ω(b_{t-1}, action[:, t-1])`` and the prior at t = 0 is b̃_0
(or ``initial_prior`` for a slice that starts mid-trial). The posterior is
``b_t = Q_ψ(prior_t, o_t[, o_{t-1}])``.

Data layout: discrete actions int64 ``[B, L]`` (one-hot inside the networks, by row lookup),
continuous actions float ``[B, L, 1]``; categorical observations int64 ``[B, L]``, continuous
observations float ``[B, L, obs_dim]``; ``mask`` bool ``[B, L]``, False on padding. Beliefs are
``[B, L, P]`` with ``P = family.param_dim`` (probabilities ``[.., K]``, or ``cat(loc, scale)``).

Autoregressive observations (railway): Q_ψ also reads ``o_{t-1}`` and ``is_first``; κ reads
``(s, a_{t-1}, o_{t-1}, is_first)``. ``is_first`` is True at t = 0 unless the caller passes the
observation and action before the slice (``prev_observation``, ``prev_action``).

:meth:`DBMM.filter` is the only time loop (training, evaluation and the ``BeliefFilter``
transform's ``step`` share the networks' ``step`` functions). Everything that does not depend
on the previous belief is hoisted out of the loop: κ's log-likelihood of every state for every
step (one batched call), the actions' and observations' first-layer contributions, weight-only
quantities (softmax of the Bayes matrices). The loop itself runs on raw tensors; the TensorDict
is built once at the end.

Speed: for the Bayes-structured networks (``architecture="bayes"``/``"bayes_kappa"``, depth 1) and
the moment-matched Gaussian filter (``architecture="moment"``) ``filter`` runs through
:mod:`dbmm_rl.model.recursion`, the same recursion with a hand-written backward through time (on
CPU its time loops compiled with numba, or NumPy's with ``DBMM.fused = "numpy"``; torch elsewhere,
``DBMM.fused = "torch"`` forces torch); ``DBMM.fused = False`` switches
back to the generic autograd loop, the reference; the tests check they agree.
:func:`filter_population` filters several models of one such architecture in one recursion.
Run training with ``torch.set_num_threads(1)``: every tensor in the loop is tiny (why:
docs/EXPERIMENTS.md, "Filter loop speed").

Public API::

    model = build_dbmm(belief="categorical", n_states=5, n_actions=4, action_dim=None,
                       observation="categorical", n_observations=3, architecture="bayes")
    td = model.filter(observation, action, mask)       # TensorDict [B, L]
    tds = filter_population([model, other], observation, action)   # one TensorDict per model
    prior, posterior = model.initial_posterior(o_0)    # at reset
    prior, posterior = model.step(posterior, a, o)     # online
    sim = model.generate(action, generator)            # learned model as a simulator
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from dbmm_rl.model.beliefs import BeliefFamily, belief_family, has_values
from dbmm_rl.model.inference import InferenceConfig, make_inference
from dbmm_rl.model.recursion import backend_for, fused_bayes_filter, fused_moment_filter
from dbmm_rl.model.observation import OBS_FAMILIES, ObservationConfig, make_observation
from dbmm_rl.model.transition import TransitionConfig, make_transition

__all__ = ["DBMM", "build_dbmm", "filter_population", "ARCHITECTURES", "stationary_distribution"]

# build_dbmm presets: architecture -> (transition architecture, inference architecture).
ARCHITECTURES = {"mlp": ("mlp", "mlp"), "gated": ("gated", "mlp"), "bayes": ("bayes", "bayes"), "bayes_kappa": ("bayes", "bayes_kappa"),
                 "moment": ("moment", "moment")}


class DBMM(nn.Module):
    """A DBMM: ``family``, ``transition`` (T_ω), ``inference`` (Q_ψ), ``observation`` (κ) and b̃_0.

    Args:
        family: the belief family (a :class:`~dbmm_rl.model.beliefs.BeliefFamily`).
        transition, inference, observation: ``TensorDictModule`` s from
            :func:`~dbmm_rl.model.transition.make_transition`, :func:`~dbmm_rl.model.inference.make_inference`,
            :func:`~dbmm_rl.model.observation.make_observation`.
        learn_initial_prior: whether b̃_0 is a parameter (True) or fixed at its initial value.

    >>> model = build_dbmm(belief="gaussian", n_states=1, action_dim=1, observation="gaussian",
    ...                    architecture="mlp", hidden=8)
    >>> prior, posterior = model.initial_posterior(torch.zeros(2, 1))
    >>> prior, posterior = model.step(posterior, torch.full((2, 1), 0.5), torch.ones(2, 1))
    >>> posterior.shape, model.dtype
    (torch.Size([2, 2]), torch.float32)
    """

    def __init__(self, family: BeliefFamily, transition: TensorDictModule, inference: TensorDictModule,
                 observation: TensorDictModule, learn_initial_prior: bool = True):
        super().__init__()
        self.family = family
        self.transition = transition
        self.inference = inference
        self.observation = observation
        #: the :func:`build_dbmm` keyword arguments that rebuild this architecture (JSON-serialisable;
        #: None for a DBMM assembled by hand)
        self.build_kwargs: dict | None = None
        init = family.initial_raw()
        #: fused Bayes-structured filter loop when the networks allow it (same values up to float
        #: rounding): "numba" (default: on CPU the loops compiled with numba, NumPy's where numba
        #: is missing; torch on other devices), "numpy", "torch", or False (the generic autograd loop)
        self.fused: str | bool = "numba"
        #: b̃_0: "learned" (a parameter), "fixed" (a buffer) or "stationary" (the stationary
        #: distribution of T_ω's matrix for action 0, recomputed from the matrices; build_dbmm(initial=...))
        self.initial_mode = "learned" if learn_initial_prior else "fixed"
        if learn_initial_prior:
            self.initial_prior_raw = nn.Parameter(init)
        else:
            self.register_buffer("initial_prior_raw", init)

    # -------------------------------------------------------------------------- helpers
    @property
    def device(self) -> torch.device:
        """The device of the model's parameters (every tensor the model creates goes there)."""
        return self.initial_prior_raw.device

    @property
    def dtype(self) -> torch.dtype:
        """The floating dtype of the model's parameters."""
        return self.initial_prior_raw.dtype

    @property
    def autoregressive(self) -> bool:
        return bool(self.observation.module.autoregressive or self.inference.module.autoregressive)

    @property
    def categorical(self) -> bool:
        """Whether the belief is enumerable (categorical): the filter then returns log-beliefs and
        κ's log-likelihood of every state."""
        return self.family.enumerable

    @property
    def transition_net(self):
        """T_ω, the network inside the ``transition`` TensorDictModule."""
        return self.transition.module

    @property
    def inference_net(self):
        """Q_ψ, the network inside the ``inference`` TensorDictModule."""
        return self.inference.module

    @property
    def kappa(self):
        """κ, the observation model inside the ``observation`` TensorDictModule."""
        return self.observation.module

    @torch.no_grad()
    def set_initial_prior(self, belief: Tensor) -> None:
        """Set b̃_0 to ``belief`` ``[P]`` (probabilities or ``cat(loc, scale)``)."""
        self.family.validate(belief, "initial_prior")
        self.initial_prior_raw.copy_(self.family.to_raw(belief))

    @torch.no_grad()
    def load_discrete_model(self, model) -> None:
        """Plug a known discrete model (``envs.models.DiscretePOMDP`` with an ``obs_loglik`` that
        depends on o only, e.g. the bridge) into a Bayes-structured DBMM with categorical κ:
        T_ω's matrices = ``model.transition`` (residual zeroed), κ = the model's observation
        table, b̃_0 = ``model.initial_belief``. With ``architecture="bayes_kappa"`` (g_ψ = 0 at
        initialisation) the DBMM is then exactly the Bayes filter of the model.
        """
        if not hasattr(self.transition_net, "set_matrices"):
            raise ValueError("architecture: load_discrete_model needs the Bayes-structured transition")
        self.transition_net.set_matrices(model.transition)
        n_obs = self.kappa.n_params
        table = model.obs_loglik(torch.arange(n_obs)).T  # [K, n_obs]
        self.kappa.set_table(table)
        self.initial_prior_raw.copy_(torch.log(model.initial_belief))

    @torch.no_grad()
    def permute_states(self, order) -> None:
        """Relabel the latent states of a categorical DBMM: new state ``j`` is old state ``order[j]``.

        Permutes b̃_0, T_ω's stochastic matrices and the belief input and output layers of its
        residual network, Q_ψ's belief input and correction output, and κ's state input (and its
        per-state autoregressive coefficients). The model computes the same function with its
        belief's entries permuted: ``filter(...)["posterior_belief"]`` of the new model equals
        ``[..., order]`` of the old one. Bayes-structured networks only (``architecture="bayes"`` or
        ``"bayes_kappa"``).

        >>> m = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
        ...                n_observations=2, architecture="bayes_kappa", hidden=4)
        >>> obs, act = torch.tensor([[0, 1, 1]]), torch.tensor([[1, 0, 0]])
        >>> before = m.filter(obs, act)["posterior_belief"]
        >>> m.permute_states([2, 0, 1])
        >>> torch.allclose(m.filter(obs, act)["posterior_belief"], before[..., [2, 0, 1]], atol=1e-6)
        True
        """
        from dbmm_rl.model.inference import BayesInference
        from dbmm_rl.model.transition import BayesTransition

        if not self.categorical:
            raise ValueError(f"permute_states: needs a categorical belief, got {type(self.family).__name__}")
        k = self.family.n_states
        order = [int(i) for i in order]
        if sorted(order) != list(range(k)):
            raise ValueError(f"permute_states: order = {order!r} is not a permutation of 0..{k - 1}")
        t_net, q_net, kappa = self.transition_net, self.inference_net, self.kappa
        if not isinstance(t_net, BayesTransition) or not isinstance(q_net, BayesInference):
            raise ValueError(f"permute_states: needs the Bayes-structured networks (architecture 'bayes' or "
                             f"'bayes_kappa'), got {type(t_net).__name__} and {type(q_net).__name__}")
        idx = torch.tensor(order, device=self.device)

        def rows(p: Tensor) -> None:
            p.copy_(p[idx])

        def cols(p: Tensor) -> None:
            p.copy_(p[:, idx])

        rows(self.initial_prior_raw)
        t_net.matrix_logits.copy_(t_net.matrix_logits[:, idx][:, :, idx])
        for trunk in (t_net.residual, q_net.trunk):  # belief in (rows), one value per state out
            rows(trunk.w_belief)
            cols(trunk.w_out)
            rows(trunk.b_out)
        rows(kappa.w_state)  # κ reads the state as a one-hot: its rows
        if getattr(kappa, "ar_coef", None) is not None:
            rows(kappa.ar_coef)

    def _initial(self, batch_shape) -> tuple[Tensor, Tensor | None]:
        if self.initial_mode == "stationary":
            params = stationary_distribution(self.transition_net.matrices()[0])
            log_params = torch.log(params.clamp_min(torch.finfo(params.dtype).tiny))
            return params.expand(*batch_shape, -1), log_params.expand(*batch_shape, -1)
        params, log_params = self.family.from_raw(self.initial_prior_raw)
        return (params.expand(*batch_shape, -1),
                None if log_params is None else log_params.expand(*batch_shape, -1))

    def initial_prior(self, batch_shape=()) -> Tensor:
        """b̃_0 ``[*batch_shape, P]``."""
        return self._initial(tuple(batch_shape))[0]

    def _log(self, belief: Tensor) -> Tensor | None:
        return self.family.log_params(belief)

    def _check_dtype(self, x: Tensor, key: str) -> None:
        if isinstance(x, Tensor) and x.is_floating_point() and x.dtype != self.dtype:
            raise ValueError(f"{key}: expected dtype {self.dtype} (the model's), got {x.dtype}; convert the "
                             f"data or the model (model.to({x.dtype}))")

    def _validate_action(self, action: Tensor, batch_shape, key="action") -> None:
        net_input = self.transition_net.action_input
        net_input.validate(action, key)
        self._check_dtype(action, key)
        expected = tuple(batch_shape) + (() if hasattr(net_input, "n") else (net_input.dim,))
        if tuple(action.shape) != expected:
            raise ValueError(f"{key}: expected shape {expected}, got {tuple(action.shape)}")

    def _validate_observation(self, observation: Tensor, batch_shape, key="observation") -> None:
        self.kappa.validate_observation(observation, key)
        self._check_dtype(observation, key)
        expected = tuple(batch_shape) + self.kappa.family.event_shape
        if tuple(observation.shape) != expected:
            raise ValueError(f"{key}: expected shape {expected}, got {tuple(observation.shape)}")

    def placeholder_observation(self, batch_shape) -> Tensor:
        """The "no previous observation" value ``[*batch_shape, ...]`` that κ and Q_ψ receive at
        a trial's first step (and in place of a missing one)."""
        return self.kappa.placeholder(tuple(batch_shape), self.dtype, self.device)

    def placeholder_action(self, batch_shape) -> Tensor:
        """The "no previous action" value ``[*batch_shape(, action_dim)]`` of a trial's first step."""
        if hasattr(self.transition_net.action_input, "n"):
            return torch.zeros(batch_shape, dtype=torch.int64, device=self.device)
        return torch.zeros(*batch_shape, self.transition_net.action_input.dim, dtype=self.dtype, device=self.device)

    def spaces(self) -> dict:
        """The action and observation spaces the model was built for: ``n_actions`` (None for
        continuous actions, then ``action_dim``) and ``n_observations`` (None for continuous
        observations, then ``obs_dim``).

        >>> build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
        ...            n_observations=4).spaces()
        {'n_actions': 2, 'n_observations': 4}
        """
        net_in, kappa = self.transition_net.action_input, self.kappa
        out: dict = {"n_actions": getattr(net_in, "n", None)}
        if out["n_actions"] is None:
            out["action_dim"] = net_in.dim
        if kappa.kind == "categorical":
            out["n_observations"] = kappa.n_params
        else:
            out["n_observations"] = None
            out["obs_dim"] = kappa.obs_dim
        return out

    def expected_obs_loglik(self, observation: Tensor, draws: tuple[Tensor, Tensor]) -> Tensor:
        """Monte-Carlo ``E_{s ~ b}[log κ(o | s)]`` ``[...]`` for a non-enumerable family.

        ``observation`` ``[..., obs_dim]``; ``draws = family.mc_states(b, n, generator)``
        (:meth:`~dbmm_rl.model.beliefs.BeliefFamily.mc_states`: reparameterised, a mixture's
        components summed exactly with their weights), so the estimate carries gradients to b.
        """
        states, weights = draws  # [N, ..., C, D], [..., C]
        n = states.shape[0]
        obs = observation.unsqueeze(-2).unsqueeze(0).expand(n, *observation.shape[:-1], 1, observation.shape[-1])
        return (self.kappa.loglik(obs, states).mean(0) * weights).sum(-1)

    def _obs_loglik(self, observation, prev_observation, prev_action, is_first) -> Tensor | None:
        """κ's ``log p(o | s)`` for every state ``[..., K]`` (categorical beliefs) or None."""
        if not self.categorical:
            return None
        return self.kappa.enumerated_loglik(observation, prev_observation, prev_action, is_first)

    # --------------------------------------------------------------------- online API
    def initial_posterior(self, observation: Tensor, initial_prior: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """At reset: ``(prior = b̃_0, posterior = Q_ψ(b̃_0, o_0))``, each ``[*batch, P]``.

        Args:
            observation: o_0, int64 ``[*batch]`` or float ``[*batch, obs_dim]``.
        """
        kappa = self.kappa
        batch_shape = observation.shape[:observation.dim() - len(kappa.family.event_shape)]
        self._validate_observation(observation, batch_shape)
        if initial_prior is None:
            prior, log_prior = self._initial(batch_shape)
        else:
            prior, log_prior = initial_prior, self._log(initial_prior)
        first = torch.ones(batch_shape, dtype=torch.bool, device=self.device)
        prev_obs, prev_act = self.placeholder_observation(batch_shape), self.placeholder_action(batch_shape)
        obs_ll = self._obs_loglik(observation, prev_obs, prev_act, first)
        posterior, _ = self._q_step(prior, log_prior, observation, prev_obs, first, obs_ll)
        return prior, posterior

    def _q_step(self, prior, log_prior, observation, prev_obs, is_first, obs_ll):
        from dbmm_rl.model.transition import flat_step
        q = self.inference_net
        enc = q.encode(observation, prev_obs, is_first, obs_ll)
        return flat_step(q.step, q.prepare(), prior, log_prior, enc)

    def step(self, posterior_belief: Tensor, action: Tensor, observation: Tensor,
             prev_observation: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One online update: ``prior = T_ω(b_{t-1}, a_{t-1})``, ``posterior = Q_ψ(prior, o_t[, o_{t-1}])``.

        Args:
            posterior_belief: b_{t-1} ``[*batch, P]``.
            action: a_{t-1}, int64 ``[*batch]`` or float ``[*batch, 1]``.
            observation: o_t.
            prev_observation: o_{t-1} (autoregressive models only); a NaN row means o_{t-1} is
                missing and the step uses the "no previous observation" branch (as at t = 0).

        Returns:
            ``(prior [*batch, P], posterior [*batch, P])``.
        """
        batch_shape = posterior_belief.shape[:-1]
        self.family.validate(posterior_belief, "posterior_belief")
        self._validate_action(action, batch_shape)
        self._validate_observation(observation, batch_shape)
        first = torch.zeros(batch_shape, dtype=torch.bool, device=self.device)
        if self.autoregressive:
            if prev_observation is None:
                raise ValueError("prev_observation: required by an autoregressive DBMM")
            if prev_observation.is_floating_point() and has_values(prev_observation):
                # a missing o_{t-1} (NaN row): the step has no previous observation, as at t = 0
                first = torch.isnan(prev_observation).any(-1)
                if first.any():
                    prev_observation = self._fill_padding(prev_observation, ~first)
            self._validate_observation(prev_observation, batch_shape, "prev_observation")
        prior, log_prior = self.transition_net.log_forward(posterior_belief, self._log(posterior_belief), action)
        obs_ll = self._obs_loglik(observation, prev_observation, action, first)
        posterior, _ = self._q_step(prior, log_prior, observation, prev_observation, first, obs_ll)
        return prior, posterior

    # ---------------------------------------------------------------------- sequences
    def filter(self, observation: Tensor, action: Tensor, mask: Tensor | None = None,
               initial_prior: Tensor | None = None, *, open_loop: bool = False,
               prev_observation: Tensor | None = None, prev_action: Tensor | None = None,
               observed: Tensor | None = None) -> TensorDict:
        """Filter a batch of sequences: one loop over time, vectorised over the batch.

        The outputs carry an autograd graph when the parameters require gradients (training);
        for evaluation or serving call it under ``torch.no_grad()`` / ``torch.inference_mode()``
        (the ``BeliefFilter`` transform always does).

        Args:
            observation: o_0..o_{L-1}, int64 ``[B, L]`` or float ``[B, L, obs_dim]``.
            action: a_0..a_{L-1}, int64 ``[B, L]`` or float ``[B, L, 1]`` (the last is unused).
            mask: bool ``[B, L]``, False on padding (those observations are not read).
            initial_prior: ``[B, P]`` prior at t = 0 for slices starting mid-trial (default b̃_0).
            open_loop: also propagate the paper's open-loop chain ``b̃_ω,t = T_ω(b̃_ω,t-1, a_{t-1})``
                (no observations) into ``open_loop_prior``.
            prev_observation, prev_action: ``[B, ...]`` o_{-1}, a_{-1} for autoregressive models on
                slices that start mid-trial; without them t = 0 is a trial's first step. A NaN row
                of a float ``prev_observation`` means o_{-1} is missing.
            observed: bool ``[B, L]``, False where o_t is missing: there the posterior is the prior
                (no Bayes update) and the observation value is a placeholder that no network reads.
                For autoregressive models the step after a missing observation has no o_{t-1}: it
                is treated like a trial's first step (``is_first`` True), i.e. κ and Q_ψ use their
                "no previous observation" branch rather than a guessed value.

        Returns:
            ``TensorDict[B, L]`` with ``prior_belief``, ``posterior_belief`` ``[B, L, P]``; for
            categorical beliefs also ``log_prior_belief``, ``log_posterior_belief`` and
            ``obs_loglik`` ``[B, L, K]`` (κ for every state); ``open_loop_prior`` (and its log) if
            requested; ``is_first`` ``[B, L]`` (True where o_{t-1} is not available: a trial's
            first step or the step after a missing observation); ``observed`` ``[B, L]``.

        >>> model = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
        ...                    n_observations=2, architecture="bayes_kappa", hidden=4)
        >>> obs, act = torch.tensor([[0, 1, 1]]), torch.tensor([[1, 0, 0]])
        >>> td = model.filter(obs, act, observed=torch.tensor([[True, False, True]]))
        >>> td.batch_size, torch.equal(td["posterior_belief"][0, 1], td["prior_belief"][0, 1])
        (torch.Size([1, 3]), True)
        """
        observation, action, prev_obs_seq, is_first, obs_ll, prior, log_prior = self._prepare_sequences(
            observation, action, mask, initial_prior, prev_observation, prev_action, observed)
        batch, length = observation.shape[:2]
        t_net, q_net = self.transition_net, self.inference_net

        kind = self._fused_kind() if self.fused and not open_loop else None
        if kind == "bayes":
            return self._filter_fused(log_prior, action, observation, prev_obs_seq, is_first, obs_ll, observed)
        if kind == "moment":
            prior_seq, post_seq = fused_moment_filter(*self._moment_inputs(prior, action, observation),
                                                      observed=observed, backend=backend_for(self.fused, self.device))
            return self._moment_outputs(prior_seq, post_seq, is_first, observed)
        seen = None if observed is None else observed.unbind(1)

        # Time-independent parts, once per call; per-step slices are views (unbind).
        t_const, q_const = t_net.prepare(), q_net.prepare()
        t_enc = list(zip(*[e.unbind(1) for e in t_net.encode(action[:, :-1])])) if length > 1 else []
        q_enc = list(zip(*[e.unbind(1) for e in q_net.encode(observation, prev_obs_seq, is_first, obs_ll)]))

        ol, log_ol = prior, log_prior
        post, log_post = prior, log_prior  # replaced at t = 0 before first use
        priors, log_priors, posts, log_posts, ols, log_ols = [], [], [], [], [], []
        for t in range(length):
            if t > 0:
                prior, log_prior = t_net.step(post, log_post, t_enc[t - 1], t_const)
                if open_loop:
                    ol, log_ol = t_net.step(ol, log_ol, t_enc[t - 1], t_const)
            post, log_post = q_net.step(prior, log_prior, q_enc[t], q_const)
            if seen is not None:
                keep = seen[t].unsqueeze(-1)
                post = torch.where(keep, post, prior)
                log_post = None if log_post is None else torch.where(keep, log_post, log_prior)
            priors.append(prior)
            posts.append(post)
            log_priors.append(log_prior)
            log_posts.append(log_post)
            if open_loop:
                ols.append(ol)
                log_ols.append(log_ol)

        out = {"prior_belief": torch.stack(priors, 1), "posterior_belief": torch.stack(posts, 1),
               "is_first": is_first, "observed": self._observed(observed, batch, length)}
        if self.categorical:
            out.update(log_prior_belief=torch.stack(log_priors, 1), log_posterior_belief=torch.stack(log_posts, 1),
                       obs_loglik=obs_ll)
        if open_loop:
            out["open_loop_prior"] = torch.stack(ols, 1)
            if self.categorical:
                out["log_open_loop_prior"] = torch.stack(log_ols, 1)
        return TensorDict(out, batch_size=[batch, length])

    def _prepare_sequences(self, observation, action, mask, initial_prior, prev_observation, prev_action,
                           observed) -> tuple:
        """Validation and the time-independent inputs of :meth:`filter`: ``(observation, action,
        prev_obs_seq, is_first, obs_ll, prior_0, log_prior_0)`` (observations with padding and
        missing values replaced by the placeholder)."""
        if observation.dim() < 2:
            raise ValueError(f"observation: expected [B, L, ...], got shape {tuple(observation.shape)}")
        batch, length = observation.shape[:2]
        if mask is not None:
            if not isinstance(mask, Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != (batch, length):
                raise ValueError(f"mask: expected a bool tensor of shape {(batch, length)}, got "
                                 f"{getattr(mask, 'dtype', type(mask))} {tuple(getattr(mask, 'shape', ()))}")
            observation = self._fill_padding(observation, mask)
        if observed is not None:
            if not isinstance(observed, Tensor) or observed.dtype != torch.bool or tuple(observed.shape) != (batch, length):
                raise ValueError(f"observed: expected a bool tensor of shape {(batch, length)}, got "
                                 f"{getattr(observed, 'dtype', type(observed))} {tuple(getattr(observed, 'shape', ()))}")
            observation = self._fill_padding(observation, observed)
        self._validate_observation(observation, (batch, length))
        self._validate_action(action, (batch, length))

        is_first = torch.zeros(batch, length, dtype=torch.bool, device=self.device)
        if prev_observation is None:
            is_first[:, 0] = True
            prev_observation = self.placeholder_observation((batch,))
            prev_action = self.placeholder_action((batch,))
        elif prev_action is None:
            raise ValueError("prev_action: required together with prev_observation")
        elif prev_observation.is_floating_point() and has_values(prev_observation):
            prev_missing = torch.isnan(prev_observation).any(-1)
            if prev_missing.any():
                is_first[:, 0] = prev_missing
                prev_observation = self._fill_padding(prev_observation.unsqueeze(1), ~prev_missing.unsqueeze(1))[:, 0]
        if observed is not None:
            # no o_{t-1} after a gap: the step uses the networks' "first step" branch
            is_first[:, 1:] |= ~observed[:, :-1]
        prev_obs_seq = torch.cat([prev_observation.unsqueeze(1), observation[:, :-1]], dim=1)
        prev_act_seq = torch.cat([prev_action.unsqueeze(1), action[:, :-1]], dim=1)
        obs_ll = self._obs_loglik(observation, prev_obs_seq, prev_act_seq, is_first)

        if initial_prior is None:
            prior, log_prior = self._initial((batch,))
        else:
            self.family.validate(initial_prior, "initial_prior")
            prior, log_prior = initial_prior, self._log(initial_prior)

        return observation, action, prev_obs_seq, is_first, obs_ll, prior, log_prior

    def _fused_kind(self) -> str | None:
        """Which fused recursion of :mod:`dbmm_rl.model.recursion` filters this model: ``"bayes"``
        (Bayes-structured T_ω and Q_ψ, depth 1), ``"moment"`` (moment-matched Gaussian T_ω and
        Q_ψ, depth-1 networks) or None (the generic loop)."""
        from dbmm_rl.model.inference import BayesInference, MomentInference
        from dbmm_rl.model.transition import BayesTransition, MomentTransition
        t, q = self.transition_net, self.inference_net
        if (isinstance(t, BayesTransition) and t.use_residual and len(t.residual.hidden_w) == 0
                and isinstance(q, BayesInference) and len(q.trunk.hidden_w) == 0):
            return "bayes"
        kappa = self.kappa
        if (isinstance(t, MomentTransition) and len(t.trunk.hidden_w) == 0 and isinstance(q, MomentInference)
                and len(kappa.hidden_layers) == 0 and kappa.obs_dim == self.family.dim
                and kappa.n_params == kappa.obs_dim):
            return "moment"
        return None

    def _moment_inputs(self, prior0, action, observation) -> tuple:
        """The positional arguments of :func:`fused_moment_filter` for these sequences."""
        t_net, q_net, kappa = self.transition_net, self.inference_net, self.kappa
        batch, length = observation.shape[:2]
        if length > 1:
            (enc_t,) = t_net.encode(action[:, :-1].transpose(0, 1))
        else:
            enc_t = torch.zeros(0, batch, t_net.trunk.w_belief.shape[1], dtype=self.dtype, device=self.device)
        trunk = t_net.trunk
        return (prior0.contiguous(), enc_t, trunk.w_belief, trunk.w_out, trunk.b_out, kappa.w_state, kappa.b_in,
                kappa.out.weight, kappa.out.bias, observation.transpose(0, 1).contiguous(), t_net.prepare(),
                q_net.prepare()[:2], (t_net.min_scale, kappa.family.min_scale, q_net.min_scale))

    def _moment_outputs(self, prior, post, is_first, observed) -> TensorDict:
        batch, length = is_first.shape
        return TensorDict({"prior_belief": prior.transpose(0, 1), "posterior_belief": post.transpose(0, 1),
                           "is_first": is_first, "observed": self._observed(observed, batch, length)},
                          batch_size=[batch, length])

    def _observed(self, observed: Tensor | None, batch: int, length: int) -> Tensor:
        if observed is None:
            return torch.ones(batch, length, dtype=torch.bool, device=self.device)
        return observed

    def _filter_fused(self, log_prior0, action, observation, prev_obs_seq, is_first, obs_ll,
                      observed=None) -> TensorDict:
        """:meth:`filter` through :class:`_FusedBayesFilter` (same values, hand-written backward)."""
        args = self._fused_inputs(log_prior0, action, observation, prev_obs_seq, is_first, obs_ll)
        log_prior, log_post = fused_bayes_filter(*args, observed=observed, backend=backend_for(self.fused, self.device))
        return self._fused_outputs(log_prior, log_post, obs_ll, is_first, observed)

    #: dimension of each :func:`fused_bayes_filter` argument along which a population stacks its members
    _FUSED_MEMBER_DIMS = (0, 0, 1, 1, 0, 0, 0, 1, 0, 0, 0, 1)

    def _fused_inputs(self, log_prior0, action, observation, prev_obs_seq, is_first, obs_ll) -> tuple:
        """The positional arguments of :func:`fused_bayes_filter` for these sequences."""
        t_net, q_net = self.transition_net, self.inference_net
        batch, length = observation.shape[:2]
        (m_stacked,) = t_net.prepare()
        # Encodings are computed time-major ([L, B, ·]) so per-step slices are contiguous.
        if length > 1:
            index, enc_t = t_net.encode(action[:, :-1].t())
        else:
            index = torch.zeros(0, batch, self.family.n_states, dtype=torch.int64, device=self.device)
            enc_t = torch.zeros(0, batch, t_net.residual.w_belief.shape[1], dtype=self.dtype, device=self.device)
        ll = obs_ll.transpose(0, 1).contiguous() if q_net.uses_obs_loglik else None
        enc_q = q_net.encode(observation.transpose(0, 1), prev_obs_seq.transpose(0, 1), is_first.t(), ll)[0]
        res, trunk = t_net.residual, q_net.trunk
        return (log_prior0.contiguous(), m_stacked, index, enc_t, res.w_belief, res.w_out, res.b_out,
                enc_q, trunk.w_belief, trunk.w_out, trunk.b_out, ll)

    def _fused_outputs(self, log_prior, log_post, obs_ll, is_first, observed) -> TensorDict:
        """:meth:`filter`'s TensorDict from the time-major ``[L, B, K]`` outputs of the recursion."""
        batch, length = is_first.shape
        log_prior, log_post = log_prior.transpose(0, 1), log_post.transpose(0, 1)
        return TensorDict({"prior_belief": log_prior.exp(), "posterior_belief": log_post.exp(),
                           "log_prior_belief": log_prior, "log_posterior_belief": log_post,
                           "obs_loglik": obs_ll, "is_first": is_first,
                           "observed": self._observed(observed, batch, length)}, batch_size=[batch, length])

    def _fill_padding(self, observation: Tensor, mask: Tensor) -> Tensor:
        """Padded or missing observations (``mask`` False) may be anything (NaN): replace them by a
        valid value so that no network reads the placeholder."""
        fill = self.placeholder_observation(())
        m = mask if observation.dim() == mask.dim() else mask.unsqueeze(-1)
        return torch.where(m, observation, fill.to(observation.dtype))

    @torch.no_grad()
    def generate(self, action: Tensor, generator: torch.Generator | None = None,
                 initial_prior: Tensor | None = None, mode: str = "state") -> TensorDict:
        """Sample latent states and observations given actions: the learned model as a simulator.

        Args:
            action: ``[B, L]`` int64 or ``[B, L, 1]`` float; ``action[:, t]`` follows o_t.
            generator: torch generator for reproducible draws.
            initial_prior: ``[B, P]`` b̃_0 override.
            mode: ``"state"`` (default) propagates the sampled state: ``s_t ~ T_ω(δ(s_{t-1}), a_{t-1})``,
                a Markov chain whose observations have the right temporal correlation;
                ``"belief"`` is the paper's generative model ``s_t ~ b̃_ω,t`` with the open-loop chain
                ``b̃_ω,t = T_ω(b̃_ω,t-1, a_{t-1})`` (states independent across time given actions).

        Returns:
            ``TensorDict[B, L]`` with ``state`` (int64 ``[B, L]`` or float ``[B, L, D]``),
            ``observation`` and ``prior_belief`` ``[B, L, P]``.
        """
        if mode not in ("state", "belief"):
            raise ValueError(f"mode: expected 'state' or 'belief', got {mode!r}")
        batch, length = action.shape[:2]
        self._validate_action(action, (batch, length))
        belief = self.initial_prior((batch,)) if initial_prior is None else initial_prior
        kappa, fam = self.kappa, self.family
        prev_obs, prev_act = self.placeholder_observation((batch,)), self.placeholder_action((batch,))
        states, observations, beliefs = [], [], []
        for t in range(length):
            first = torch.full((batch,), t == 0, dtype=torch.bool, device=self.device)
            if t > 0:
                source = fam.point_mass(states[-1], self.dtype) if mode == "state" else belief
                belief = self.transition_net.log_forward(source, None, action[:, t - 1])[0]
                prev_act = action[:, t - 1]
            state = fam.sample(belief, generator)
            obs = kappa.sample(state, prev_obs, prev_act, first, generator=generator)
            states.append(state)
            observations.append(obs)
            beliefs.append(belief)
            prev_obs = obs
        return TensorDict({"state": torch.stack(states, 1), "observation": torch.stack(observations, 1),
                           "prior_belief": torch.stack(beliefs, 1)}, batch_size=[batch, length])


def filter_population(models: list[DBMM], observation: Tensor, action: Tensor, mask: Tensor | None = None,
                      initial_prior: Tensor | None = None, *, prev_observation: Tensor | None = None,
                      prev_action: Tensor | None = None, observed: Tensor | None = None) -> list[TensorDict]:
    """:meth:`DBMM.filter` of the same sequences under every model of ``models`` (a population
    of restarts), with one recursion for all of them where the models allow it.

    Models of one fused architecture (``"bayes"`` / ``"bayes_kappa"``, or ``"moment"`` for Gaussian
    beliefs, with the same shapes) run as a single :func:`~dbmm_rl.model.recursion.fused_bayes_filter`
    (:func:`~dbmm_rl.model.recursion.fused_moment_filter`) call with a member dimension:
    the per-step work is shared, the time-independent parts (κ's log-likelihoods, encodings) are
    computed per model. Member i's outputs and gradients are those of ``models[i].filter(...)``
    (the tests compare them). Other architectures filter one model after the other.

    >>> models = [build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
    ...                      n_observations=2, architecture="bayes_kappa", hidden=4) for _ in range(2)]
    >>> obs, act = torch.tensor([[0, 1, 1]]), torch.tensor([[1, 0, 0]])
    >>> together = filter_population(models, obs, act)
    >>> [torch.equal(td["posterior_belief"], m.filter(obs, act)["posterior_belief"]) for td, m in zip(together, models)]
    [True, True]
    """
    def alone() -> list[TensorDict]:
        return [m.filter(observation, action, mask, initial_prior, prev_observation=prev_observation,
                         prev_action=prev_action, observed=observed) for m in models]

    kinds = {m._fused_kind() if m.fused else None for m in models}
    if len(models) < 2 or len(kinds) > 1 or None in kinds:
        return alone()
    backends = {backend_for(m.fused, m.device) for m in models}
    if kinds == {"moment"}:
        return _filter_population_moment(models, backends, observation, action, mask, initial_prior,
                                         prev_observation, prev_action, observed) or alone()
    prepared = [m._prepare_sequences(observation, action, mask, initial_prior, prev_observation, prev_action,
                                     observed) for m in models]
    inputs = [m._fused_inputs(p[6], p[1], p[0], p[2], p[3], p[4]) for m, p in zip(models, prepared)]
    shapes = {tuple(None if x is None else tuple(x.shape) for x in args) for args in inputs}
    if len(backends) > 1 or len(shapes) > 1 or len({(m.dtype, m.device) for m in models}) > 1:
        return alone()  # different widths, dtypes or devices: no common recursion
    stacked = [None if args[0] is None else _StackMembers.apply(dim, *args)
               for args, dim in zip(zip(*inputs), DBMM._FUSED_MEMBER_DIMS)]
    log_prior, log_post = fused_bayes_filter(*stacked, observed=observed, backend=backends.pop())
    # contiguous per-member outputs: the losses then reduce them in the same order as one model's
    return [m._fused_outputs(log_prior[:, i].contiguous(), log_post[:, i].contiguous(), p[4], p[3], observed)
            for i, (m, p) in enumerate(zip(models, prepared))]


def _filter_population_moment(models, backends, observation, action, mask, initial_prior, prev_observation,
                              prev_action, observed) -> list[TensorDict] | None:
    """:func:`filter_population` for moment-matched Gaussian models (None: no common recursion)."""
    prepared = [m._prepare_sequences(observation, action, mask, initial_prior, prev_observation, prev_action,
                                     observed) for m in models]
    inputs = [m._moment_inputs(p[5], p[1], p[0]) for m, p in zip(models, prepared)]
    shared = [(args[9], args[10], args[11], args[12]) for args in inputs]  # obs, quadratures, min scales
    same = all(torch.equal(a[0], shared[0][0]) and a[3] == shared[0][3]
               and all(torch.equal(x, y) for x, y in zip((*a[1], *a[2]), (*shared[0][1], *shared[0][2])))
               for a in shared)
    shapes = {tuple(tuple(x.shape) for x in args[:9]) for args in inputs}
    if len(backends) > 1 or len(shapes) > 1 or not same or len({(m.dtype, m.device) for m in models}) > 1:
        return None
    dims = (0, 1, 0, 0, 0, 0, 0, 0, 0)  # prior0 [M, B, 2D], enc_t [L-1, M, B, H], weights [M, ...]
    stacked = [_StackMembers.apply(dim, *args) for args, dim in zip(zip(*(a[:9] for a in inputs)), dims)]
    prior, post = fused_moment_filter(*stacked, *shared[0], observed=observed, backend=backends.pop())
    return [m._moment_outputs(prior[:, i].contiguous(), post[:, i].contiguous(), p[3], observed)
            for i, (m, p) in enumerate(zip(models, prepared))]


class _StackMembers(torch.autograd.Function):
    """``torch.stack(tensors, dim)`` whose backward hands every member a contiguous gradient:
    a reduction over a strided slice (e.g. a bias gradient) may sum in another order than over
    the gradient of a member filtering alone, and the population must reproduce that run exactly."""

    @staticmethod
    def forward(ctx, dim, *tensors):
        ctx.dim = dim
        return torch.stack(tensors, dim)

    @staticmethod
    def backward(ctx, grad):
        return (None, *(g.contiguous() for g in grad.unbind(ctx.dim)))


def build_dbmm(*, belief: str, n_states: int, n_actions: int | None = None, action_dim: int | None = None,
               observation: str, n_observations: int | None = None, obs_dim: int = 1,
               architecture: str = "gated", hidden: int = 100, depth: int = 1,
               obs_upper_bound: float | None = None, autoregressive_obs: bool = False,
               transition_architecture: str | None = None, inference_architecture: str | None = None,
               matrix_init: str = "sticky", obs_init: str = "random", residual: bool = True,
               min_scale: float = 1e-3, learn_initial_prior: bool = True, obs_mean: str = "free",
               n_components: int | None = None, action_bounds: tuple[float, float] | list | None = None,
               init_scale: float | None = None, initial: str = "learned",
               initial_probs: list[float] | None = None) -> DBMM:
    """Build a :class:`DBMM`.

    Args:
        belief: a name in :data:`~dbmm_rl.model.beliefs.BELIEF_FAMILIES`: ``"categorical"`` (``n_states`` =
            K latent states), ``"gaussian"`` (``n_states`` = D) or ``"mixture"`` (a mixture of
            ``n_components`` diagonal Gaussians over ``R^n_states``).
        n_actions / action_dim: discrete action count, or continuous action dimension (exactly one).
        observation: κ's family, one of ``categorical``, ``gaussian``, ``truncated_normal``,
            ``truncated_student_t``; ``n_observations`` for categorical, ``obs_dim`` otherwise,
            ``obs_upper_bound`` for the truncated families.
        architecture: ``"mlp"`` (plain MLPs), ``"gated"`` (the authors': gated T_ω, MLP Q_ψ),
            ``"bayes"`` (Bayes-structured T_ω and Q_ψ), ``"bayes_kappa"`` (Bayes-structured T_ω,
            Q_ψ = softmax(log b̃ + log κ + g_ψ)), ``"moment"`` (Gaussian beliefs: T_ω a learned
            Gaussian state transition and Q_ψ the Bayes update with κ, both moment-matched; κ with
            ``obs_mean="identity"``). ``transition_architecture`` /
            ``inference_architecture`` override the two halves.
        hidden, depth: hidden units and hidden layers of every network (default 1 × 100, ReLU).
        autoregressive_obs: κ reads (s, a_{t-1}, o_{t-1}, is_first), Q_ψ reads o_{t-1} (railway).
        matrix_init: initial stochastic matrices of the Bayes-structured T_ω (``"sticky"``,
            ``"uniform"``, ``"deteriorating"``).
        obs_init: ``"random"`` or ``"ordinal"`` (categorical κ: state k emits mostly the k-th
            observation level, see :meth:`ObservationModel.init_ordinal`).
        residual: Bayes-structured networks only: False freezes the residual r of T_ω and the
            correction g_ψ of Q_ψ at zero, leaving the pure structured model (stochastic matrices,
            exact Bayes update for κ); it cannot overfit through the residual MLPs.
        obs_mean: Gaussian κ with a Gaussian belief: ``"free"`` (MLP location), ``"identity"``
            (location = state, learned std) or ``"identity_residual"`` (state + zero-initialised
            MLP residual); see :mod:`dbmm_rl.model.observation`.
        n_components: the mixture belief's number of components (default 2; other families take none).
        action_bounds: ``(low, high)`` of continuous actions (the env's action space); actions
            outside it are refused with a ``ValueError``. None: no range check.
        init_scale: the initial std of T_ω's state-transition noise ``σ_ω(s, a)``, the same for
            every state and action (``"moment"`` transition): its std head starts with zero
            weights and the bias ``softplus⁻¹(init_scale − min_scale)``. None: the head's random
            initialisation (std ≈ 0.7). κ's std keeps its random initialisation: started small
            it makes the belief follow the observations, a wrong optimum of the ELBO
            (docs/EXPERIMENTS.md).
        initial: the initial prior b̃_0 of a categorical belief: ``"learned"`` (a parameter; with
            ``learn_initial_prior=False`` fixed at uniform), ``"fixed"`` (``initial_probs``, not
            learned) or ``"stationary"`` (the stationary distribution of the transition matrix of
            action 0 — the no-op of the benchmarks —, recomputed from T_ω's matrices: needs the
            Bayes-structured transition).
        initial_probs: the ``[K]`` probabilities of ``initial="fixed"``.

    >>> model = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
    ...                    n_observations=3, architecture="bayes_kappa")
    >>> model.build_kwargs["architecture"], model.family
    ('bayes_kappa', CategoricalBelief(n_states=5))
    """
    build_kwargs = {k: v for k, v in locals().items()}
    presets = ARCHITECTURES
    if architecture not in presets:
        raise ValueError(f"architecture: expected one of {sorted(presets)}, got {architecture!r}")
    t_arch, q_arch = presets[architecture]
    t_arch = transition_architecture or t_arch
    q_arch = inference_architecture or q_arch
    family_cls = belief_family(belief)
    options = {} if n_components is None else {"n_components": n_components}
    try:
        family: BeliefFamily = family_cls(n_states, **options)
    except TypeError:
        raise ValueError(f"n_components: the {belief!r} belief takes no n_components, got {n_components!r}") from None
    if observation not in OBS_FAMILIES:
        raise ValueError(f"observation: expected one of {OBS_FAMILIES}, got {observation!r}")
    if (n_actions is None) == (action_dim is None):
        raise ValueError(f"n_actions/action_dim: give exactly one, got {n_actions!r}/{action_dim!r}")
    if action_bounds is not None:
        if action_dim is None or len(action_bounds) != 2 or not float(action_bounds[0]) <= float(action_bounds[1]):
            raise ValueError(f"action_bounds: expected (low, high) with low <= high for continuous actions, "
                             f"got {action_bounds!r}")
        action_bounds = (float(action_bounds[0]), float(action_bounds[1]))
        build_kwargs["action_bounds"] = list(action_bounds)
    transition = make_transition(family, n_actions=n_actions, action_dim=action_dim, action_bounds=action_bounds,
                                 config=TransitionConfig(t_arch, hidden, depth, min_scale, matrix_init))
    inference = make_inference(family, n_observations=n_observations if observation == "categorical" else None,
                               obs_dim=obs_dim, autoregressive=autoregressive_obs,
                               config=InferenceConfig(q_arch, hidden, depth, min_scale))
    kappa = make_observation(family, ObservationConfig(observation, hidden, depth, min_scale, obs_upper_bound,
                                                       autoregressive_obs, obs_mean=obs_mean),
                             n_observations=n_observations, obs_dim=obs_dim, n_actions=n_actions,
                             action_dim=action_dim)
    if not residual:
        if t_arch != "bayes" or q_arch not in ("bayes", "bayes_kappa"):
            raise ValueError("residual: residual=False needs the Bayes-structured architecture")
        for net in (transition.module.residual, inference.module.trunk):
            for p in net.parameters():
                p.requires_grad_(False)
            net.w_out.zero_()
            net.b_out.zero_()
        inference.module.w_obs.requires_grad_(False)
    if obs_init == "ordinal":
        kappa.module.init_ordinal()
    elif obs_init != "random":
        raise ValueError(f"obs_init: expected 'random' or 'ordinal', got {obs_init!r}")
    if init_scale is not None:
        _init_noise_scale(transition.module, float(init_scale), min_scale)
    if hasattr(inference.module, "attach_observation"):  # 'moment' inference: the Bayes update with κ
        inference.module.attach_observation(kappa.module)
    if initial not in ("learned", "fixed", "stationary"):
        raise ValueError(f"initial: expected 'learned', 'fixed' or 'stationary', got {initial!r}")
    if (initial_probs is not None) != (initial == "fixed"):
        raise ValueError(f"initial_probs: give it exactly with initial='fixed' (got initial={initial!r}, "
                         f"initial_probs={initial_probs!r})")
    if initial != "learned" and not family.enumerable:
        raise ValueError(f"initial: {initial!r} needs a categorical belief, got belief={belief!r}")
    if initial == "stationary" and not hasattr(transition.module, "matrices"):
        raise ValueError("initial: 'stationary' needs the Bayes-structured transition (its stochastic matrices)")
    model = DBMM(family, transition, inference, kappa, learn_initial_prior=learn_initial_prior and initial == "learned")
    if initial == "fixed":
        probs = torch.as_tensor(list(initial_probs), dtype=model.dtype)
        if (probs.shape != (n_states,) or not bool(torch.isfinite(probs).all()) or bool((probs < 0).any())
                or abs(float(probs.sum()) - 1.0) > 1e-6):
            raise ValueError(f"initial_probs: expected {n_states} non-negative probabilities summing to 1, "
                             f"got {list(initial_probs)!r}")
        model.set_initial_prior(probs / probs.sum())
    if initial == "stationary":
        model.initial_mode = "stationary"
    if initial_probs is not None:
        build_kwargs["initial_probs"] = [float(p) for p in initial_probs]
    model.build_kwargs = build_kwargs
    return model


def stationary_distribution(matrix: Tensor) -> Tensor:
    """The stationary distribution ``π = π P`` of a stochastic matrix ``P [K, K]`` (differentiable).

    Solves ``(Pᵀ − I) π = 0`` with ``Σ π = 1``; when that system is singular (several closed
    classes), the long-run average from the uniform start is used instead.

    >>> stationary_distribution(torch.tensor([[0.9, 0.1], [0.2, 0.8]], dtype=torch.float64))
    tensor([0.6667, 0.3333], dtype=torch.float64)
    """
    k = matrix.shape[-1]
    system = matrix.transpose(-1, -2) - torch.eye(k, dtype=matrix.dtype, device=matrix.device)
    system = torch.cat([system[:-1], torch.ones(1, k, dtype=matrix.dtype, device=matrix.device)])
    rhs = torch.zeros(k, dtype=matrix.dtype, device=matrix.device)
    rhs[-1] = 1.0
    pi, info = torch.linalg.solve_ex(system, rhs)
    if int(info) != 0 or not bool(torch.isfinite(pi).all()) or bool((pi < -1e-6).any()):
        power = torch.linalg.matrix_power(matrix, 64)
        steps = [torch.full((k,), 1.0 / k, dtype=matrix.dtype, device=matrix.device)]
        for _ in range(63):
            steps.append(steps[-1] @ power)
        pi = torch.stack(steps).mean(0)
    pi = pi.clamp_min(0)
    return pi / pi.sum()


@torch.no_grad()
def _init_noise_scale(transition, init_scale: float, min_scale: float) -> None:
    """Start T_ω's state-transition std at ``init_scale`` everywhere (``build_dbmm(init_scale=...)``)."""
    from dbmm_rl.model.transition import MomentTransition

    if not isinstance(transition, MomentTransition):
        raise ValueError(f"init_scale: needs the 'moment' transition (a learned Gaussian state transition), got "
                         f"{type(transition).__name__}")
    if not init_scale > min_scale:
        raise ValueError(f"init_scale: expected a std > min_scale = {min_scale!r}, got {init_scale!r}")
    raw = math.log(math.expm1(init_scale - min_scale))  # softplus(raw) + min_scale = init_scale
    d = transition.family.dim
    transition.trunk.w_out[:, d:].zero_()
    transition.trunk.b_out[d:].fill_(raw)
