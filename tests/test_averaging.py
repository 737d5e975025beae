"""The weight average that collects and evaluates (optim.ema_decay), alone and in a DBMM
population (loop.population: an average per member), and the initial noise scale of the moment
networks (model.init_scale)."""
import copy
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torch import nn

from dbmm_rl.training import config as C
from dbmm_rl.training.averaging import WeightAverage, averaged_state_dict
from dbmm_rl.common.checkpoint import FAULT_ENV, load_checkpoint
from dbmm_rl.training.data import make_replay_buffer, trajectories_to_sequences
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.records.io import load_model
from dbmm_rl.training.population import POPULATION_COLUMNS, Population, heldout_elbo
from dbmm_rl.training.train import TIMING_COLUMNS, build_parts, collect, run, update
from _csvfile import read_csv

ROOT = Path(__file__).parents[1]
CONF_DIR = str((ROOT / "conf").resolve())
SHORT = ["env=continuous", "env.horizon=12", "loop.evaluations=3", "loop.trials=16", "loop.updates=4",
         "loop.epochs=null", "loop.batch_size=8", "loop.simulator_trials=16", "loop.progress=false", "loop.figures=false",
         "env.reference_filters.pf.particles=300", "env.reference_filters.enkf.members=100",
         "env.reference_filters.pf.trials=16", "env.reference_filters.enkf.trials=16",
         "loop.population.size=1", "loop.population.select_at=[]", "loop.population.keep=[]"]


def _cfg(*extra):
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose("config", overrides=[*SHORT, *extra])


def _by_hand(trajectory, decay):
    """Σ_k (1 − d) d^(n−k) θ_k / Σ_k (1 − d) d^(n−k): the weighted mean written out."""
    n = len(trajectory)
    weights = [(1 - decay) * decay ** (n - k) for k in range(1, n + 1)]
    return sum(w * t for w, t in zip(weights, trajectory)) / sum(weights)


def test_average_is_the_bias_corrected_weighted_mean_and_resumes_exactly():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))
    net[1].bias.requires_grad_(False)  # frozen: not averaged, left alone
    avg = WeightAverage(net, decay=0.8)
    assert avg.averaged() == {}
    seen = []
    for step in range(7):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        seen.append({k: v.detach().clone() for k, v in net.named_parameters()})
        avg.update(net)
        if step == 3:  # a checkpoint here, continued by a second average
            resumed = WeightAverage(net, decay=0.8)
            resumed.load_state_dict(avg.state_dict())
        elif step > 3:
            resumed.update(net)
    got = avg.averaged()
    assert set(got) == {"0.weight", "0.bias", "1.weight"}
    for name, value in got.items():
        expected = _by_hand([s[name] for s in seen], 0.8)
        torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-6)
        assert torch.equal(resumed.averaged()[name], value)
    # applied(): averaged inside, the trained weights back after (also after an exception)
    trained = {k: v.detach().clone() for k, v in net.named_parameters()}
    with pytest.raises(RuntimeError):
        with avg.applied(net):
            for name, p in net.named_parameters():
                assert torch.equal(p, got.get(name, trained[name]))
            raise RuntimeError("inside")
    for name, p in net.named_parameters():
        assert torch.equal(p, trained[name])
    full = averaged_state_dict(net.state_dict(), avg.state_dict())
    assert torch.equal(full["0.weight"], got["0.weight"]) and torch.equal(full["1.bias"], net[1].bias)


def test_average_refuses_bad_decay_and_a_foreign_state():
    net = nn.Linear(2, 2)
    for decay in (0.0, 1.0, -0.5, 1.5):
        with pytest.raises(ValueError, match=r"decay: expected a number in \(0, 1\)"):
            WeightAverage(net, decay)
    with pytest.raises(ValueError, match="decay 0.5"):
        WeightAverage(net, 0.9).load_state_dict(WeightAverage(net, 0.5).state_dict())
    with pytest.raises(ValueError, match="averages"):
        WeightAverage(net, 0.9).load_state_dict(WeightAverage(nn.Linear(2, 2, bias=False), 0.9).state_dict())


def test_update_feeds_the_average_after_every_gradient_step():
    cfg = _cfg("optim.ema_decay=0.7")
    torch.manual_seed(0)
    parts = build_parts(cfg)
    buffer = make_replay_buffer(16)
    buffer.extend(trajectories_to_sequences(collect(cfg, parts.env, parts.policy, parts.dbmm, 0, parts.horizon)))
    avg = WeightAverage(parts.dbmm, 0.7)
    seen = []
    parts.optimizer.register_step_post_hook(
        lambda *_: seen.append({k: v.detach().clone() for k, v in parts.dbmm.named_parameters()}))
    _, _, steps = update(cfg, parts.loss_module, parts.optimizer, parts.scheduler, buffer, 0, 0, average=avg)
    assert steps == len(seen) == 4 and avg.steps == 4
    for name, value in avg.averaged().items():
        torch.testing.assert_close(value, _by_hand([s[name] for s in seen], 0.7), rtol=1e-5, atol=1e-7)
    assert any(not torch.equal(seen[0][k], seen[-1][k]) for k in seen[0])  # the steps moved the weights


