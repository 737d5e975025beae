"""The next action for every asset: a saved policy applied to records.

:func:`load_policy` reads a policy from a run dir:

* a ``dbmm-solve`` dir (``policy.pt`` of alpha vectors ``[N, K]`` with their first actions):
  the belief is the filtered belief of the fitted DBMM the solver was given (``model_path``,
  the states in the order of ``learned_model.json``), or the exact Bayes belief of the
  benchmark it solved; the action is ``actions[argmax_n α_n·b]`` and the value
  ``max_n α_n·b``, the expected discounted reward-to-go under the model from that belief (a
  lower bound of the optimal one); the robust policy of an ensemble (``dbmm-solve run=`` on a
  ``dbmm-fit ensemble=N`` dir, ``DIR/robust/``) acts on the exact joint belief over (member,
  state) of the members' mixture, which learns from the inspections which member is right;
* a ``dbmm-rl`` dir (``policy_best.pt``, else ``policy.pt``): its actor on its own input (the
  DBMM belief, the exact belief, the raw observation or the LSTM over the observations so far),
  acting deterministically; the value is its critic's (PPO; DQN: the largest action value),
  in reward units.

:func:`recommend` runs it over records (``trial, t, observation, action``; a trial's last row
has no action yet: it is the decision to make now) and returns one row per (trial, t): the
recommended action after that row's observation given the trial's history up to it, its value
and the belief. A policy dir holding ``members/<i>/`` (one policy per member of a ``dbmm-fit
ensemble=N``, each a policy dir), and the ensemble's robust policy (which names them), also
report ``agree``: how many members recommend the same action on their own belief.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dbmm_rl.common.errors import UserError

__all__ = ["Policy", "load_policy", "recommend"]

ALPHA_FORMATS = ("alpha_vectors", "dbmm-rl/alpha-policy")
RL_FORMAT = "dbmm-rl/policy"


@dataclass
class Policy:
    """A policy ready to act on records (what :func:`load_policy` returns).

    Attributes:
        kind: ``"alpha_vectors"`` or ``"rl"``.
        source: the file it was read from.
        n_actions, n_observations: the spaces the records must fit.
        n_states: belief size reported (``None``: the policy acts on observations only).
        members: the policies of an ensemble's members (empty for a single fit).
    """

    kind: str
    source: str
    n_actions: int
    n_observations: int
    n_states: int | None
    members: list = field(default_factory=list)
    _act: Any = None  # callable(records) -> (belief [B, L, K] | None, action [B, L], value [B, L])

    def act(self, records):
        """``(belief [B, L, K] or None, action [B, L], value [B, L])`` on :class:`Records`."""
        return self._act(records)


# ------------------------------------------------------------------------------ beliefs
@torch.no_grad()
def dbmm_beliefs(dbmm, records, batch_size: int = 512) -> torch.Tensor:
    """The DBMM's filtered belief after o_t (its prior where o_t is missing): ``[B, L, K]``,
    in the DBMM's own state order. ``batch_size`` trials per filter call (512 keeps the
    filter's per-step arrays in cache: measured 9x faster per trial than 2048)."""
    data = records.data
    parts = []
    for lo in range(0, len(records), batch_size):
        d = data[lo:lo + batch_size]
        out = dbmm.filter(d["observation"], d["action"], mask=d["mask"], observed=d["observed"])
        parts.append(torch.where(d["observed"].unsqueeze(-1), out["posterior_belief"], out["prior_belief"]))
    return torch.cat(parts).double()


def json_state_order(dbmm) -> list[int] | None:
    """``learned_model.json``'s state order of a fitted DBMM (``None``: its own order)."""
    from dbmm_rl.decisions.learned_env import json_state_order as order

    try:
        return order(dbmm)
    except ValueError as err:
        raise UserError(str(err)) from None


def exact_beliefs(model, records) -> torch.Tensor:
    """The exact Bayes filter of a known model (prior where o_t is missing): ``[B, L, S]``."""
    from envs.inference import exact_filter

    d = records.data
    return exact_filter(model, d["observation"], d["action"], d["mask"], observed=d["observed"]).filtered.double()


