"""Logged trials as tables: the record format, its loader, and filtering of new records.

Record format (CSV or Parquet; one row per step)::

    trial,t,action,observation[,reward]          # or observation_0, observation_1, ... (a vector)
    bridge-7,0,0,2
    bridge-7,1,3,           <- empty observation: no inspection at this step (missing)
    bridge-7,2,,1           <- the trial's last row: no action

- ``trial``: any id (kept as text from CSV, as stored in Parquet); ``t``: integers
  ``0..L-1``, contiguous within a trial (rows may come in any order; trials may differ in length).
- ``action``: the action taken after o_t; empty only on a trial's last row. Discrete actions
  are integers ``0..n_actions-1``, continuous ones floats (one column: action dimension 1).
- ``observation`` (one value) or ``observation_0..observation_{D-1}`` (a float vector):
  discrete observations are integers ``0..n_observations-1``, continuous ones floats. An empty
  cell means the observation is *missing* at that step (for a vector: every component empty).
- ``reward`` (optional): the reward received for that step's action.
- One series: without a ``trial`` column the file is one trial; without an ``action`` column
  there is one action (``n_actions = 1``, never a choice), e.g. ``t,observation``.

Whether actions/observations are discrete, and ``n_actions``/``n_observations``, are declared
or inferred (integers everywhere → discrete, count = largest value + 1); inferred values are
logged, and recorded on the :class:`Records`.

Loading gives :class:`Records`: ``data`` is the ``[B, L]`` sequence TensorDict of
:class:`~dbmm_rl.model.loss.DBMMLoss` (``observation``, ``action``, ``mask`` False on padding) plus
``observed`` (bool ``[B, L]``, False where the observation is missing; there the observation is a
placeholder: 0 for categorical, NaN for float observations) and ``reward`` (float ``[B, L]``,
NaN where empty) when the file has it. Bad records raise ``ValueError`` naming the file, the
row (line, trial, t) and the column; nothing is returned half-built.

:func:`filter_records` runs a trained DBMM over records and returns one row per (trial, t):
the filtered belief after o_t (the prior where o_t is missing) and the one-step predictive
log-likelihood ``log p(o_t | o_<t, a_<t)`` (NaN where o_t is missing).
"""
from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor

from dbmm_rl.common.errors import UserError, plain

__all__ = ["Records", "load_records", "model_input", "records_from_dataframe", "read_table", "filter_records",
           "model_load_kwargs", "records_for_model", "write_table", "SPACE_KINDS"]

log = logging.getLogger(__name__)

SPACE_KINDS = ("auto", "discrete", "continuous")
_VECTOR = re.compile(r"^observation_(\d+)$")


