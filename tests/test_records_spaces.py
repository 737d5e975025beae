"""Record spaces a user may not have meant: one series without trial/action columns, stray
categories (warned, with the keys that declare the space), and plain numbers in messages."""
import numpy as np
import pandas as pd
import pytest

from dbmm_rl.records.format import load_records, records_from_dataframe


def test_a_series_without_trial_or_action_column_is_one_trial_with_one_action(tmp_path):
    p = tmp_path / "series.csv"
    p.write_text("t,observation\n0,0.5\n1,\n2,-1.25\n3,2.0\n")
    r = load_records(p)
    assert r.trials == ["0"] and r.lengths.tolist() == [4]
    assert r.discrete_actions and r.n_actions == 1 and r.data["action"].tolist() == [[0, 0, 0, 0]]
    assert r.data["observed"].tolist() == [[True, False, True, True]]
    assert "trial" in r.inferred and "actions" in r.inferred
    with pytest.raises(ValueError, match="no 'action' column.*continuous"):
        load_records(p, actions="continuous")


def _frame(obs):
    n = len(obs)
    return pd.DataFrame({"trial": np.arange(n) // 10, "t": np.arange(n) % 10,
                         "action": np.where(np.arange(n) % 10 == 9, np.nan, 0), "observation": obs})


def test_a_stray_category_is_warned_with_its_row_and_the_keys_to_declare():
    obs = np.r_[np.tile([0, 1, 2], 40), 4].astype(float)
    obs = np.r_[obs, np.zeros(9)]  # complete the last trial
    r = records_from_dataframe(_frame(obs), source="r.csv")
    assert r.n_observations == 5 and len(r.warnings) == 1
    text = r.warnings[0]
    assert "observation 4 is seen in 1 row(s)" in text and "line 122" in text and "level(s) 3 never" in text
    assert "n_observations=N" in text
    # well-populated levels: no warning; declared spaces: no warning either
    assert records_from_dataframe(_frame(np.tile([0, 1, 2], 50).astype(float))).warnings == []
    assert records_from_dataframe(_frame(obs), n_observations=5).warnings == []


def test_messages_print_plain_numbers():
    df = pd.DataFrame({"trial": [0, 0], "t": [0, 1], "action": [0, None], "observation": [2.5, 1.0]})
    with pytest.raises(ValueError, match=r": 2\.5 is not an integer category") as err:
        records_from_dataframe(df, observations="discrete")
    assert "np." not in str(err.value)
    df = pd.DataFrame({"trial": np.array([7, 7], dtype=np.int64), "t": [0.0, 1.5], "action": [0, None],
                       "observation": [1, 1]})
    with pytest.raises(ValueError, match=r"\(trial 7, t=1\.5\), column 't': 1\.5 is not an integer step") as err:
        records_from_dataframe(df)
    assert "np." not in str(err.value)
