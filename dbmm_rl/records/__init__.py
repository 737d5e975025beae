"""Your own records instead of a simulator: the tabular format and its checks, saving and
loading fitted models, ``dbmm-fit`` (fit a DBMM to records) and ``dbmm-filter`` (beliefs of a
fitted model on records).

May import: :mod:`dbmm_rl.common`, :mod:`dbmm_rl.model`, :mod:`dbmm_rl.benchmarks`,
:mod:`dbmm_rl.training`, :mod:`envs`.
"""
from dbmm_rl.common.lazy import lazy_exports

_EXPORTS = {
    **{name: "dbmm_rl.records.format" for name in (
        "Records", "load_records", "records_from_dataframe", "filter_records", "read_table", "write_table")},
    **{name: "dbmm_rl.records.io" for name in ("load_model", "save_model")},
    "smooth_records": "dbmm_rl.records.smoothing",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