def arrays_beliefs(arrays, records) -> torch.Tensor:
    """The exact Bayes filter of a finite POMDP given as arrays (:class:`~dbmm_rl.decisions.solver.
    POMDPArrays`; prior where o_t is missing): ``[B, L, S]`` float64, by the one forward algorithm
    (:func:`envs.hmm.hmm_filter`). o_0 is scored by ``first_observation``, o_t by
    ``observation[a_{t-1}]``."""
    from envs.hmm import hmm_filter

    d = records.data
    obs = d["observation"].long().clamp(0, arrays.n_observations - 1)  # missing: placeholders, never scored
    act = d["action"].long().clamp(0, arrays.n_actions - 1)
    observation = torch.as_tensor(arrays.observation, dtype=torch.float64)  # [A, S, O]
    first = arrays.first_observation if arrays.first_observation is not None else arrays.observation[0]
    lik = torch.empty(*obs.shape, arrays.n_states, dtype=torch.float64)
    lik[:, 0] = torch.as_tensor(first, dtype=torch.float64)[:, obs[:, 0]].T
    lik[:, 1:] = observation[act[:, :-1], :, obs[:, 1:]]  # [B, L-1, S]
    result = hmm_filter(torch.as_tensor(arrays.initial_belief, dtype=torch.float64),
                        torch.as_tensor(arrays.transition, dtype=torch.float64), None, act, obs_lik=lik,
                        observed=d["observed"] & d["mask"], keep_predicted=False)
    return result.filtered


# ------------------------------------------------------------------------------ loading
def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _benchmark_model(name: str):
    from dbmm_rl.benchmarks.registry import discrete_env

    try:
        return discrete_env(name, 1, 0).model
    except ValueError as err:
        raise UserError(f"policy benchmark {name!r}: {err}") from None


def _alpha_policy(path: Path, payload: dict) -> Policy:
    alphas = torch.as_tensor(payload["alphas"], dtype=torch.float64)
    actions = torch.as_tensor(payload["actions"], dtype=torch.int64)
    if alphas.ndim != 2 or actions.shape != alphas.shape[:1]:
        raise UserError(f"{str(path)!r}: alphas [N, K] and actions [N] expected, got {tuple(alphas.shape)} "
                        f"and {tuple(actions.shape)}")
    model_path = payload.get("model_path")
    benchmark = payload.get("benchmark")
    if model_path is None and benchmark is None:
        benchmark = _read_json(path.parent / "solution.json").get("env")
    if payload.get("member_sizes") is not None:  # the robust policy of an ensemble: the members' mixture
        mixture = _mixture(path, payload)
        n_obs, n_states, model_actions = mixture.n_observations, mixture.n_states, mixture.n_actions

        def belief(records):
            return arrays_beliefs(mixture, records)
    elif model_path is not None:
        from dbmm_rl.records.io import load_model

        try:
            dbmm = load_model(model_path)
        except ValueError as err:
            raise UserError(f"{str(path)!r}: model_path: {err}") from None
        if not dbmm.categorical:
            raise UserError(f"{str(path)!r}: the model at {model_path!r} has no finite states")
        spaces = dbmm.spaces()
        n_obs, n_states, model_actions = spaces["n_observations"], dbmm.family.n_states, spaces["n_actions"]
        order = json_state_order(dbmm)

        def belief(records):
            b = dbmm_beliefs(dbmm, records)
            return b if order is None else b[..., order]
    elif benchmark is not None:
        model = _benchmark_model(benchmark)
        n_obs, n_states, model_actions = model.n_observations, model.n_states, None

        def belief(records):
            return exact_beliefs(model, records)
    else:
        raise UserError(f"{str(path)!r}: the policy names neither a model file (model_path) nor a benchmark")
    if alphas.shape[1] != n_states:
        raise UserError(f"{str(path)!r}: alpha vectors over {alphas.shape[1]} states, the model has {n_states}")
    n_actions = int(actions.max()) + 1 if model_actions is None else int(model_actions)

    def act(records):
        b = belief(records)
        values, best = [], []
        flat = b.reshape(-1, b.shape[-1])
        for chunk in flat.split(65536):  # one GEMM [rows, K] x [K, N] per chunk, not [B, L, N] at once
            v, i = (chunk @ alphas.T).max(-1)
            values.append(v)
            best.append(i)
        return b, actions[torch.cat(best)].reshape(b.shape[:-1]), torch.cat(values).reshape(b.shape[:-1])

    return Policy("alpha_vectors", str(path), n_actions, int(n_obs), n_states, _act=act)


def _mixture(path: Path, payload: dict):
    """The POMDP of an ensemble-robust policy (``dbmm-solve run=`` on an ensemble): the members'
    models (``payload["members"]``, model files) as one mixture, (member, state) blocks in each
    member's learned_model.json order."""
    from dbmm_rl.decisions.solver import learned_pomdp_arrays, mixture_arrays
    from dbmm_rl.records.io import load_model

    members, sizes = payload.get("members") or [], list(payload["member_sizes"])
    if len(members) != len(sizes):
        raise UserError(f"{str(path)!r}: {len(members)} member models for {len(sizes)} member_sizes")
    worlds = []
    for i, (member, size) in enumerate(zip(members, sizes)):
        try:
            arrays = learned_pomdp_arrays(load_model(member), reward=None)
        except ValueError as err:
            raise UserError(f"{str(path)!r}: member {i} ({member!r}): {err}") from None
        if arrays.n_states != int(size):
            raise UserError(f"{str(path)!r}: member {i} ({member!r}) has {arrays.n_states} states, the policy "
                            f"was solved with {size}")
        worlds.append(arrays)
    return mixture_arrays(worlds)


