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
    n_actions, n_states = transition.shape[:2]
    loglik = model.obs_loglik(torch.arange(n_obs, device=model.transition.device))  # [O, S]
    table = loglik.double().exp().T.cpu().numpy()  # [S, O]
    table = table / table.sum(-1, keepdims=True)
    states = torch.arange(n_states, device=env.device).repeat(n_actions)
    actions = torch.arange(n_actions, device=env.device).repeat_interleave(n_states)
    reward = env._reward(states, actions).reshape(n_actions, n_states).double().cpu().numpy()
    return POMDPArrays(transition=transition, observation=np.broadcast_to(table, (n_actions, *table.shape)).copy(),
                       reward=reward, initial_belief=model.initial_belief.double().cpu().numpy(),
                       first_observation=table)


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
    """

    max_beliefs: int = 300
    min_distance: float = 1e-3
    expansions: int = 30
    backups: int = 400
    tol: float = 1e-6
    upper_sweeps: int = 200

    def __post_init__(self):
        for name in ("max_beliefs", "expansions", "backups", "upper_sweeps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0 or (name == "max_beliefs" and value < 1):
                raise ValueError(f"{name}: expected a non-negative int (max_beliefs ≥ 1), got {value!r}")
        for name in ("min_distance", "tol"):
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

    def lower_value(self, beliefs: np.ndarray) -> np.ndarray:
        """``max_k α_k·b`` ``[N]`` at ``beliefs [N, S]``."""
        return (beliefs @ self.alphas.T).max(-1)

    def upper_value(self, beliefs: np.ndarray) -> np.ndarray:
        """The tightest valid upper bound ``[N]``: min(FIB, sawtooth over the points)."""
        fib = (beliefs @ self.fib.T).max(-1)
        return np.minimum(fib, sawtooth_upper(beliefs, self.points, self.point_upper, self.corner_upper))

    def action(self, beliefs: np.ndarray) -> np.ndarray:
        """The PBVI policy's action ``[N]`` at ``beliefs [N, S]``."""
        return self.actions[(beliefs @ self.alphas.T).argmax(-1)]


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
    """PBVI lower bound + policy, FIB and sawtooth upper bound, for the start of ``arrays``.

    Args:
        arrays: the POMDP.
        gamma: discount in (0, 1).
        config: :class:`PBVIConfig`.
        progress: optional callable ``(round, n_points, lower, upper)`` called after each round.

    >>> sol = solve_pomdp(tiger_pomdp(), 0.95, PBVIConfig(max_beliefs=200, expansions=20))
    >>> round(sol.lower, 1), round(sol.upper, 1)
    (19.4, 19.4)
    """
    _check_gamma(gamma)
    cfg = config or PBVIConfig()
    starts, start_p = arrays.start_beliefs()
    fib = fast_informed_bound(arrays, gamma)
    corners = fib.max(0)
    points = np.unique(np.concatenate([starts, arrays.initial_belief[None]]), axis=0)
    frontier = points
    alphas = blind_policy_alphas(arrays, gamma)
    actions = np.arange(arrays.n_actions)
    upper_pts = np.minimum((points @ fib.T).max(-1), np.inf)

    def report() -> tuple[float, float]:
        lo = float(start_p @ (starts @ alphas.T).max(-1))
        up_fib = (starts @ fib.T).max(-1)
        up = np.minimum(up_fib, sawtooth_upper(starts, points, upper_pts, corners))
        return lo, float(start_p @ up)

    for rnd in range(cfg.expansions + 1):
        if rnd > 0:
            new = _expand(points, frontier, arrays, cfg)
            if len(new) == 0 and len(frontier) == 0:
                break
            frontier = new
            if len(new):
                points = np.concatenate([points, new])
                upper_pts = np.concatenate([upper_pts, (new @ fib.T).max(-1)])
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
        for _ in range(cfg.upper_sweeps):
            post, p_o = _successors(corners_and_points, arrays)
            n, a_n, o_n, s_n = post.shape
            succ = sawtooth_upper(post.reshape(-1, s_n), points, upper_pts, corners).reshape(n, a_n, o_n)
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
            progress(rnd, len(points), lo, up)
        if len(frontier) == 0 and rnd > 0:
            break
    lo, up = report()
    return Solution(alphas=alphas, actions=actions, fib=fib, points=points, point_upper=upper_pts, corner_upper=corners,
                    gamma=float(gamma), belief=arrays.initial_belief.copy(), lower=lo, upper=up)


def _prune_pointwise(points: np.ndarray, alphas: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep only the vectors that are best at some point (the rest never set a point value)."""
    keep = np.unique((points @ alphas.T).argmax(-1))
    return alphas[keep], actions[keep]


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


def save_solution(solution: Solution, run_dir: str | os.PathLike, meta: dict | None = None) -> None:
    """Write ``solution.json`` (bounds) and ``policy.pt`` (alpha vectors), atomically."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    summary = {"lower": solution.lower, "upper": solution.upper, "gamma": solution.gamma,
               "belief": solution.belief.tolist(), "gap": solution.upper - solution.lower,
               "relative_gap": (solution.upper - solution.lower) / max(abs(solution.lower), 1e-12),
               "n_alphas": int(len(solution.alphas)), "n_points": int(len(solution.points)),
               **(meta or {})}
    atomic_write_text(run_dir / SOLUTION_JSON, json.dumps(summary, indent=2))
    payload = {"format": "dbmm-rl/alpha-policy", "version": 1,
               "alphas": torch.from_numpy(solution.alphas), "actions": torch.from_numpy(solution.actions).long(),
               "fib": torch.from_numpy(solution.fib), "gamma": solution.gamma,
               "belief": torch.from_numpy(solution.belief), "lower": solution.lower, "upper": solution.upper}
    atomic_torch_save(run_dir / POLICY_FILE, payload)


def load_solution(path: str | os.PathLike, belief_key: NestedKey = "bayes_belief") -> AlphaVectorPolicy:
    """The :class:`AlphaVectorPolicy` saved by :func:`save_solution` (a run dir or its ``policy.pt``)."""
    path = Path(path)
    if path.is_dir():
        path = path / POLICY_FILE
    if not path.exists():
        raise ValueError(f"path: no alpha-vector policy at {path}")
    payload = torch.load(path, weights_only=True)
    if payload.get("format") != "dbmm-rl/alpha-policy":
        raise ValueError(f"path: {path} is not an alpha-vector policy file (format {payload.get('format')!r})")
    return AlphaVectorPolicy(payload["alphas"], payload["actions"], belief_key=belief_key)
