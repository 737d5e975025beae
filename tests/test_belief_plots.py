"""dbmm-filter plot=...: the figures are written and show the numbers of the table."""
import numpy as np
import pytest

from dbmm_rl.common.errors import UserError
from dbmm_rl.records.belief_plots import plot_dir, plot_trials, select_trials
from dbmm_rl.records.filter_app import run_filter
from dbmm_rl.records.format import load_records
from dbmm_rl.records.io import save_model

from test_smoothing import K, known_model, records_frame


@pytest.fixture()
def saved(tmp_path):
    save_model(known_model(seed=5), tmp_path, meta={"state_order": [2, 0, 1]})
    df = records_frame(seed=6, n=4)
    df.to_csv(tmp_path / "records.csv", index=False)
    return tmp_path, df


def test_plot_writes_figures_beside_out_with_the_table_numbers(saved):
    d, df = saved
    out = d / "beliefs.csv"
    table = run_filter(str(d), str(d / "records.csv"), str(out), smooth=True, plot=2)
    folder = plot_dir(out)
    assert folder == d / "beliefs_plots"
    assert sorted(p.name for p in folder.iterdir()) == ["trial_tr0.png", "trial_tr1.png"]
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in folder.iterdir())
    records = load_records(d / "records.csv", actions="discrete", n_actions=2, observations="discrete",
                           n_observations=3)
    drawn = plot_trials(table, records, ["tr1", "tr3"], d / "again")
    for trial, arrays in drawn.items():
        rows = table[table["trial"] == trial]
        np.testing.assert_array_equal(arrays["belief"], rows[[f"b_{k}" for k in range(K)]].to_numpy())
        np.testing.assert_array_equal(arrays["smoothed"], rows[[f"smoothed_{k}" for k in range(K)]].to_numpy())
        np.testing.assert_array_equal(arrays["viterbi"], rows["viterbi"].to_numpy())
        raw = df[df["trial"] == trial]
        np.testing.assert_array_equal(np.isnan(arrays["observation"]), raw["observation"].isna().to_numpy())
        np.testing.assert_array_equal(arrays["observation"][~np.isnan(arrays["observation"])],
                                      raw["observation"].dropna().to_numpy(dtype=float))
        np.testing.assert_array_equal(arrays["action"][:-1], raw["action"].to_numpy(dtype=float)[:-1])
        assert arrays["path"].exists()


def test_plot_selection_and_errors(saved):
    d, _ = saved
    assert select_trials(0, ["a"]) == [] and select_trials(None, ["a"]) == []
    assert select_trials("b", ["a", "b"]) == ["b"]
    with pytest.raises(UserError, match="trial 'zz' is not in the records"):
        run_filter(str(d), str(d / "records.csv"), str(d / "b.csv"), plot=["tr0", "zz"])
    with pytest.raises(UserError, match="config key 'plot'"):
        select_trials(1.5, ["a"])
    run_filter(str(d), str(d / "records.csv"), str(d / "c.csv"), plot=["tr3"])  # without smooth: one panel less
    assert [p.name for p in (d / "c_plots").iterdir()] == ["trial_tr3.png"]
