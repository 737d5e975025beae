"""`BeliefFilter`: a TorchRL transform that runs a DBMM online, writing its beliefs into rollouts.

At reset it writes the initial prior ``prior_belief`` = b̃_0 and ``posterior_belief`` =
Q(b̃_0, o_0); at every step it reads the previous ``posterior_belief`` and ``action`` from the
root tensordict and o_{t+1} from ``("next", observation)`` (plus o_t from the root for
autoregressive observation models) and writes the new prior ``T(b_t, a_t)`` and posterior
into the ``"next"`` tensordict. The beliefs are observation keys, so they travel through
``step_mdp``, ``env.rollout`` and collectors like any other observation.

The transform holds a *reference* to the :class:`~dbmm_rl.model.dbmm.DBMM` it is given, never a
copy: the module the trainer optimises is the module that filters the next rollout. That
guarantee holds in the process that owns the module, so put the filter on the *outer* env:
``TransformedEnv(ParallelEnv(n, make_env), BeliefFilter(dbmm))`` filters all workers'
observations in the main process (vectorised over workers). A filter placed inside the
workers of a ``ParallelEnv`` or ``MultiSyncCollector`` runs on a pickled copy, which the
trainer has to rebuild (e.g. a new collector per loop) to see new parameters.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["BeliefFilter", "BeliefFilterKeys"]

_MISSING_MODES = ("error", "skip")


@dataclass
class BeliefFilterKeys:
    """Keys the filter reads and writes (all configurable).

    >>> BeliefFilterKeys(observation="obs").posterior_belief
    'posterior_belief'
    """

    observation: NestedKey = "observation"
    action: NestedKey = "action"
    prior_belief: NestedKey = "prior_belief"
    posterior_belief: NestedKey = "posterior_belief"


class BeliefFilter(Transform):
    """Online DBMM belief filter as a torchrl ``Transform``.

    Args:
        dbmm: the :class:`~dbmm_rl.model.dbmm.DBMM` (or any module with the same ``initial_posterior``
            / ``step`` / ``family.param_dim`` interface). Held by reference: in-place parameter
            updates by an optimiser change the very next filtering step.
        observation_key, action_key, prior_key, posterior_key: keys, see
            :class:`BeliefFilterKeys`.
        autoregressive: whether the model's likelihood needs o_{t-1} (railway). Defaults to
            ``dbmm.autoregressive`` if the module has it, else False.
        missing: ``"error"`` (default): a NaN observation raises ``ValueError``. ``"skip"``:
            a NaN observation counts as missing data and the posterior equals the prior for
            that row (no update). Infinite observations always raise. For autoregressive
            models the step after a gap has no o_{t-1} and uses the model's "no previous
            observation" branch, as :meth:`DBMM.filter <dbmm_rl.model.dbmm.DBMM.filter>` does.

    Shapes (env batch ``[*B]``): ``observation [*B, *obs]``, ``action [*B, *act]``, beliefs
    ``[*B, param_dim]``. Batched envs, ``SerialEnv``/``ParallelEnv`` (with the filter outside)
    and partial resets (``"_reset"`` masks: only reset rows get a new initial belief) are
    supported. No gradients flow: the filter runs under ``torch.no_grad()``.

    >>> from torchrl.envs import TransformedEnv
    >>> from envs import BridgeMaintenanceEnv
    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> env = BridgeMaintenanceEnv(batch_size=(2,), seed=0)
    >>> dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
    ...                   n_observations=3, architecture="bayes_kappa", hidden=8)
    >>> td = TransformedEnv(env, BeliefFilter(dbmm)).rollout(3)
    >>> td["next", "posterior_belief"].shape
    torch.Size([2, 3, 5])
    """

    def __init__(
        self,
        dbmm: torch.nn.Module,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        prior_key: NestedKey = "prior_belief",
        posterior_key: NestedKey = "posterior_belief",
        autoregressive: bool | None = None,
        missing: str = "error",
    ):
        if missing not in _MISSING_MODES:
            raise ValueError(f"missing={missing!r}: expected one of {_MISSING_MODES}")
        if autoregressive is None:
            autoregressive = bool(getattr(dbmm, "autoregressive", False))
        self.keys = BeliefFilterKeys(observation_key, action_key, prior_key, posterior_key)
        super().__init__(in_keys=[observation_key, action_key], out_keys=[prior_key, posterior_key])
        # A registered submodule is still the caller's object (no copy): ``.to()`` and
        # ``state_dict`` of the env reach it, which is what a checkpoint wants.
        self.dbmm = dbmm
        self.autoregressive = autoregressive
        self.missing = missing

    # ------------------------------------------------------------------ specs
    def set_container(self, container) -> None:
        super().set_container(container)
        self.check_specs()

    def check_specs(self) -> None:
        """Raise ``ValueError`` if the DBMM does not fit the parent env's observation/action specs.

        Checked when the transform is appended to an env (``set_container``): the observation's
        dtype and, for categorical observations, the number of classes (for continuous ones the
        dimension), and the same for actions. The message names the DBMM's expectation and the
        env's spec. A module without a DBMM's ``observation``/``transition`` networks is not checked.
        """
        parent = self.parent
        kappa = getattr(getattr(self.dbmm, "observation", None), "module", None)
        trans = getattr(getattr(self.dbmm, "transition", None), "module", None)
        if parent is None or kappa is None or trans is None:
            return
        for key, net_input, which in ((self.keys.observation, kappa.obs_input, "full_observation_spec"),
                                      (self.keys.action, trans.action_input, "full_action_spec")):
            try:
                spec = getattr(parent, which)[key]
            except KeyError:
                raise ValueError(f"BeliefFilter: the env has no {key!r} in its {which.replace('full_', '')}; "
                                 f"the DBMM reads {key!r}") from None
            _check_input_against_spec(key, net_input, spec, getattr(self.dbmm, "dtype", None))

    @property
    def param_dim(self) -> int:
        return int(self.dbmm.family.param_dim)

    def _belief_dtype(self) -> torch.dtype:
        for p in self.dbmm.parameters():
            if p.is_floating_point():
                return p.dtype
        return torch.get_default_dtype()

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        # Unbounded even for probabilities: exp(log-belief) may exceed 1 by an ulp.
        shape = (*observation_spec.shape, self.param_dim)
        dtype = self._belief_dtype()
        for key in (self.keys.prior_belief, self.keys.posterior_belief):
            observation_spec[key] = Unbounded(shape=shape, dtype=dtype, device=observation_spec.device)
        return observation_spec

    def _parent_spec(self, which: str, key: NestedKey):
        """The spec of ``key`` before this transform (cached; ``None`` outside an env)."""
        cache = self.__dict__.setdefault("_spec_cache", {})
        if (which, key) not in cache:
            parent = self.parent
            spec = None
            if parent is not None:
                try:
                    spec = getattr(parent, which)[key]
                except KeyError:
                    spec = None
            cache[(which, key)] = spec
        return cache[(which, key)]

    def empty_cache(self) -> None:
        # torchrl calls this when the transforms around us change.
        self.__dict__["_spec_cache"] = {}
        self.__dict__["_reset_keys"] = None
        super().empty_cache()

    # ------------------------------------------------------------ validation
    def _check_observation(self, obs: Tensor | None, batch_shape: torch.Size, rows: Tensor | None) -> Tensor:
        """Validate an observation; returns the bool ``[*B]`` mask of missing (NaN) rows."""
        key = self.keys.observation
        if obs is None:
            raise ValueError(f"BeliefFilter: observation key {key!r} not found in the tensordict")
        spec = self._parent_spec("full_observation_spec", key)
        if spec is not None:
            _check_tensor(key, obs, spec, batch_shape, rows, allow_nan=self.missing == "skip")
        if obs.shape[: len(batch_shape)] != batch_shape:
            raise ValueError(
                f"BeliefFilter: {key!r} has shape {tuple(obs.shape)}, expected leading batch "
                f"shape {tuple(batch_shape)}"
            )
        if not obs.is_floating_point():
            return torch.zeros(batch_shape, dtype=torch.bool, device=obs.device)
        flat = obs.reshape(*batch_shape, -1)
        selected = flat if rows is None else flat[rows]
        if torch.isinf(selected).any():
            raise ValueError(f"BeliefFilter: {key!r} contains inf values")
        nan = torch.isnan(flat).any(-1)
        if rows is not None:
            nan = nan & rows
        if self.missing == "error" and nan.any():
            raise ValueError(
                f"BeliefFilter: {key!r} contains NaN values (use missing='skip' to treat NaN as "
                "a missing observation)"
            )
        return nan

    def _check_action(self, action: Tensor | None, batch_shape: torch.Size, rows: Tensor | None) -> None:
        key = self.keys.action
        if action is None:
            raise ValueError(f"BeliefFilter: action key {key!r} not found in the tensordict")
        spec = self._parent_spec("full_action_spec", key)
        if spec is not None:
            _check_tensor(key, action, spec, batch_shape, rows, allow_nan=False)
        elif action.is_floating_point() and not torch.isfinite(action).all():
            raise ValueError(f"BeliefFilter: {key!r} contains non-finite values")

    def _check_belief(self, key: NestedKey, belief: Tensor) -> None:
        if not torch.isfinite(belief).all():
            raise ValueError(
                f"BeliefFilter: the DBMM produced a non-finite {key!r}; refusing to write it "
                "(check the model's parameters and the observations)"
            )

    # -------------------------------------------------------------- helpers
    def _batch_shape(self, tensordict: TensorDictBase) -> torch.Size:
        # The env's batch size (the tensordicts a batch-locked env passes us have it).
        return tensordict.batch_size

    def _reset_mask(self, tensordict: TensorDictBase, batch_shape: torch.Size) -> Tensor | None:
        reset_keys = self.__dict__.get("_reset_keys")
        if reset_keys is None:
            parent = self.parent
            reset_keys = list(parent.reset_keys) if parent is not None else ["_reset"]
            self.__dict__["_reset_keys"] = reset_keys
        masks = [tensordict.get(k, None) for k in reset_keys]
        masks = [m for m in masks if m is not None]
        if not masks:
            return None
        mask = torch.zeros(batch_shape, dtype=torch.bool, device=masks[0].device)
        for m in masks:
            mask = mask | m.reshape(*batch_shape, -1).any(-1)
        return mask

    def _flat(self, x: Tensor, batch_shape: torch.Size) -> Tensor:
        # DBMM methods take one batch dimension; envs may have none ([]) or several ([W, N]).
        return x.reshape(-1, *x.shape[len(batch_shape):])

    @staticmethod
    def _substitute(x: Tensor, bad: Tensor, batch_shape: torch.Size) -> Tensor:
        """Replace the rows ``bad`` ``[*B]`` of ``x`` by a valid row (the first good one, else 0).

        The model must never see NaN (missing data) or the placeholders of rows not being reset
        or stepped; their results are discarded, so any in-domain value will do.
        """
        if not bad.any():
            return x
        flat, flat_bad = x.reshape(-1, *x.shape[len(batch_shape):]), bad.reshape(-1)
        good = torch.nonzero(~flat_bad)
        fill = flat[good[0, 0]] if good.numel() else torch.zeros_like(flat[0])
        mask = flat_bad.reshape(-1, *([1] * (flat.ndim - 1)))
        return torch.where(mask, fill, flat).reshape(x.shape)

    def _unflat(self, x: Tensor, batch_shape: torch.Size) -> Tensor:
        # contiguous: a model may return expanded views (e.g. b̃_0), which collectors then
        # fail to update in place.
        return x.reshape(*batch_shape, *x.shape[1:]).contiguous()

    # ---------------------------------------------------------------- reset
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch_shape = self._batch_shape(tensordict_reset)
        rows = self._reset_mask(tensordict, batch_shape)
        if rows is not None and not rows.any():
            return tensordict_reset
        obs = tensordict_reset.get(self.keys.observation, None)
        missing_rows = self._check_observation(obs, batch_shape, rows)
        unused = missing_rows if rows is None else missing_rows | ~rows
        obs = self._substitute(obs, unused, batch_shape)
        with torch.no_grad():
            prior, posterior = self.dbmm.initial_posterior(self._flat(obs, batch_shape))
        prior = self._unflat(prior, batch_shape)
        posterior = self._unflat(posterior, batch_shape)
        posterior = torch.where(missing_rows.unsqueeze(-1), prior, posterior)
        if rows is not None and not rows.all():
            # Rows not reset keep their belief when the caller passed it; otherwise
            # ``EnvBase.reset`` restores them from its input (``_update_during_reset``).
            prior = self._keep_rows(tensordict, self.keys.prior_belief, prior, rows)
            posterior = self._keep_rows(tensordict, self.keys.posterior_belief, posterior, rows)
            check_rows = rows.unsqueeze(-1)
            self._check_belief(self.keys.posterior_belief, torch.where(check_rows, posterior, 0.0))
            self._check_belief(self.keys.prior_belief, torch.where(check_rows, prior, 0.0))
        else:
            self._check_belief(self.keys.prior_belief, prior)
            self._check_belief(self.keys.posterior_belief, posterior)
        tensordict_reset.set(self.keys.prior_belief, prior)
        tensordict_reset.set(self.keys.posterior_belief, posterior)
        return tensordict_reset

    @staticmethod
    def _keep_rows(tensordict: TensorDictBase, key: NestedKey, new: Tensor, rows: Tensor) -> Tensor:
        old = tensordict.get(key, None)
        if old is None or old.shape != new.shape:
            return new
        return torch.where(rows.unsqueeze(-1), new, old.to(new.dtype))

    # ----------------------------------------------------------------- step
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = self._batch_shape(tensordict)
        stepped = tensordict.get("_step", None)
        rows = None if stepped is None else stepped.reshape(*batch_shape, -1).any(-1)
        prev_posterior = tensordict.get(self.keys.posterior_belief, None)
        if prev_posterior is None:
            raise ValueError(
                f"BeliefFilter: {self.keys.posterior_belief!r} missing from the step input; "
                "reset the env (env.reset()) before stepping"
            )
        action = tensordict.get(self.keys.action, None)
        self._check_action(action, batch_shape, rows)
        obs = next_tensordict.get(self.keys.observation, None)
        missing_rows = self._check_observation(obs, batch_shape, rows)
        obs = self._substitute(obs, missing_rows if rows is None else missing_rows | ~rows, batch_shape)
        if rows is not None:
            action = self._substitute(action, ~rows, batch_shape)
        prev_obs = None
        if self.autoregressive:
            prev_obs = tensordict.get(self.keys.observation, None)
            self._check_observation(prev_obs, batch_shape, rows)
            if rows is not None:
                prev_obs = self._substitute(prev_obs, ~rows, batch_shape)
            prev_obs = self._flat(prev_obs, batch_shape)
        with torch.no_grad():
            prior, posterior = self.dbmm.step(
                self._flat(prev_posterior, batch_shape),
                self._flat(action, batch_shape),
                self._flat(obs, batch_shape),
                prev_observation=prev_obs,
            )
        prior = self._unflat(prior, batch_shape)
        posterior = self._unflat(posterior, batch_shape)
        posterior = torch.where(missing_rows.unsqueeze(-1), prior, posterior)
        if rows is not None:
            # Rows not stepped (partial steps) keep their belief.
            prev_prior = tensordict.get(self.keys.prior_belief, prior)
            prior = torch.where(rows.unsqueeze(-1), prior, prev_prior)
            posterior = torch.where(rows.unsqueeze(-1), posterior, prev_posterior)
        self._check_belief(self.keys.prior_belief, prior)
        self._check_belief(self.keys.posterior_belief, posterior)
        next_tensordict.set(self.keys.prior_belief, prior)
        next_tensordict.set(self.keys.posterior_belief, posterior)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "BeliefFilter runs inside an env (TransformedEnv); to filter stored sequences "
            "call DBMM.filter(observation, action, mask, initial_prior)"
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(keys={self.keys}, param_dim={self.param_dim}, "
            f"autoregressive={self.autoregressive}, missing={self.missing!r})"
        )


def _check_tensor(key, value: Tensor, spec, batch_shape: torch.Size, rows: Tensor | None,
                  allow_nan: bool) -> None:
    """Raise ``ValueError`` unless ``value`` has the spec's dtype and shape and lies in its domain.

    Only the rows selected by ``rows`` (``[*B]`` bool, or all) are range-checked: rows not
    reset/stepped may hold placeholders. With ``allow_nan`` rows containing NaN (missing data)
    are left to the caller.
    """
    if value.dtype != spec.dtype:
        raise ValueError(f"BeliefFilter: {key!r} has dtype {value.dtype}, expected {spec.dtype} ({spec})")
    if value.shape != spec.shape:
        raise ValueError(
            f"BeliefFilter: {key!r} has shape {tuple(value.shape)}, expected {tuple(spec.shape)}"
        )
    item_spec = spec[(0,) * len(batch_shape)] if len(batch_shape) else spec
    flat = value.reshape(-1, *item_spec.shape)
    if rows is not None:
        flat = flat[rows.reshape(-1)]
    if allow_nan and flat.is_floating_point():
        flat = flat[~torch.isnan(flat.reshape(flat.shape[0], -1)).any(-1)]
    if flat.shape[0] == 0:
        return
    if flat.is_floating_point() and not torch.isfinite(flat).all():
        bad = "NaN" if torch.isnan(flat).any() else "inf"
        raise ValueError(f"BeliefFilter: {key!r} contains {bad} values")
    if isinstance(item_spec, Categorical) and item_spec.mask is None:
        # two reductions instead of expanding the spec and its is_in machinery (~10 % of a
        # collection step); same domain: n == -1 means unbounded
        n = item_spec.space.n
        inside = bool(flat.min() >= 0) and (n == -1 or bool(flat.max() < n))
    else:
        inside = item_spec.expand(flat.shape[0], *item_spec.shape).is_in(flat)
    if not inside:
        raise ValueError(
            f"BeliefFilter: {key!r} has values outside its spec {item_spec} "
            f"(min {flat.min().item()}, max {flat.max().item()})"
        )


def _check_input_against_spec(key, net_input, spec, model_dtype) -> None:
    """The DBMM's expectation for ``key`` (a Discrete/ContinuousInput) against the env's spec."""
    n = getattr(net_input, "n", None)
    if n is not None:
        expected = f"int64 indices in [0, {n})"
        spec_n = getattr(getattr(spec, "space", None), "n", None)
        if spec.dtype != torch.int64 or spec_n is None or (spec_n != -1 and spec_n != n):
            raise ValueError(f"BeliefFilter: the DBMM expects {key!r} as {expected}, but the env's spec is "
                             f"{type(spec).__name__}(dtype={spec.dtype}, n={spec_n}, shape={tuple(spec.shape)})")
        return
    expected = f"{model_dtype} vectors of dimension {net_input.dim}"
    if not spec.dtype.is_floating_point or (model_dtype is not None and spec.dtype != model_dtype) \
            or tuple(spec.shape[-1:]) != (net_input.dim,):
        raise ValueError(f"BeliefFilter: the DBMM expects {key!r} as {expected}, but the env's spec is "
                         f"{type(spec).__name__}(dtype={spec.dtype}, shape={tuple(spec.shape)})")
