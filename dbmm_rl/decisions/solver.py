"""Planning in a known discrete POMDP: point-based value iteration and the fast informed bound.

The optimal discounted value ``V*(b) = max_a [b·R_a + γ Σ_o p(o | b, a) V*(b^{a,o})]`` of a
finite POMDP is bracketed from both sides:

* **lower bound and policy** — point-based value iteration (PBVI, Pineau et al. 2003) over
  beliefs reachable from the initial one: a set of alpha vectors ``Γ`` ``[K, S]`` with
  ``V_Γ(b) = max_k α_k·b ≤ V*(b)`` for every belief. It starts from the values of the blind
  policies ("always a"), which are lower bounds, and the point-based backup maps lower bounds to
  lower bounds (it is monotone and below the exact backup), so every iterate stays below V*.
  Each vector carries the action of its first step: acting greedily on the exact belief,
  ``a(b) = action[argmax_k α_k·b]``, is the PBVI policy (:class:`AlphaVectorPolicy`).
* **upper bound** — the fast informed bound (FIB, Hauskrecht 2000): one vector per action,
  ``Q_a(s) = R(a, s) + γ Σ_o max_a' Σ_s' P(s' | s, a) Z(o | s', a) Q_a'(s')``; its fixed point
  satisfies ``V*(b) ≤ max_a Q_a·b``. FIB is tightened where it matters by the sawtooth upper
  bound over the same belief points (point values ``v_i ≥ V*(b_i)`` updated by the exact Bellman
  backup at b_i, interpolated with the sawtooth rule between the corners), as in HSVI (Smith &
  Simmons 2004).

Arrays (all float64 NumPy, vectorised over beliefs, actions and observations):
``transition [A, S, S]`` = p(s' | s, a), ``observation [A, S, O]`` = p(o | s', a) for the
observation emitted after the transition into s', ``reward [A, S]`` = reward of taking a in s
(before the transition, as in the environments of :mod:`envs`). Step order: reward of (a, s),
then s' ~ P[a][s], then o' ~ Z[a][s'].
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from dbmm_rl.common.checkpoint import atomic_torch_save, atomic_write_text

__all__ = [
    "POMDPArrays",
    "PBVIConfig",
    "Solution",
    "pomdp_arrays",
    "mixture_arrays",
    "evaluate_alpha_policy",
    "learned_pomdp_arrays",
    "tiger_pomdp",
    "blind_policy_alphas",
    "fast_informed_bound",
    "point_backup",
    "sawtooth_upper",
    "solve_pomdp",
    "AlphaVectorPolicy",
    "save_solution",
    "load_solution",
]


@dataclasses.dataclass(frozen=True)
class POMDPArrays:
    """A finite POMDP as arrays (see the module docstring for the conventions).

    Attributes:
        transition: ``[A, S, S]``.
        observation: ``[A, S, O]``, p(o | s', a) after the transition into s'.
        reward: ``[A, S]``.
        initial_belief: ``[S]`` distribution of s_0.
        first_observation: ``[S, O]`` p(o_0 | s_0) of the observation emitted at reset, or
            ``None`` when the decision process starts without one.

    >>> arrays = tiger_pomdp()
    >>> arrays.n_states, arrays.n_actions, arrays.n_observations
    (2, 3, 2)
    """

    transition: np.ndarray
    observation: np.ndarray
    reward: np.ndarray
    initial_belief: np.ndarray
    first_observation: np.ndarray | None = None

    def __post_init__(self):
        t, z, r, b = self.transition, self.observation, self.reward, self.initial_belief
        if t.ndim != 3 or t.shape[1] != t.shape[2]:
            raise ValueError(f"transition: expected [A, S, S], got shape {t.shape}")
        a, s = t.shape[:2]
        if z.ndim != 3 or z.shape[:2] != (a, s):
            raise ValueError(f"observation: expected [A={a}, S={s}, O], got shape {z.shape}")
        if r.shape != (a, s):
            raise ValueError(f"reward: expected [A={a}, S={s}], got shape {r.shape}")
        if b.shape != (s,):
            raise ValueError(f"initial_belief: expected [S={s}], got shape {b.shape}")
        for name, m in (("transition", t), ("observation", z), ("initial_belief", b)):
            if (m < 0).any() or not np.allclose(m.sum(-1), 1.0, atol=1e-6):
                raise ValueError(f"{name}: rows must be probability distributions")
        if not np.isfinite(r).all():
            raise ValueError("reward: must be finite")
        f = self.first_observation
        if f is not None and (f.shape != (s, z.shape[2]) or not np.allclose(f.sum(-1), 1.0, atol=1e-6)):
            raise ValueError(f"first_observation: expected [S={s}, O={z.shape[2]}] stochastic rows, got {f.shape}")

    @property
    def n_actions(self) -> int:
        return self.transition.shape[0]

    @property
    def n_states(self) -> int:
        return self.transition.shape[1]

    @property
    def n_observations(self) -> int:
        return self.observation.shape[2]

    def start_beliefs(self) -> tuple[np.ndarray, np.ndarray]:
        """The beliefs after o_0 and their probabilities: ``([M, S], [M])``.

        Without a first observation: the initial belief with probability 1.
        """
        if self.first_observation is None:
            return self.initial_belief[None], np.ones(1)
        joint = self.initial_belief[:, None] * self.first_observation  # [S, O]
        p_o = joint.sum(0)
        keep = p_o > 0
        return (joint[:, keep] / p_o[keep]).T, p_o[keep]


def pomdp_arrays(env) -> POMDPArrays:
    """The arrays of a discrete-observation benchmark env (e.g. ``envs.BridgeMaintenanceEnv``).

    The reward table is read from the env's own reward function over every (a, s) pair, so
    costs such as the bridge's per-step inspection cost are included exactly as the env pays
    them.

    Raises:
        ValueError: the env's model has no finite observation table (e.g. the railway's
            continuous autoregressive observation law, whose belief MDP has the previous
            observation as an extra continuous state).

    >>> from envs import BridgeMaintenanceEnv
    >>> arrays = pomdp_arrays(BridgeMaintenanceEnv(seed=0))
    >>> arrays.reward[0].tolist()
    [-4.0, -4.0, -4.0, -304.0, -2004.0]
    """
    model = getattr(env, "model", None)
    n_obs = getattr(model, "n_observations", None)
    if model is None or not hasattr(model, "transition") or n_obs is None:
        raise ValueError(
            f"env {type(env).__name__}: expected a discrete-state model with a finite observation set "
            "(model.n_observations); observations that depend on the previous observation (railway) "
            "make the belief MDP continuous in o_{t-1} and are not supported by this solver")
    transition = model.transition.double().cpu().numpy()
    n_actions = transition.shape[0]
    loglik = model.obs_loglik(torch.arange(n_obs, device=model.transition.device))  # [O, S]
    table = loglik.double().exp().T.cpu().numpy()  # [S, O]
    table = table / table.sum(-1, keepdims=True)
    reward = env.reward_table().double().cpu().numpy()
    return POMDPArrays(transition=transition, observation=np.broadcast_to(table, (n_actions, *table.shape)).copy(),
                       reward=reward, initial_belief=model.initial_belief.double().cpu().numpy(),
                       first_observation=table)


SIMULATE_INSTEAD = "use `dbmm-rl sim=learned run=FIT_DIR` (PPO in the fitted model used as a simulator)"


def learned_pomdp_arrays(dbmm, reward: np.ndarray | None, check_trials: int = 64, check_steps: int = 12,
                         tol: float = 1e-4) -> POMDPArrays:
    """The POMDP of a fitted DBMM, in learned_model.json's state order, with rewards ``[A, K]``.

    ``transition[a][k, k']`` is T_ω at the point mass of k (with action a), ``observation`` the
    categorical κ(o | k') (the same for every action) and ``initial_belief`` b̃_0; the first
    observation is emitted by κ like every other. The solver is exact for the model only when
    the DBMM's own filter is the Bayes filter of these arrays (a hidden-Markov structure): that
    is checked by running both on random action/observation sequences. ``reward=None`` gives a
    zero table (for callers that need only the sizes and κ).

    Raises:
        UserError: the model's belief is not categorical, its observations are not
            categorical, κ reads the previous observation, or its filter is not the Bayes filter
            of its matrices (residual networks); the message says to simulate instead.
    """
    from dbmm_rl.common.errors import UserError
    from dbmm_rl.records.fit import learned_model

    if not dbmm.categorical:
        raise UserError(f"run: the solver needs categorical beliefs, the model's are {type(dbmm.family).__name__}; "
                        f"{SIMULATE_INSTEAD}")
    spaces = dbmm.spaces()
    if spaces.get("n_actions") is None or spaces.get("n_observations") is None:
        raise UserError(f"run: the solver needs discrete actions and observations, the model has {spaces}; "
                        f"{SIMULATE_INSTEAD}")
    if getattr(dbmm.kappa, "autoregressive", False):
        raise UserError(f"run: the model's observation law reads the previous observation; {SIMULATE_INSTEAD}")
    order = list((getattr(dbmm, "meta", None) or {}).get("state_order") or range(dbmm.family.n_states))
    learned = learned_model(dbmm, order)
    transition = np.asarray(learned["transition"], dtype=np.float64)
    transition /= transition.sum(-1, keepdims=True)
    table = np.asarray(learned["observation"]["probabilities"], dtype=np.float64)
    table /= table.sum(-1, keepdims=True)
    initial = np.asarray(learned["initial_belief"], dtype=np.float64)
    initial /= initial.sum()
    n_a, k = transition.shape[:2]
    if reward is None:
        reward = np.zeros((n_a, k))
    reward = np.asarray(reward, dtype=np.float64)
    if reward.shape != (n_a, k):
        raise UserError(f"reward model: expected an [A={n_a}][K={k}] table, got shape {list(reward.shape)}")
    arrays = POMDPArrays(transition=transition, observation=np.broadcast_to(table, (n_a, *table.shape)).copy(),
                         reward=reward, initial_belief=initial, first_observation=table)
    error = _filter_mismatch(dbmm, arrays, order, check_trials, check_steps)
    if error > tol:
        raise UserError(f"run: the model's filter is not the Bayes filter of its transition matrices and κ "
                        f"(largest belief difference {error:.2g} on random sequences: a residual or correction "
                        f"network is active), so the solver's values would not be the model's; {SIMULATE_INSTEAD}")
    return arrays


def _filter_mismatch(dbmm, arrays: POMDPArrays, order: list[int], trials: int, steps: int) -> float:
    """Largest difference between the DBMM's posterior beliefs and the exact Bayes filter of ``arrays``."""
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(arrays.n_observations, (trials, steps), generator=g)
    act = torch.randint(arrays.n_actions, (trials, steps), generator=g)
    with torch.no_grad():
        post = dbmm.filter(obs, act)["posterior_belief"].double().numpy()[..., order]  # published order
    o, a = obs.numpy(), act.numpy()
    b = arrays.initial_belief[None] * arrays.first_observation[:, o[:, 0]].T
    b /= b.sum(1, keepdims=True)
    worst = np.abs(b - post[:, 0]).max()
    for t in range(1, steps):
        b = np.einsum("ns,nst->nt", b, arrays.transition[a[:, t - 1]]) * arrays.first_observation[:, o[:, t]].T
        b /= b.sum(1, keepdims=True)
        worst = max(worst, np.abs(b - post[:, t]).max())
    return float(worst)


def tiger_pomdp(listen_accuracy: float = 0.85, listen_reward: float = -1.0, treasure: float = 10.0,
                tiger: float = -100.0) -> POMDPArrays:
    """The tiger problem (Kaelbling, Littman & Cassandra 1998): states tiger-left/right,
    actions listen / open-left / open-right, observations hear-left/right.

    >>> tiger_pomdp().reward[1].tolist()
    [-100.0, 10.0]
    """
    p = listen_accuracy
    listen = np.eye(2)
    reset = np.full((2, 2), 0.5)
    transition = np.stack([listen, reset, reset])
    hear = np.array([[p, 1 - p], [1 - p, p]])
    observation = np.stack([hear, reset, reset])
    reward = np.array([[listen_reward, listen_reward], [tiger, treasure], [treasure, tiger]])
    return POMDPArrays(transition, observation, reward, np.array([0.5, 0.5]))


# ------------------------------------------------------------------------ building blocks
def _successors(beliefs: np.ndarray, arrays: POMDPArrays) -> tuple[np.ndarray, np.ndarray]:
    """``(posterior [N, A, O, S], p(o | b, a) [N, A, O])``; rows with p = 0 are uniform."""
    pred = np.einsum("ns,ast->nat", beliefs, arrays.transition)
    joint = pred[:, :, :, None] * arrays.observation[None]  # [N, A, S', O]
    p_o = joint.sum(2)
    post = np.where(p_o[:, :, None, :] > 0, joint / np.maximum(p_o[:, :, None, :], 1e-300), 1.0 / arrays.n_states)
    return post.transpose(0, 1, 3, 2), p_o


def blind_policy_alphas(arrays: POMDPArrays, gamma: float) -> np.ndarray:
    """Values ``[A, S]`` of the blind policies "always a": ``(I − γ P_a)^{-1} R_a``. Lower bounds."""
    eye = np.eye(arrays.n_states)
    return np.stack([np.linalg.solve(eye - gamma * arrays.transition[a], arrays.reward[a])
                     for a in range(arrays.n_actions)])


def fast_informed_bound(arrays: POMDPArrays, gamma: float, tol: float = 1e-9,
                        max_iter: int = 100_000) -> np.ndarray:
    """The fast informed bound ``Q [A, S]`` (fixed point; ``V*(b) ≤ max_a Q_a·b``).

    Started from the MDP value (an upper bound); the FIB operator is a γ-contraction and
    monotone, so every iterate stays an upper bound.

    >>> q = fast_informed_bound(tiger_pomdp(), 0.95)
    >>> bool(q.max(0) @ [0.5, 0.5] > 19.0)
    True
    """
    _check_gamma(gamma)
    t, z, r = arrays.transition, arrays.observation, arrays.reward
    # MDP value iteration for the start.
    v = r.max(0) / (1 - gamma) if (r.max() <= 0) else np.full(arrays.n_states, r.max() / (1 - gamma))
    for _ in range(max_iter):
        v_new = (r + gamma * t @ v).max(0)
        if np.abs(v_new - v).max() < tol:
            v = v_new
            break
        v = v_new
    q = r + gamma * t @ v  # [A, S]
    tz = t[:, :, :, None] * z[:, None, :, :]  # [A, S, S', O]
    for _ in range(max_iter):
        # inner[a, s, o, a'] = Σ_s' P(s'|s,a) Z(o|s',a) Q_a'(s')
        inner = np.einsum("asto,bt->asob", tz, q)
        q_new = r + gamma * inner.max(-1).sum(-1)
        if np.abs(q_new - q).max() < tol:
            return q_new
        q = q_new
    return q


def point_backup(beliefs: np.ndarray, alphas: np.ndarray, arrays: POMDPArrays, gamma: float,
                 chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """The point-based Bellman backup of ``alphas [K, S]`` at ``beliefs [N, S]``.

    Returns ``(new_alphas [N, S], actions [N])``: for each belief the best one-step lookahead
    vector ``R_a + γ Σ_o argmax_{g ∈ G_{a,o}} g·b`` with ``G_{a,o} = {P_a diag(Z_{a,·,o}) α}``.
    """
    t, z, r = arrays.transition, arrays.observation, arrays.reward
    g = np.einsum("ast,ato,kt->aoks", t, z, alphas)  # [A, O, K, S]
    out_alpha, out_action = [], []
    a_idx = np.arange(arrays.n_actions)[None, :, None]
    o_idx = np.arange(arrays.n_observations)[None, None, :]
    for start in range(0, len(beliefs), chunk):
        b = beliefs[start:start + chunk]
        values = np.einsum("ns,aoks->naok", b, g)
        best = values.argmax(-1)  # [n, A, O]
        chosen = g[a_idx, o_idx, best]  # [n, A, O, S]
        cand = r[None] + gamma * chosen.sum(2)  # [n, A, S]
        act = np.einsum("nas,ns->na", cand, b).argmax(-1)
        out_alpha.append(cand[np.arange(len(b)), act])
        out_action.append(act)
    return np.concatenate(out_alpha), np.concatenate(out_action)


def sawtooth_upper(query: np.ndarray, points: np.ndarray, point_values: np.ndarray,
                   corner_values: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Sawtooth interpolation of an upper bound: ``[M]`` at ``query [M, S]``.

    ``V(b) = min(b·c, min_i [b·c + φ_i(b) (v_i − b_i·c)])`` with corner values ``c [S]``,
    point values ``v_i ≥ V*(b_i)`` at ``points [N, S]`` and ``φ_i(b) = min_{s: b_i(s) > 0}
    b(s) / b_i(s)``. Any convex function below the corners and the points lies below it.
    """
    base = query @ corner_values  # [M]
    if len(points) == 0:
        return base
    gain = point_values - points @ corner_values  # [N] (≤ 0 when the point improves on corners)
    support = points > 0
    inv = np.where(support, 1.0 / np.where(support, points, 1.0), 0.0)  # [N, S]
    out = np.empty(len(query))
    for start in range(0, len(query), chunk):
        q = query[start:start + chunk]
        ratio = np.where(support[None], q[:, None, :] * inv[None], np.inf)
        phi = ratio.min(-1)  # [m, N]
        b = base[start:start + chunk]
        out[start:start + chunk] = np.minimum(b, (b[:, None] + phi * gain[None]).min(-1))
    return out


class FreudenthalGrid:
    """The regular grid of resolution ``m`` on the belief simplex and its Freudenthal triangulation.

    Grid beliefs have coordinates in multiples of ``1/m``; there are ``C(m + S − 1, S − 1)`` of
    them. Any belief lies in one simplex of the triangulation (Freudenthal, as in Lovejoy 1991)
    and is the convex combination of its ``S`` vertices given by :meth:`interpolate`, found in
    ``O(S log S)``. A convex function (``V*``) lies below the interpolation of its grid values,
    so value iteration with interpolated successor values is an upper bound (:func:`grid_upper`).

    >>> grid = FreudenthalGrid(3, 2)
    >>> len(grid.beliefs)
    6
    >>> idx, w = grid.interpolate(np.array([[0.5, 0.25, 0.25]]))
    >>> bool(np.allclose(w @ grid.beliefs[idx[0]], [0.5, 0.25, 0.25]))
    True
    """

    def __init__(self, n_states: int, resolution: int):
        import itertools

        if n_states < 2 or resolution < 1:
            raise ValueError(f"grid: expected n_states ≥ 2 and resolution ≥ 1, got {n_states}, {resolution}")
        self.n_states, self.resolution = n_states, resolution
        m, n = resolution, n_states - 1
        # x_i = m Σ_{j ≥ i} b_j for i = 1..S−1: integers m ≥ x_1 ≥ ... ≥ x_{S−1} ≥ 0
        combos = np.array(list(itertools.combinations_with_replacement(range(m + 1), n)), dtype=np.int64)
        self._x = combos[:, ::-1].copy()
        if (m + 1) ** n >= 2 ** 62:
            raise ValueError(f"grid: resolution {m} with {n_states} states is too fine to index")
        codes = self._encode(self._x)
        self._order = np.argsort(codes)
        self._codes = codes[self._order]
        full = np.concatenate([np.full((len(self._x), 1), m), self._x, np.zeros((len(self._x), 1), np.int64)], 1)
        self.beliefs = (full[:, :-1] - full[:, 1:]) / m  # [G, S]

    @staticmethod
    def size(n_states: int, resolution: int) -> int:
        """Number of grid beliefs, ``C(m + S − 1, S − 1)``."""
        from math import comb

        return comb(resolution + n_states - 1, n_states - 1)

    def _encode(self, x: np.ndarray) -> np.ndarray:
        code = np.zeros(len(x), dtype=np.int64)
        for j in range(x.shape[1]):
            code = code * (self.resolution + 1) + x[:, j]
        return code

    def _lookup(self, codes: np.ndarray) -> np.ndarray:
        """Grid index of each code, -1 where the code is not a grid belief."""
        pos = np.clip(np.searchsorted(self._codes, codes), 0, len(self._codes) - 1)
        return np.where(self._codes[pos] == codes, self._order[pos], -1)

    def interpolate(self, beliefs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vertex indices ``[N, S]`` and barycentric weights ``[N, S]`` of ``beliefs [N, S]``."""
        m, n = self.resolution, self.n_states - 1
        x = m * np.cumsum(beliefs[:, ::-1], 1)[:, ::-1][:, 1:]
        # x is non-increasing in exact arithmetic; keep it so under rounding (else a vertex
        # could leave the simplex), and snap coordinates within 1e-9 of a grid line onto it
        x = np.clip(np.minimum.accumulate(x, axis=1), 0.0, m)
        x = np.where(np.abs(x - np.round(x)) < 1e-9, np.round(x), x)
        base = np.floor(x)
        frac = np.clip(x - base, 0.0, 1.0)
        order = np.argsort(-frac, 1, kind="stable")
        sorted_frac = np.take_along_axis(frac, order, 1)
        weights = np.empty((len(beliefs), n + 1))
        weights[:, 0] = 1.0 - sorted_frac[:, 0]
        weights[:, 1:n] = sorted_frac[:, :-1] - sorted_frac[:, 1:]
        weights[:, n] = sorted_frac[:, -1]
        vertex = base.astype(np.int64)
        rows = np.arange(len(beliefs))
        index = np.empty((len(beliefs), n + 1), dtype=np.int64)
        index[:, 0] = self._lookup(self._encode(vertex))
        for k in range(n):
            vertex = vertex.copy()
            vertex[rows, order[:, k]] += 1
            # a vertex of zero weight may fall outside the simplex: point it anywhere valid
            inside = (vertex <= m).all(1)
            code = self._encode(np.minimum(vertex, m))
            index[:, k + 1] = np.where(inside, self._lookup(code), -1)
        index = np.where(weights > 1e-12, index, np.maximum(index, 0))
        if (index < 0).any():
            raise AssertionError("Freudenthal interpolation left the grid")
        return index, weights

    def value(self, beliefs: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Interpolated ``values [G]`` at ``beliefs [N, S]``: ``[N]``."""
        index, weights = self.interpolate(beliefs)
        return (values[index] * weights).sum(-1)


def grid_resolution(n_states: int, max_points: int) -> int:
    """The finest resolution whose grid has at most ``max_points`` beliefs (0 when none fits).

    >>> grid_resolution(5, 150_000), FreudenthalGrid.size(5, 41)
    (41, 148995)
    """
    m = 0
    while (FreudenthalGrid.size(n_states, m + 1) <= max_points and m < 100_000
           and (m + 2) ** (n_states - 1) < 2 ** 62):
        m += 1
    return m


def grid_upper(arrays: POMDPArrays, gamma: float, grid: FreudenthalGrid, start: np.ndarray,
               tol: float = 1e-6, max_iter: int = 5_000) -> np.ndarray:
    """Upper-bound values ``[G]`` at the grid beliefs: value iteration with interpolated successors.

    ``U(g) = max_a [g·R_a + γ Σ_o p(o | g, a) Ũ(g^{a,o})]`` where ``Ũ`` interpolates U over the
    triangulation. Since V* is convex, ``Ũ ≥ V*`` wherever ``U ≥ V*`` on the grid, so the fixed
    point is above V*. Iteration stops at a sup-norm change below ``tol``; the result is raised by
    ``γ·tol / (1 − γ)``, which bounds the distance to the fixed point, so it stays valid.
    ``start [G]`` is the first iterate (e.g. the fast informed bound at the grid beliefs).
    """
    import scipy.sparse as sparse

    n_grid, n_s, n_o = len(grid.beliefs), arrays.n_states, arrays.n_observations
    operators = []
    chunk = max(1, 200_000 // max(1, n_o))
    for a in range(arrays.n_actions):
        rows, cols, vals = [], [], []
        for lo in range(0, n_grid, chunk):
            b = grid.beliefs[lo:lo + chunk]
            pred = b @ arrays.transition[a]  # [n, S']
            joint = pred[:, :, None] * arrays.observation[a][None]  # [n, S', O]
            p_o = joint.sum(1)  # [n, O]
            post = (joint / np.maximum(p_o[:, None, :], 1e-300)).transpose(0, 2, 1).reshape(-1, n_s)
            post = np.where(p_o.reshape(-1, 1) > 0, post, 1.0 / n_s)
            index, weights = grid.interpolate(post)
            rows.append(np.repeat(np.arange(lo, lo + len(b)), n_o * n_s))
            cols.append(index.reshape(-1))
            vals.append((weights * p_o.reshape(-1, 1)).reshape(-1))
        operators.append(sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                           shape=(n_grid, n_grid)))
    immediate = grid.beliefs @ arrays.reward.T  # [G, A]
    value = np.array(start, dtype=np.float64)
    for _ in range(max_iter):
        new = np.max([immediate[:, a] + gamma * (operators[a] @ value) for a in range(arrays.n_actions)], 0)
        change = np.abs(new - value).max()
        value = new
        if change < tol:
            break
    return value + gamma * change / (1 - gamma)


def _check_gamma(gamma: float) -> None:
    if not (isinstance(gamma, (int, float)) and 0.0 < gamma < 1.0):
        raise ValueError(f"gamma: expected a discount in (0, 1), got {gamma!r}")


# --------------------------------------------------------------------------- the solver
@dataclasses.dataclass
class PBVIConfig:
    """Options of :func:`solve_pomdp`.

    Attributes:
        max_beliefs: size limit of the reachable belief set.
        min_distance: a successor belief joins the set only if its L1 distance to every
            point already in it exceeds this.
        expansions: rounds of belief-set expansion (each adds the successors of the newest
            points, then runs value iteration).
        backups: point-based backup sweeps after each expansion (stops early at ``tol``).
        tol: stop the sweeps when no point's lower value changes by more than this.
        upper_sweeps: sawtooth upper-bound sweeps over the belief set (0: FIB only).
        trials: at most this many heuristic search trials after the sweeps (HSVI, Smith &
            Simmons 2004: from the start, follow the action best for the upper bound and the
            observation whose successor's gap weighs most; back up both bounds at every belief
            visited, on the way back). 0: none.
        target_gap: stop the trials when the relative gap ``(upper − lower) / |lower|`` at
            the start is at most this.
        max_depth: length limit of a trial.
        max_seconds: wall-clock limit of the trials (the bounds stay valid when it stops them).
        grid_points: size limit of the Freudenthal grid of the grid upper bound (the finest
            resolution that fits; 0: no grid).
    """

    max_beliefs: int = 300
    min_distance: float = 1e-3
    expansions: int = 30
    backups: int = 400
    tol: float = 1e-6
    upper_sweeps: int = 200
    trials: int = 2000
    target_gap: float = 2.5e-3
    max_depth: int = 150
    max_seconds: float = 100.0
    grid_points: int = 150_000

    def __post_init__(self):
        for name in ("max_beliefs", "expansions", "backups", "upper_sweeps", "trials", "max_depth", "grid_points"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0 or (name == "max_beliefs" and value < 1):
                raise ValueError(f"{name}: expected a non-negative int (max_beliefs ≥ 1), got {value!r}")
        for name in ("min_distance", "tol", "target_gap", "max_seconds"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value >= 0):
                raise ValueError(f"{name}: expected a non-negative number, got {value!r}")


@dataclasses.dataclass
class Solution:
    """Result of :func:`solve_pomdp`.

    Attributes:
        alphas: ``[K, S]`` lower-bound alpha vectors; ``actions [K]`` their first actions.
        fib: ``[A, S]`` fast-informed-bound vectors.
        points, point_upper: belief set ``[N, S]`` and its upper values ``[N]`` (sawtooth).
        corner_upper: ``[S]`` upper values at the corners (point masses) of the simplex.
        gamma: the discount.
        belief: ``[S]`` the belief the bounds are reported for (before o_0).
        lower, upper: bounds on the optimal value at ``belief`` (averaged over o_0 when the
            process starts with an observation).
        grid, grid_upper: the :class:`FreudenthalGrid` and its upper values ``[G]``, or ``None``.
        stats: counts and timings of the phases (for ``solution.json``).
    """

    alphas: np.ndarray
    actions: np.ndarray
    fib: np.ndarray
    points: np.ndarray
    point_upper: np.ndarray
    corner_upper: np.ndarray
    gamma: float
    belief: np.ndarray
    lower: float
    upper: float
    grid: FreudenthalGrid | None = None
    grid_upper: np.ndarray | None = None
    stats: dict = dataclasses.field(default_factory=dict)

    def lower_value(self, beliefs: np.ndarray) -> np.ndarray:
        """``max_k α_k·b`` ``[N]`` at ``beliefs [N, S]``."""
        return (beliefs @ self.alphas.T).max(-1)

    def upper_value(self, beliefs: np.ndarray) -> np.ndarray:
        """The tightest valid upper bound ``[N]``: min(FIB, grid, sawtooth over the points)."""
        return _UpperBound(self.fib, self.grid, self.grid_upper, self.points, self.point_upper,
                           self.corner_upper)(beliefs)

    def action(self, beliefs: np.ndarray) -> np.ndarray:
        """The PBVI policy's action ``[N]`` at ``beliefs [N, S]``."""
        return self.actions[(beliefs @ self.alphas.T).argmax(-1)]


class _UpperBound:
    """min(FIB, grid interpolation, sawtooth) — each an upper bound of V*, so the minimum is one."""

    def __init__(self, fib, grid, grid_values, points, point_values, corners):
        self.fib, self.grid, self.grid_values = fib, grid, grid_values
        self.points, self.point_values, self.corners = points, point_values, corners

    def fixed(self, beliefs: np.ndarray) -> np.ndarray:
        """min(FIB, grid) ``[N]``: the part that the sawtooth sweeps do not change."""
        value = (beliefs @ self.fib.T).max(-1)
        if self.grid is not None:
            value = np.minimum(value, self.grid.value(beliefs, self.grid_values))
        return value

    def __call__(self, beliefs: np.ndarray) -> np.ndarray:
        return np.minimum(self.fixed(beliefs), sawtooth_upper(beliefs, self.points, self.point_values, self.corners))


def _expand(points: np.ndarray, frontier: np.ndarray, arrays: POMDPArrays, cfg: PBVIConfig) -> np.ndarray:
    """New points: the successors of ``frontier`` farther than ``min_distance`` from every point."""
    post, p_o = _successors(frontier, arrays)
    cand = post[p_o > 1e-12]
    if len(cand) == 0:
        return cand
    cand = np.unique(np.round(cand, 12), axis=0)
    room = cfg.max_beliefs - len(points)
    new: list[np.ndarray] = []
    # distances to the existing set, vectorised; greedy among the candidates themselves
    dist = np.abs(cand[:, None, :] - points[None]).sum(-1).min(-1)
    order = np.argsort(-dist)
    for i in order:
        if room <= 0 or dist[i] <= cfg.min_distance:
            break
        c = cand[i]
        if new and np.abs(np.stack(new) - c).sum(-1).min() <= cfg.min_distance:
            continue
        new.append(c)
        room -= 1
    return np.stack(new) if new else cand[:0]


def solve_pomdp(arrays: POMDPArrays, gamma: float = 0.95, config: PBVIConfig | None = None,
                progress=None) -> Solution:
    """PBVI lower bound + policy and an upper bound (FIB, grid, sawtooth) for the start of ``arrays``.

    Phases: (1) the fast informed bound; (2) the grid upper bound on the finest Freudenthal
    grid of at most ``grid_points`` beliefs; (3) PBVI over the reachable beliefs with sawtooth
    sweeps of the upper bound over the same points; (4) heuristic search trials (HSVI) refining
    both bounds until the relative gap at the start is at most ``target_gap``.

    Args:
        arrays: the POMDP.
        gamma: discount in (0, 1).
        config: :class:`PBVIConfig`.
        progress: optional callable ``(phase, n_points, lower, upper)`` called after each round.

    >>> sol = solve_pomdp(tiger_pomdp(), 0.95, PBVIConfig(max_beliefs=200, expansions=20))
    >>> round(sol.lower, 1), round(sol.upper, 1)
    (19.4, 19.4)
    """
    import time

    _check_gamma(gamma)
    cfg = config or PBVIConfig()
    clock = time.perf_counter()
    stats: dict = {}
    starts, start_p = arrays.start_beliefs()
    fib = fast_informed_bound(arrays, gamma)
    corners = fib.max(0)
    grid = grid_values = None
    resolution = grid_resolution(arrays.n_states, cfg.grid_points) if cfg.grid_points else 0
    if resolution >= 1:
        grid = FreudenthalGrid(arrays.n_states, resolution)
        grid_values = grid_upper(arrays, gamma, grid, (grid.beliefs @ fib.T).max(-1))
        corners = np.minimum(corners, grid.value(np.eye(arrays.n_states), grid_values))
    stats.update(grid_resolution=resolution, grid_points=0 if grid is None else len(grid.beliefs),
                 seconds_grid=time.perf_counter() - clock)
    points = np.unique(np.concatenate([starts, arrays.initial_belief[None]]), axis=0)
    frontier = points
    alphas = blind_policy_alphas(arrays, gamma)
    actions = np.arange(arrays.n_actions)

    def upper_fn(point_set, point_values, corner_values):
        return _UpperBound(fib, grid, grid_values, point_set, point_values, corner_values)

    upper_pts = upper_fn(points[:0], np.zeros(0), corners)(points)

    def report() -> tuple[float, float]:
        lo = float(start_p @ (starts @ alphas.T).max(-1))
        return lo, float(start_p @ upper_fn(points, upper_pts, corners)(starts))

    for rnd in range(cfg.expansions + 1):
        if rnd > 0:
            new = _expand(points, frontier, arrays, cfg)
            if len(new) == 0 and len(frontier) == 0:
                break
            frontier = new
            if len(new):
                new_upper = upper_fn(points, upper_pts, corners)(new)
                points = np.concatenate([points, new])
                upper_pts = np.concatenate([upper_pts, new_upper])
        # lower bound: point-based backups until the point values settle
        values = (points @ alphas.T).max(-1)
        for _ in range(cfg.backups):
            new_alphas, new_actions = point_backup(points, alphas, arrays, gamma)
            # keep the old vector where the backup did not improve a point (it cannot hurt the bound)
            alphas, idx = np.unique(np.concatenate([new_alphas, alphas]), axis=0, return_index=True)
            actions = np.concatenate([new_actions, actions])[idx]
            alphas, actions = _prune_pointwise(points, alphas, actions)
            new_values = (points @ alphas.T).max(-1)
            change = np.abs(new_values - values).max()
            values = new_values
            if change < cfg.tol:
                break
        # upper bound: Bellman backups of the sawtooth values at the points and at the corners
        # (the corners start at FIB and tighten too; without that, beliefs near a corner keep
        # the loose FIB value and it propagates back along the listen/do-nothing chains)
        corners_and_points = np.concatenate([np.eye(arrays.n_states), points])
        post, p_o = _successors(corners_and_points, arrays)
        n, a_n, o_n, s_n = post.shape
        flat_post = post.reshape(-1, s_n)
        # the FIB and grid parts of the successors' bound do not change between sweeps
        fixed = upper_fn(points, upper_pts, corners).fixed(flat_post)
        for _ in range(cfg.upper_sweeps):
            succ = np.minimum(fixed, sawtooth_upper(flat_post, points, upper_pts, corners)).reshape(n, a_n, o_n)
            q = corners_and_points @ arrays.reward.T + gamma * (p_o * succ).sum(-1)  # [S + N, A]
            backed = q.max(-1)
            new_corners = np.minimum(corners, backed[:s_n])
            new_upper = np.minimum(upper_pts, backed[s_n:])
            change = max(np.abs(new_upper - upper_pts).max(), np.abs(new_corners - corners).max())
            upper_pts, corners = new_upper, new_corners
            if change < cfg.tol:
                break
        lo, up = report()
        if progress is not None:
            progress(f"round {rnd}", len(points), lo, up)
        if len(frontier) == 0 and rnd > 0:
            break
    stats.update(seconds_pbvi=time.perf_counter() - clock - stats["seconds_grid"], pbvi_points=len(points))
    if cfg.trials > 0:
        start_trials = time.perf_counter()
        alphas, actions, points, upper_pts, corners, n_trials = _heuristic_search(
            arrays, gamma, cfg, starts, start_p, upper_fn, alphas, actions, points, upper_pts, corners, progress)
        stats.update(trials=n_trials, seconds_trials=time.perf_counter() - start_trials)
    lo, up = report()
    stats.update(seconds=time.perf_counter() - clock, n_points=len(points))
    return Solution(alphas=alphas, actions=actions, fib=fib, points=points, point_upper=upper_pts, corner_upper=corners,
                    gamma=float(gamma), belief=arrays.initial_belief.copy(), lower=lo, upper=up, grid=grid,
                    grid_upper=grid_values, stats=stats)


class _GrowingRows:
    """Rows ``[n, S]`` (and one value per row) appended one at a time, stored with spare capacity."""

    def __init__(self, rows: np.ndarray, values: np.ndarray):
        self._rows = np.array(rows, dtype=np.float64).reshape(len(rows), -1)
        self._values = np.array(values, dtype=np.float64)
        self.n = len(rows)

    @property
    def rows(self) -> np.ndarray:
        return self._rows[:self.n]

    @property
    def values(self) -> np.ndarray:
        return self._values[:self.n]

    def append(self, row: np.ndarray, value: float) -> None:
        if self.n == len(self._rows):
            self._rows = np.concatenate([self._rows, np.empty_like(self._rows)])
            self._values = np.concatenate([self._values, np.empty_like(self._values)])
        self._rows[self.n] = row
        self._values[self.n] = value
        self.n += 1


def _heuristic_search(arrays, gamma, cfg, starts, start_p, upper_fn, alphas, actions, points, upper_pts, corners,
                      progress):
    """HSVI-style trials (Smith & Simmons 2004) refining both bounds where the start's value depends.

    A trial starts at the start belief with the largest weighted gap, then repeatedly takes the
    action with the best upper Q value and the observation whose successor has the largest
    ``p(o | b, a) · (gap − ε γ^{−depth})``, until the gap at the current belief is below
    ``ε γ^{−depth}`` (ε: the target gap at the start). On the way back every visited belief gets a
    point-based backup of the lower bound (a new alpha vector when it improves the value there)
    and an exact Bellman backup of the upper bound (a new sawtooth point). Both stay valid bounds:
    a backup of a lower (upper) bound is a lower (upper) bound.
    """
    import time

    t0 = time.perf_counter()
    r = arrays.reward
    tz = arrays.transition[:, :, :, None] * arrays.observation[:, None, :, :]  # [A, S, S', O]
    lower_set = _GrowingRows(alphas, actions)
    upper_set = _GrowingRows(points, upper_pts)
    seen = _GrowingRows(points, np.zeros(len(points)))

    def lower(b):
        return (b @ lower_set.rows.T).max(-1)

    def upper(b):
        return upper_fn_now(b)

    def refresh():
        nonlocal upper_fn_now
        upper_fn_now = upper_fn(upper_set.rows, upper_set.values, corners)

    upper_fn_now = None
    refresh()

    def upper_q(b, post, p_o):
        succ = upper(post.reshape(-1, arrays.n_states)).reshape(p_o.shape)
        return r @ b + gamma * (p_o * succ).sum(-1)  # [A]

    def backup(b):
        post, p_o = _successors(b[None], arrays)
        post, p_o = post[0], p_o[0]
        value = upper_q(b, post, p_o).max()
        if value < upper(b[None])[0] - 1e-9:
            upper_set.append(b, value)
            refresh()
        # lower: for each (a, o) the best vector at b^{a,o}, then R_a + γ Σ_o P_a diag(Z_{a,·,o}) α
        best = (post.reshape(-1, arrays.n_states) @ lower_set.rows.T).argmax(-1).reshape(p_o.shape)
        cand = r + gamma * np.einsum("asto,aot->as", tz, lower_set.rows[best])  # [A, S]
        act = int((cand @ b).argmax())
        if cand[act] @ b > lower(b[None])[0] + 1e-9:
            lower_set.append(cand[act], float(act))
        seen.append(b, 0.0)

    def root():
        gaps = upper(starts) - lower(starts)
        return gaps, float(start_p @ gaps), float(start_p @ lower(starts))

    n_trials = 0
    while n_trials < cfg.trials:
        gaps, gap, lo = root()
        eps = cfg.target_gap * abs(lo)
        if gap <= eps or time.perf_counter() - t0 > cfg.max_seconds:
            break
        n_trials += 1
        b = starts[int(np.argmax(start_p * gaps))]
        path = []
        for depth in range(cfg.max_depth):
            threshold = eps * gamma ** -depth
            if upper(b[None])[0] - lower(b[None])[0] <= threshold:
                break
            path.append(b)
            post, p_o = _successors(b[None], arrays)
            post, p_o = post[0], p_o[0]
            a = int(upper_q(b, post, p_o).argmax())
            excess = p_o[a] * (upper(post[a]) - lower(post[a]) - threshold / gamma)
            b = post[a, int(excess.argmax())]
        for b in reversed(path):
            backup(b)
        if n_trials % 25 == 0:
            # keep only vectors that are best at some belief seen (the others set no value there)
            keep = np.unique((seen.rows @ lower_set.rows.T).argmax(-1))
            lower_set = _GrowingRows(lower_set.rows[keep], lower_set.values[keep])
            if progress is not None:
                _, gap, lo = root()
                progress(f"trial {n_trials}", upper_set.n, lo, lo + gap)
    keep = np.unique((seen.rows @ lower_set.rows.T).argmax(-1))
    return (lower_set.rows[keep].copy(), lower_set.values[keep].astype(np.int64), upper_set.rows.copy(),
            upper_set.values.copy(), corners, n_trials)


def _prune_pointwise(points: np.ndarray, alphas: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep only the vectors that are best at some point (the rest never set a point value)."""
    keep = np.unique((points @ alphas.T).argmax(-1))
    return alphas[keep], actions[keep]


# ------------------------------------------------------------------ several models at once
def mixture_arrays(members: list[POMDPArrays], weights: np.ndarray | None = None) -> POMDPArrays:
    """The POMDP whose hidden state is (member m, state k of m): one of the models is the true one.

    Block-diagonal transitions (the member never changes), each member's observation law and
    rewards, initial belief ``weights[m] · b0_m``. A belief over it is the posterior over which
    member is right and its state; PBVI on it gives a policy robust across the members (it
    maximises the weighted mean of their values, learning the member from the inspections).

    >>> t = tiger_pomdp()
    >>> mixture_arrays([t, t]).n_states
    4
    """
    if not members:
        raise ValueError("members: expected at least one POMDP")
    a_n, o_n = members[0].n_actions, members[0].n_observations
    for i, m in enumerate(members):
        if (m.n_actions, m.n_observations) != (a_n, o_n):
            raise ValueError(f"member {i}: {m.n_actions} actions and {m.n_observations} observations, "
                             f"member 0 has {a_n} and {o_n}")
    w = np.full(len(members), 1.0 / len(members)) if weights is None else np.asarray(weights, dtype=np.float64)
    sizes = [m.n_states for m in members]
    n = sum(sizes)
    transition = np.zeros((a_n, n, n))
    lo = 0
    for m, k in zip(members, sizes):
        transition[:, lo:lo + k, lo:lo + k] = m.transition
        lo += k
    first = None
    if all(m.first_observation is not None for m in members):
        first = np.concatenate([m.first_observation for m in members])
    return POMDPArrays(transition=transition, observation=np.concatenate([m.observation for m in members], 1),
                       reward=np.concatenate([m.reward for m in members], 1),
                       initial_belief=np.concatenate([wi * m.initial_belief for wi, m in zip(w, members)]),
                       first_observation=first)


def evaluate_alpha_policy(world: POMDPArrays, belief_model: POMDPArrays, alphas: np.ndarray, actions: np.ndarray,
                          gamma: float, trials: int = 2000, steps: int = 200, seed: int = 0) -> tuple[float, float]:
    """Monte-Carlo value ``(mean, standard error)`` of an alpha-vector policy acting on the exact
    belief of ``belief_model`` while the inspections come from ``world`` (another model, e.g. an
    ensemble member). Discounted returns over ``steps`` steps (γ^200 ≈ 3.5e-5 at γ = 0.95)."""
    rng = np.random.default_rng(seed)

    def draw(p):
        return (rng.random((len(p), 1)) > p.cumsum(1)).sum(1).clip(max=p.shape[1] - 1)

    if world.first_observation is None or belief_model.first_observation is None:
        raise ValueError("evaluate_alpha_policy: both models need the observation emitted at reset")
    s = draw(np.broadcast_to(world.initial_belief, (trials, world.n_states)))
    o = draw(world.first_observation[s])
    b = belief_model.initial_belief[None] * belief_model.first_observation[:, o].T
    b /= np.maximum(b.sum(1, keepdims=True), 1e-300)
    ret = np.zeros(trials)
    for t in range(steps):
        a = actions[(b @ alphas.T).argmax(-1)]
        ret += gamma ** t * world.reward[a, s]
        s = draw(world.transition[a, s])
        o = draw(world.observation[a, s])
        b = np.einsum("ns,nst->nt", b, belief_model.transition[a]) * belief_model.observation[a, :, o]
        total = b.sum(1, keepdims=True)
        b = np.where(total > 0, b / np.maximum(total, 1e-300), belief_model.initial_belief[None])
    return float(ret.mean()), float(ret.std() / np.sqrt(trials))


# ---------------------------------------------------------------------------- the policy
class AlphaVectorPolicy(TensorDictModuleBase):
    """The PBVI policy acting on the exact belief: ``action = actions[argmax_k α_k·b]``.

    Args:
        alphas: ``[K, S]``; actions: ``[K]`` int.
        belief_key: key of the exact belief ``[*batch, S]`` (the ``ExactBayesFilter`` writes
            ``bayes_belief``).
        action_key: key written (int64 ``[*batch]``).

    >>> import torch
    >>> from tensordict import TensorDict
    >>> policy = AlphaVectorPolicy(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([2, 1]))
    >>> policy(TensorDict({"bayes_belief": torch.tensor([[0.2, 0.8]])}, [1]))["action"].tolist()
    [1]
    """

    def __init__(self, alphas, actions, belief_key: NestedKey = "bayes_belief", action_key: NestedKey = "action"):
        super().__init__()
        alphas = torch.as_tensor(alphas, dtype=torch.float64)
        actions = torch.as_tensor(actions, dtype=torch.int64)
        if alphas.ndim != 2 or actions.shape != alphas.shape[:1]:
            raise ValueError(f"alphas [K, S] and actions [K] expected, got {tuple(alphas.shape)} and "
                             f"{tuple(actions.shape)}")
        self.register_buffer("alphas", alphas)
        self.register_buffer("actions", actions)
        self.in_keys = [belief_key]
        self.out_keys = [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        belief = tensordict.get(self.in_keys[0])
        if belief.shape[-1] != self.alphas.shape[1]:
            raise ValueError(f"{self.in_keys[0]!r}: expected {self.alphas.shape[1]} states, "
                             f"got shape {tuple(belief.shape)}")
        best = (belief.to(torch.float64) @ self.alphas.T).argmax(-1)
        tensordict.set(self.out_keys[0], self.actions[best])
        return tensordict


# ------------------------------------------------------------------------------- storage
SOLUTION_JSON = "solution.json"
POLICY_FILE = "policy.pt"
POLICY_KIND = "alpha_vectors"


def save_solution(solution: Solution, run_dir: str | os.PathLike, *, horizon: int | None = None,
                  costs: str = "", model: str = "", model_path: str | None = None, benchmark: str | None = None,
                  extra: dict | None = None, policy_extra: dict | None = None) -> Path:
    """Write ``solution.json`` and ``policy.pt`` (the alpha-vector policy), atomically.

    ``solution.json``: ``lower``, ``upper`` (bounds on the optimal discounted value at the start),
    ``gap`` = (upper − lower) / |lower| (relative), ``gap_abs``, ``gamma``, ``horizon``,
    ``n_alpha``, ``seconds``, ``costs`` (where the rewards came from), ``model`` (the fitted
    model's file or the benchmark's name), the solver's phase statistics, plus ``extra``.

    ``policy.pt``: ``{"kind": "alpha_vectors", "alphas": float64 [N, K], "actions": int64 [N],
    "gamma", "model_path" (absolute path of the fitted model, or None), "benchmark" (or None),
    "state_order": "learned_model.json"}``: acting greedily, ``actions[argmax_n alphas[n]·b]``,
    on a belief ``b`` over the states in the order of ``learned_model.json`` (for a benchmark,
    its own state order). ``policy_extra`` adds entries to ``policy.pt``.

    Returns the run dir.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    gap_abs = solution.upper - solution.lower
    summary = {"lower": solution.lower, "upper": solution.upper, "gap": gap_abs / max(abs(solution.lower), 1e-12),
               "gap_abs": gap_abs, "gamma": solution.gamma, "horizon": horizon, "n_alpha": int(len(solution.alphas)),
               "seconds": solution.stats.get("seconds"), "costs": costs, "model": model,
               "belief": solution.belief.tolist(), "solver": solution.stats, **(extra or {})}
    atomic_write_text(run_dir / SOLUTION_JSON, json.dumps(summary, indent=2))
    payload = {"kind": POLICY_KIND, "alphas": torch.from_numpy(np.ascontiguousarray(solution.alphas)).double(),
               "actions": torch.from_numpy(np.asarray(solution.actions)).long(), "gamma": float(solution.gamma),
               "model_path": None if model_path is None else str(Path(model_path).resolve()),
               "benchmark": benchmark, "state_order": "learned_model.json",
               "belief": torch.from_numpy(solution.belief), "lower": solution.lower, "upper": solution.upper,
               **(policy_extra or {})}
    atomic_torch_save(run_dir / POLICY_FILE, payload)
    return run_dir


def load_solution(path: str | os.PathLike, belief_key: NestedKey = "bayes_belief") -> AlphaVectorPolicy:
    """The :class:`AlphaVectorPolicy` saved by :func:`save_solution` (a run dir or its ``policy.pt``)."""
    path = Path(path)
    if path.is_dir():
        path = path / POLICY_FILE
    if not path.exists():
        raise ValueError(f"path: no alpha-vector policy at {path}")
    payload = torch.load(path, weights_only=True)
    if not isinstance(payload, dict) or payload.get("kind") != POLICY_KIND:
        kind = payload.get("kind") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"path: {path} is not an alpha-vector policy file (kind {kind!r})")
    return AlphaVectorPolicy(payload["alphas"], payload["actions"], belief_key=belief_key)
