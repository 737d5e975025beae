"""Smoke and logic tests of ``experiments/bench.py`` and its parts (correctness only: no timing assertions).

The benchmark helpers run on tiny problems (4 trials of 5 steps, batch 8) through the same code
paths as the real measurement; the time-to-quality bookkeeping and the target verdicts are
checked against hand-computed values.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import bench  # noqa: E402
import bench_common  # noqa: E402
import bench_grad_step  # noqa: E402
import bench_render  # noqa: E402
import bench_speedup  # noqa: E402
import bench_trainer  # noqa: E402

TINY_OVERRIDES = ("env.horizon=5", "loop.batch_size=2", "loop.updates=2", "loop.evaluations=2")


def _row(paper_dbmm, paper_exact, ce_dbmm, ce_exact, collect=1.0, evaluate=0.5, train=10.0, steps=100):
    return {"paper_ce_dbmm": str(paper_dbmm), "paper_ce_exact": str(paper_exact), "ce_dbmm": str(ce_dbmm),
            "ce_exact": str(ce_exact), "collect_seconds": str(collect), "eval_seconds": str(evaluate),
            "train_seconds": str(train), "update_steps": str(steps)}


def test_quality_times_counts_work_before_the_evaluation_that_meets_the_criterion():
    rows = [_row(1.50, 1.06, 2.0, 0.33, collect=1, evaluate=0.5, train=10),
            _row(1.08, 1.06, 0.36, 0.33, collect=2, evaluate=0.5, train=20),   # 1.9 % off: not yet; CE 9 %
            _row(1.07, 1.06, 0.336, 0.33, collect=3, evaluate=1.0, train=30),  # 0.94 %, CE 1.8 %
            _row(1.20, 1.06, 0.50, 0.33)]                                       # later regressions ignored
    out = bench_trainer.quality_times(rows)
    # loops 0 and 1 complete (1 + 0.5 + 10 + 2 + 0.5 + 20), then loop 2's collection and evaluation
    assert out["time_to_quality_s"] == pytest.approx(34.0 + 4.0)
    assert out["quality_loop"] == 2 and out["quality_update_steps"] == 200
    assert out["time_to_ce2_s"] == pytest.approx(38.0) and out["ce2_loop"] == 2
    # proper CE within 10 % already at loop 1: loop 0 complete, then loop 1's collection and evaluation
    assert out["time_to_ce10_s"] == pytest.approx(11.5 + 2.5) and out["ce10_loop"] == 1
    assert out["ce10_update_steps"] == 100


def test_quality_times_first_row_and_never():
    rows = [_row(1.065, 1.06, 1.0, 0.33, collect=2, evaluate=1)]
    out = bench_trainer.quality_times(rows)
    assert out["time_to_quality_s"] == pytest.approx(3.0) and out["quality_update_steps"] == 0
    assert out["time_to_ce2_s"] is None and out["ce2_loop"] is None
    assert out["time_to_ce10_s"] is None and out["ce10_loop"] is None  # CE 3x exact
    assert bench_trainer.quality_times([])["time_to_quality_s"] is None


def test_evaluate_targets_directions_and_missing_values():
    out = bench.evaluate_targets({"grad_step_ms": 10.0, "epoch_s": 0.3, "env_steps_per_s": 2e6,
                                  "filter_ratio": 3.0, "compile_s": 0.0, "collect_s": None})
    assert out["grad_step_ms"]["met"] is True and out["grad_step_ms"]["moonshot_met"] is True
    assert out["epoch_s"]["met"] is False
    assert out["env_steps_per_s"]["met"] is True and out["env_steps_per_s"]["op"] == ">="
    assert out["filter_ratio"]["met"] is True  # the bound itself meets a "<=" target
    assert out["collect_s"]["met"] is None and out["time_to_quality_s"]["met"] is None
    assert set(out) == set(bench.TARGETS)


def test_bench_config_rejects_bad_values():
    with pytest.raises(ValueError, match="repeats"):
        bench_common.BenchConfig(repeats=0)
    with pytest.raises(ValueError, match="ttq_timeout"):
        bench_common.BenchConfig(ttq_timeout=0)


def test_timed_counts_calls():
    calls = []
    stats = bench_common.timed(lambda: calls.append(1), repeats=3, warmup=2)
    assert len(calls) == 5 and stats["repeats"] == 3
    assert 0 <= stats["min_s"] <= stats["median_s"]


@pytest.fixture(scope="module")
def tiny_result(tmp_path_factory):
    cfg = dict(quick=True, repeats=1, warmup=0, grad_batch=4, grad_length=5, grad_hidden=8, trials=4,
               filter_batch=8, filter_steps=2, env_steps=5, scaling_T=(3, 5), scaling_batch=(2, 4), scaling_hidden=(4, 8),
               scaling_repeats=1, overrides=TINY_OVERRIDES)
    return bench.run(bench_common.BenchConfig(**cfg), log=lambda s: None)


# The JSON keys of `bench.py --quick` (top level and per part), as the benchmark has always written them.
QUICK_KEYS = {"bench_config", "bench_wall_s", "collect_s", "compile_s", "details", "env_steps_per_s", "epoch_s",
              "filter_ratio", "grad_step_ms", "loadavg_end", "loadavg_start", "machine", "mode", "scaling", "targets",
              "time_to_ce10_s", "time_to_ce2_s", "time_to_quality_s", "trainer_defaults",
              # the fast paths against their reference loops (bench_speedup.py), added later
              "continuous_step_ms", "continuous_step_ratio", "population_step_ms", "population_step_ratio",
              "continuous_population_step_ratio", "default_step_ratio", "grad_step_vs_authors"}
QUICK_DETAIL_KEYS = {
    "grad_step": {"T", "architecture", "batch", "cpu_share", "estimator", "grad_step_ms", "grad_step_ms_cpu",
                  "hidden", "prior", "warmup_s"},
    "collect": {"collect_min_s", "collect_s", "collect_s_cpu", "collector", "next_keys", "repeats", "steps", "trials"},
    "epoch": {"batch_size", "epoch_min_s", "epoch_s", "epoch_s_cpu", "ms_per_step", "sequence_length",
              "steps_per_epoch", "trials"},
    "env": {"bare_step_steps_per_s", "batch", "env_steps_per_cpu_s", "env_steps_per_s", "env_steps_per_s_best",
            "steps"},
    "filter": {"architecture", "batch", "belief_filter_step_ms", "dbmm_step_ms", "exact_filter_step_ms",
               "filter_ratio", "transform_overhead_ms"},
    "speedup": {"continuous_step", "population_step", "continuous_population_step", "default_step", "loadavg"},
}


def test_run_tiny_has_every_key(tiny_result):
    r = tiny_result
    assert set(r) == QUICK_KEYS
    assert {k: set(v) for k, v in r["details"].items()} == QUICK_DETAIL_KEYS
    assert set(r["bench_config"]) == {f.name for f in bench_common.BenchConfig.__dataclass_fields__.values()}
    for key in ("grad_step_ms", "epoch_s", "compile_s", "collect_s", "env_steps_per_s", "filter_ratio",
                "time_to_quality_s", "time_to_ce10_s", "time_to_ce2_s", "scaling", "targets", "machine", "loadavg_start"):
        assert key in r, key
    assert r["time_to_quality_s"] is None  # quick mode skips the trainer run
    assert set(r["scaling"]) == {"T", "batch", "hidden"}
    assert list(r["scaling"]["T"]) == [3, 5] and all(v > 0 for v in r["scaling"]["batch"].values())
    for key in ("cpu_count", "torch_threads", "torch", "torchrl", "tensordict", "loadavg"):
        assert key in r["machine"]
    d = r["details"]
    # the trainer's defaults, not the benchmark script's own
    cfg = bench_common.trainer_config(TINY_OVERRIDES, trials=4)
    assert d["grad_step"]["architecture"] == cfg.model.architecture
    assert (d["grad_step"]["batch"], d["grad_step"]["T"], d["grad_step"]["hidden"]) == (4, 5, 8)
    assert d["collect"]["trials"] == 4 and d["collect"]["steps"] == 5
    assert {"posterior_belief", "prior_belief", "bayes_belief"} <= set(d["collect"]["next_keys"])
    # 4 trials of 5 steps → 6 observations; batch 2 → 2 gradient steps per epoch
    assert d["epoch"]["sequence_length"] == 6 and d["epoch"]["steps_per_epoch"] == math.ceil(4 / 2)
    f = d["filter"]
    assert f["filter_ratio"] == pytest.approx(f["belief_filter_step_ms"] / f["exact_filter_step_ms"])
    assert d["env"]["batch"] == 8
    sp = d["speedup"]
    for pair in ("continuous_step", "population_step", "continuous_population_step", "default_step"):
        x = sp[pair]
        assert x["rounds"] == 3 and x["fast_ms"] > 0 and x["reference_ms"] > 0, pair
    assert sp["population_step"]["members"] == 4 and sp["continuous_population_step"]["members"] == 2
    assert r["population_step_ratio"] == sp["population_step"]["ratio"]
    assert r["grad_step_vs_authors"] == pytest.approx(bench_speedup.AUTHORS_STEP_MS / sp["default_step"]["fast_ms"])
    json.dumps(r)  # JSON-ready


def test_markdown_and_plot_keep_findings(tiny_result, tmp_path):
    md, png = tmp_path / "BENCHMARKS.md", tmp_path / "fig" / "scaling.png"
    bench_render.write_markdown(tiny_result, md, bench_render.plot_scaling(tiny_result, png), "x.json")
    assert png.exists() and png.stat().st_size > 1000
    text = md.read_text()
    for key in bench.TARGETS:
        assert f"`{key}`" in text
    assert "fig/scaling.png" in text and bench_render.FINDINGS_MARKER in text
    md.write_text(text + "\nhand-written finding\n")
    # regenerate from the JSON round trip (keys become strings)
    bench_render.write_markdown(json.loads(json.dumps(tiny_result)), md, png, "x.json")
    assert md.read_text().count("hand-written finding") == 1


def test_time_to_quality_subprocess_tiny():
    out = bench_trainer.time_to_quality(bench_common.BenchConfig(
        ttq_timeout=120, overrides=(*TINY_OVERRIDES, "loop.trials=4", "loop.simulator_trials=4")))
    assert out["stopped"] in ("finished", "both criteria met")
    assert out["loops_run"] >= 1 and len(out["per_loop"]) == out["loops_run"]
    if out["stopped"] == "finished":
        assert out["loops_run"] == 2


def test_full_mode_extras_in_markdown(tiny_result, tmp_path):
    tiny = bench_common.BenchConfig(repeats=1, warmup=0, grad_batch=4, grad_length=5, grad_hidden=8, trials=4,
                             filter_batch=8, filter_steps=2, overrides=TINY_OVERRIDES)
    result = json.loads(json.dumps(tiny_result))
    archs = bench_trainer.architectures(tiny)
    assert set(archs) == set(bench_trainer.ARCHITECTURES)
    for a in archs.values():
        assert a["filter_ratio"] == pytest.approx(a["belief_filter_step_ms"] / a["exact_filter_step_ms"])
    result["details"]["architectures"] = archs
    result["details"]["threads"] = bench_grad_step.threads(bench_common.trainer_config(TINY_OVERRIDES, trials=4), tiny)
    result["details"]["collectors"] = bench_trainer.collectors(tiny, envs=("bridge",))
    c = result["details"]["collectors"]["bridge"]
    assert c["speedup_multi"] == pytest.approx(c["single_s"] / c["multi_s"])
    md = tmp_path / "B.md"
    bench_render.write_markdown(result, md, None, None)
    text = md.read_text()
    for arch in bench_trainer.ARCHITECTURES:
        assert f"| `{arch}`" in text
    assert "2 thread(s)" in text
    assert "| bridge |" in text
