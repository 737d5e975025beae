"""Pictures of records: one figure per trial with the belief over time (stacked areas, in the
state order of ``learned_model.json``), the smoothed belief and the Viterbi path when present, and
the observations, missing steps and actions below (``dbmm-filter ... plot=N``).

The figures are drawn from the table ``dbmm-filter`` writes (its ``b_k``, ``smoothed_k`` and
``viterbi`` columns) and the records themselves, so a picture shows exactly the numbers of the file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dbmm_rl.common.errors import UserError

__all__ = ["select_trials", "plot_trials", "plot_dir"]


def plot_dir(out: str | Path) -> Path:
    """Where the figures of ``out=beliefs.csv`` go: ``beliefs_plots/`` beside it."""
    out = Path(out)
    return out.with_name(out.stem + "_plots")


def select_trials(plot: Any, trials: list) -> list:
    """The trials a ``plot`` setting names: an int N (the first N trials, in the records' order) or a
    list of trial ids (matched as text); 0, None or an empty list: none.

    >>> select_trials(2, ["a", "b", "c"]), select_trials(["c", 1], ["a", 1, "c"])
    (['a', 'b'], ['c', 1])
    """
    if plot is None or plot is False:
        return []
    if isinstance(plot, bool) or (isinstance(plot, (int, float)) and not float(plot).is_integer()):
        raise UserError(f"config key 'plot' = {plot!r}: expected a number of trials or a list of trial ids")
    if isinstance(plot, (int, float)):
        if plot < 0:
            raise UserError(f"config key 'plot' = {plot!r}: expected a number of trials >= 0 or a list of trial ids")
        return list(trials[: int(plot)])
    if isinstance(plot, str):
        plot = [plot]
    by_name = {str(t): t for t in trials}
    chosen = []
    for name in list(plot):
        if str(name) not in by_name:
            some = ", ".join(str(t) for t in trials[:5])
            raise UserError(f"config key 'plot': trial {name!r} is not in the records (trials: {some}"
                            f"{', ...' if len(trials) > 5 else ''})")
        chosen.append(by_name[str(name)])
    return chosen


def _columns(table, prefix: str) -> list[str]:
    cols = [c for c in table.columns if c.startswith(prefix) and c[len(prefix):].isdigit()]
    return sorted(cols, key=lambda c: int(c[len(prefix):]))


def plot_trials(table, records, trials: list, directory: str | Path) -> dict[Any, dict[str, np.ndarray]]:
    """Write ``directory/trial_<id>.png`` for every trial of ``trials``; return the arrays drawn.

    Args:
        table: ``dbmm-filter``'s DataFrame (``trial, t, b_k`` and optionally ``smoothed_k``,
            ``viterbi``); Gaussian beliefs (``mean_i, std_i``) are drawn as a mean line with a ±1 std band.
        records: the :class:`~dbmm_rl.records.format.Records` that were filtered.
        trials: trial ids (see :func:`select_trials`).
        directory: created if needed.

    Returns:
        ``{trial: {"t", "belief", "smoothed" (or absent), "viterbi" (or absent), "observation",
        "observed", "action", "path"}}``: per trial the arrays plotted (``belief [L, K]`` in the
        columns' order; ``observation`` NaN where missing; ``action`` NaN at the last step).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    from dbmm_rl.training.plots import save_figure

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    belief_cols, smooth_cols = _columns(table, "b_"), _columns(table, "smoothed_")
    mean_cols, std_cols = _columns(table, "mean_"), _columns(table, "std_")
    index = {str(t): i for i, t in enumerate(records.trials)}
    out: dict[Any, dict[str, np.ndarray]] = {}
    for trial in trials:
        i = index[str(trial)]
        rows = table[table["trial"].astype(str) == str(trial)].sort_values("t")
        length = int(records.data["mask"][i].sum())
        t = rows["t"].to_numpy()
        observed = records.data["observed"][i, :length].numpy()
        obs = records.data["observation"][i, :length].double().numpy()
        obs = obs if obs.ndim == 1 else obs[:, 0]
        obs = np.where(observed, obs, np.nan)
        act = records.data["action"][i, :length].double().numpy()
        act = (act if act.ndim == 1 else act[:, 0]).copy()
        act[-1] = np.nan  # the last row's action is not part of the trial
        arrays: dict[str, np.ndarray] = {"t": t, "observation": obs, "observed": observed, "action": act}
        panels = 2 + bool(smooth_cols)
        fig, axes = plt.subplots(panels + 1, 1, figsize=(8, 1.9 * panels + 1.3), sharex=True,
                                 gridspec_kw={"height_ratios": [3] * panels + [1]})
        labels = [c[2:] for c in belief_cols]
        if belief_cols:
            belief = rows[belief_cols].to_numpy(dtype=float)
            arrays["belief"] = belief
            axes[0].stackplot(t, belief.T, labels=[f"state {k}" for k in labels], step=None)
            axes[0].set_ylim(0, 1)
            axes[0].set_ylabel("filtered belief")
            axes[0].legend(fontsize=7, loc="upper right", ncol=min(len(labels), 6))
        else:
            mean, std = rows[mean_cols[0]].to_numpy(float), rows[std_cols[0]].to_numpy(float)
            arrays["belief"] = np.stack([mean, std], 1)
            axes[0].plot(t, mean, color="C0", label="filtered mean")
            axes[0].fill_between(t, mean - std, mean + std, color="C0", alpha=0.3, label="± 1 std")
            axes[0].set_ylabel("filtered belief")
            axes[0].legend(fontsize=7, loc="upper right")
        row = 1
        if smooth_cols:
            smoothed = rows[smooth_cols].to_numpy(dtype=float)
            arrays["smoothed"] = smoothed
            axes[1].stackplot(t, smoothed.T)
            axes[1].set_ylim(0, 1)
            axes[1].set_ylabel("smoothed belief")
            if "viterbi" in rows:
                path = rows["viterbi"].to_numpy()
                arrays["viterbi"] = path
                k = len(smooth_cols)
                axes[1].step(t, (path + 0.5) / k, where="mid", color="black", lw=1.2,
                             label="Viterbi path (state k at (k + 0.5) / K)")
                axes[1].legend(fontsize=7, loc="upper right")
            row = 2
        ax = axes[row]
        ax.plot(t, obs, "o-", ms=3, lw=0.8, color="C3", label="observation")
        missing = t[~observed]
        for m in missing:
            for a in axes[:row + 1]:
                a.axvspan(m - 0.5, m + 0.5, color="grey", alpha=0.25, lw=0)
        if len(missing):
            ax.plot(missing, np.full(len(missing), np.nanmin(obs) if np.isfinite(obs).any() else 0.0), "x",
                    color="grey", label="missing (grey bands)")
        ax.set_ylabel("observation")
        if records.discrete_observations:
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        if records.discrete_actions:
            axes[-1].yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.legend(fontsize=7, loc="upper right")
        axes[-1].step(t, act, where="post", color="C2")
        axes[-1].plot(t, act, "|", color="C2", ms=8)
        axes[-1].set_ylabel("action")
        axes[-1].set_xlabel("t")
        fig.suptitle(f"trial {trial}", fontsize=10)
        name = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(trial))
        path = save_figure(fig, directory / f"trial_{name}.png")
        arrays["path"] = path
        out[trial] = arrays
    return out
