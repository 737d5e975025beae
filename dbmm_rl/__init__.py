"""dbmm-rl: Deep Belief Markov Models for POMDP belief inference, as TorchRL components.

The public API is exported lazily (PEP 562), so ``import dbmm_rl.bayes`` from the
environments does not pull in the trainer, Hydra or matplotlib, and the package has no import
cycles with :mod:`envs`.

>>> import dbmm_rl
>>> sorted(dbmm_rl.BENCHMARKS) == sorted(dbmm_rl.benchmarks.BENCHMARKS)
True
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    # shared numerics
    "bayes_update": "dbmm_rl.bayes",
    "predict": "dbmm_rl.bayes",
    "forward_loglik": "dbmm_rl.bayes",
    "TruncatedNormal": "dbmm_rl.distributions",
    "TruncatedStudentT": "dbmm_rl.distributions",
    # the DBMM
    "BeliefFamily": "dbmm_rl.beliefs",
    "CategoricalBelief": "dbmm_rl.beliefs",
    "GaussianBelief": "dbmm_rl.beliefs",
    "DBMM": "dbmm_rl.dbmm",
    "KalmanInference": "dbmm_rl.inference",
    "OBS_MEANS": "dbmm_rl.observation",
    "build_dbmm": "dbmm_rl.dbmm",
    "DBMMLoss": "dbmm_rl.loss",
    "elbo_terms": "dbmm_rl.loss",
    "BeliefFilter": "dbmm_rl.filter",
    "BeliefFilterKeys": "dbmm_rl.filter",
    # reference filters and behaviour policies
    "ExactBayesFilter": "dbmm_rl.reference_filters",
    "EnsembleKalmanFilter": "dbmm_rl.reference_filters",
    "ParticleFilter": "dbmm_rl.reference_filters",
    "EnsembleKalmanFilterConfig": "dbmm_rl.reference_filters",
    "ParticleFilterConfig": "dbmm_rl.reference_filters",
    "systematic_resample": "dbmm_rl.reference_filters",
    "UniformRandomPolicy": "dbmm_rl.policies",
    "EpsilonDoNothingPolicy": "dbmm_rl.policies",
    # data
    "make_collector": "dbmm_rl.data",
    "make_replay_buffer": "dbmm_rl.data",
    "trajectories_to_sequences": "dbmm_rl.data",
    "TrialReplayBuffer": "dbmm_rl.data",
    "SliceBatch": "dbmm_rl.data",
    # benchmarks, training loop, configuration, checkpoints
    "BENCHMARKS": "dbmm_rl.benchmarks",
    "Benchmark": "dbmm_rl.benchmarks",
    "ReferenceFilter": "dbmm_rl.benchmarks",
    "run": "dbmm_rl.train",
    "evaluate": "dbmm_rl.train",
    "metric_columns": "dbmm_rl.train",
    "validate_config": "dbmm_rl.config",
    "ConfigError": "dbmm_rl.config",
    "TrainConfig": "dbmm_rl.config",
    "save_checkpoint": "dbmm_rl.checkpoint",
    "load_checkpoint": "dbmm_rl.checkpoint",
    "CheckpointError": "dbmm_rl.checkpoint",
    # offline records: load, fit, filter
    "load_model": "dbmm_rl.io",
    "save_model": "dbmm_rl.io",
    "Records": "dbmm_rl.records",
    "load_records": "dbmm_rl.records",
    "records_from_dataframe": "dbmm_rl.records",
    "filter_records": "dbmm_rl.records",
    # evaluation metrics
    **{name: "dbmm_rl.metrics" for name in (
        "paper_ce", "proper_ce", "kl_categorical", "align_states", "permute_belief",
        "multiclass_accuracy", "kl_gaussian", "mse", "gaussian_pit", "pit_ks",
        "reliability_bins", "gen_tv", "gen_w1", "MetricSuite", "DiscreteBeliefMetrics",
        "GaussianBeliefMetrics", "SimulatorMetric", "ObservationTV", "ObservationW1")},
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module 'dbmm_rl' has no attribute {name!r}") from None
    return getattr(importlib.import_module(module), name)


def __dir__():
    return sorted(set(globals()) | set(__all__))
