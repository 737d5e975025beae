"""Evaluation metrics: pure functions on tensors.

Discrete-state metrics are computed over the beliefs after each step's observation,
b_1..b_T (the ``("next", ...)`` keys of a rollout); callers flatten trials and steps into one
leading dimension or keep any leading shape ``[...]``: every function reduces over all of it.

States learned without supervision are identifiable only up to a permutation, so the
learned beliefs are aligned to the true states (:func:`align_states`,
:func:`permute_belief`) before per-class accuracy, cross-entropy or KL against the truth.

A benchmark's metric suite (:class:`MetricSuite`: :class:`DiscreteBeliefMetrics`,
:class:`GaussianBeliefMetrics`, each with a :class:`SimulatorMetric`) turns these functions into
the columns of one ``metrics.csv`` row; :mod:`dbmm_rl.benchmarks.registry` names each benchmark's suite.
"""
from __future__ import annotations

import abc

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

__all__ = [
    "PROB_FLOOR",
    "paper_ce",
    "proper_ce",
    "kl_categorical",
    "confusion_matrix",
    "align_states",
    "permute_belief",
    "multiclass_accuracy",
    "kl_gaussian",
    "mse",
    "reliability_bins",
    "gaussian_pit",
    "pit_ks",
    "gen_tv",
    "gen_w1",
    "SimulatorMetric",
    "ObservationTV",
    "ObservationW1",
    "MetricSuite",
    "DiscreteBeliefMetrics",
    "GaussianBeliefMetrics",
]

# Smallest probability used inside a log: a belief that puts exactly 0 on the true state
# scores -log(1e-12) ≈ 27.6 nats instead of inf, so one confident mistake cannot turn a
# mean over 50 000 steps into inf while still dominating it.
PROB_FLOOR = 1e-12


def _check_belief(belief: Tensor, name: str) -> None:
    if belief.ndim < 1 or not torch.is_floating_point(belief):
        raise ValueError(f"{name} must be a float tensor [..., n_states], got dtype {belief.dtype} "
                         f"shape {tuple(belief.shape)}")
    if not torch.isfinite(belief).all():
        raise ValueError(f"{name} contains non-finite values")


def _check_labels(belief: Tensor, state: Tensor, name: str = "state") -> None:
    if state.shape != belief.shape[:-1]:
        raise ValueError(f"{name} must have shape {tuple(belief.shape[:-1])} (the belief's leading shape), "
                         f"got {tuple(state.shape)}")
    if state.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
        raise ValueError(f"{name} must be an integer tensor of state indices, got {state.dtype}")


def paper_ce(belief: Tensor, state: Tensor) -> Tensor:
    """The paper's "CE loss": ``torch.nn.CrossEntropyLoss`` fed belief *probabilities* as logits.

    Softmax is applied again to probabilities, so a uniform belief over 5 states scores
    log 5 ≈ 1.609 and even a one-hot correct belief scores about 0.904 (5 states).
    Reported only for comparison with the paper's figure; :func:`proper_ce` is the real one.

    Args:
        belief: ``[..., S]`` probabilities.
        state: ``[...]`` int64 true state indices.

    Returns:
        scalar mean over all leading positions.

    >>> paper_ce(torch.full((2, 5), 0.2), torch.tensor([0, 3])).item()  # log 5
    1.6094...
    """
    _check_belief(belief, "belief")
    _check_labels(belief, state)
    return torch.nn.functional.cross_entropy(belief.reshape(-1, belief.shape[-1]).double(), state.reshape(-1).long())


def proper_ce(belief: Tensor, state: Tensor) -> Tensor:
    """Cross-entropy ``-log b(s_true)``, with ``b`` floored at :data:`PROB_FLOOR`.

    Args:
        belief: ``[..., S]`` probabilities.
        state: ``[...]`` int64 true state indices.

    Returns:
        scalar mean over all leading positions.

    >>> proper_ce(torch.tensor([[0.5, 0.5], [0.9, 0.1]]), torch.tensor([0, 0])).item()  # (log 2 + log 1/0.9) / 2
    0.3992...
    """
    _check_belief(belief, "belief")
    _check_labels(belief, state)
    p_true = belief.double().gather(-1, state.long().unsqueeze(-1)).squeeze(-1)
    return -torch.log(p_true.clamp_min(PROB_FLOOR)).mean()


