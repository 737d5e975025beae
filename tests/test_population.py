"""The DBMM population (``loop.population``): selection by held-out ELBO against the true model's
log-likelihood, the trainer's slot 0 untouched by the other members, exact resume, config checks."""
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from envs.inference import forward_loglik
from dbmm_rl.common.checkpoint import FAULT_ENV, load_checkpoint
from dbmm_rl.training.config import ConfigError, validate_config
from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.training.global_init import HMMParams, load_hmm
from dbmm_rl.model.loss import DBMMLoss
from dbmm_rl.training.population import POPULATION_COLUMNS, Member, Population, heldout_elbo
from dbmm_rl.training.train import TIMING_COLUMNS, run
from _csvfile import read_csv

ROOT = Path(__file__).parents[1]
CONF_DIR = str((ROOT / "conf").resolve())
SHORT = ["env=railway", "env.horizon=20", "loop.trials=16", "loop.updates=3", "loop.batch_size=8",
         "loop.progress=false", "loop.figures=false", "loop.simulator_trials=16", "loop.evaluations=3"]
POP = ["loop.population.size=3", "loop.population.select_at=[1]", "loop.population.keep=[1]"]


def _cfg(*extra):
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return compose("config", overrides=SHORT + list(extra))


def _columns(header, rows, drop=()):
    keep = [i for i, c in enumerate(header) if c not in TIMING_COLUMNS and c not in drop]
    return [[r[i] for i in keep] for r in rows]


# ----------------------------------------------------------------------------- selection
def _bridge_member(ident, lr=1e-2):
    dbmm = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical", n_observations=3,
                      architecture="bayes_kappa", hidden=16)
    loss = DBMMLoss(dbmm, estimator="enumerate")
    optimizer = torch.optim.Adam(dbmm.parameters(), lr=lr)
    return Member(ident, dbmm, loss, optimizer, torch.optim.lr_scheduler.ExponentialLR(optimizer, 0.999))


@pytest.fixture(scope="module")
def bridge_data():
    from envs.bridge import BridgeModel
    from envs.inference import sample_trajectory

    model = BridgeModel()
    g = torch.Generator().manual_seed(3)
    action = torch.randint(0, 4, (300, 40), generator=g)
    traj = sample_trajectory(model, action, g)
    seq = TensorDict({"observation": traj["observation"], "action": traj["action"],
                      "mask": torch.ones(300, 40, dtype=torch.bool)}, batch_size=[300, 40])
    return model, seq


def _true_hmm(model, scale_transition=None):
    transition = model.transition.double()
    if scale_transition is not None:  # a wrong but plausible model: transitions mixed with uniform
        transition = (1 - scale_transition) * transition + scale_transition / transition.shape[-1]
    return HMMParams(model.initial_belief.double()[None], transition[None], model.observation_matrix.double()[None])


def test_selection_keeps_the_true_model_and_moves_its_whole_state(bridge_data):
    model, seq = bridge_data
    torch.manual_seed(0)
    members = [_bridge_member(i, lr=1e-3 * (i + 1)) for i in range(4)]
    load_hmm(members[2].dbmm, _true_hmm(model))
    load_hmm(members[1].dbmm, _true_hmm(model, scale_transition=0.3))  # close, but not the truth
    truth = {k: v.clone() for k, v in members[2].dbmm.state_dict().items()}
    population = Population(members, select_at=[5, 7], keep=[2, 1])
    scores = population.score(seq, seed=0)
    # the true model's ELBO is the exact log-likelihood per step (forward algorithm, independent code)
    exact = forward_loglik(model, seq["observation"], seq["action"]).mean().item()  # per step
    assert scores[2].item() == pytest.approx(exact, abs=1e-4)
    assert scores[2] > scores[1] > scores[[0, 3]].max()
    # not a selection loop: every member stays, the best is moved into slot 0, the others follow by score
    info = population.select(scores, loop=4)
    by_score = sorted(range(4), key=lambda i: -scores[i].item())
    assert [m.ident for m in population.members] == by_score
    assert info["ident"] == 2 and info["elbo_best"] == scores[2].item() and info["elbo_worst"] == scores.min().item()
    assert all(torch.equal(truth[k], v) for k, v in members[0].dbmm.state_dict().items())
    assert members[0].optimizer.param_groups[0]["lr"] == pytest.approx(3e-3)  # the optimiser moved with it
    assert heldout_elbo(members[0].loss_module, seq, seed=0) == pytest.approx(exact, abs=1e-4)
    # a selection loop: the best two survive, then the best one
    population.select(population.score(seq, seed=0), loop=5)
    assert [m.ident for m in population.members] == [2, 1]
    population.select(population.score(seq, seed=0), loop=7)
    assert population.size == 1 and population.members[0].ident == 2
    assert all(torch.equal(truth[k], v) for k, v in population.members[0].dbmm.state_dict().items())