def _rl_policy(path: Path, payload: dict) -> Policy:
    from omegaconf import OmegaConf
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import set_recurrent_mode

    from dbmm_rl.decisions.rl import belief_key, build_policy, load_frozen_dbmm, probe_env

    cfg = OmegaConf.create(payload["config"])
    dbmm = load_frozen_dbmm(cfg.dbmm_path) if cfg.belief == "dbmm" else None
    env = probe_env(cfg, dbmm)
    built = build_policy(cfg, env)
    built.actor.load_state_dict(payload["actor"])
    critic = None
    if built.critic is not None and payload.get("critic") is not None:
        built.critic.load_state_dict(payload["critic"])
        critic = built.critic
    scale = float(cfg.reward_scale)
    n_actions = int(env.action_spec.space.n)
    model = getattr(env.base_env, "model", None)
    n_obs = int(dbmm.spaces()["n_observations"] if dbmm is not None else model.n_observations)
    order = json_state_order(dbmm) if dbmm is not None else None
    n_states = None if cfg.belief in ("none", "lstm") else int(env.observation_spec[belief_key(cfg.belief)].shape[-1])
    key = belief_key(cfg.belief)

    @torch.no_grad()
    def act(records):
        d = records.data
        b = None
        if cfg.belief == "dbmm":
            b = dbmm_beliefs(dbmm, records)
        elif cfg.belief == "exact":
            b = exact_beliefs(model, records)
        else:
            gaps = d["mask"] & ~d["observed"]
            if bool(gaps.any()):
                i, t = gaps.nonzero()[0].tolist()
                raise UserError(f"records {records.source!r}, trial {records.trials[i]!r}, t={t}, column "
                                f"'observation': missing, but this policy (belief={cfg.belief}) acts on the "
                                "observation itself; it needs every observation")
        td = TensorDict({key: b.float() if b is not None else d["observation"]}, batch_size=d.batch_size)
        if cfg.belief == "lstm":
            is_init = torch.zeros(d.batch_size + (1,), dtype=torch.bool)
            is_init[:, 0] = True
            td["is_init"] = is_init
        with set_exploration_type(ExplorationType.DETERMINISTIC), set_recurrent_mode(cfg.belief == "lstm"):
            built.actor(td)
            if critic is not None:
                critic(td)
                value = td["state_value"][..., 0].double() / scale
            elif "action_value" in td.keys():
                value = td["action_value"].max(-1).values.double() / scale
            else:
                value = torch.full(d.batch_size, float("nan"), dtype=torch.float64)
        action = td["action"]
        if action.ndim == d.batch_size.__len__() + 1:  # one-hot
            action = action.argmax(-1)
        if b is not None and order is not None:
            b = b[..., order]
        return b, action.long(), value

    return Policy("rl", str(path), n_actions, n_obs, n_states, _act=act)


def _policy_file(path: Path) -> Path:
    if path.is_dir():
        for name in ("policy_best.pt", "policy.pt"):
            if (path / name).is_file():
                return path / name
        raise UserError(f"policy {str(path)!r}: the directory holds no policy.pt (a dbmm-solve or dbmm-rl run dir)")
    if not path.is_file():
        raise UserError(f"policy {str(path)!r}: no such file or directory")
    return path


