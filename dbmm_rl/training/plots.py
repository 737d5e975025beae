"""Figures of a training run (matplotlib, Agg backend: no display needed).

Every function takes plain data (the metrics rows of ``metrics.csv``, or the last loop's
diagnostics arrays) and writes one PNG atomically (a temporary file renamed over the old
figure, so a figure being watched is never half-written); nothing here computes a metric.
``title`` (e.g. ``"bridge, seed 0"``) is prefixed to every figure's title so a PNG names
its run.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

__all__ = ["save_figure", "plot_ce", "plot_elbo", "plot_mse", "plot_kl", "plot_reliability", "plot_pit_reliability",
           "plot_confusion", "plot_run"]


def _column(rows: Sequence[Mapping], key: str) -> np.ndarray:
    return np.array([float(r[key]) for r in rows])


def _loop_axis(ax) -> None:
    """Evaluation loops are integers: no 0.5 ticks."""
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("evaluation loop (model trained on loops before it)")


def _title(fig, title: str | None, what: str) -> None:
    fig.suptitle(f"{title}: {what}" if title else what, fontsize=10)


def save_figure(fig, path: str | os.PathLike, *, tight: bool = False) -> Path:
    """Write ``fig`` to ``path`` atomically (the format from the suffix, 110 dpi) and close it;
    ``tight``: crop to the drawn area (``bbox_inches="tight"``) instead of ``tight_layout``.

    >>> import tempfile
    >>> fig, ax = plt.subplots(); _ = ax.plot([0, 1])
    >>> save_figure(fig, Path(tempfile.mkdtemp()) / "line.png").read_bytes()[:4]
    b'\x89PNG'
    """
    import io

    from dbmm_rl.common.checkpoint import atomic_write_bytes

    path = Path(path)
    buffer = io.BytesIO()
    try:
        if not tight:
            fig.tight_layout()
        fig.savefig(buffer, format=path.suffix.lstrip(".") or "png", dpi=110,
                    bbox_inches="tight" if tight else None)
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def plot_ce(rows: Sequence[Mapping], path: Path, title: str | None = None) -> Path:
    """CE per evaluation loop: the paper's CE (left) and the proper CE (right), DBMM vs exact.

    Examples:
        >>> import tempfile
        >>> rows = [{"loop": i, "paper_ce_dbmm": 1.3 - 0.1 * i, "paper_ce_exact": 1.06,
        ...          "ce_dbmm": 1.0 - 0.2 * i, "ce_exact": 0.33} for i in range(3)]
        >>> plot_ce(rows, Path(tempfile.mkdtemp()) / "ce.png", title="bridge, seed 0").name
        'ce.png'
    """
    loops = _column(rows, "loop")
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, prefix, sub, ylabel in (
            (axes[0], "paper_ce", "paper's CE (softmax of probabilities)", "paper's CE (nats)"),
            (axes[1], "ce", "proper CE  −log b(s_true)", "cross-entropy (nats)")):
        ax.plot(loops, _column(rows, f"{prefix}_dbmm"), "k.-", label="DBMM belief")
        ax.plot(loops, _column(rows, f"{prefix}_exact"), "r-", label="exact belief (true model)")
        _loop_axis(ax)
        ax.set_ylabel(ylabel)
        ax.set_title(sub, fontsize=9)
        ax.legend()
    _title(fig, title, "belief cross-entropy to the true state per step (lower is better)")
    return save_figure(fig, path)


def plot_elbo(rows: Sequence[Mapping], path: Path, title: str | None = None) -> Path:
    """DBMM ELBO per step against the true model's predictive log-likelihood per step.

    Examples:
        >>> import tempfile
        >>> rows = [{"loop": i, "elbo": -0.6 + 0.05 * i, "loglik_exact": -0.4} for i in range(3)]
        >>> plot_elbo(rows, Path(tempfile.mkdtemp()) / "elbo.png").name
        'elbo.png'
    """
    loops = _column(rows, "loop")
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(loops, _column(rows, "elbo"), "k.-", label="DBMM ELBO")
    if "loglik_exact" in rows[0]:
        ax.plot(loops, _column(rows, "loglik_exact"), "r-", label="log-likelihood under the true model")
    _loop_axis(ax)
    ax.set_ylabel("nats per observation (higher is better)")
    ax.legend()
    _title(fig, title, "ELBO on each loop's new trials")
    return save_figure(fig, path)


def plot_mse(rows: Sequence[Mapping], path: Path, title: str | None = None) -> Path:
    """MSE of belief means (or observations) against the true state, per loop.

    Examples:
        >>> import tempfile
        >>> rows = [{"loop": i, "mse_obs": 0.1, "mse_enkf": 0.02, "mse_pf": 0.018, "mse_dbmm": 0.05 / (i + 1)}
        ...         for i in range(3)]
        >>> plot_mse(rows, Path(tempfile.mkdtemp()) / "mse.png").name
        'mse.png'
    """
    loops = _column(rows, "loop")
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    # DBMM drawn last and thickest; the legend sits outside the axes so it hides no curve.
    for key, style, label, width in (("mse_obs", "r-", "raw observation", 1.2),
                                     ("mse_enkf", "g-", "EnKF (true model)", 1.2),
                                     ("mse_pf", "b--", "particle filter (true model)", 1.2),
                                     ("mse_dbmm", "k.-", "DBMM belief mean", 2.0)):
        ax.plot(loops, _column(rows, key), style, label=label, lw=width)
    ax.set_yscale("log")
    _loop_axis(ax)
    ax.set_ylabel("MSE to the true state (log scale)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, borderaxespad=0)
    _title(fig, title, "state estimate error per loop (lower is better)")
    return save_figure(fig, path)


def plot_kl(rows: Sequence[Mapping], path: Path, title: str | None = None) -> Path:
    """KL to the particle filter's Gaussian fit, per loop (continuous).

    Examples:
        >>> import tempfile
        >>> rows = [{"loop": i, "kl_dbmm": 0.5 / (i + 1), "kl_enkf": 0.05} for i in range(3)]
        >>> plot_kl(rows, Path(tempfile.mkdtemp()) / "kl.png").name
        'kl.png'
    """
    loops = _column(rows, "loop")
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(loops, _column(rows, "kl_dbmm"), "k.-", label="DBMM", lw=2.0)
    ax.plot(loops, _column(rows, "kl_enkf"), "g-", label="EnKF (true model)")
    ax.set_yscale("log")
    _loop_axis(ax)
    ax.set_ylabel("KL(particle filter ‖ belief), nats (log scale)")
    ax.legend()
    _title(fig, title, "distance to the particle filter's belief (lower is better)")
    return save_figure(fig, path)


def plot_reliability(bin_confidence: Mapping[str, np.ndarray], bin_frequency: Mapping[str, np.ndarray],
                     path: Path, title: str | None = None) -> Path:
    """Reliability diagram of categorical beliefs: mean predicted probability per bin vs the
    empirical frequency of the event, one line per belief (e.g. ``{"DBMM": ..., "exact": ...}``).

    Examples:
        >>> import tempfile
        >>> conf = {"DBMM": [0.1, 0.5, 0.9], "exact": [0.1, 0.5, 0.9]}
        >>> freq = {"DBMM": [0.2, 0.5, 0.8], "exact": [0.1, 0.5, 0.9]}
        >>> plot_reliability(conf, freq, Path(tempfile.mkdtemp()) / "reliability.png").name
        'reliability.png'
    """
    fig, ax = plt.subplots(figsize=(5.2, 5.2))
    ax.plot([0, 1], [0, 1], ":", color="grey", label="calibrated")
    for name in bin_confidence:
        conf, freq = np.asarray(bin_confidence[name]), np.asarray(bin_frequency[name])
        keep = np.isfinite(conf) & np.isfinite(freq)
        ax.plot(conf[keep], freq[keep], ".-", label=name)
    ax.set_xlabel("predicted probability of a state")
    ax.set_ylabel("frequency the state was the true one")
    ax.legend()
    _title(fig, title, "reliability of the beliefs (last loop)")
    return save_figure(fig, path)


def plot_pit_reliability(pit: Mapping[str, np.ndarray], path: Path, title: str | None = None) -> Path:
    """Reliability diagram of continuous beliefs: the empirical CDF of the PIT values
    (calibrated beliefs lie on the diagonal).

    Examples:
        >>> import tempfile
        >>> pit = {"DBMM": np.linspace(0, 1, 50), "EnKF": np.linspace(0, 1, 50) ** 2}
        >>> plot_pit_reliability(pit, Path(tempfile.mkdtemp()) / "reliability.png").name
        'reliability.png'
    """
    fig, ax = plt.subplots(figsize=(5.2, 5.2))
    ax.plot([0, 1], [0, 1], ":", color="grey", label="calibrated")
    for name, values in pit.items():
        u = np.sort(np.asarray(values).ravel())
        ax.plot(u, np.arange(1, u.size + 1) / u.size, label=name)
    ax.set_xlabel("PIT value (belief CDF at the true state)")
    ax.set_ylabel("fraction of steps with a smaller PIT value")
    ax.legend()
    _title(fig, title, "calibration of the beliefs (last loop)")
    return save_figure(fig, path)


def plot_confusion(matrices: Mapping[str, np.ndarray], path: Path, title: str | None = None) -> Path:
    """Row-normalised confusion matrices (true state rows, predicted state columns).

    Examples:
        >>> import tempfile
        >>> m = {"exact": [[8, 2], [1, 9]], "DBMM (aligned)": [[7, 3], [2, 8]]}
        >>> plot_confusion(m, Path(tempfile.mkdtemp()) / "confusion.png").name
        'confusion.png'
    """
    fig, axes = plt.subplots(1, len(matrices), figsize=(4.4 * len(matrices), 4.4), squeeze=False)
    for ax, (name, matrix) in zip(axes[0], matrices.items()):
        m = np.asarray(matrix, dtype=float)
        norm = m / np.maximum(m.sum(1, keepdims=True), 1)
        ax.imshow(norm, vmin=0, vmax=1, cmap="Blues")
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                ax.text(j, i, f"{norm[i, j]:.2f}", ha="center", va="center",
                        color="white" if norm[i, j] > 0.5 else "black", fontsize=8)
        ax.set_xticks(range(m.shape[1]))
        ax.set_yticks(range(m.shape[0]))
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("predicted state (argmax of the belief)")
        ax.set_ylabel("true state")
    _title(fig, title, "confusion matrices, row-normalised (last loop)")
    return save_figure(fig, path)


def plot_run(rows: Sequence[Mapping], diagnostics: Mapping, figure_dir: Path, discrete: bool,
             title: str | None = None) -> list[Path]:
    """All figures of a run into ``figure_dir``; ``diagnostics`` from the last loop's evaluation.

    Examples:
        >>> import tempfile
        >>> rows = [{"loop": i, "elbo": -0.5, "mse_obs": 0.1, "mse_enkf": 0.02, "mse_pf": 0.02,
        ...          "mse_dbmm": 0.03, "kl_dbmm": 0.1, "kl_enkf": 0.01} for i in range(2)]
        >>> [p.name for p in plot_run(rows, {}, Path(tempfile.mkdtemp()), discrete=False)]
        ['elbo.png', 'mse.png', 'kl.png']
    """
    figure_dir = Path(figure_dir)
    paths = [plot_elbo(rows, figure_dir / "elbo.png", title)]
    if discrete:
        paths.append(plot_ce(rows, figure_dir / "ce.png", title))
        if "confusion" in diagnostics:
            paths.append(plot_confusion(diagnostics["confusion"], figure_dir / "confusion.png", title))
        if "bin_confidence" in diagnostics:
            paths.append(plot_reliability(diagnostics["bin_confidence"], diagnostics["bin_frequency"],
                                          figure_dir / "reliability.png", title))
    else:
        paths.append(plot_mse(rows, figure_dir / "mse.png", title))
        paths.append(plot_kl(rows, figure_dir / "kl.png", title))
        if "pit" in diagnostics:
            paths.append(plot_pit_reliability(diagnostics["pit"], figure_dir / "reliability.png", title))
    return paths
