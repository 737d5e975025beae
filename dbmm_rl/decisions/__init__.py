"""Decisions from beliefs: the point-based POMDP solver (``dbmm-solve``), TorchRL PPO/DQN on
beliefs (``dbmm-rl``), a fitted DBMM as a TorchRL simulator and heuristic maintenance policies.

May import every other ``dbmm_rl`` package and :mod:`envs`.
"""
from dbmm_rl.common.lazy import lazy_exports

_EXPORTS = {
    **{name: "dbmm_rl.decisions.solver" for name in (
        "POMDPArrays", "PBVIConfig", "Solution", "pomdp_arrays", "solve_pomdp", "AlphaVectorPolicy")},
    **{name: "dbmm_rl.decisions.rl" for name in ("RLConfig", "load_policy")},
    "LearnedPOMDPEnv": "dbmm_rl.decisions.learned_env",
    **{name: "dbmm_rl.decisions.heuristics" for name in ("ConstantPolicy", "PeriodicPolicy", "ThresholdPolicy")},
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
