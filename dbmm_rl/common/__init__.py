"""What every part of dbmm-rl shares: atomic files and checkpoints, RNG capture, lazy exports,
the user-error class, the config schema checks, the command-line apps' entry point and their
allocator settings.

May import: the standard library, numpy and torch; Hydra and OmegaConf (in ``config`` and
``app`` only); no other ``dbmm_rl`` package, no ``envs``.
"""
from dbmm_rl.common.lazy import lazy_exports

_EXPORTS = {name: "dbmm_rl.common.checkpoint" for name in (
    "CheckpointError", "save_checkpoint", "load_checkpoint", "capture_rng_state", "restore_rng_state",
    "atomic_write_bytes", "atomic_write_text", "atomic_torch_save")}
_EXPORTS["keep_freed_memory"] = "dbmm_rl.common.memory"
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
