"""Record format: loading against hand-built tensors, round trips, every bad-record error."""
import math

import numpy as np
import pandas as pd
import pytest
import torch

from dbmm_rl.records.format import load_records, records_to_dataframe, write_table

GOOD = """trial,t,action,observation,reward
a,0,1,0,1.5
a,1,0,,-2
a,2,,2,
b,1,0,1,0.25
b,0,2,2,3
"""


def _write(tmp_path, text, name="r.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_hand_built(tmp_path, caplog):
    with caplog.at_level("INFO"):
        r = load_records(_write(tmp_path, GOOD))
    assert r.trials == ["a", "b"]
    assert r.lengths.tolist() == [3, 2]
    assert r.discrete_actions and r.discrete_observations
    assert (r.n_actions, r.n_observations) == (3, 3)
    assert r.inferred == {"actions": "discrete", "n_actions": 3, "observations": "discrete", "n_observations": 3}
    assert "inferred" in caplog.text and "n_actions=3" in caplog.text
    d = r.data
    assert d.batch_size == torch.Size([2, 3])
    assert d["mask"].tolist() == [[True, True, True], [True, True, False]]
    assert d["observed"].tolist() == [[True, False, True], [True, True, False]]
    assert d["action"].tolist() == [[1, 0, 0], [2, 0, 0]]  # b is reordered by t
    assert d["observation"][0, 0] == 0 and d["observation"][0, 2] == 2
    assert d["observation"][1].tolist()[:2] == [2, 1]
    rew = d["reward"]
    assert rew[0, 0] == 1.5 and rew[0, 1] == -2 and math.isnan(rew[0, 2]) and rew[1, 0] == 3 and rew[1, 1] == 0.25


def test_declared_counts_and_kinds(tmp_path):
    r = load_records(_write(tmp_path, GOOD), n_actions=5, n_observations=4)
    assert (r.n_actions, r.n_observations) == (5, 4) and r.inferred == {"actions": "discrete",
                                                                         "observations": "discrete"} or \
        r.inferred == {}
    r = load_records(_write(tmp_path, GOOD), actions="continuous", observations="continuous")
    assert r.data["action"].dtype == torch.float32 and r.data["action"].shape == (2, 3, 1)
    assert r.data["observation"].shape == (2, 3, 1) and torch.isnan(r.data["observation"][0, 1, 0])


def test_vector_and_parquet_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    b, l = 4, 6
    obs = torch.tensor(rng.normal(size=(b, l, 2)), dtype=torch.float32)
    act = torch.tensor(rng.uniform(size=(b, l, 1)), dtype=torch.float32)
    mask = torch.ones(b, l, dtype=torch.bool)
    mask[1, 4:] = False
    observed = torch.tensor(rng.uniform(size=(b, l)) > 0.3) & mask
    obs[~observed] = float("nan")
    from tensordict import TensorDict

    td = TensorDict({"observation": obs, "action": act, "mask": mask, "observed": observed}, [b, l])
    df = records_to_dataframe(td, trials=[10, 11, 12, 13])
    assert list(df.columns) == ["trial", "t", "action", "observation_0", "observation_1"]
    for name in ("r.parquet", "r.csv"):
        path = write_table(df.sample(frac=1.0, random_state=1), tmp_path / name)  # rows shuffled
        r = load_records(path)
        assert not r.discrete_actions and not r.discrete_observations and r.obs_dim == 2
        perm = [int(str(x)) - 10 for x in r.trials]  # first-appearance order of the shuffled file
        assert sorted(perm) == [0, 1, 2, 3]
        o, a, mk, ob = obs[perm], act[perm], mask[perm], observed[perm]
        assert r.lengths.tolist() == mk.sum(1).tolist()
        assert r.data["mask"].equal(mk) and r.data["observed"].equal(ob)
        got = r.data["observation"]
        m = ob.unsqueeze(-1).expand_as(o)
        torch.testing.assert_close(got[m], o[m])
        assert torch.isnan(got[(mk & ~ob).unsqueeze(-1).expand_as(o)]).all()
        last = torch.zeros_like(mk)
        last[torch.arange(b), mk.sum(1) - 1] = True
        keep = mk & ~last
        torch.testing.assert_close(r.data["action"][keep], a[keep])
        assert sorted(map(str, r.trials)) == ["10", "11", "12", "13"]


def test_discrete_round_trip(tmp_path):
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(3, (5, 7), generator=g)
    act = torch.randint(4, (5, 7), generator=g)
    mask = torch.ones(5, 7, dtype=torch.bool)
    mask[2, 3:] = False
    observed = (torch.rand(5, 7, generator=g) > 0.2) & mask
    from tensordict import TensorDict

    td = TensorDict({"observation": obs, "action": act, "mask": mask, "observed": observed}, [5, 7])
    r = load_records(write_table(records_to_dataframe(td, trials=list("vwxyz")), tmp_path / "d.csv"),
                     n_actions=4, n_observations=3)
    assert r.trials == list("vwxyz")
    assert r.data["observed"].equal(observed) and r.data["mask"].equal(mask)
    assert r.data["observation"][observed].equal(obs[observed])
    last = torch.zeros_like(mask)
    last[torch.arange(5), mask.sum(1) - 1] = True
    assert r.data["action"][mask & ~last].equal(act[mask & ~last])


def test_replay_buffer(tmp_path):
    r = load_records(_write(tmp_path, GOOD.replace(",1.5", ",1.5")), observations="continuous")
    buf = r.to_replay_buffer()
    assert len(buf) == 2
    stored = buf.all()
    assert stored["observed"].equal(r.data["observed"]) and torch.isfinite(stored["observation"]).all()


def test_model_input_fills_only_missing_float_observations(tmp_path):
    from dbmm_rl.records.format import model_input

    r = load_records(_write(tmp_path, GOOD), observations="continuous")
    raw = r.data["observation"]
    assert torch.isnan(raw).any()  # the file has missing observations
    inp = r.loss_input()
    assert "reward" not in inp.keys() and torch.isnan(r.data["observation"]).any()  # data not changed
    missing = torch.isnan(raw)
    assert inp["observation"][missing].eq(0).all()
    assert inp["observation"][~missing].equal(raw[~missing])
    assert model_input(r.data)["observation"].equal(inp["observation"])


def test_split(tmp_path):
    rows = "\n".join(f"{i},{t},0,1" for i in range(20) for t in range(3))
    r = load_records(_write(tmp_path, "trial,t,action,observation\n" + rows))
    tr, va = r.split(0.2, seed=3)
    assert len(tr) == 16 and len(va) == 4 and not set(tr.trials) & set(va.trials)
    tr2, va2 = r.split(0.2, seed=3)
    assert va2.trials == va.trials
    assert r.split(0.2, seed=4)[1].trials != va.trials


BAD = {
    "duplicate t": ("trial,t,action,observation\na,0,0,1\na,1,0,1\na,1,0,2\n", r"line \d \(trial 'a', t=1\), column 't'.*duplicate"),
    "gap in t": ("trial,t,action,observation\na,0,0,1\na,2,0,1\n", r"line 3 \(trial 'a', t=2\), column 't'.*not contiguous"),
    "t not from 0": ("trial,t,action,observation\na,1,0,1\na,2,,1\n", r"line 2 \(trial 'a', t=1\), column 't'.*expected t=0"),
    "t not integer": ("trial,t,action,observation\na,0.5,0,1\n", r"line 2.*column 't'.*not an integer"),
    "action out of range": ("trial,t,action,observation\na,0,0,1\na,1,4,1\na,2,,1\n", r"line 3 \(trial 'a', t=1\), column 'action'.*outside the declared range 0..3"),
    "observation out of range": ("trial,t,action,observation\na,0,0,1\na,1,1,3\n", r"line 3 \(trial 'a', t=1\), column 'observation'.*outside"),
    "negative observation": ("trial,t,action,observation\na,0,0,-1\n", r"column 'observation'.*-1 is negative"),
    "NaN action": ("trial,t,action,observation\na,0,,1\na,1,,1\n", r"line 2 \(trial 'a', t=0\), column 'action'.*empty/NaN action"),
    "nan text action": ("trial,t,action,observation\na,0,nan,1\na,1,,1\n", r"column 'action'.*empty/NaN"),
    "non-numeric observation": ("trial,t,action,observation\na,0,0,1\na,1,0,high\n", r"line 3 \(trial 'a', t=1\), column 'observation'.*'high' is not a number"),
    "non-numeric action": ("trial,t,action,observation\na,0,x,1\n", r"line 2.*column 'action'.*'x' is not a number"),
    "NA text": ("trial,t,action,observation\na,0,0,NA\n", r"column 'observation'.*'NA' is not a number"),
    "infinite": ("trial,t,action,observation\na,0,0,inf\n", r"column 'observation'.*not finite"),
    "non-integer discrete": ("trial,t,action,observation\na,0,1.5,1\na,1,,1\n", r"column 'action'.*not an integer category"),
    "missing observation column": ("trial,t,action\na,0,1\n", r"missing column\(s\) observation"),
    "header only": ("trial,t,action,observation\n", r"is empty"),
    "empty file": ("", r"is empty"),
    "partial vector": ("trial,t,action,observation_0,observation_1\na,0,0.1,1.0,\n", r"column 'observation_1'.*partly missing"),
    "vector gap": ("trial,t,action,observation_0,observation_2\na,0,0.1,1.0,2\n", r"expected \['observation_0', 'observation_1'\]"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_records(tmp_path, case):
    text, pattern = BAD[case]
    path = _write(tmp_path, text)
    kwargs = {"n_actions": 4, "n_observations": 3} if "range" in case else {}
    if case == "non-integer discrete":
        kwargs = {"actions": "discrete"}
    with pytest.raises(ValueError, match=pattern) as err:
        load_records(path, **kwargs)
    assert str(path) in str(err.value)


def test_bad_parquet_names_row(tmp_path):
    df = pd.DataFrame({"trial": ["a", "a"], "t": [0, 1], "action": [0.0, None], "observation": ["1", "zz"]})
    path = tmp_path / "bad.parquet"
    df.to_parquet(path)
    with pytest.raises(ValueError, match=r"bad.parquet', row 1 \(trial 'a', t=1\), column 'observation'.*'zz'"):
        load_records(path)


def test_missing_file_and_format(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_records(tmp_path / "none.csv")
    p = tmp_path / "r.xlsx"
    p.write_text("x")
    with pytest.raises(ValueError, match="unknown format"):
        load_records(p)
    with pytest.raises(ValueError, match="actions: expected one of"):
        load_records(_write(tmp_path, GOOD), actions="ordinal")


def test_no_action_column_with_declared_actions_is_an_error(tmp_path):
    # Without an 'action' column the records are one series of one action; declared actions
    # that the file cannot hold are refused, naming the file and the keys.
    path = _write(tmp_path, "trial,t,observation\na,0,1\n")
    with pytest.raises(ValueError, match=r"r\.csv.*no 'action' column.*n_actions=4"):
        load_records(path, n_actions=4)
    assert load_records(path).n_actions == 1