@dataclass
class Records:
    """Loaded trials.

    Attributes:
        data: ``TensorDict[B, L]`` with ``observation`` (int64 ``[B, L]`` or float32
            ``[B, L, D]``), ``action`` (int64 ``[B, L]`` or float32 ``[B, L, 1]``), ``mask``,
            ``observed`` (bool ``[B, L]``) and optionally ``reward`` (float32 ``[B, L]``).
        trials: the B trial ids, in order of first appearance in the file.
        lengths: int64 ``[B]`` steps per trial.
        discrete_actions, discrete_observations: the spaces' kinds.
        n_actions, n_observations: category counts (None for continuous spaces).
        obs_dim: observation dimension (1 for a discrete observation).
        inferred: which of kinds/counts were inferred rather than declared (and ``trial`` /
            ``actions`` when the file has no such column: one trial / one action).
        source: the file (or ``"<DataFrame>"``).
        warnings: doubts about inferred spaces (a category seen in only a few rows, levels
            never seen), each saying how to declare the spaces; also logged.
    """

    data: TensorDict
    trials: list
    lengths: Tensor
    discrete_actions: bool
    discrete_observations: bool
    n_actions: int | None
    n_observations: int | None
    obs_dim: int
    inferred: dict = field(default_factory=dict)
    source: str = "<DataFrame>"
    warnings: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.trials)

    @property
    def n_steps(self) -> int:
        return int(self.lengths.sum())

    def dbmm_spaces(self) -> dict[str, Any]:
        """The space arguments of :func:`dbmm_rl.build_dbmm` for these records."""
        out: dict[str, Any] = {}
        if self.discrete_actions:
            out["n_actions"] = self.n_actions
        else:
            out["action_dim"] = 1
        if self.discrete_observations:
            out["n_observations"] = self.n_observations
        else:
            out["obs_dim"] = self.obs_dim
        return out

    def subset(self, index: Tensor | Iterable[int]) -> Records:
        """The trials at ``index`` (a new :class:`Records`; padding trimmed to the longest)."""
        index = torch.as_tensor(list(index) if not isinstance(index, Tensor) else index, dtype=torch.long)
        lengths = self.lengths[index]
        length = int(lengths.max()) if len(index) else 0
        data = self.data[index][:, :length].clone()
        return Records(data, [self.trials[i] for i in index.tolist()], lengths, self.discrete_actions,
                       self.discrete_observations, self.n_actions, self.n_observations, self.obs_dim,
                       dict(self.inferred), self.source, list(self.warnings))

    def split(self, validation: float = 0.2, seed: int = 0) -> tuple[Records, Records]:
        """Seeded split by trial into (training, validation); validation gets
        ``round(validation · B)`` trials (at least 1 of each when ``0 < validation < 1``)."""
        if not 0.0 <= validation < 1.0:
            raise UserError(f"validation: expected a fraction in [0, 1), got {validation!r}")
        n = len(self)
        n_val = int(round(validation * n))
        if validation > 0:
            n_val = min(max(n_val, 1), n - 1)
        if n - n_val < 1:
            raise UserError(f"split: {n} trials cannot be split into training and validation")
        order = torch.randperm(n, generator=torch.Generator().manual_seed(int(seed)))
        val, train = order[:n_val].sort().values, order[n_val:].sort().values
        return self.subset(train), self.subset(val)

    def loss_input(self) -> TensorDict:
        """The keys :class:`~dbmm_rl.model.loss.DBMMLoss` reads: :func:`model_input` of ``data``."""
        return model_input(self.data)

    def to_replay_buffer(self, buffer=None, **kwargs):
        """Put the trials into a :class:`~dbmm_rl.training.data.TrialReplayBuffer` (a new one unless given).

        The buffer validates real steps for finite values; :meth:`loss_input` has stored the float
        placeholders of missing observations as 0 (``observed`` says they are not observations).

        >>> import pandas as pd
        >>> rec = records_from_dataframe(pd.DataFrame({"trial": [0, 0, 1, 1, 2, 2], "t": [0, 1] * 3,
        ...                                            "action": [0, 1] * 3, "observation": [0, 1, 1, 2, 0, 0]}))
        >>> rec.trials, rec.data.batch_size, rec.n_observations
        ([0, 1, 2], torch.Size([3, 2]), 3)
        >>> train, val = rec.split(1 / 3, seed=0)  # by trial
        >>> train.trials, val.trials
        ([0, 1], [2])
        >>> buffer = train.to_replay_buffer()
        >>> len(buffer), buffer.sample(2)["observation"].shape
        (2, torch.Size([2, 2]))
        """
        from dbmm_rl.training.data import make_replay_buffer

        data = self.loss_input()
        if buffer is None:
            buffer = make_replay_buffer(max(len(self), 1), **kwargs)
        buffer.extend(data)
        return buffer


def model_input(data: TensorDict) -> TensorDict:
    """Records' ``[B, L]`` data as a model reads it: without ``reward``, the NaN placeholders of
    missing float observations replaced by 0 (a new TensorDict; ``data`` is not changed).

    The placeholder is never read as an observation (``observed`` is False there); 0 only keeps
    the tensors finite for the networks, the replay buffer's checks and gradients.

    >>> from tensordict import TensorDict
    >>> data = TensorDict({"observation": torch.tensor([[[0.5], [float("nan")]]]), "reward": torch.zeros(1, 2)},
    ...                   batch_size=[1, 2])
    >>> model_input(data)["observation"].flatten().tolist(), "reward" in model_input(data).keys()
    ([0.5, 0.0], False)
    """
    out = data.exclude("reward")
    obs = out["observation"]
    if obs.is_floating_point():
        out["observation"] = torch.where(torch.isnan(obs), torch.zeros_like(obs), obs)  # inf stays inf
    return out