def kl_categorical(p: Tensor, q: Tensor) -> Tensor:
    """``KL(p ‖ q) = Σ_s p(s) (log p(s) - log q(s))``, mean over leading positions.

    Terms with ``p(s) = 0`` contribute 0; ``q`` is floored at :data:`PROB_FLOOR`.

    Args:
        p: ``[..., S]`` reference probabilities (e.g. the exact belief).
        q: ``[..., S]`` approximating probabilities (e.g. the DBMM belief, aligned).

    >>> kl_categorical(torch.tensor([[1.0, 0.0]]), torch.tensor([[0.5, 0.5]])).item()  # log 2
    0.6931...
    """
    _check_belief(p, "p")
    _check_belief(q, "q")
    if p.shape != q.shape:
        raise ValueError(f"p and q must have the same shape, got {tuple(p.shape)} and {tuple(q.shape)}")
    p = p.double()
    q = q.double()
    log_ratio = torch.log(p.clamp_min(PROB_FLOOR)) - torch.log(q.clamp_min(PROB_FLOOR))
    terms = torch.where(p > 0, p * log_ratio, torch.zeros_like(p))
    return terms.sum(-1).mean()


def confusion_matrix(true_label: Tensor, pred_label: Tensor, n_true: int, n_pred: int | None = None) -> Tensor:
    """``C[i, j]`` = number of positions with true label i and predicted label j: ``[n_true, n_pred]``.

    >>> confusion_matrix(torch.tensor([0, 0, 1]), torch.tensor([0, 1, 1]), 2)
    tensor([[1, 1],
            [0, 1]])
    """
    n_pred = n_true if n_pred is None else n_pred
    if true_label.shape != pred_label.shape:
        raise ValueError(f"true_label and pred_label must have the same shape, got {tuple(true_label.shape)} "
                         f"and {tuple(pred_label.shape)}")
    t = true_label.reshape(-1).long()
    p = pred_label.reshape(-1).long()
    if t.numel() and (t.min() < 0 or t.max() >= n_true):
        raise ValueError(f"true_label must lie in [0, {n_true}), got range [{int(t.min())}, {int(t.max())}]")
    if p.numel() and (p.min() < 0 or p.max() >= n_pred):
        raise ValueError(f"pred_label must lie in [0, {n_pred}), got range [{int(p.min())}, {int(p.max())}]")
    flat = torch.bincount(t * n_pred + p, minlength=n_true * n_pred)
    return flat.reshape(n_true, n_pred)


def align_states(true_state: Tensor, pred_state: Tensor, n_states: int) -> Tensor:
    """Optimal one-to-one relabelling of learned states onto true states.

    Maximises the number of agreements (the trace of the permuted confusion matrix) with
    ``scipy.optimize.linear_sum_assignment``.

    Args:
        true_state: ``[...]`` true state indices.
        pred_state: ``[...]`` learned state indices (e.g. belief argmax), same shape.
        n_states: number of states of both.

    Returns:
        ``[n_states]`` int64 permutation ``perm`` with ``perm[k]`` = the true state that
        learned state ``k`` stands for.

    >>> align_states(torch.tensor([0, 0, 1, 2]), torch.tensor([2, 2, 0, 1]), 3)  # learned 2 is true 0
    tensor([1, 2, 0])
    """
    conf = confusion_matrix(true_state, pred_state, n_states).numpy()
    true_idx, pred_idx = linear_sum_assignment(conf, maximize=True)
    perm = np.empty(n_states, dtype=np.int64)
    perm[pred_idx] = true_idx
    return torch.from_numpy(perm)