def test_select_refuses_bad_scores():
    population = Population([_bridge_member(0), _bridge_member(1)], select_at=[], keep=[])
    with pytest.raises(ValueError, match="scores"):
        population.select(torch.zeros(3), loop=0)
    with pytest.raises(FloatingPointError, match="not finite"):
        population.select(torch.tensor([0.0, float("nan")]), loop=0)


# ----------------------------------------------------------------------------- in the trainer
def _fixed_scores(winner):
    def score(self, sequences, seed):
        return torch.tensor([1.0 if m.ident == winner else 0.0 for m in self.members], dtype=torch.float64)
    return score


def test_extra_members_leave_slot_0_as_without_a_population(tmp_path, monkeypatch):
    """A population whose member 0 always wins writes the run without a population, row for row;
    when member 1 wins at loop 0 the rows after it differ (the selection is wired in)."""
    run(_cfg("loop.population.size=1"), tmp_path / "off")
    header_off, off = read_csv(tmp_path / "off" / "metrics.csv")
    assert not set(POPULATION_COLUMNS) & set(header_off)
    monkeypatch.setattr(Population, "score", _fixed_scores(0))
    run(_cfg(*POP), tmp_path / "zero")
    header, zero = read_csv(tmp_path / "zero" / "metrics.csv")
    assert header[-len(TIMING_COLUMNS) - len(POPULATION_COLUMNS):-len(TIMING_COLUMNS)] == list(POPULATION_COLUMNS)
    assert _columns(header, zero, POPULATION_COLUMNS) == _columns(header_off, off)
    col = {c: [r[i] for r in zero] for i, c in enumerate(header)}
    assert col["population_size"] == ["3", "3", "1"] and col["population_member"] == ["0", "0", "0"]
    monkeypatch.setattr(Population, "score", _fixed_scores(1))
    run(_cfg(*POP), tmp_path / "one")
    _, one = read_csv(tmp_path / "one" / "metrics.csv")
    # loop 0 is evaluated before its selection; its update (train_loss) is already member 1's
    one_rows = _columns(header, one, (*POPULATION_COLUMNS, "train_loss"))
    off_rows = _columns(header_off, off, ("train_loss",))
    assert one_rows[0] == off_rows[0] and one_rows[1] != off_rows[1]
    assert [r[header.index("population_member")] for r in one] == ["0", "1", "1"]
    assert load_checkpoint(tmp_path / "one" / "checkpoint.pt")["population"] == {"ident": 1, "members": []}


def test_every_member_is_set_up_like_slot_0():
    """Members 1.. get the trainer's loss and optimiser set-up: with ``optim.initial_prior_lr`` b̃_0
    is its own parameter group in every member, so a member's optimiser state fits slot 0's."""
    from dbmm_rl.training.train import build_parts

    cfg = _cfg(*POP, "optim.initial_prior_lr=0.05")
    population = Population.build(cfg, build_parts(cfg))
    for member in population.members:
        groups = member.optimizer.param_groups
        assert [g["lr"] for g in groups] == [pytest.approx(3e-3), pytest.approx(0.05)]
        assert groups[1]["params"] == [member.dbmm.initial_prior_raw]
    population.members[0].load_state_dict(population.members[2].state_dict())


def test_population_run_scores_slot_0_as_the_row_and_reproduces(tmp_path):
    run(_cfg(*POP), tmp_path / "a")
    run(_cfg(*POP), tmp_path / "b")
    header, a = read_csv(tmp_path / "a" / "metrics.csv")
    _, b = read_csv(tmp_path / "b" / "metrics.csv")
    assert _columns(header, a) == _columns(header, b)
    col = {c: [float(r[i]) for r in a] for i, c in enumerate(header)}
    for loop in (0, 1):  # slot 0's held-out score is the row's elbo: it lies between best and worst
        assert col["population_elbo_worst"][loop] <= col["elbo"][loop] <= col["population_elbo_best"][loop]