def test_training_with_the_average_collects_with_it_saves_it_and_resumes(tmp_path):
    plain, averaged = tmp_path / "plain", tmp_path / "ema"
    run(_cfg(), plain)
    run(_cfg("optim.ema_decay=0.5"), averaged)
    a = (plain / "metrics.csv").read_text().splitlines()
    b = (averaged / "metrics.csv").read_text().splitlines()
    cut = lambda line: line.split(",")[:-3]  # noqa: E731  (timing columns last)
    # loop 0 evaluates the initial weights either way; later loops the average of the steps
    assert cut(a[1]) == cut(b[1]) and cut(a[2]) != cut(b[2])
    state = load_checkpoint(averaged / "checkpoint.pt")
    assert state["average"]["steps"] == state["global_step"] == 12
    # the raw weights are the plain run's (the average does not touch the gradient steps) ...
    raw = load_checkpoint(plain / "checkpoint.pt")["model"]
    for name, value in raw.items():
        assert torch.equal(value, state["model"][name]), name
    # ... and load_model gives the averaged ones: the weights the run collected and evaluated with
    model = load_model(averaged)
    expected = averaged_state_dict(state["model"], state["average"])
    changed = 0
    for name, value in model.state_dict().items():
        assert torch.equal(value, expected[name]), name
        changed += not torch.equal(value, state["model"][name])
    assert changed > 0
    # kill -9 after loop 1's checkpoint, resume: the uninterrupted run's metrics.csv
    from test_train import _start

    killed = tmp_path / "killed"
    proc = _start("continuous", "after_checkpoint:2:KILL", killed, *SHORT[1:], "optim.ema_decay=0.5")
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert load_checkpoint(killed / "checkpoint.pt")["loop"] == 2
    run(_cfg("optim.ema_decay=0.5", "resume=true"), killed)
    assert [cut(x) for x in (killed / "metrics.csv").read_text().splitlines()] == [cut(x) for x in b]
    # a checkpoint without the average cannot continue an averaged run
    with pytest.raises(ValueError, match="config differs"):
        run(_cfg("resume=true"), killed)


@pytest.mark.parametrize("overrides, message", [
    (["optim.ema_decay=1.0"], r"'optim.ema_decay' = 1.0"),
    (["optim.ema_decay=0"], r"'optim.ema_decay' = 0"),
    (["model.init_scale=-0.1"], r"'model.init_scale' = -0.1"),
    (["model=mlp", "model.init_scale=0.1"], r"init_scale: needs the 'moment' transition"),
    (["model.init_scale=0.0005"], r"init_scale: expected a std > min_scale"),
])
def test_config_refuses_bad_average_and_init_scale(overrides, message):
    with pytest.raises(C.ConfigError, match=message):
        C.validate_config(_cfg(*overrides))


def test_average_with_a_basin_search_is_refused_and_with_a_population_allowed():
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        bridge = compose("config", overrides=["env=bridge", "optim.ema_decay=0.9"])  # basin search on
    with pytest.raises(C.ConfigError, match=r"'optim.ema_decay' = 0.9 must be null while loop.init_search.loops"):
        C.validate_config(bridge)
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):  # the polish alone
        polish_only = compose("config", overrides=["env=bridge", "optim.ema_decay=0.9", "loop.init_search.loops=[]",
                                                   "loop.init_search.split_merge_loops=[]"])
    with pytest.raises(C.ConfigError, match=r"polish_from = 0 are set"):
        C.validate_config(polish_only)
    C.validate_config(_cfg("optim.ema_decay=0.9", *POP_EMA[1:]))


# ----------------------------------------------------------------------------- in a population
POP_EMA = ["optim.ema_decay=0.6", "loop.population.size=3", "loop.population.select_at=[]",
           "loop.population.keep=[]"]


def _snapshot(module):
    return {k: v.detach().clone() for k, v in module.named_parameters()}