# ---------------------------------------------------------------------------------- reading
def read_table(path: str | os.PathLike):
    """Read a CSV or Parquet file into a DataFrame, without silent coercion.

    CSV: only an empty cell is missing (``NA``, ``null``, … stay text, so they are reported as
    non-numeric cells); ``trial`` is read as text.
    """
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise UserError(f"records file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        elif suffix in (".csv", ".txt", ""):
            df = pd.read_csv(path, keep_default_na=False, na_values=[""], dtype={"trial": str},
                             skipinitialspace=True)
        else:
            raise UserError(f"records file {str(path)!r}: unknown format {suffix!r}; expected .csv or .parquet")
    except pd.errors.EmptyDataError:
        raise UserError(f"records file {str(path)!r} is empty (expected a header trial,t,action,observation "
                        "and one row per step)") from None
    except (pd.errors.ParserError, OSError) as err:
        raise UserError(f"records file {str(path)!r} could not be read: {err}") from None
    except ImportError as err:  # pragma: no cover - pyarrow is a dependency
        raise UserError(f"records file {str(path)!r}: reading Parquet needs pyarrow ({err})") from None
    return df


def load_records(path: str | os.PathLike, *, actions: str = "auto", observations: str = "auto",
                 n_actions: int | None = None, n_observations: int | None = None) -> Records:
    """Load a records file (CSV or Parquet) into :class:`Records`.

    Args:
        path: the file.
        actions, observations: ``"auto"`` (integers everywhere → discrete), ``"discrete"`` or
            ``"continuous"``. A vector observation is always continuous.
        n_actions, n_observations: declared category counts (None: inferred and logged).

    Raises:
        ValueError: naming file, row and column: an empty file, missing columns, a non-numeric
            cell, non-contiguous or duplicate ``t``, an empty/NaN action before a trial's last
            row, an action or observation outside the declared range, a partly missing vector.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "r.csv"
    >>> _ = p.write_text("trial,t,action,observation\\na,0,1,0\\na,1,0,\\na,2,,2\\nb,0,,1\\n")
    >>> r = load_records(p, n_actions=2, n_observations=3)
    >>> r.trials, r.lengths.tolist(), r.data["observed"].tolist()
    (['a', 'b'], [3, 1], [[True, False, True], [True, False, False]])
    """
    return records_from_dataframe(read_table(path), source=str(path), actions=actions, observations=observations,
                                  n_actions=n_actions, n_observations=n_observations)


class _Where:
    """Names a row of the source: ``line`` for CSV (header = line 1), ``row`` otherwise."""

    def __init__(self, source: str, trial, t, csv: bool):
        self.source, self.trial, self.t, self.csv = source, trial, t, csv

    def __call__(self, i: int, column: str) -> str:
        place = f"line {i + 2}" if self.csv else f"row {i}"
        t = self.t[i]
        t_text = "?" if t is None or (isinstance(t, float) and math.isnan(t)) else (
            int(t) if float(t).is_integer() else t)
        return f"records {self.source!r}, {place} (trial {plain(self.trial[i])}, t={t_text}), column {column!r}"


def _numeric(df, column: str, where: _Where) -> np.ndarray:
    """Column as float64 with NaN for empty cells; a non-numeric or infinite cell raises."""
    import pandas as pd

    series = df[column]
    if pd.api.types.is_bool_dtype(series):
        raise UserError(f"{where(0, column)}: boolean column, expected numbers")
    if pd.api.types.is_numeric_dtype(series):
        values = series.to_numpy(dtype=np.float64, na_value=np.nan)
    else:
        values = pd.to_numeric(series, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
        text = series.astype("string").str.strip().fillna("")
        bad = np.isnan(values) & ~text.isin(["", "nan", "NaN"]).to_numpy()
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise UserError(f"{where(i, column)}: {plain(series.iloc[i])} is not a number")
    inf = np.isinf(values)
    if inf.any():
        i = int(np.flatnonzero(inf)[0])
        raise UserError(f"{where(i, column)}: {plain(values[i])} is not finite")
    return values


def _is_integral(values: np.ndarray) -> bool:
    finite = values[~np.isnan(values)]
    return bool(np.all(finite == np.round(finite)))


def _kind(name: str, declared: str, values: np.ndarray, count: int | None, inferred: dict) -> bool:
    if declared not in SPACE_KINDS:
        raise UserError(f"{name}: expected one of {SPACE_KINDS}, got {declared!r}")
    if declared == "auto":
        discrete = count is not None or _is_integral(values)
        if count is None:
            inferred[name] = "discrete" if discrete else "continuous"
        return discrete
    if declared == "continuous" and count is not None:
        raise UserError(f"n_{name}: given ({count}) for continuous {name}")
    return declared == "discrete"


RARE_ROWS = 5  # an inferred category seen in fewer rows than this (in >= 100 rows) is reported


def _categories(values: np.ndarray, rows: np.ndarray, column: str, count: int | None, where: _Where,
                name: str, inferred: dict, warnings: list | None = None) -> int:
    """Check integer categories ``0..count-1`` (inferring ``count``); returns the count.

    An inferred count comes with ``warnings`` (appended) when a level is seen in fewer than
    ``RARE_ROWS`` rows or a level below the largest is never seen: one stray cell would
    otherwise silently become a new category."""
    present = ~np.isnan(values)
    nonint = present & (values != np.round(values))
    if nonint.any():
        i = int(np.flatnonzero(nonint)[0])
        raise UserError(f"{where(rows[i], column)}: {plain(values[i])} is not an integer category "
                         f"(discrete {name}: 0..n-1)")
    if count is not None:
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise UserError(f"n_{name}: expected a positive int, got {count!r}")
        out = present & ((values < 0) | (values >= count))
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise UserError(f"{where(rows[i], column)}: {int(values[i])} is outside the declared range "
                             f"0..{count - 1} (n_{name}={count})")
        return count
    neg = present & (values < 0)
    if neg.any():
        i = int(np.flatnonzero(neg)[0])
        raise UserError(f"{where(rows[i], column)}: {int(values[i])} is negative; discrete {name} are 0..n-1")
    count = int(np.nanmax(values)) + 1 if present.any() else 1
    inferred[f"n_{name}"] = count
    if warnings is not None and present.any():
        seen = np.bincount(values[present].astype(np.int64), minlength=count)
        unseen = np.flatnonzero(seen == 0).tolist()
        rare = [c for c in np.flatnonzero((seen > 0) & (seen < RARE_ROWS)).tolist()] if present.sum() >= 100 else []
        if unseen or rare:
            parts = []
            for c in rare:
                first = int(np.flatnonzero(present & (values == c))[0])
                parts.append(f"{name[:-1]} {c} is seen in {int(seen[c])} row(s) only (first at "
                             f"{where(rows[first], column)})")
            if unseen:
                parts.append(f"{name[:-1]} level(s) {', '.join(map(str, unseen))} never appear")
            warnings.append(f"records {where.source!r}: n_{name}={count} was inferred from the largest value, but "
                            + "; ".join(parts) + f". If the {name} are 0..N-1, declare them: n_{name}=N "
                            f"(dbmm-fit and load_records take n_{name} and {name}=discrete); a stray value is "
                            "better corrected in the file.")
    return count


def records_from_dataframe(df, *, source: str = "<DataFrame>", actions: str = "auto", observations: str = "auto",
                           n_actions: int | None = None, n_observations: int | None = None,
                           csv: bool | None = None) -> Records:
    """:func:`load_records` on a DataFrame (same format, same checks).

    >>> import pandas as pd
    >>> df = pd.DataFrame({"trial": [1, 1, 2, 2], "t": [1, 0, 0, 1], "action": [None, 0.5, 0.1, None],
    ...                    "observation": [0.3, None, 1.2, -0.4]})
    >>> r = records_from_dataframe(df)
    >>> r.discrete_actions, r.discrete_observations, r.data["action"].shape, r.data["observed"].tolist()
    (False, False, torch.Size([2, 2, 1]), [[False, True], [True, True]])
    """
    import pandas as pd

    csv = source.lower().endswith((".csv", ".txt")) if csv is None else csv
    if len(df.columns) == 0 or len(df) == 0:
        raise UserError(f"records {source!r} is empty (no rows); expected one row per step")
    columns = [str(c) for c in df.columns]
    df = df.copy()
    df.columns = columns
    vector_cols = sorted((c for c in columns if _VECTOR.match(c)), key=lambda c: int(_VECTOR.match(c).group(1)))
    inferred: dict = {}
    # One series: no 'trial' column means one trial; no 'action' column, one action (never taken).
    if "trial" not in columns:
        df["trial"] = "0"
        columns.append("trial")
        inferred["trial"] = "one trial (no 'trial' column)"
    if "action" not in columns and "t" in columns:
        if actions == "continuous" or (n_actions is not None and n_actions != 1):
            raise UserError(f"records {source!r}: no 'action' column, but actions={actions!r}, "
                             f"n_actions={n_actions!r} were declared (without the column: one discrete action)")
        last = df.groupby("trial", sort=False)["t"].transform("max")
        df["action"] = np.where(pd.to_numeric(df["t"], errors="coerce") == pd.to_numeric(last, errors="coerce"),
                                np.nan, 0.0)
        columns.append("action")
        inferred["actions"] = "one action (no 'action' column)"
        actions, n_actions = "discrete", 1
    required = ["trial", "t", "action"]
    missing = [c for c in required if c not in columns]
    if "observation" not in columns and not vector_cols:
        missing.append("observation (or observation_0, observation_1, ...)")
    if missing:
        raise UserError(f"records {source!r}: missing column(s) {', '.join(missing)}; found {columns}")
    if "observation" in columns and vector_cols:
        raise UserError(f"records {source!r}: both 'observation' and {vector_cols} columns; use one form")
    if vector_cols:
        expected = [f"observation_{i}" for i in range(len(vector_cols))]
        if vector_cols != expected:
            raise UserError(f"records {source!r}: vector observation columns {vector_cols}, expected {expected}")
    trial_raw = df["trial"]
    if trial_raw.isna().any():
        i = int(np.flatnonzero(trial_raw.isna().to_numpy())[0])
        raise UserError(f"records {source!r}, {'line ' + str(i + 2) if csv else 'row ' + str(i)}, column 'trial': "
                        "empty trial id")
    trial_values = trial_raw.tolist()
    t_raw = df["t"].tolist()
    where = _Where(source, trial_values, [None] * len(df), csv)
    t = _numeric(df, "t", where)
    where.t = t.tolist()
    bad_t = np.isnan(t) | (t != np.round(t))
    if bad_t.any():
        i = int(np.flatnonzero(bad_t)[0])
        raise UserError(f"{where(i, 't')}: {plain(t_raw[i])} is not an integer step index")
    codes, uniques = pd.factorize(trial_raw, sort=False)
    order = np.lexsort((t, codes))  # by trial (first appearance), then t
    sc, st = codes[order], t[order].astype(np.int64)
    start = np.r_[True, sc[1:] != sc[:-1]]
    group_start = np.maximum.accumulate(np.where(start, np.arange(len(sc)), 0))
    position = np.arange(len(sc)) - group_start
    dup = ~start & (st == np.r_[-1, st[:-1]])
    if dup.any():
        j = int(np.flatnonzero(dup)[0])
        raise UserError(f"{where(int(order[j]), 't')}: duplicate t={st[j]} in trial {plain(trial_values[order[j]])}")
    gap = st != position
    if gap.any():
        j = int(np.flatnonzero(gap)[0])
        raise UserError(f"{where(int(order[j]), 't')}: t is not contiguous in trial {plain(trial_values[order[j]])}: "
                         f"expected t={position[j]}, got t={st[j]} (steps run 0..L-1)")
    n_trials = len(uniques)
    lengths = np.bincount(sc, minlength=n_trials)
    length = int(lengths.max())
    is_last = np.r_[sc[1:] != sc[:-1], True]

    warnings: list[str] = []
    # actions
    act = _numeric(df, "action", where)[order]
    empty_act = np.isnan(act) & ~is_last
    if empty_act.any():
        j = int(np.flatnonzero(empty_act)[0])
        raise UserError(f"{where(int(order[j]), 'action')}: empty/NaN action before the trial's last row "
                        "(only the last row of a trial may have no action)")
    act_used = np.where(is_last, np.nan, act)  # the last row's action is never used
    discrete_actions = _kind("actions", actions, act_used, n_actions, inferred)
    if discrete_actions:
        n_actions = _categories(act_used, order, "action", n_actions, where, "actions", inferred, warnings)
    # observations
    obs_cols = vector_cols or ["observation"]
    obs = np.stack([_numeric(df, c, where)[order] for c in obs_cols], -1)  # [N, D]
    empty = np.isnan(obs)
    partial = empty.any(-1) & ~empty.all(-1)
    if partial.any():
        j = int(np.flatnonzero(partial)[0])
        col = obs_cols[int(np.flatnonzero(empty[j])[0])]
        raise UserError(f"{where(int(order[j]), col)}: partly missing vector observation (leave every "
                        "component empty for a missing observation)")
    observed_flat = ~empty.all(-1)
    if vector_cols:
        if observations == "discrete":
            raise UserError(f"observations: 'discrete' needs a single 'observation' column, records {source!r} "
                            f"have {len(vector_cols)} components")
        discrete_obs = False
        if n_observations is not None:
            raise UserError(f"n_observations: given ({n_observations}) for vector (continuous) observations")
    else:
        discrete_obs = _kind("observations", observations, obs[:, 0], n_observations, inferred)
    if discrete_obs:
        n_observations = _categories(obs[:, 0], order, obs_cols[0], n_observations, where, "observations", inferred,
                                     warnings)
    reward = _numeric(df, "reward", where)[order] if "reward" in columns else None

    # scatter into [B, L]
    b_idx, t_idx = sc, st
    mask = np.zeros((n_trials, length), bool)
    mask[b_idx, t_idx] = True
    observed = np.zeros((n_trials, length), bool)
    observed[b_idx, t_idx] = observed_flat
    out: dict[str, Tensor] = {"mask": torch.from_numpy(mask), "observed": torch.from_numpy(observed)}
    if discrete_actions:
        a = np.zeros((n_trials, length), np.int64)
        a[b_idx, t_idx] = np.nan_to_num(act_used, nan=0.0).astype(np.int64)
        out["action"] = torch.from_numpy(a)
    else:
        a = np.zeros((n_trials, length, 1), np.float32)
        a[b_idx, t_idx, 0] = np.nan_to_num(act_used, nan=0.0)
        out["action"] = torch.from_numpy(a)
    if discrete_obs:
        o = np.zeros((n_trials, length), np.int64)
        o[b_idx, t_idx] = np.nan_to_num(obs[:, 0], nan=0.0).astype(np.int64)
    else:
        o = np.zeros((n_trials, length, len(obs_cols)), np.float32)
        o[b_idx, t_idx] = obs  # NaN where missing (placeholder, never read)
    out["observation"] = torch.from_numpy(o)
    if reward is not None:
        r = np.full((n_trials, length), np.nan, np.float32)
        r[b_idx, t_idx] = reward
        out["reward"] = torch.from_numpy(r)
    data = TensorDict(out, batch_size=[n_trials, length])
    trials = [trial_values[i] for i in order[start]]
    if inferred:
        log.info("records %s: inferred %s (declare them to override)", source,
                 ", ".join(f"{k}={v}" for k, v in inferred.items()))
    for text in warnings:
        log.warning("%s", text)
    return Records(data, trials, torch.from_numpy(lengths.astype(np.int64)), discrete_actions, discrete_obs,
                   n_actions if discrete_actions else None, n_observations if discrete_obs else None,
                   len(obs_cols), inferred, source, warnings)


# ---------------------------------------------------------------------------------- writing
def _csv_bytes(df) -> bytes:
    """CSV with empty cells for NaN/NA: Arrow's writer (about 10x faster than ``DataFrame.to_csv``
    on a million rows), pandas' for columns Arrow cannot type (e.g. mixed-type ids)."""
    import pyarrow as pa
    from pyarrow import csv as pacsv

    try:
        table = pa.Table.from_pandas(df, preserve_index=False)  # NaN -> null -> empty cell
        out = pa.BufferOutputStream()
        # Unquoted cells; Arrow refuses a value that would need quotes (then pandas quotes it).
        pacsv.write_csv(table, out, pacsv.WriteOptions(quoting_style="none"))
        return out.getvalue().to_pybytes()
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return df.to_csv(index=False, na_rep="").encode("utf-8")


def write_table(df, path: str | os.PathLike) -> Path:
    """Write a DataFrame as CSV or Parquet (by suffix) atomically
    (:func:`dbmm_rl.common.checkpoint.atomic_write_bytes`: a reader sees the old file or the new one)."""
    import io

    from dbmm_rl.common.checkpoint import atomic_write_bytes

    path = Path(path)
    if path.suffix.lower() in (".parquet", ".pq"):
        buffer = io.BytesIO()
        df.to_parquet(buffer, index=False)
        data = buffer.getvalue()
    else:
        data = _csv_bytes(df)
    atomic_write_bytes(path, data)
    return path


def records_to_dataframe(data: TensorDict, trials: list | None = None):
    """The inverse of :func:`records_from_dataframe` for a ``[B, L]`` TensorDict (``observation``,
    ``action``, ``mask``, optional ``observed``/``reward``): one row per real step."""
    import pandas as pd

    mask = data["mask"].numpy()
    b, t = np.nonzero(mask)
    trials = list(range(mask.shape[0])) if trials is None else list(trials)
    lengths = mask.sum(1)
    last = t == lengths[b] - 1
    cols: dict[str, Any] = {"trial": np.asarray(trials, dtype=object)[b], "t": t}
    act = data["action"].numpy()
    if act.ndim == 3:
        act = act[..., 0]
    a = act[b, t]
    if np.issubdtype(a.dtype, np.integer):
        cols["action"] = pd.array(np.where(last, 0, a), dtype="Int64")
        cols["action"][last] = pd.NA
    else:
        cols["action"] = np.where(last, np.nan, a.astype(np.float64))
    obs = data["observation"].numpy()
    observed = data["observed"].numpy()[b, t] if "observed" in data.keys() else np.ones(len(b), bool)
    if obs.ndim == 2:
        o = obs[b, t]
        if np.issubdtype(o.dtype, np.integer):
            cols["observation"] = pd.array(o, dtype="Int64")
            cols["observation"][~observed] = pd.NA
        else:
            cols["observation"] = np.where(observed, o.astype(np.float64), np.nan)
    else:
        for i in range(obs.shape[-1]):
            cols[f"observation_{i}"] = np.where(observed, obs[b, t, i].astype(np.float64), np.nan)
    if "reward" in data.keys():
        cols["reward"] = data["reward"].numpy()[b, t].astype(np.float64)
    return pd.DataFrame(cols)


# ---------------------------------------------------------------------------------- filtering
def _supports_observed(dbmm) -> bool:
    import inspect

    return "observed" in inspect.signature(dbmm.filter).parameters


def _filter_batch(dbmm, data: TensorDict, n_samples: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Filtered beliefs ``[B, L, P]`` (posterior; prior where missing) and predictive log-lik ``[B, L]``."""
    obs, act, mask, observed = data["observation"], data["action"], data["mask"], data["observed"]
    missing_any = bool((mask & ~observed).any())
    kwargs = {}
    if _supports_observed(dbmm):
        kwargs["observed"] = observed
    elif missing_any:
        raise UserError("records have missing observations, but this DBMM's filter has no 'observed' argument")
    if obs.is_floating_point():
        nan = torch.isnan(obs)
        if nan.any():
            obs = torch.where(nan, torch.zeros_like(obs), obs)
    out = dbmm.filter(obs, act, mask=mask, **kwargs)
    prior, post = out["prior_belief"], out["posterior_belief"]
    belief = torch.where(observed.unsqueeze(-1), post, prior)
    if dbmm.categorical:
        loglik = torch.logsumexp(out["log_prior_belief"] + out["obs_loglik"], -1)
    else:
        # log ∫ N(s; prior) κ(o | s) ds by Monte Carlo with common seeded draws.
        # Draws in chunks of 4: κ's network on [draws, B, L, hidden] at once would need GBs.
        fam = dbmm.family
        parts = []
        for lo in range(0, n_samples, 4):
            n = min(4, n_samples - lo)
            states = fam.rsample(prior.unsqueeze(0).expand(n, *prior.shape), generator)
            parts.append(torch.logsumexp(dbmm.kappa.loglik(obs.unsqueeze(0).expand(n, *obs.shape), states), 0))
        loglik = torch.logsumexp(torch.stack(parts), 0) - math.log(n_samples)
    loglik = torch.where(observed & mask, loglik, torch.full_like(loglik, float("nan")))
    return belief, loglik


def model_load_kwargs(dbmm, **given) -> dict:
    """The loader's space keywords for records read against ``dbmm`` (its discrete or continuous
    actions and observations and their counts), where ``given`` does not set them."""
    kw = dict(given)
    kinds = dbmm.spaces()
    kw.setdefault("actions", "discrete" if kinds.get("n_actions") is not None else "continuous")
    kw.setdefault("observations", "discrete" if kinds.get("n_observations") is not None else "continuous")
    if kw["actions"] == "discrete":
        kw.setdefault("n_actions", kinds["n_actions"])
    if kw["observations"] == "discrete":
        kw.setdefault("n_observations", kinds["n_observations"])
    return kw


def records_for_model(dbmm, records, **load_kwargs) -> Records:
    """``records`` (:class:`Records` or a DataFrame, read with :func:`model_load_kwargs`), checked
    against ``dbmm``'s spaces (:func:`check_compatible`)."""
    if not isinstance(records, Records):
        records = records_from_dataframe(records, **model_load_kwargs(dbmm, **load_kwargs))
    check_compatible(dbmm, records)
    return records


@torch.no_grad()
def filter_records(dbmm, records: Records | Any, *, batch_size: int = 512, n_samples: int = 64,
                   seed: int = 0, **load_kwargs):
    """Filter records with a trained DBMM: one row per (trial, t).

    Args:
        dbmm: the model (e.g. :func:`dbmm_rl.load_model`).
        records: :class:`Records`, or a DataFrame in the record format (read with
            :func:`records_from_dataframe`; ``load_kwargs`` go there; the model's spaces are
            declared from the model).
        batch_size: trials per filter call (512: the filter's per-step arrays stay in cache;
            measured 10x less CPU than 2048 per trial).
        n_samples: Monte-Carlo draws for a Gaussian belief's predictive log-likelihood.

    Returns:
        a DataFrame ``trial, t, b_0..b_{K-1}`` (categorical beliefs, in the order of
        ``dbmm.meta["state_order"]`` when the model has one, as ``dbmm-fit`` models do) or
        ``mean_i, std_i`` (Gaussian), and ``predictive_loglik`` (NaN where the observation is missing).

    >>> import pandas as pd
    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> m = build_dbmm(belief="categorical", n_states=2, n_actions=2, observation="categorical",
    ...                n_observations=3, architecture="bayes_kappa", hidden=4)
    >>> df = pd.DataFrame({"trial": ["x", "x", "x"], "t": [0, 1, 2], "action": [0, 1, None],
    ...                    "observation": [2, 0, 1]})
    >>> out = filter_records(m, df)
    >>> list(out.columns), len(out)
    (['trial', 't', 'b_0', 'b_1', 'predictive_loglik'], 3)
    """
    import pandas as pd

    records = records_for_model(dbmm, records, **load_kwargs)
    generator = torch.Generator().manual_seed(int(seed))
    beliefs, logliks = [], []
    n = len(records)
    for lo in range(0, n, batch_size):
        belief, loglik = _filter_batch(dbmm, records.data[lo:lo + batch_size], n_samples, generator)
        beliefs.append(belief)
        logliks.append(loglik)
    belief = torch.cat(beliefs)
    loglik = torch.cat(logliks)
    mask = records.data["mask"].numpy()
    b, t = np.nonzero(mask)
    cols: dict[str, Any] = {"trial": np.asarray(records.trials, dtype=object)[b], "t": t}
    flat = belief.numpy()[b, t]
    if dbmm.categorical:
        # dbmm-fit saves the state order of learned_model.json (state 0 = most frequent initial
        # state); b_k follows it so the two files speak of the same states.
        order = (getattr(dbmm, "meta", None) or {}).get("state_order")
        if order is not None:
            if sorted(order) != list(range(flat.shape[-1])):
                raise UserError(f"model meta 'state_order' = {order!r} is not a permutation of "
                                f"0..{flat.shape[-1] - 1}")
            flat = flat[:, list(order)]
        for k in range(flat.shape[-1]):
            cols[f"b_{k}"] = flat[:, k]
    else:
        d = flat.shape[-1] // 2
        for i in range(d):
            cols[f"mean_{i}"] = flat[:, i]
            cols[f"std_{i}"] = flat[:, d + i]
    cols["predictive_loglik"] = loglik.numpy()[b, t]
    return pd.DataFrame(cols)


def check_compatible(dbmm, records: Records) -> None:
    """Raise ``ValueError`` if the records' spaces do not fit the model's."""
    spaces = dbmm.spaces()
    if records.discrete_actions != (spaces["n_actions"] is not None):
        raise UserError(f"records {records.source!r}: {'discrete' if records.discrete_actions else 'continuous'} "
                        "actions, the model expects "
                        f"{'discrete' if spaces['n_actions'] is not None else 'continuous'}")
    if records.discrete_actions and records.n_actions > spaces["n_actions"]:
        raise UserError(f"records {records.source!r}: n_actions={records.n_actions}, the model has "
                        f"{spaces['n_actions']}")
    if records.discrete_observations != (spaces["n_observations"] is not None):
        raise UserError(f"records {records.source!r}: "
                        f"{'discrete' if records.discrete_observations else 'continuous'} observations, the model "
                        f"expects {'discrete' if spaces['n_observations'] is not None else 'continuous'}")
    if records.discrete_observations and records.n_observations > spaces["n_observations"]:
        raise UserError(f"records {records.source!r}: n_observations={records.n_observations}, the model has "
                        f"{spaces['n_observations']}")
    if not records.discrete_observations and records.obs_dim != spaces["obs_dim"]:
        raise UserError(f"records {records.source!r}: observation dimension {records.obs_dim}, the model has "
                        f"{spaces['obs_dim']}")
