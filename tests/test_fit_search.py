"""dbmm-fit's choices: it keeps the restart with the best validation score (whichever trains
longest), chooses the smallest number of states within one standard error of the best, and
validates on held-out time blocks when there are too few trials."""
import json
import math

import pytest
import torch

from dbmm_rl.records import fit as fit_module
from dbmm_rl.records.fit import fit
from dbmm_rl.records.format import load_records
from dbmm_rl.records.io import load_model
from dbmm_rl.training import global_init
from dbmm_rl.training.global_init import HMMParams, SearchRestart, dbmm_hmm, hmm_loglik, random_hmm

from test_fit import TinyHMM, _cfg, _csv, _simulate


def _truth() -> HMMParams:
    m = TinyHMM()
    return HMMParams(m.initial_belief.double()[None], m.transition.double()[None],
                     m.observation_matrix.double()[None])


def _close_to(params: HMMParams, other: HMMParams, tol: float = 1e-5) -> bool:
    return all(torch.allclose(getattr(params, n).double(), getattr(other, n).double(), atol=tol)
               for n in ("initial", "transition", "emission"))


def test_search_keeps_the_restart_with_the_best_validation_score(tmp_path, monkeypatch):
    obs, act = _simulate(n=80, length=30, seed=11)
    data = _csv(tmp_path / "r.csv", obs, act)
    truth = _truth()
    g = torch.Generator().manual_seed(0)
    others = random_hmm(3, 2, 2, 3, g)
    # restart 1 is the truth; restart 3, the last, has "trained" longest
    fits = HMMParams.cat([others.select(0), truth, others.select(1), others.select(2)])
    infos = [SearchRestart("random", 5, 0, 0.0), SearchRestart("truth", 1, 0, 0.0),
             SearchRestart("random", 5, 0, 0.0), SearchRestart("random", 500, 300, 0.0)]
    monkeypatch.setattr(global_init, "basin_search", lambda *a, **k: (fits, infos))
    summary = fit(_cfg(data, "refit=false"), tmp_path / "run")
    entry = summary["per_k"][0]
    assert entry["method"] == "basin search" and summary["best_restart"] == 1 == entry["best_restart"]
    assert summary["val_elbo"] == max(r["val_elbo"] for r in entry["restarts"])
    # the saved model is restart 1's, and reproduces its validation score
    saved = dbmm_hmm(load_model(tmp_path / "run"))
    assert _close_to(saved, truth)
    records = load_records(data)
    val = records.subset([records.trials.index(t) for t in summary["validation_trials"]])
    mask = val.data["mask"] & val.data["observed"]
    exact = hmm_loglik(truth, val.data["observation"], val.data["action"], mask).sum() / mask.sum()
    assert summary["val_elbo"] == pytest.approx(float(exact), abs=1e-5)


def test_adam_restarts_keep_the_best_even_when_another_trains_longer(tmp_path, monkeypatch):
    obs, act = _simulate(n=80, length=30, seed=12)
    data = _csv(tmp_path / "r.csv", obs, act)
    truth = _truth()
    seeds = {}

    class Injected(fit_module._Trainer):
        """Restart 1 starts at the true model and cannot move (lr 0: it stops at the patience);
        the others start at random and train until the step budget, slowly."""

        def __init__(self, cfg, kwargs, plan, seed, state=None):
            super().__init__(cfg, kwargs, plan, seed, state)
            restart = seeds.setdefault(seed, len(seeds))
            for group in self.optimizer.param_groups:
                group["lr"] = 0.0 if restart == 1 else 1e-3
            if restart == 1 and state is None:
                global_init.load_hmm(self.dbmm, truth)
                self.best, self.best_units = fit_module._score(self.dbmm, plan, cfg, seed)
                self.best_state = {k: v.detach().clone() for k, v in self.dbmm.state_dict().items()}

    monkeypatch.setattr(fit_module, "_Trainer", Injected)
    summary = fit(_cfg(data, "refit=false", "search.enabled=false", "screen_steps=0", "optim.max_steps=60",
                       "optim.patience_steps=10", "optim.min_delta=0.0"), tmp_path / "run")
    entry = summary["per_k"][0]
    steps = {r["restart"]: r["steps"] for r in entry["restarts"]}
    assert entry["method"] == "Adam restarts" and steps[1] < min(steps[0], steps[2])  # restart 1 trained least
    assert summary["best_restart"] == 1
    assert _close_to(dbmm_hmm(load_model(tmp_path / "run")), truth, tol=1e-4)


def _separated(k: int, n: int = 60, length: int = 40, seed: int = 0):
    """A well-separated K-state HMM (state i emits symbol i with 0.9, stays with 0.9)."""
    g = torch.Generator().manual_seed(seed)
    trans = torch.full((k, k), 0.1 / (k - 1)) + torch.eye(k) * (0.9 - 0.1 / (k - 1))
    emit = torch.full((k, k), 0.1 / (k - 1)) + torch.eye(k) * (0.9 - 0.1 / (k - 1))
    s = torch.randint(k, (n,), generator=g)
    obs = []
    for _ in range(length):
        obs.append(torch.multinomial(emit[s], 1, generator=g)[:, 0])
        s = torch.multinomial(trans[s], 1, generator=g)[:, 0]
    return torch.stack(obs, 1), torch.zeros(n, length, dtype=torch.long)


@pytest.mark.parametrize("k", [2, 3, 4])
def test_auto_chooses_the_true_number_of_states(tmp_path, k):
    # One standard error is a noisy yardstick: on about one data set in eight a K + 1 fit is
    # luckier than that on held-out trials (measured over seeds; these are fixed).
    obs, act = _separated(k, n=100, length=40, seed=5 + k)
    data = _csv(tmp_path / "r.csv", obs, act)
    summary = fit(_cfg(data, "model.n_states=auto", f"model.auto_states=[{k - 1},{k},{k + 1}]",
                       "search.split_merge_rounds=1",
                       "search.split_merge_top=2", "refit=false"), tmp_path / "run")
    assert summary["n_states"] == k
    table = {p["n_states"]: p for p in summary["per_k"]}
    assert table[k]["within_one_se"]
    # a K larger than the truth is as good (a duplicated state) but not chosen
    assert table[k + 1]["val_elbo"] > table[k]["val_elbo"] - 3 * table[k + 1]["se_to_best_k"] - 1e-3
    assert not table[k - 1]["within_one_se"]
    written = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert written["n_states"] == k and written["n_states_rule"] == "one_se"


def test_one_series_is_validated_on_its_last_block(tmp_path):
    obs, act = _simulate(n=1, length=300, seed=13)
    data = _csv(tmp_path / "r.csv", obs, act)
    summary = fit(_cfg(data, "refit=false"), tmp_path / "run")
    assert summary["validation_scheme"] == "blocks" and summary["validation_steps"] == 60
    assert "last 0.2 of every trial" in summary["validation"]
    # the score is log p(o_240..o_299 | o_0..o_239) of the saved model, computed independently
    model = dbmm_hmm(load_model(tmp_path / "run"))
    mask = torch.ones(1, 300, dtype=torch.bool)
    head = mask.clone()
    head[:, 240:] = False
    block = hmm_loglik(model, obs, act, mask) - hmm_loglik(model, obs, act, head)
    assert summary["val_elbo"] == pytest.approx(float(block) / 60, abs=1e-5)
    assert math.isfinite(summary["per_k"][0]["val_elbo_se"])