def test_every_member_averages_its_own_steps_is_scored_with_them_and_the_average_moves_with_it():
    cfg = _cfg(*POP_EMA)
    torch.manual_seed(0)
    parts = build_parts(cfg)
    average = WeightAverage(parts.dbmm, 0.6)  # the trainer's: slot 0's
    population = Population.build(cfg, parts, average)
    members = list(population.members)  # the slots' objects (a selection moves states, not objects)
    assert members[0].average is average
    assert len({id(m.average) for m in members}) == 3 and all(m.average.decay == 0.6 for m in members)
    sequences = trajectories_to_sequences(collect(cfg, parts.env, parts.policy, parts.dbmm, 0, parts.horizon))
    buffer = make_replay_buffer(16)
    buffer.extend(sequences)
    seen = {m.ident: [] for m in members}  # every member's weights after each of its steps, by identity
    for m in members:  # m.ident is read at each step: after a selection the slot's new member
        m.optimizer.register_step_post_hook(lambda *_, m=m: seen[m.ident].append(_snapshot(m.dbmm)))

    def train_all(loop):
        for m in members:
            buffer.seed(loop)
            update(cfg, m.loss_module, m.optimizer, m.scheduler, buffer, 0, loop, average=m.average)

    def check_averages():
        for m in members:
            got = m.average.averaged()
            assert m.average.steps == len(seen[m.ident])
            for name, value in got.items():
                torch.testing.assert_close(value, _by_hand([s[name] for s in seen[m.ident]], 0.6),
                                           rtol=1e-5, atol=1e-7)

    train_all(0)
    check_averages()
    name = next(iter(average.averaged()))
    assert not torch.allclose(members[0].average.averaged()[name], members[1].average.averaged()[name])
    # scored with the averaged weights: a copy of the member that holds them, scored without an average
    scores = population.score(sequences, seed=7)
    for m, score in zip(members, scores.tolist()):
        trained = _snapshot(m.dbmm)
        twin = copy.deepcopy(m.loss_module)
        twin.dbmm.load_state_dict(averaged_state_dict(m.dbmm.state_dict(), m.average.state_dict()))
        assert score == pytest.approx(heldout_elbo(twin, sequences, seed=7), abs=1e-7)
        raw = heldout_elbo(m.loss_module, sequences, seed=7)
        assert abs(raw - score) > 1e-4  # the trained weights would score otherwise
        assert all(torch.equal(v, trained[k]) for k, v in m.dbmm.named_parameters())  # and are back
    # member 2 wins, member 1 second: the averages move with the weights; slot 0's is the trainer's object
    population.select(torch.tensor([0.0, 1.0, 2.0]), loop=0)
    assert [m.ident for m in population.members] == [2, 1, 0] and population.members[0].average is average
    check_averages()
    for name, value in average.averaged().items():
        torch.testing.assert_close(value, _by_hand([s[name] for s in seen[2]], 0.6), rtol=1e-5, atol=1e-7)
    # ... and go on averaging each member's own steps in its new slot
    train_all(1)
    assert average.steps == len(seen[2]) == 8
    check_averages()


def _fixed_scores(winner):
    def score(self, sequences, seed):
        return torch.tensor([1.0 if m.ident == winner else 0.0 for m in self.members], dtype=torch.float64)
    return score


def test_population_with_the_average_in_the_trainer(tmp_path, monkeypatch):
    """Member 0 always best: the rows of the run without a population. Member 1 best from loop 0 on:
    member 0 trains in slot 1 with its own average — the weights and the average of the run without
    a population — while slot 0 holds member 1's."""
    single = tmp_path / "single"
    run(_cfg("optim.ema_decay=0.6"), single)
    monkeypatch.setattr(Population, "score", _fixed_scores(0))
    run(_cfg(*POP_EMA), tmp_path / "zero")
    def rows(path, drop=()):
        header, body = read_csv(path / "metrics.csv")
        keep = [i for i, c in enumerate(header) if c not in TIMING_COLUMNS and c not in POPULATION_COLUMNS
                and c not in drop]
        return [[r[i] for i in keep] for r in body], {c: [r[i] for r in body] for i, c in enumerate(header)}

    assert rows(tmp_path / "zero")[0] == rows(single)[0]
    monkeypatch.setattr(Population, "score", _fixed_scores(1))
    run(_cfg(*POP_EMA), tmp_path / "one")
    one, col = rows(tmp_path / "one", ("train_loss",))
    assert col["population_member"] == ["0", "1", "1"]
    assert one[0] == rows(single, ("train_loss",))[0][0] and one[1] != rows(single, ("train_loss",))[0][1]
    state, alone = load_checkpoint(tmp_path / "one" / "checkpoint.pt"), load_checkpoint(single / "checkpoint.pt")
    assert state["population"]["ident"] == 1 and [m["ident"] for m in state["population"]["members"]] == [0, 2]
    member0 = state["population"]["members"][0]
    assert member0["average"]["steps"] == alone["average"]["steps"] == state["average"]["steps"] == 12
    for name, value in alone["average"]["sum"].items():
        assert torch.equal(member0["average"]["sum"][name], value), name
        assert not torch.equal(state["average"]["sum"][name], value), name
    assert all(torch.equal(member0["model"][k], v) for k, v in alone["model"].items())
    # load_model: slot 0's averaged weights (member 1's), the weights the last row describes
    expected = averaged_state_dict(state["model"], state["average"])
    assert all(torch.equal(v, expected[k]) for k, v in load_model(tmp_path / "one").state_dict().items())


