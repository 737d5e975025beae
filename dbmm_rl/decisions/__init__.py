"""Decisions from beliefs: the point-based POMDP solver (``dbmm-solve``), TorchRL PPO/DQN on
beliefs (``dbmm-rl``), a fitted DBMM as a TorchRL simulator, heuristic maintenance policies and
the next action for every asset from a saved policy (``dbmm-decide``).

May import every other ``dbmm_rl`` package and :mod:`envs`.
"""
from dbmm_rl.common.lazy import lazy_exports

_EXPORTS = {
    **{name: "dbmm_rl.decisions.solver" for name in (
        "POMDPArrays", "PBVIConfig", "Solution", "pomdp_arrays", "solve_pomdp", "AlphaVectorPolicy")},
    "RLConfig": "dbmm_rl.decisions.rl",
    **{name: "dbmm_rl.decisions.policy" for name in ("Policy", "load_policy", "recommend")},
    "LearnedPOMDPEnv": "dbmm_rl.decisions.learned_env",
    **{name: "dbmm_rl.decisions.heuristics" for name in ("ConstantPolicy", "PeriodicPolicy", "ThresholdPolicy")},
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
