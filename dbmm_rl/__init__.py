"""dbmm-rl: Deep Belief Markov Models for POMDP belief inference, as TorchRL components.

The public API is exported lazily (PEP 562): ``import dbmm_rl`` imports nothing else, and
``dbmm_rl.build_dbmm`` imports the model package only, not the trainer, Hydra or matplotlib.

The packages, each allowed to import only those above it (``tests/test_public_api.py`` walks
the import graph):

- :mod:`envs` (top-level): the benchmark POMDPs and known-model inference; imports no ``dbmm_rl``;
- :mod:`dbmm_rl.common`: atomic files, checkpoints, lazy exports;
- :mod:`dbmm_rl.model`: the DBMM, its loss and the belief-filter transform;
- :mod:`dbmm_rl.benchmarks`: the benchmark registry, reference filters, metrics;
- :mod:`dbmm_rl.training`: the online trainer (``dbmm-train``);
- :mod:`dbmm_rl.records`: your own records (``dbmm-fit``, ``dbmm-filter``);
- :mod:`dbmm_rl.decisions`: solver, RL, learned simulator, recommendations (``dbmm-solve``,
  ``dbmm-rl``, ``dbmm-decide``).

>>> import dbmm_rl
>>> sorted(dbmm_rl.BENCHMARKS) == sorted(dbmm_rl.benchmarks.registry.BENCHMARKS)
True
"""
from __future__ import annotations

from dbmm_rl.common.lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    # shared numerics
    "bayes_update": "envs.inference",
    "predict": "envs.inference",
    "forward_loglik": "envs.inference",
    "TruncatedNormal": "envs.distributions",
    "TruncatedStudentT": "envs.distributions",
    # the DBMM
    "BeliefFamily": "dbmm_rl.model.beliefs",
    "CategoricalBelief": "dbmm_rl.model.beliefs",
    "GaussianBelief": "dbmm_rl.model.beliefs",
    "DBMM": "dbmm_rl.model.dbmm",
    "KalmanInference": "dbmm_rl.model.inference",
    "OBS_MEANS": "dbmm_rl.model.observation",
    "build_dbmm": "dbmm_rl.model.dbmm",
    "DBMMLoss": "dbmm_rl.model.loss",
    "elbo_terms": "dbmm_rl.model.loss",
    "BeliefFilter": "dbmm_rl.model.filter",
    "BeliefFilterKeys": "dbmm_rl.model.filter",
    # reference filters and behaviour policies
    "ExactBayesFilter": "dbmm_rl.benchmarks.reference_filters",
    "EnsembleKalmanFilter": "dbmm_rl.benchmarks.reference_filters",
    "ParticleFilter": "dbmm_rl.benchmarks.reference_filters",
    "EnsembleKalmanFilterConfig": "dbmm_rl.benchmarks.reference_filters",
    "ParticleFilterConfig": "dbmm_rl.benchmarks.reference_filters",
    "systematic_resample": "dbmm_rl.benchmarks.reference_filters",
    "UniformRandomPolicy": "dbmm_rl.training.policies",
    "EpsilonDoNothingPolicy": "dbmm_rl.training.policies",
    # data
    "make_collector": "dbmm_rl.training.data",
    "make_replay_buffer": "dbmm_rl.training.data",
    "trajectories_to_sequences": "dbmm_rl.training.data",
    "TrialReplayBuffer": "dbmm_rl.training.data",
    "SliceBatch": "dbmm_rl.training.data",
    # benchmarks, training loop, configuration, checkpoints
    "BENCHMARKS": "dbmm_rl.benchmarks.registry",
    "Benchmark": "dbmm_rl.benchmarks.registry",
    "ReferenceFilter": "dbmm_rl.benchmarks.registry",
    "run": "dbmm_rl.training.train",
    "evaluate": "dbmm_rl.training.train",
    "metric_columns": "dbmm_rl.training.train",
    "validate_config": "dbmm_rl.training.config",
    "ConfigError": "dbmm_rl.training.config",
    "TrainConfig": "dbmm_rl.training.config",
    "save_checkpoint": "dbmm_rl.common.checkpoint",
    "load_checkpoint": "dbmm_rl.common.checkpoint",
    "CheckpointError": "dbmm_rl.common.checkpoint",
    "keep_freed_memory": "dbmm_rl.common.memory",
    # offline records: load, fit, filter
    "load_model": "dbmm_rl.records.io",
    "save_model": "dbmm_rl.records.io",
    "Records": "dbmm_rl.records.format",
    "load_records": "dbmm_rl.records.format",
    "records_from_dataframe": "dbmm_rl.records.format",
    "filter_records": "dbmm_rl.records.format",
    "smooth_records": "dbmm_rl.records.smoothing",
    # decisions: the next action for every asset
    "load_policy": "dbmm_rl.decisions.policy",
    "recommend": "dbmm_rl.decisions.policy",
    # evaluation metrics
    **{name: "dbmm_rl.benchmarks.metrics" for name in (
        "paper_ce", "proper_ce", "kl_categorical", "align_states", "permute_belief",
        "multiclass_accuracy", "kl_gaussian", "mse", "gaussian_pit", "pit_ks",
        "reliability_bins", "gen_tv", "gen_w1", "MetricSuite", "DiscreteBeliefMetrics",
        "GaussianBeliefMetrics", "SimulatorMetric", "ObservationTV", "ObservationW1")},
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