def _start_population(fault, run_dir, *extra):
    overrides = [*SHORT, *POP_EMA, f"hydra.run.dir={run_dir}", *extra]
    environ = {**os.environ, FAULT_ENV: fault}
    return subprocess.run([sys.executable, "-m", "dbmm_rl.training.train", *overrides], cwd=ROOT, env=environ,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=300)


@pytest.mark.parametrize("fault, loops_in_checkpoint", [
    ("after_checkpoint:2:KILL", 2),  # after loop 1: three members with their averages in the checkpoint
    ("update:2:KILL", 1),            # inside loop 1, after its scoring moved states between slots
])
def test_sigkill_then_resume_with_a_population_and_the_average_matches_uninterrupted(fault, loops_in_checkpoint,
                                                                                      tmp_path):
    cut = lambda line: line.split(",")[:-3]  # noqa: E731  (timing columns last)
    run(_cfg(*POP_EMA), tmp_path / "reference")
    expected = (tmp_path / "reference" / "metrics.csv").read_text().splitlines()
    header = expected[0].split(",")
    members = [line.split(",")[header.index("population_member")] for line in expected[1:]]
    assert members[1:] != ["0", "0"]  # the scoring moved another member into slot 0 (with its average)
    proc = _start_population(fault, tmp_path / "killed")
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    state = load_checkpoint(tmp_path / "killed" / "checkpoint.pt")
    assert state["loop"] == loops_in_checkpoint
    assert all(m["average"]["steps"] == state["average"]["steps"] > 0 for m in state["population"]["members"])
    run(_cfg(*POP_EMA, "resume=true"), tmp_path / "killed")
    resumed = (tmp_path / "killed" / "metrics.csv").read_text().splitlines()
    assert [cut(x) for x in resumed] == [cut(x) for x in expected]
    a = load_checkpoint(tmp_path / "reference" / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "killed" / "checkpoint.pt")
    for m, n in zip([a, *a["population"]["members"]], [b, *b["population"]["members"]]):
        assert all(torch.equal(v, n["average"]["sum"][k]) for k, v in m["average"]["sum"].items())


def test_init_scale_starts_the_transition_std_there_for_every_state_and_action():
    kwargs = dict(belief="gaussian", n_states=1, action_dim=1, observation="gaussian", obs_dim=1,
                  architecture="moment", obs_mean="identity", min_scale=1e-3)
    torch.manual_seed(0)
    model = build_dbmm(**kwargs, init_scale=0.08)
    torch.manual_seed(0)
    random_init = build_dbmm(**kwargs)
    states = torch.linspace(-0.5, 1.5, 9).unsqueeze(-1)
    # κ keeps its random initialisation (started small, the belief follows the observations)
    torch.testing.assert_close(model.observation.module.noise_scale(states),
                               random_init.observation.module.noise_scale(states))
    t = model.transition.module
    for a in (0.0, 0.4, 1.0):
        (encoded,) = t.encode(torch.full((9, 1), a))
        mean, std = t.state_transition(states, encoded)
        torch.testing.assert_close(std, torch.full((9, 1), 0.08))
        # the mean head is the random initialisation's (same seed): only the std heads changed
        mean0, std0 = random_init.transition.module.state_transition(states, random_init.transition.module.encode(
            torch.full((9, 1), a))[0])
        torch.testing.assert_close(mean, mean0)
        assert float(std0.detach().min()) > 0.3  # what the random initialisation starts at
    # the std of a point-mass belief's prediction is the transition's (moment matching)
    prior = t.step(model.family.join(states, torch.zeros_like(states)), None, t.encode(torch.zeros(9, 1)),
                   t.prepare())[0]
    torch.testing.assert_close(model.family.split(prior)[1], torch.full((9, 1), 0.08), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"needs the 'moment' transition .*, got MLPTransition"):
        build_dbmm(**{**kwargs, "transition_architecture": "mlp"}, init_scale=0.1)
    assert math.isclose(float(torch.nn.functional.softplus(t.trunk.b_out.detach()[1])) + 1e-3, 0.08, rel_tol=1e-6)