def permute_belief(belief: Tensor, perm: Tensor) -> Tensor:
    """Re-index a learned belief into true-state order: ``out[..., perm[k]] = belief[..., k]``.

    Args:
        belief: ``[..., S]``; perm: ``[S]`` from :func:`align_states`.

    >>> permute_belief(torch.tensor([0.1, 0.2, 0.7]), torch.tensor([1, 2, 0]))
    tensor([0.7000, 0.1000, 0.2000])
    """
    if perm.shape != belief.shape[-1:]:
        raise ValueError(f"perm must have shape [{belief.shape[-1]}], got {tuple(perm.shape)}")
    inverse = torch.empty_like(perm)
    inverse[perm] = torch.arange(perm.numel())
    return belief[..., inverse]


def multiclass_accuracy(true_state: Tensor, pred_state: Tensor, n_states: int) -> Tensor:
    """Per-class accuracy (recall): for each true state k, the fraction of positions in state k
    whose predicted state is k.

    Predictions of learned states must be aligned first (``perm[pred]``).

    Args:
        true_state, pred_state: ``[...]`` integer labels of the same shape.

    Returns:
        ``[n_states]`` float64; NaN for a class that never occurs.

    >>> multiclass_accuracy(torch.tensor([0, 0, 1, 1]), torch.tensor([0, 1, 1, 1]), 3)
    tensor([0.5000, 1.0000,    nan], dtype=torch.float64)
    """
    conf = confusion_matrix(true_state, pred_state, n_states).double()
    return conf.diagonal() / conf.sum(1)


def kl_gaussian(mean_p: Tensor, std_p: Tensor, mean_q: Tensor, std_q: Tensor) -> Tensor:
    """``KL(N(mean_p, std_p²) ‖ N(mean_q, std_q²))`` elementwise (same broadcast shape).

    >>> kl_gaussian(torch.tensor(0.0), torch.tensor(1.0), torch.tensor(1.0), torch.tensor(1.0))
    tensor(0.5000, dtype=torch.float64)
    """
    for name, value in (("std_p", std_p), ("std_q", std_q)):
        if not (value > 0).all():
            raise ValueError(f"{name} must be positive everywhere")
    mean_p, std_p, mean_q, std_q = (x.double() for x in (mean_p, std_p, mean_q, std_q))
    return torch.log(std_q / std_p) + (std_p**2 + (mean_p - mean_q) ** 2) / (2 * std_q**2) - 0.5


def mse(prediction: Tensor, target: Tensor) -> Tensor:
    """Mean squared error over all elements (shapes must match).

    >>> mse(torch.tensor([1.0, 2.0]), torch.tensor([1.0, 4.0])).item()
    2.0
    """
    if prediction.shape != target.shape:
        raise ValueError(f"prediction and target must have the same shape, got {tuple(prediction.shape)} "
                         f"and {tuple(target.shape)}")
    return ((prediction.double() - target.double()) ** 2).mean()


def reliability_bins(belief: Tensor, state: Tensor, n_bins: int = 10) -> tuple[Tensor, Tensor, Tensor]:
    """Calibration of categorical beliefs over all (position, class) pairs.

    Each pair contributes its predicted probability ``b(k)`` and the event ``s_true == k``;
    pairs are binned by probability into ``n_bins`` equal bins on [0, 1] (1.0 in the last).

    Args:
        belief: ``[..., S]`` probabilities; state: ``[...]`` int64.

    Returns:
        ``(mean_probability [n_bins], event_frequency [n_bins], count [n_bins])``, NaN for empty bins.

    >>> mean_p, freq, count = reliability_bins(torch.tensor([[0.95, 0.05]]), torch.tensor([0]), n_bins=2)
    >>> freq.tolist(), count.tolist()  # the 0.05 pair missed, the 0.95 pair hit
    ([0.0, 1.0], [1.0, 1.0])
    """
    _check_belief(belief, "belief")
    _check_labels(belief, state)
    p = belief.double().reshape(-1)
    hit = torch.nn.functional.one_hot(state.long(), belief.shape[-1]).double().reshape(-1)
    index = (p * n_bins).long().clamp(0, n_bins - 1)
    count = torch.bincount(index, minlength=n_bins).double()
    mean_p = torch.bincount(index, weights=p, minlength=n_bins) / count
    freq = torch.bincount(index, weights=hit, minlength=n_bins) / count
    return mean_p, freq, count