def load_policy(path: str | os.PathLike, members: list | None = None) -> Policy:
    """The policy saved in a ``dbmm-solve`` or ``dbmm-rl`` run dir (or its policy file).

    Args:
        path: the run dir, or the policy file itself.
        members: policy dirs of an ensemble's members (default: ``path/members/*/`` when present,
            else the ``member_policies`` an ensemble's robust policy names).

    >>> import tempfile, torch
    >>> d = tempfile.mkdtemp()
    >>> torch.save({"kind": "alpha_vectors", "alphas": torch.tensor([[0., 0, 0, -500, -2000],
    ...             [-300., -300, -300, -300, -300]], dtype=torch.float64), "actions": torch.tensor([0, 3]),
    ...             "gamma": 0.95, "model_path": None, "benchmark": "bridge"}, d + "/policy.pt")
    >>> policy = load_policy(d)
    >>> policy.kind, policy.n_actions, policy.n_observations, policy.n_states
    ('alpha_vectors', 4, 3, 5)
    """
    path = Path(path)
    file = _policy_file(path)
    try:
        payload = torch.load(file, weights_only=False, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - any unreadable file is the user's to fix
        raise UserError(f"policy {str(file)!r}: not a readable policy file ({err})") from None
    if not isinstance(payload, dict):
        raise UserError(f"policy {str(file)!r}: not a policy file")
    kind = payload.get("kind", payload.get("format"))
    if kind in ALPHA_FORMATS:
        policy = _alpha_policy(file, payload)
    elif kind == RL_FORMAT:
        policy = _rl_policy(file, payload)
    else:
        raise UserError(f"policy {str(file)!r}: kind {kind!r}, expected one of {ALPHA_FORMATS + (RL_FORMAT,)}")
    if members is None and path.is_dir() and (path / "members").is_dir():
        members = sorted((p for p in (path / "members").iterdir() if p.is_dir()),
                         key=lambda p: (len(p.name), p.name))
    elif members is None and payload.get("member_policies"):  # an ensemble's robust policy names them
        members = [file.parent / m for m in payload["member_policies"]]
        missing = [str(m) for m in members if not m.exists()]
        if missing:
            raise UserError(f"policy {str(file)!r}: the member policies it names are missing: {missing}")
    policy.members = [load_policy(m, members=[]) for m in (members or [])]
    for m in policy.members:
        if (m.n_actions, m.n_observations) != (policy.n_actions, policy.n_observations):
            raise UserError(f"policy member {m.source!r}: {m.n_actions} actions and {m.n_observations} observations, "
                            f"the policy has {policy.n_actions} and {policy.n_observations}")
    return policy


# ------------------------------------------------------------------------------ recommend
def _records(policy: Policy, records):
    from dbmm_rl.records.format import Records, load_records, records_from_dataframe

    if isinstance(records, Records):
        if records.n_actions > policy.n_actions or records.n_observations is None or \
                records.n_observations > policy.n_observations:
            raise UserError(f"records {records.source!r}: {records.n_actions} actions and {records.n_observations} "
                            f"observations, the policy has {policy.n_actions} and {policy.n_observations}")
        return records
    kw = dict(actions="discrete", n_actions=policy.n_actions, observations="discrete",
              n_observations=policy.n_observations)
    try:
        if isinstance(records, (str, os.PathLike)):
            return load_records(records, **kw)
        return records_from_dataframe(records, **kw)
    except UserError:
        raise
    except ValueError as err:
        raise UserError(str(err)) from None


def recommend(policy: Policy | str | os.PathLike, records) -> Any:
    """The recommended action after every row of ``records``, given its trial's history.

    Args:
        policy: :func:`load_policy`'s result, or a path for it.
        records: a records file (CSV/Parquet) or DataFrame with columns ``trial, t,
            observation, action`` (empty observation: missing; the last row of a trial may have
            no action), or :class:`~dbmm_rl.records.format.Records`.

    Returns:
        a DataFrame, one row per (trial, t), trials in order of first appearance and t
        ascending: ``trial, t, action`` (after o_t), ``value`` (expected discounted
        reward-to-go from that belief under the model), ``b_0..b_{K-1}`` (the belief after o_t,
        in the state order of ``learned_model.json``; absent for policies on raw observations)
        and, for an ensemble, ``agree`` (members recommending the same action).

    Raises:
        UserError: naming file, trial, t and column for records that do not fit the policy.

    >>> import pandas as pd, tempfile, torch
    >>> d = tempfile.mkdtemp()
    >>> torch.save({"kind": "alpha_vectors", "alphas": torch.tensor([[0., 0, 0, -500, -2000],
    ...             [-300., -300, -300, -300, -300]], dtype=torch.float64), "actions": torch.tensor([0, 3]),
    ...             "gamma": 0.95, "model_path": None, "benchmark": "bridge"}, d + "/policy.pt")
    >>> records = pd.DataFrame({"trial": ["a", "a", "b"], "t": [0, 1, 0], "action": [0, None, None],
    ...                         "observation": [0, 2, 0]})
    >>> out = recommend(load_policy(d), records)
    >>> out[["trial", "t", "action"]].values.tolist()
    [['a', 0, 0], ['a', 1, 3], ['b', 0, 0]]
    """
    import pandas as pd

    if not isinstance(policy, Policy):
        policy = load_policy(policy)
    records = _records(policy, records)
    belief, action, value = policy.act(records)
    mask = records.data["mask"].numpy()
    b, t = np.nonzero(mask)
    cols: dict[str, Any] = {"trial": np.asarray(records.trials, dtype=object)[b], "t": t,
                            "action": action.numpy()[b, t], "value": value.numpy()[b, t]}
    if belief is not None:
        flat = belief.numpy()[b, t]
        for k in range(flat.shape[-1]):
            cols[f"b_{k}"] = flat[:, k]
    if policy.members:
        votes = np.zeros(len(b), dtype=np.int64)
        for member in policy.members:
            votes += member.act(records)[1].numpy()[b, t] == cols["action"]
        cols["agree"] = votes
    return pd.DataFrame(cols)
