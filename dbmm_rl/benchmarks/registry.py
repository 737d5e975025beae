"""The benchmark registry: everything the trainer needs to know about a benchmark, in one entry.

A :class:`Benchmark` names the env class (``envs/``), the parameter dataclass it is built
from, the kind of model description it exposes as ``env.model``, the known-model reference
filters that write the yardstick beliefs into every rollout, and the metric suite that scores
the DBMM on them. The trainer and the config validation read only this registry, so adding a
benchmark is one env file plus one :func:`register` call (see ``docs/ARCHITECTURE.md``).

>>> sorted(BENCHMARKS)
['bridge', 'bridge_noisy', 'continuous', 'railway']
>>> get("railway").metrics.kind, list(get("railway").reference_filters)
('discrete', ['exact'])
"""
from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from dbmm_rl.benchmarks import metrics as M
from dbmm_rl.benchmarks.reference_filters import (
    EnsembleKalmanFilter,
    EnsembleKalmanFilterConfig,
    ExactBayesFilter,
    ParticleFilter,
    ParticleFilterConfig,
)
from envs.bridge import BridgeMaintenanceEnv, BridgeModel, BridgeNoisyMaintenanceEnv, BridgeNoisyParams, BridgeParams
from envs.continuous import ContinuousMaintenanceEnv, ContinuousMaintenanceModel, ContinuousParams
from envs.models import ContinuousPOMDP, DiscretePOMDP
from envs.railway import RailwayMaintenanceEnv, RailwayModel, RailwayParams

__all__ = ["ReferenceFilter", "Benchmark", "BENCHMARKS", "register", "get", "discrete_env"]


@dataclass(frozen=True)
class ReferenceFilter:
    """A known-model filter transform and how the config's options reach it.

    Attributes:
        transform: the ``Transform`` class, called as ``transform(env.model, **options)``
            (plus ``seed=`` when :attr:`seed_offset` is set).
        options: the dataclass that checks the options (its fields are the allowed keys), or
            ``None`` to take the allowed keys from the transform's keyword arguments.
        seed_offset: the filter's seed is the loop's reference seed plus this; ``None``: the
            filter draws no random numbers.

    >>> pf = get("continuous").reference_filters["pf"]
    >>> pf.option_names()
    ('particles', 'resample', 'ess_threshold', 'max_chunk_elements', 'trials')
    >>> pf.check({"particles": 1})
    Traceback (most recent call last):
        ...
    ValueError: ParticleFilterConfig.particles must be an int >= 2, got 1.
    """

    transform: type
    options: type | None = None
    seed_offset: int | None = None

    def option_names(self) -> tuple[str, ...]:
        """The option keys the config may set for this filter."""
        if self.options is not None:
            return tuple(f.name for f in dataclasses.fields(self.options) if f.name != "seed")
        params = inspect.signature(self.transform).parameters.values()
        return tuple(p.name for p in params if p.kind is p.KEYWORD_ONLY)

    def check(self, options: Mapping[str, Any]) -> None:
        """Raise ``ValueError`` for an unknown option or a value the options dataclass refuses."""
        allowed = self.option_names()
        for key in options:
            if key not in allowed:
                raise ValueError(f"option {key!r} is not allowed; allowed: {', '.join(allowed) or 'none'}")
        if self.options is not None:
            self.options(**options)

    def build(self, model, seed: int, options: Mapping[str, Any]):
        """The transform on ``model`` with ``options``, seeded from ``seed`` if it samples."""
        if self.seed_offset is None:
            return self.transform(model, **options)
        return self.transform(model, seed=seed + self.seed_offset, **options)


