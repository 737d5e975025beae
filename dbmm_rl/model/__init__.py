"""The Deep Belief Markov Model: belief families, the networks T_ω, Q_ψ and κ, their
composition (:class:`DBMM`), its fast recursion, the ELBO (:class:`DBMMLoss`) and the
:class:`BeliefFilter` transform that puts the learned belief into any TorchRL env.

May import: :mod:`dbmm_rl.common`, :mod:`envs.inference`, :mod:`envs.distributions`.
"""
from dbmm_rl.common.lazy import lazy_exports

_EXPORTS = {
    **{name: "dbmm_rl.model.beliefs" for name in (
        "BELIEF_FAMILIES", "BeliefFamily", "CategoricalBelief", "GaussianBelief", "belief_family")},
    "MixtureGaussianBelief": "dbmm_rl.model.belief_mixture",
    **{name: "dbmm_rl.model.transition" for name in ("TransitionConfig", "make_transition")},
    **{name: "dbmm_rl.model.inference" for name in ("InferenceConfig", "make_inference", "KalmanInference")},
    **{name: "dbmm_rl.model.observation" for name in (
        "ObservationConfig", "make_observation", "OBS_FAMILIES", "OBS_MEANS", "ObservationFamily")},
    **{name: "dbmm_rl.model.dbmm" for name in ("DBMM", "build_dbmm", "ARCHITECTURES")},
    **{name: "dbmm_rl.model.loss" for name in ("DBMMLoss", "elbo_terms")},
    **{name: "dbmm_rl.model.filter" for name in ("BeliefFilter", "BeliefFilterKeys")},
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
