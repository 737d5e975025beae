"""What a DBMM is measured against: the benchmark registry (env, parameters, model kind,
known-model reference filters, metric suite per benchmark), the reference filters as TorchRL
transforms (exact Bayes, ensemble Kalman, particle filter) and the belief metrics.

May import: :mod:`dbmm_rl.common`, :mod:`dbmm_rl.model`, :mod:`envs`.
"""
from dbmm_rl.common.lazy import lazy_exports

_EXPORTS = {
    **{name: "dbmm_rl.benchmarks.registry" for name in ("BENCHMARKS", "Benchmark", "ReferenceFilter", "get",
                                                        "register")},
    **{name: "dbmm_rl.benchmarks.reference_filters" for name in (
        "ExactBayesFilter", "EnsembleKalmanFilter", "ParticleFilter", "EnsembleKalmanFilterConfig",
        "ParticleFilterConfig", "systematic_resample")},
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