@dataclass(frozen=True)
class Benchmark:
    """One benchmark POMDP.

    Attributes:
        name: the ``env=`` choice and ``env.name``.
        env_class: batched TorchRL env, ``env_class(batch_size=(n,), device=..., seed=...,
            params=...)``.
        params_class: its parameter dataclass (has a ``horizon`` field).
        model_kind: the model description class ``env.model`` is an instance of
            (:class:`~envs.models.DiscretePOMDP` or :class:`~envs.models.ContinuousPOMDP`).
        reference_filters: name (key of ``env.reference_filters``) → :class:`ReferenceFilter`;
            every one is required, since the metric suite reads their beliefs.
        metrics: the :class:`~dbmm_rl.benchmarks.metrics.MetricSuite` scoring each evaluation loop.
        doc: one line for listings.
        model_class: the model description's class, ``model_class(params)`` (what ``env.model``
            is, built without an env: :meth:`make_model`).

    >>> bridge = get("bridge")
    >>> env = bridge.make_env(4, seed=0, horizon=10)
    >>> env.batch_size, env.horizon, bridge.discrete, bridge.metrics.simulator.columns
    (torch.Size([4]), 10, True, ('gen_tv', 'gen_tv_floor'))
    """

    name: str
    env_class: type
    params_class: type
    model_kind: type
    reference_filters: Mapping[str, ReferenceFilter]
    metrics: M.MetricSuite
    doc: str = ""
    model_class: type | None = None

    def make_model(self, params: Any = None):
        """The benchmark's model description with ``params`` (default: its own), no env built."""
        if self.model_class is None:
            raise ValueError(f"benchmark {self.name!r}: no model_class registered")
        return self.model_class(self.params_class() if params is None else params)

    @property
    def discrete(self) -> bool:
        """Discrete states and actions (categorical beliefs, action indices)."""
        return issubclass(self.model_kind, DiscretePOMDP)

    def make_env(self, batch_size: int, *, seed: int, device: Any = "cpu", horizon: int | None = None,
                 ground_truth: bool = False):
        """The env with ``batch_size`` parallel trials; ``horizon`` replaces the benchmark's own;
        ``ground_truth=True`` makes it emit ``state`` (and ``exact_belief``) for evaluation."""
        kwargs = {}
        if horizon is not None:
            kwargs["params"] = dataclasses.replace(self.params_class(), horizon=int(horizon))
        return self.env_class(batch_size=(batch_size,), device=device, seed=seed, ground_truth=ground_truth, **kwargs)


BENCHMARKS: dict[str, Benchmark] = {}
_EXACT = ReferenceFilter(ExactBayesFilter)


def register(benchmark: Benchmark) -> Benchmark:
    """Add ``benchmark`` to :data:`BENCHMARKS` (the config's ``env.name`` choices).

    >>> import dataclasses
    >>> short = register(dataclasses.replace(get("bridge"), name="bridge_copy"))
    >>> "bridge_copy" in BENCHMARKS
    True
    >>> del BENCHMARKS["bridge_copy"]
    """
    if benchmark.name in BENCHMARKS:
        raise ValueError(f"benchmark {benchmark.name!r} is already registered")
    BENCHMARKS[benchmark.name] = benchmark
    return benchmark


def get(name: str) -> Benchmark:
    """The registered benchmark ``name``; ``ValueError`` naming the registered ones otherwise."""
    try:
        return BENCHMARKS[name]
    except KeyError:
        raise ValueError(f"benchmark {name!r} is not registered; registered: {', '.join(BENCHMARKS)}") from None


def discrete_env(name: str, batch_size: int, seed: int, ground_truth: bool = False):
    """The env of the discrete-state benchmark ``name`` (``ValueError`` naming them otherwise).

    >>> discrete_env("bridge", 2, seed=0).n_states
    5
    """
    discrete = sorted(n for n, b in BENCHMARKS.items() if b.discrete)
    if name not in discrete:
        raise ValueError(f"env.name: expected one of {discrete} (discrete-state benchmarks), got {name!r}")
    return BENCHMARKS[name].make_env(batch_size, seed=seed, ground_truth=ground_truth)


register(Benchmark(
    "bridge", BridgeMaintenanceEnv, BridgeParams, DiscretePOMDP, {"exact": _EXACT},
    M.DiscreteBeliefMetrics(M.ObservationTV()),
    doc="bridge maintenance: 5 condition states, 4 actions, 3 inspection outcomes (paper 4.1)",
    model_class=BridgeModel))
register(Benchmark(
    "bridge_noisy", BridgeNoisyMaintenanceEnv, BridgeNoisyParams, DiscretePOMDP, {"exact": _EXACT},
    M.DiscreteBeliefMetrics(M.ObservationTV()),
    doc="the bridge with inspections mixed toward uniform (w = 0.4) and replacement 1 000 dearer",
    model_class=BridgeModel))
register(Benchmark(
    "continuous", ContinuousMaintenanceEnv, ContinuousParams, ContinuousPOMDP,
    {"enkf": ReferenceFilter(EnsembleKalmanFilter, EnsembleKalmanFilterConfig, seed_offset=0),
     "pf": ReferenceFilter(ParticleFilter, ParticleFilterConfig, seed_offset=1)},
    M.GaussianBeliefMetrics(M.ObservationW1()),
    doc="continuous maintenance: real state, action in [0, 1], noisy measurement (paper 4.2)",
    model_class=ContinuousMaintenanceModel))
register(Benchmark(
    "railway", RailwayMaintenanceEnv, RailwayParams, DiscretePOMDP, {"exact": _EXACT},
    M.DiscreteBeliefMetrics(M.ObservationW1()),
    doc="railway track maintenance: 4 states, 3 actions, truncated Student-t measurements (paper 4.3)",
    model_class=RailwayModel))