def _start(fault, run_dir, *extra):
    overrides = [*SHORT, *POP, f"hydra.run.dir={run_dir}", *extra]
    environ = {**os.environ, FAULT_ENV: fault}
    return subprocess.run([sys.executable, "-m", "dbmm_rl.training.train", *overrides], cwd=ROOT, env=environ,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=300)


@pytest.mark.parametrize("fault, loops_in_checkpoint", [
    ("after_checkpoint:1:KILL", 1),  # after loop 0: three members alive, all in the checkpoint
    ("update:2:KILL", 1),            # inside loop 1, after its selection moved states between slots
])
def test_sigkill_then_resume_with_a_population_matches_uninterrupted(fault, loops_in_checkpoint, tmp_path):
    run(_cfg(*POP), tmp_path / "reference")
    proc = _start(fault, tmp_path / "killed")
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    state = load_checkpoint(tmp_path / "killed" / "checkpoint.pt")
    assert state["loop"] == loops_in_checkpoint and len(state["population"]["members"]) == 2
    run(_cfg(*POP, "resume=true"), tmp_path / "killed")
    header, expected = read_csv(tmp_path / "reference" / "metrics.csv")
    _, resumed = read_csv(tmp_path / "killed" / "metrics.csv")
    assert _columns(header, resumed) == _columns(header, expected)
    a = load_checkpoint(tmp_path / "reference" / "checkpoint.pt")
    b = load_checkpoint(tmp_path / "killed" / "checkpoint.pt")
    assert a["population"]["ident"] == b["population"]["ident"]
    assert all(torch.equal(v, b["model"][k]) for k, v in a["model"].items())


# ----------------------------------------------------------------------------- config
@pytest.mark.parametrize("overrides, match", [
    (["loop.population.size=0"], "loop.population.size"),
    (["loop.population.size=3", "loop.population.select_at=[1, 2]", "loop.population.keep=[1]"],
     "loop.population.keep"),
    (["loop.population.size=3", "loop.population.select_at=[2, 1]", "loop.population.keep=[2, 1]"],
     "loop.population.select_at"),
    (["loop.population.size=3", "loop.population.select_at=[1, 2]", "loop.population.keep=[1, 2]"],
     "loop.population.keep"),
    (["loop.population.size=3", "loop.population.select_at=[1]", "loop.population.keep=[4]"],
     "loop.population.keep"),
    (["loop.population.size=3", "loop.population.select_at=[-1]", "loop.population.keep=[1]"],
     "loop.population.select_at"),
])
def test_bad_population_config_names_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match):
        validate_config(_cfg(*overrides))


def test_population_and_basin_search_or_windows_are_not_combined():
    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("config", overrides=["loop.population.size=2"])  # bridge: basin search on
        windows = compose("config", overrides=["loop.population.size=2", "loop.init_search.loops=[]",
                                               "loop.slice_len=10"])
    with pytest.raises(ConfigError, match="loop.population.size.*loop.init_search.loops"):
        validate_config(cfg)
    with pytest.raises(ConfigError, match="loop.population.size.*loop.slice_len"):
        validate_config(windows)


# ------------------------------------------------------------------ members filtering together
def _railway_members(n, dtype=torch.float64, estimator="enumerate"):
    """``n`` railway-shaped members (bayes_kappa, autoregressive Student-t κ) in ``dtype``."""
    members = []
    for ident in range(n):
        torch.manual_seed(100 + ident)
        dbmm = build_dbmm(belief="categorical", n_states=4, n_actions=3, observation="truncated_student_t",
                          obs_upper_bound=0.0, autoregressive_obs=True, architecture="bayes_kappa",
                          hidden=8).to(dtype)
        with torch.no_grad():  # non-zero residuals, so that every weight gets a gradient
            for p in dbmm.parameters():
                p.add_(0.3 * torch.randn_like(p))
        optimizer = torch.optim.Adam(dbmm.parameters(), lr=1e-2)
        members.append(Member(ident, dbmm, DBMMLoss(dbmm, estimator=estimator), optimizer,
                              torch.optim.lr_scheduler.ExponentialLR(optimizer, 0.99)))
    return members


