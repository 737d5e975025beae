"""The one metrics-CSV writer: exact bytes, consistent quoting, values that read back exactly."""
import csv
import math

import numpy as np
import torch

from dbmm_rl.common.metrics_csv import format_cell, write_metrics


def test_bytes_quoting_and_round_trip(tmp_path):
    path = tmp_path / "m.csv"
    rows = [{"loop": 0, "elbo": 0.1 + 0.2, "scores, by member": "1: -0.5, 2: -0.7", "say \"hi\"": None},
            {"loop": np.int64(1), "elbo": np.float32(-1.5), "scores, by member": "", "say \"hi\"": torch.tensor(2.0)}]
    write_metrics(path, rows)
    # header and values follow one rule: quoted only with a comma or a quote inside, quotes doubled
    expected = ('loop,elbo,"scores, by member","say ""hi"""\r\n'
                '0,0.30000000000000004,"1: -0.5, 2: -0.7",\r\n'
                '1,-1.5,,2.0\r\n')
    assert path.read_bytes() == expected.encode()
    with open(path, newline="") as handle:
        header, *cells = list(csv.reader(handle))
    assert header == list(rows[0])
    assert float(cells[0][1]) == 0.1 + 0.2  # the exact float back
    assert cells[1][:2] == ["1", "-1.5"] and cells[0][3] == ""


def test_cells():
    assert format_cell(float("nan")) == "nan" and format_cell(-math.inf) == "-inf"
    assert format_cell(np.float64(2.5)) == "2.5" and format_cell(True) == "True"
    assert format_cell(1e-20) == "1e-20"


def test_the_apps_write_their_metrics_with_it(tmp_path):
    import dbmm_rl.decisions.rl as rl
    import dbmm_rl.records.fit as fit
    import dbmm_rl.training.train as train

    assert train.write_metrics is fit.write_metrics is rl.write_metrics is write_metrics
    rows = [{c: float(i) if c != "n_states" else 2 for c in fit.METRIC_COLUMNS} for i in range(2)]
    fit._write_metrics(tmp_path / "a.csv", rows)
    write_metrics(tmp_path / "b.csv", rows, fit.METRIC_COLUMNS)
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
