"""recommend / load_policy / dbmm-decide against an independent NumPy filter on known models."""
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

from dbmm_rl.common.errors import UserError
from dbmm_rl.decisions.policy import load_policy, recommend
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.records.io import save_model
from envs.bridge import BridgeModel

PERM = [3, 0, 4, 1, 2]  # internal state i of the fitted model = bridge state PERM[i]


class _Permuted:
    def __init__(self, model, perm):
        self.transition = model.transition[:, perm][:, :, perm]
        self.initial_belief = model.initial_belief[perm]
        self._model, self._perm = model, perm

    def obs_loglik(self, observation, *args, **kwargs):
        return self._model.obs_loglik(observation)[..., self._perm]


def _numpy_filter(records: pd.DataFrame) -> dict:
    """Exact Bayes filter of the bridge, written out in NumPy: {(trial, t): belief [5]}."""
    m = BridgeModel()
    P = m.transition.double().numpy()
    O = m.observation_matrix.double().numpy()
    out = {}
    for trial, rows in records.groupby("trial", sort=False):
        rows = rows.sort_values("t")
        b, prev_action = None, None
        for _, row in rows.iterrows():
            b = m.initial_belief.double().numpy() if b is None else b @ P[int(prev_action)]
            if not pd.isna(row["observation"]):
                b = b * O[:, int(row["observation"])]
                b = b / b.sum()
            out[(trial, int(row["t"]))] = b
            prev_action = row["action"]
    return out


def _records(n_trials=40, length=12, seed=0) -> pd.DataFrame:
    """Trials sampled from the bridge under a random behaviour policy, 15 % of inspections missing."""
    m = BridgeModel()
    P, O = m.transition.double().numpy(), m.observation_matrix.double().numpy()
    P, O = P / P.sum(-1, keepdims=True), O / O.sum(-1, keepdims=True)
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_trials):
        s = int(rng.choice(5, p=m.initial_belief.double().numpy()))
        for t in range(length):
            obs = int(rng.choice(3, p=O[s])) if rng.random() > 0.15 else None
            action = int(rng.choice(4, p=[0.7, 0.1, 0.1, 0.1])) if t < length - 1 else None
            rows.append({"trial": f"asset-{i}", "t": t, "action": action, "observation": obs})
            if action is not None:
                s = int(rng.choice(5, p=P[action, s]))
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def alphas():
    # one vector per state (best where that state is likely) plus noise, and two random ones
    rng = np.random.default_rng(1)
    alphas = np.concatenate([1000 * np.eye(5) + rng.normal(0, 50, (5, 5)), rng.normal(0, 300, (2, 5))])
    return torch.from_numpy(alphas), torch.tensor([0, 1, 2, 3, 3, 1, 2])


def _solve_dir(path, alphas, model_path=None, benchmark=None):
    path.mkdir(parents=True, exist_ok=True)
    torch.save({"kind": "alpha_vectors", "alphas": alphas[0], "actions": alphas[1], "gamma": 0.95,
                "model_path": None if model_path is None else str(model_path), "benchmark": benchmark,
                "state_order": "learned_model.json"}, path / "policy.pt")
    return path


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """A fitted-model dir holding the bridge with permuted internal states (meta state_order
    = the inverse permutation, so learned_model.json's state j is bridge state j)."""
    d = tmp_path_factory.mktemp("fit")
    dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                      n_observations=3, architecture="bayes_kappa", residual=False)
    dbmm.load_discrete_model(_Permuted(BridgeModel(), PERM))
    order = np.argsort(PERM).tolist()
    save_model(dbmm, d / "model.pt", meta={"source": "dbmm-fit", "state_order": order})
    return d / "model.pt"


@pytest.mark.parametrize("source", ["fitted", "benchmark"])
def test_recommend_is_argmax_alpha_belief_of_an_exact_filter(tmp_path, alphas, fitted, source):
    records = _records()
    kwargs = {"model_path": fitted} if source == "fitted" else {"benchmark": "bridge"}
    policy = load_policy(_solve_dir(tmp_path / "solve", alphas, **kwargs))
    out = recommend(policy, records)
    assert len(out) == len(records) and list(out.columns[:4]) == ["trial", "t", "action", "value"]
    reference = _numpy_filter(records)
    A, acts = alphas[0].numpy(), alphas[1].numpy()
    beliefs = out[[f"b_{k}" for k in range(5)]].to_numpy()
    expected = np.stack([reference[(tr, t)] for tr, t in zip(out["trial"], out["t"])])
    np.testing.assert_allclose(beliefs, expected, atol=2e-5)
    scores = expected @ A.T
    np.testing.assert_array_equal(out["action"].to_numpy(), acts[scores.argmax(-1)])
    np.testing.assert_allclose(out["value"].to_numpy(), scores.max(-1), rtol=1e-4)
    # the recommended actions are not all the same (the test would pass vacuously otherwise)
    assert out["action"].nunique() >= 3