def gaussian_pit(value: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Probability integral transform ``Φ((value - mean) / std)`` elementwise: in [0, 1].

    >>> gaussian_pit(torch.tensor([0.0, 1.0]), torch.zeros(2), torch.ones(2))
    tensor([0.5000, 0.8413], dtype=torch.float64)
    """
    z = (value.double() - mean.double()) / std.double()
    return 0.5 * torch.special.erfc(-z / 2**0.5)


def pit_ks(pit: Tensor) -> Tensor:
    """Kolmogorov–Smirnov distance of PIT values (any shape, flattened) from Uniform[0, 1].

    ``D = max_i max(i/n - u_(i), u_(i) - (i-1)/n)`` over the sorted values ``u_(1..n)``.

    >>> pit_ks(torch.tensor([0.25, 0.75])).item()
    0.25
    """
    u = pit.reshape(-1).double().sort().values
    n = u.numel()
    if n == 0:
        raise ValueError("pit must contain at least one value")
    i = torch.arange(1, n + 1, dtype=torch.float64)
    return torch.maximum(i / n - u, u - (i - 1) / n).max()


def gen_tv(obs_a: Tensor, obs_b: Tensor, n_obs: int) -> Tensor:
    """Mean over time steps of the total-variation distance between per-step histograms.

    Args:
        obs_a: ``[N, T]`` int observation indices of one set of sequences.
        obs_b: ``[M, T]`` int observation indices of another set (same T).
        n_obs: number of observation symbols.

    Returns:
        scalar ``mean_t ½ Σ_o |p_a,t(o) - p_b,t(o)|``.

    >>> gen_tv(torch.tensor([[0, 1]]), torch.tensor([[0, 0]]), n_obs=2).item()  # step 0 agrees, step 1 does not
    0.5
    """
    if obs_a.ndim != 2 or obs_b.ndim != 2 or obs_a.shape[1] != obs_b.shape[1]:
        raise ValueError(f"obs_a and obs_b must be [N, T] and [M, T], got {tuple(obs_a.shape)} "
                         f"and {tuple(obs_b.shape)}")

    def histogram(obs: Tensor) -> Tensor:
        one_hot = torch.nn.functional.one_hot(obs.long(), n_obs).double()  # [N, T, O]
        return one_hot.mean(0)

    return 0.5 * (histogram(obs_a) - histogram(obs_b)).abs().sum(-1).mean()


def gen_w1(obs_a: Tensor, obs_b: Tensor) -> Tensor:
    """Mean over time steps of the 1-D Wasserstein-1 distance between per-step samples.

    ``W1 = ∫ |F_a(x) - F_b(x)| dx`` with the empirical CDFs, computed for all steps at once.

    Args:
        obs_a: ``[N, T]`` (or ``[N, T, 1]``) real observations.
        obs_b: ``[M, T]`` (or ``[M, T, 1]``), same T.

    Returns:
        scalar mean over T of W1.

    >>> gen_w1(torch.zeros(3, 2), torch.full((4, 2), 0.5)).item()
    0.5
    """
    obs_a = obs_a.squeeze(-1) if obs_a.ndim == 3 else obs_a
    obs_b = obs_b.squeeze(-1) if obs_b.ndim == 3 else obs_b
    if obs_a.ndim != 2 or obs_b.ndim != 2 or obs_a.shape[1] != obs_b.shape[1]:
        raise ValueError(f"obs_a and obs_b must be [N, T] and [M, T], got {tuple(obs_a.shape)} "
                         f"and {tuple(obs_b.shape)}")
    a = obs_a.double().T.contiguous().sort(-1).values  # [T, N]
    b = obs_b.double().T.contiguous().sort(-1).values  # [T, M]
    grid = torch.cat([a, b], -1).sort(-1).values  # [T, N + M]
    widths = grid[:, 1:] - grid[:, :-1]
    points = grid[:, :-1].contiguous()
    cdf_a = torch.searchsorted(a, points, right=True).double() / a.shape[1]
    cdf_b = torch.searchsorted(b, points, right=True).double() / b.shape[1]
    return ((cdf_a - cdf_b).abs() * widths).sum(-1).mean()


# ---------------------------------------------------------------------------------- suites
class SimulatorMetric(abc.ABC):
    """The learned model as a simulator: a distance between observation samples.

    Called with the DBMM's generated observations, a second sample of the true env (the noise
    floor: what two samples of the same law score) and the evaluation trials' observations,
    all ``[N, L, ...]`` and driven by the same actions.
    """

    #: ``(distance, distance of the noise floor)`` column names.
    columns: tuple[str, str]

    @abc.abstractmethod
    def distance(self, obs_a: Tensor, obs_b: Tensor, model) -> Tensor:
        """Scalar distance between two ``[N, L, ...]`` observation samples."""

    def __call__(self, generated: Tensor, floor: Tensor, observed: Tensor, model) -> dict[str, float]:
        return {self.columns[0]: self.distance(generated, observed, model).item(),
                self.columns[1]: self.distance(floor, observed, model).item()}


class ObservationTV(SimulatorMetric):
    """:func:`gen_tv` for categorical observations (``model.n_observations`` symbols).

    >>> obs = torch.tensor([[0, 1], [1, 1]])
    >>> ObservationTV()(obs, obs, obs, model=type("M", (), {"n_observations": 2}))
    {'gen_tv': 0.0, 'gen_tv_floor': 0.0}
    """

    columns = ("gen_tv", "gen_tv_floor")

    def distance(self, obs_a: Tensor, obs_b: Tensor, model) -> Tensor:
        return gen_tv(obs_a, obs_b, model.n_observations)


class ObservationW1(SimulatorMetric):
    """:func:`gen_w1` for real-valued observations.

    >>> a, b = torch.zeros(4, 3, 1), torch.ones(4, 3, 1)
    >>> ObservationW1()(a, b, b, model=None)
    {'gen_w1': 1.0, 'gen_w1_floor': 0.0}
    """

    columns = ("gen_w1", "gen_w1_floor")

    def distance(self, obs_a: Tensor, obs_b: Tensor, model) -> Tensor:
        return gen_w1(obs_a, obs_b)


class MetricSuite(abc.ABC):
    """What one evaluation loop of a benchmark reports about the DBMM's beliefs.

    A suite scores the beliefs of a rollout (``rollout["next"]``: b_1..b_T against the true
    state and the reference filters' beliefs) and names its ``metrics.csv`` columns; its
    :attr:`simulator` scores the learned model as a simulator. The trainer adds the ELBO
    columns before and its own bookkeeping columns after.
    """

    #: ``"discrete"`` (categorical beliefs: CE, confusion, reliability figures) or ``"continuous"``.
    kind: str
    #: Columns printed after every loop (besides the ELBO).
    headline: tuple[str, ...]

    def __init__(self, simulator: SimulatorMetric):
        self.simulator = simulator

    @abc.abstractmethod
    def belief_columns(self, n_states: int | None) -> list[str]:
        """The belief-quality columns, in file order."""

    def columns(self, n_states: int | None = None) -> list[str]:
        """Belief-quality then simulator columns."""
        return [*self.belief_columns(n_states), *self.simulator.columns]

    def check_model(self, dbmm, model) -> None:  # noqa: B027 (optional hook, no check by default)
        """Raise ``ValueError`` if the suite cannot score ``dbmm``'s beliefs on ``model``."""

    @abc.abstractmethod
    def score_beliefs(self, rollout, sequences, dbmm, model) -> tuple[dict[str, float], dict]:
        """``(row, diagnostics)``: the belief-quality columns and what the figures need.

        Args:
            rollout: the collected ``[N, T]`` rollout (beliefs under ``("next", ...)``).
            sequences: the same trials as ``[N, T + 1]`` training sequences.
            dbmm: the DBMM that filtered the rollout online.
            model: the env's model description.
        """


class DiscreteBeliefMetrics(MetricSuite):
    """Categorical beliefs against the true state and the exact Bayes belief (``bayes_belief``).

    Learned states are aligned to the true ones (:func:`align_states`) before every
    comparison. Columns: the exact model's predictive log-likelihood per step, proper and paper
    CE, KL(exact ‖ DBMM), per-class and overall accuracy of DBMM and exact beliefs.

    >>> DiscreteBeliefMetrics(ObservationTV()).columns(2)[:3]
    ['loglik_exact', 'ce_dbmm', 'ce_exact']
    """

    kind = "discrete"
    headline = ("paper_ce_dbmm", "paper_ce_exact", "ce_dbmm", "ce_exact")

    def belief_columns(self, n_states: int | None) -> list[str]:
        if n_states is None:
            raise ValueError("n_states: the discrete metric columns need the env's state count")
        cols = ["loglik_exact", "ce_dbmm", "ce_exact", "paper_ce_dbmm", "paper_ce_exact", "kl_exact_dbmm"]
        cols += [f"mca_dbmm_{k}" for k in range(n_states)] + [f"mca_exact_{k}" for k in range(n_states)]
        return cols + ["accuracy_dbmm", "accuracy_exact"]

    def check_model(self, dbmm, model) -> None:
        if dbmm.family.param_dim != model.n_states:
            raise ValueError(f"the DBMM's {dbmm.family.param_dim} latent states must equal the env's "
                             f"{model.n_states} states for the aligned discrete metrics (null: the env's)")

    def score_beliefs(self, rollout, sequences, dbmm, model) -> tuple[dict[str, float], dict]:
        from envs.inference import forward_loglik

        row: dict[str, float] = {}
        nxt = rollout["next"]
        n_states = model.n_states
        state = nxt["state"]
        exact = nxt["bayes_belief"]
        learned = nxt["posterior_belief"]
        if learned.shape[-1] != n_states:
            raise ValueError(f"model.n_latent = {learned.shape[-1]} must equal the env's {n_states} states "
                             "for the aligned discrete metrics")
        row["loglik_exact"] = forward_loglik(model, sequences["observation"], sequences["action"]).mean().item()
        perm = align_states(state, learned.argmax(-1), n_states)
        aligned = permute_belief(learned, perm)
        row["ce_dbmm"] = proper_ce(aligned, state).item()
        row["ce_exact"] = proper_ce(exact, state).item()
        row["paper_ce_dbmm"] = paper_ce(aligned, state).item()
        row["paper_ce_exact"] = paper_ce(exact, state).item()
        row["kl_exact_dbmm"] = kl_categorical(exact, aligned).item()
        pred_dbmm, pred_exact = aligned.argmax(-1), exact.argmax(-1)
        mca_dbmm = multiclass_accuracy(state, pred_dbmm, n_states)
        mca_exact = multiclass_accuracy(state, pred_exact, n_states)
        for k in range(n_states):
            row[f"mca_dbmm_{k}"] = mca_dbmm[k].item()
            row[f"mca_exact_{k}"] = mca_exact[k].item()
        row["accuracy_dbmm"] = (pred_dbmm == state).double().mean().item()
        row["accuracy_exact"] = (pred_exact == state).double().mean().item()
        conf_d, freq_d, _ = reliability_bins(aligned, state)
        conf_e, freq_e, _ = reliability_bins(exact, state)
        diagnostics = {
            "confusion": {"exact": confusion_matrix(state, pred_exact, n_states).tolist(),
                          "DBMM (aligned)": confusion_matrix(state, pred_dbmm, n_states).tolist()},
            "bin_confidence": {"DBMM": conf_d.tolist(), "exact": conf_e.tolist()},
            "bin_frequency": {"DBMM": freq_d.tolist(), "exact": freq_e.tolist()},
            "permutation": perm.tolist(),
        }
        return row, diagnostics


class GaussianBeliefMetrics(MetricSuite):
    """Gaussian beliefs on a scalar state against the truth, the EnKF (``enkf_belief``) and the
    particle filter (``pf_belief``, the gold standard), both ``(mean, std)``.

    Columns: MSE of the raw observation, the DBMM mean, EnKF and PF means; ``mse_ratio_pf``, the
    DBMM's MSE over the PF's on the same trials; KL(PF ‖ ·) of the DBMM and the EnKF;
    Kolmogorov–Smirnov distance of their PIT values from uniform.

    The reference filters may run on an evaluation subset of the trials (their ``trials``
    option; the other trials' reference beliefs are NaN): every column that involves a reference
    filter is computed on the trials that filter ran on (``kl_enkf`` on those of both), the
    others (``mse_obs``, ``mse_dbmm``, ``pit_ks_dbmm``) on all trials.

    >>> GaussianBeliefMetrics(ObservationW1()).columns()[:2]
    ['mse_obs', 'mse_dbmm']
    """

    kind = "continuous"
    headline = ("mse_dbmm", "mse_pf", "mse_obs")

    def belief_columns(self, n_states: int | None) -> list[str]:
        return ["mse_obs", "mse_dbmm", "mse_enkf", "mse_pf", "mse_ratio_pf", "kl_dbmm", "kl_enkf", "pit_ks_dbmm",
                "pit_ks_enkf"]

    @staticmethod
    def _filtered_trials(belief: Tensor, key: str) -> Tensor:
        """Trials ``[N]`` bool on which a reference filter ran (its beliefs are finite)."""
        rows = torch.isfinite(belief).flatten(1).all(-1)
        if not rows.any():
            raise ValueError(f"{key}: no trial with a finite reference belief; expected the filter to run on "
                             f"at least one trial (its 'trials' option)")
        return rows

    def score_beliefs(self, rollout, sequences, dbmm, model) -> tuple[dict[str, float], dict]:
        row: dict[str, float] = {}
        nxt = rollout["next"]
        state = nxt["state"]
        obs = nxt["observation"]
        loc, scale = dbmm.family.split(nxt["posterior_belief"])
        enkf, pf = nxt["enkf_belief"], nxt["pf_belief"]
        on_pf, on_enkf = self._filtered_trials(pf, "pf_belief"), self._filtered_trials(enkf, "enkf_belief")
        on_both = on_pf & on_enkf
        row["mse_obs"] = mse(obs, state).item()
        row["mse_dbmm"] = mse(loc, state).item()
        row["mse_enkf"] = mse(enkf[on_enkf][..., :1], state[on_enkf]).item()
        row["mse_pf"] = mse(pf[on_pf][..., :1], state[on_pf]).item()
        row["mse_ratio_pf"] = mse(loc[on_pf], state[on_pf]).item() / row["mse_pf"]
        pf_std = pf[..., 1:].clamp_min(1e-6)
        enkf_std = enkf[..., 1:].clamp_min(1e-6)
        row["kl_dbmm"] = kl_gaussian(pf[on_pf][..., :1], pf_std[on_pf], loc[on_pf], scale[on_pf]).mean().item()
        row["kl_enkf"] = kl_gaussian(pf[on_both][..., :1], pf_std[on_both], enkf[on_both][..., :1],
                                     enkf_std[on_both]).mean().item()
        pit_dbmm = gaussian_pit(state, loc, scale)
        pit_enkf = gaussian_pit(state[on_enkf], enkf[on_enkf][..., :1], enkf_std[on_enkf])
        row["pit_ks_dbmm"] = pit_ks(pit_dbmm).item()
        row["pit_ks_enkf"] = pit_ks(pit_enkf).item()
        return row, {"pit": {"DBMM": pit_dbmm.flatten().float(), "EnKF": pit_enkf.flatten().float()}}
