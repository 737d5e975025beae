"""Figures of a training run (matplotlib, Agg backend: no display needed).

Every function takes plain data (the metrics rows of ``metrics.csv``, or the last loop's
diagnostics arrays) and writes one PNG; nothing here computes a metric.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_ce", "plot_elbo", "plot_mse", "plot_kl", "plot_reliability", "plot_pit_reliability",
           "plot_confusion", "plot_run"]


def _column(rows: Sequence[Mapping], key: str) -> np.ndarray:
    return np.array([float(r[key]) for r in rows])


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_ce(rows: Sequence[Mapping], path: Path) -> Path:
    """CE per evaluation loop: the paper's CE (left) and the proper CE (right), DBMM vs exact."""
    loops = _column(rows, "loop")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, prefix, title in ((axes[0], "paper_ce", "paper's CE (softmax of probabilities)"),
                              (axes[1], "ce", "proper CE  −log b(s_true)")):
        ax.plot(loops, _column(rows, f"{prefix}_dbmm"), "k.-", label="DBMM belief")
        ax.plot(loops, _column(rows, f"{prefix}_exact"), "r-", label="exact belief")
        ax.set_xlabel("evaluation loop")
        ax.set_title(title)
        ax.legend()
    return _save(fig, path)


def plot_elbo(rows: Sequence[Mapping], path: Path) -> Path:
    """DBMM ELBO per step against the true model's predictive log-likelihood per step."""
    loops = _column(rows, "loop")
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(loops, _column(rows, "elbo"), "k.-", label="DBMM ELBO / step")
    if "loglik_exact" in rows[0]:
        ax.plot(loops, _column(rows, "loglik_exact"), "r-", label="exact log-likelihood / step")
    ax.set_xlabel("evaluation loop")
    ax.legend()
    return _save(fig, path)


def plot_mse(rows: Sequence[Mapping], path: Path) -> Path:
    """MSE of belief means (or observations) against the true state, per loop."""
    loops = _column(rows, "loop")
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, style, label in (("mse_obs", "r-", "observation"), ("mse_enkf", "g-", "EnKF (true model)"),
                              ("mse_pf", "b--", "particle filter (true model)"), ("mse_dbmm", "k.-", "DBMM")):
        ax.plot(loops, _column(rows, key), style, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("evaluation loop")
    ax.set_ylabel("MSE to the true state")
    ax.legend()
    return _save(fig, path)


def plot_kl(rows: Sequence[Mapping], path: Path) -> Path:
    """KL to the particle filter's Gaussian fit, per loop (continuous)."""
    loops = _column(rows, "loop")
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(loops, _column(rows, "kl_dbmm"), "k.-", label="DBMM")
    ax.plot(loops, _column(rows, "kl_enkf"), "g-", label="EnKF")
    ax.set_yscale("log")
    ax.set_xlabel("evaluation loop")
    ax.set_ylabel("KL(PF ‖ belief)")
    ax.legend()
    return _save(fig, path)


def plot_reliability(bin_confidence: Mapping[str, np.ndarray], bin_frequency: Mapping[str, np.ndarray],
                     path: Path) -> Path:
    """Reliability diagram of categorical beliefs: mean predicted probability per bin vs the
    empirical frequency of the event, one line per belief (e.g. ``{"DBMM": ..., "exact": ...}``)."""
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], ":", color="grey", label="calibrated")
    for name in bin_confidence:
        conf, freq = np.asarray(bin_confidence[name]), np.asarray(bin_frequency[name])
        keep = np.isfinite(conf) & np.isfinite(freq)
        ax.plot(conf[keep], freq[keep], ".-", label=name)
    ax.set_xlabel("predicted probability")
    ax.set_ylabel("observed frequency")
    ax.legend()
    return _save(fig, path)


def plot_pit_reliability(pit: Mapping[str, np.ndarray], path: Path) -> Path:
    """Reliability diagram of continuous beliefs: the empirical CDF of the PIT values
    (calibrated beliefs lie on the diagonal)."""
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], ":", color="grey", label="calibrated")
    for name, values in pit.items():
        u = np.sort(np.asarray(values).ravel())
        ax.plot(u, np.arange(1, u.size + 1) / u.size, label=name)
    ax.set_xlabel("PIT value (belief CDF at the true state)")
    ax.set_ylabel("empirical CDF")
    ax.legend()
    return _save(fig, path)


def plot_confusion(matrices: Mapping[str, np.ndarray], path: Path) -> Path:
    """Row-normalised confusion matrices (true state rows, predicted state columns)."""
    fig, axes = plt.subplots(1, len(matrices), figsize=(4.2 * len(matrices), 4), squeeze=False)
    for ax, (name, matrix) in zip(axes[0], matrices.items()):
        m = np.asarray(matrix, dtype=float)
        norm = m / np.maximum(m.sum(1, keepdims=True), 1)
        ax.imshow(norm, vmin=0, vmax=1, cmap="Blues")
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                ax.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center",
                        color="white" if norm[i, j] > 0.5 else "black", fontsize=8)
        ax.set_title(name)
        ax.set_xlabel("predicted state")
        ax.set_ylabel("true state")
    return _save(fig, path)


def plot_run(rows: Sequence[Mapping], diagnostics: Mapping, figure_dir: Path, discrete: bool) -> list[Path]:
    """All figures of a run into ``figure_dir``; ``diagnostics`` from the last loop's evaluation."""
    figure_dir = Path(figure_dir)
    paths = [plot_elbo(rows, figure_dir / "elbo.png")]
    if discrete:
        paths.append(plot_ce(rows, figure_dir / "ce.png"))
        if "confusion" in diagnostics:
            paths.append(plot_confusion(diagnostics["confusion"], figure_dir / "confusion.png"))
        if "bin_confidence" in diagnostics:
            paths.append(plot_reliability(diagnostics["bin_confidence"], diagnostics["bin_frequency"],
                                          figure_dir / "reliability.png"))
    else:
        paths.append(plot_mse(rows, figure_dir / "mse.png"))
        paths.append(plot_kl(rows, figure_dir / "kl.png"))
        if "pit" in diagnostics:
            paths.append(plot_pit_reliability(diagnostics["pit"], figure_dir / "reliability.png"))
    return paths