def test_a_trial_history_only(tmp_path, alphas, fitted):
    records = _records(n_trials=20, length=15, seed=3)
    policy = load_policy(_solve_dir(tmp_path / "solve", alphas, model_path=fitted))
    full = recommend(policy, records)
    rng = np.random.default_rng(0)
    cut = {tr: int(rng.integers(1, 16)) for tr in records["trial"].unique()}
    short = records[records["t"] < records["trial"].map(cut)].copy()
    # each cut trial's new last row gets an empty action (its current decision); and shuffled rows
    last = short["t"] == short["trial"].map(cut) - 1
    short.loc[last, "action"] = None
    # a later trial's rows change nothing either: drop every other trial
    short = short[short["trial"].isin(list(cut)[::2])].sample(frac=1.0, random_state=0)
    part = recommend(policy, short).set_index(["trial", "t"])
    ref = full.set_index(["trial", "t"]).loc[part.index]
    pd.testing.assert_frame_equal(part, ref)


def test_bad_records_name_file_trial_t_column(tmp_path, alphas):
    policy = load_policy(_solve_dir(tmp_path / "solve", alphas, benchmark="bridge"))
    path = tmp_path / "r.csv"
    path.write_text("trial,t,action,observation\na,0,0,1\na,1,0,3\na,2,,0\n")
    with pytest.raises(UserError, match=r"r\.csv.*line 3 \(trial 'a', t=1\), column 'observation'.*0\.\.2"):
        recommend(policy, path)
    path.write_text("trial,t,action,observation\na,0,7,1\na,1,,0\n")
    with pytest.raises(UserError, match=r"trial 'a', t=0\), column 'action'.*0\.\.3"):
        recommend(policy, path)
    path.write_text("trial,t,observation\na,0,1\n")
    with pytest.raises(UserError, match="no .action. column"):
        recommend(policy, path)
    path.write_text("trial,t,action,observation\na,0,0,1\na,2,,0\n")
    with pytest.raises(UserError, match=r"trial 'a', t=2\), column 't'.*contiguous"):
        recommend(policy, path)
    with pytest.raises(UserError, match="no policy.pt"):
        load_policy(tmp_path)


