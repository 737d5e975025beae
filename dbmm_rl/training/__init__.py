"""The online trainer (the paper's Algorithm 1) and what it is made of: behaviour policies,
collectors and replay buffers, the Hydra config schema and builders, the basin search,
populations of restarts, weight averaging, run figures and the ``dbmm-train`` app.

May import: :mod:`dbmm_rl.common`, :mod:`dbmm_rl.model`, :mod:`dbmm_rl.benchmarks`, :mod:`envs`.
"""
from dbmm_rl.common.lazy import lazy_exports

_EXPORTS = {
    **{name: "dbmm_rl.training.train" for name in ("run", "evaluate", "metric_columns")},
    **{name: "dbmm_rl.training.config" for name in ("validate_config", "ConfigError", "TrainConfig")},
    **{name: "dbmm_rl.training.data" for name in (
        "make_collector", "make_replay_buffer", "trajectories_to_sequences", "TrialReplayBuffer", "SliceBatch")},
    **{name: "dbmm_rl.training.policies" for name in ("UniformRandomPolicy", "EpsilonDoNothingPolicy")},
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