def _railway_batch(batch=5, length=7, dtype=torch.float64, gaps=False):
    g = torch.Generator().manual_seed(11)
    td = {"observation": -torch.rand(batch, length, 1, generator=g, dtype=dtype) * 3,
          "action": torch.randint(0, 3, (batch, length), generator=g),
          "mask": torch.ones(batch, length, dtype=torch.bool)}
    td["mask"][0, -2:] = False
    if gaps:
        td["observed"] = torch.rand(batch, length, generator=g) > 0.3
    return TensorDict(td, batch_size=[batch, length])


@pytest.mark.parametrize("backend", ["numba", "numpy", "torch"])
@pytest.mark.parametrize("gaps", [False, True])
def test_population_filter_matches_members_alone(backend, gaps):
    """One recursion with a member dimension == every member's own fused filter: outputs, losses
    and every parameter's gradient (float64, to 1e-10; in fact bit for bit)."""
    from dbmm_rl.model.dbmm import filter_population
    from dbmm_rl.training.population import PopulationLoss

    members = _railway_members(3)
    for m in members:
        m.dbmm.fused = backend
    batch = _railway_batch(gaps=gaps)
    together = filter_population([m.dbmm for m in members], **members[0].loss_module.filter_inputs(batch))
    outs = PopulationLoss(members).member_losses(batch)
    sum(sum(v for k, v in o.items() if k.startswith("loss_")) for o in outs).backward()
    grads = [{n: p.grad.clone() for n, p in m.dbmm.named_parameters()} for m in members]
    for m, td, out, grad in zip(members, together, outs, grads):
        m.dbmm.zero_grad(set_to_none=True)
        alone = m.dbmm.filter(**m.loss_module.filter_inputs(batch))
        for key in ("log_prior_belief", "log_posterior_belief", "obs_loglik"):
            torch.testing.assert_close(td[key], alone[key], rtol=0, atol=1e-10)
        ref = m.loss_module(batch)
        (ref["loss_nll"] + ref["loss_kl"]).backward()
        assert out["elbo"].item() == pytest.approx(ref["elbo"].item(), abs=1e-10)
        for name, p in m.dbmm.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, name
            torch.testing.assert_close(grad[name], p.grad, rtol=0, atol=1e-10, msg=name)


@pytest.mark.parametrize("estimator", ["enumerate", "mc"])
def test_population_steps_together_as_one_after_the_other(estimator):
    """The trainer's update with :meth:`Population.together` == updating the members one after
    the other from the same seed (weights, Adam state, lr after 4 steps; logged loss = slot 0's),
    bit for bit; with Monte-Carlo draws every member sees the numbers it would have drawn alone."""
    from omegaconf import OmegaConf

    from dbmm_rl.training.data import make_replay_buffer
    from dbmm_rl.training.train import update

    cfg = OmegaConf.create({"loop": {"batch_size": 3, "epochs": None, "slice_len": None, "updates": 4,
                                     "progress": False},
                            "optim": {"clip_value": 0.05}, "loss": {"kl_anneal_start": 0.0, "kl_anneal_steps": 0}})
    data = _railway_batch(batch=6, length=6)
    alone = _railway_members(3, estimator=estimator)
    together_members = _railway_members(3, estimator=estimator)  # twins: the same seeds
    results = []
    for m in alone:
        buffer = make_replay_buffer(6)
        buffer.extend(data)
        buffer.seed(5)
        torch.manual_seed(9)
        results.append(update(cfg, m.loss_module, m.optimizer, m.scheduler, buffer, 0, 0))
    buffer = make_replay_buffer(6)
    buffer.extend(data)
    buffer.seed(5)
    torch.manual_seed(9)
    together = Population(together_members, [1], [1]).together()
    result = update(cfg, together.loss_module, together.optimizer, together.scheduler, buffer, 0, 0)
    assert result == results[0]  # slot 0's steps and mean loss, exactly
    for a, b in zip(alone, together_members):
        for (name, p), q in zip(a.dbmm.named_parameters(), b.dbmm.parameters()):
            assert torch.equal(p, q), (name, (p - q).abs().max().item())
        assert a.scheduler.get_last_lr() == b.scheduler.get_last_lr()
        sa, sb = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
        for i in sa:
            torch.testing.assert_close(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"], rtol=0, atol=1e-12)


def test_population_score_matches_members_alone(bridge_data):
    _, bridge_data = bridge_data
    members = [_bridge_member(i) for i in range(3)]
    population = Population(members, [1], [1])
    scores = population.score(bridge_data[:50], seed=4)
    assert scores.tolist() == [heldout_elbo(m.loss_module, bridge_data[:50], seed=4) for m in members]