def test_dbmm_decide_command(tmp_path, alphas):
    solve = _solve_dir(tmp_path / "solve", alphas, benchmark="bridge")
    data = tmp_path / "records.csv"
    _records(n_trials=3, length=4).to_csv(data, index=False)
    out = tmp_path / "actions.csv"
    cmd = [sys.executable, "-m", "dbmm_rl.decisions.decide", f"policy={solve}", f"data={data}", f"out={out}"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    table = pd.read_csv(out)
    assert len(table) == 12 and {"action", "value", "b_4"} <= set(table.columns)
    data.write_text("trial,t,action,observation\na,0,0,5\n")
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "trial 'a', t=0" in lines[0] and "'observation'" in lines[0], done.stderr


def test_ensemble_members_agree(tmp_path, alphas, fitted):
    records = _records(n_trials=10, length=6)
    main = _solve_dir(tmp_path / "solve", alphas, model_path=fitted)
    _solve_dir(main / "members" / "0", alphas, model_path=fitted)
    _solve_dir(main / "members" / "1", alphas, benchmark="bridge")
    flipped = (alphas[0], (alphas[1] + 1) % 4)  # every action different from the main policy's
    _solve_dir(main / "members" / "2", flipped, benchmark="bridge")
    out = recommend(load_policy(main), records)
    assert (out["agree"] == 2).all()


def _rollout_records(run_dir, n=6, seed=5):
    """Trials of the bridge acted on by a dbmm-rl run's actor, as records, with its actions."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from dbmm_rl.benchmarks.registry import discrete_env
    from dbmm_rl.decisions.rl import load_frozen_dbmm, make_env
    from dbmm_rl.decisions.rl import load_policy as load_rl

    built, cfg = load_rl(run_dir)
    dbmm = load_frozen_dbmm(cfg.dbmm_path) if cfg.belief == "dbmm" else None
    env = make_env(discrete_env("bridge", n, seed), cfg.belief, dbmm)
    for primer in built.primers:
        env.append_transform(primer.clone())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(30, built.actor, break_when_any_done=False)
    obs, act = td["observation"].numpy(), td["action"].numpy()
    rows = [{"trial": i, "t": t, "observation": int(obs[i, t]), "action": None if t == 29 else int(act[i, t])}
            for i in range(n) for t in range(30)]
    return pd.DataFrame(rows), act, built, td


@pytest.mark.parametrize("belief", ["exact", "dbmm", "lstm", "none"])
def test_rl_run_dir_acts_as_in_the_env(tmp_path, fitted, belief):
    from omegaconf import OmegaConf

    from dbmm_rl.decisions.rl import PPOConfig, RLConfig, train

    cfg = OmegaConf.structured(RLConfig)
    cfg.env = {"name": "bridge"}
    cfg.rl = OmegaConf.structured(PPOConfig)
    cfg.update({"n_envs": 4, "iterations": 1, "eval_every": 1, "eval_trials": 10, "progress": False,
                "belief": belief, "dbmm_path": str(fitted) if belief == "dbmm" else None})
    train(cfg, tmp_path)
    records, actions, built, td = _rollout_records(tmp_path)
    out = recommend(load_policy(tmp_path), records)
    np.testing.assert_array_equal(out["action"].to_numpy().reshape(6, 30), actions)
    assert np.isfinite(out["value"]).all()
    if belief in ("exact", "dbmm"):
        key = "bayes_belief" if belief == "exact" else "posterior_belief"
        # the DBMM's internal state i is bridge state PERM[i]; the reported columns are in the
        # state order of learned_model.json (= bridge order here)
        internal = td[key].double().numpy().reshape(-1, 5)
        reported = internal if belief == "exact" else internal[:, np.argsort(PERM)]
        np.testing.assert_allclose(out[[f"b_{k}" for k in range(5)]].to_numpy(), reported, atol=1e-5)
    else:
        assert "b_0" not in out.columns
    if belief == "exact":
        # value: the saved critic's, divided by reward_scale (reward units)
        from dbmm_rl.decisions.rl import build_policy, make_env as rl_env
        from dbmm_rl.benchmarks.registry import discrete_env

        payload = torch.load(tmp_path / "policy_best.pt", weights_only=False)
        critic = build_policy(cfg, rl_env(discrete_env("bridge", 1, 0), "exact")).critic
        critic.load_state_dict(payload["critic"])
        with torch.no_grad():
            value = critic(td.select("bayes_belief").clone())["state_value"][..., 0].double().numpy().reshape(-1)
        np.testing.assert_allclose(out["value"].to_numpy(), value / cfg.reward_scale, rtol=1e-5)


def test_acting_online_through_recommend_is_the_alpha_vector_policy(tmp_path):
    """experiments/run_decisions.py's online loop: recommend on the records so far, at every
    step, earns exactly what the alpha-vector policy earns on the exact belief in a rollout of
    the same seeded env (common random numbers), trial by trial."""
    import importlib.util
    from pathlib import Path

    from dbmm_rl.benchmarks.registry import discrete_env
    from dbmm_rl.decisions.rl import evaluate_policy, make_env
    from dbmm_rl.decisions.solver import AlphaVectorPolicy, PBVIConfig, pomdp_arrays, solve_pomdp

    path = Path(__file__).resolve().parents[1] / "experiments" / "run_decisions.py"
    spec = importlib.util.spec_from_file_location("run_decisions", path)
    run_decisions = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_decisions)
    sol = solve_pomdp(pomdp_arrays(discrete_env("bridge", 1, 0)), 0.95, PBVIConfig(max_beliefs=60, expansions=6))
    alphas = (torch.from_numpy(sol.alphas), torch.from_numpy(sol.actions))
    solve = _solve_dir(tmp_path / "solve", alphas, benchmark="bridge")
    online = run_decisions.act_online("bridge", 40, 11, 0.95, run_decisions.recommender(load_policy(solve)))
    env = make_env(discrete_env("bridge", 40, 11), "exact")
    env.set_seed(11)
    rollout = evaluate_policy(AlphaVectorPolicy(*alphas), env, 0.95)["returns"].numpy()
    np.testing.assert_allclose(online, rollout, rtol=1e-9)
    # and a different policy earns something else on the same trials (the check can fail)
    nothing = run_decisions.act_online("bridge", 40, 11, 0.95, lambda h: np.zeros(40, dtype=np.int64))
    assert abs(nothing.mean() - rollout.mean()) > 1000
