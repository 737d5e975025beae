"""A population of DBMM restarts selected by held-out ELBO (the trainer's ``loop.population``).

The ELBO of a DBMM has wrong local optima (a state the belief never separates, two true states
merged) that are only a few tenths of a percent to two percent less likely than the right one,
and gradient steps from a random start do not leave them; which optimum a run reaches depends
on the networks' initialisation. A population trains ``size`` DBMMs side by side, each from its
own initialisation seed with its own optimiser and lr schedule, on the same minibatches (the
initialisation is then the only difference between members, so their scores compare
initialisations, not data orders). In every loop while more than one member is alive, all
members are scored by the ELBO per step on the trials just collected — held out: no member has
been trained on them yet — and the best member is moved into slot 0, the DBMM the trainer
collects and evaluates with. At the loops of ``select_at`` only the best ``keep[i]`` members
survive; after the last selection with ``keep = 1`` the run is a single DBMM again.

Slot 0 is the trainer's own DBMM, loss, optimiser and schedule (the objects that the filtered
env and the checkpoint's ``model`` entry refer to): a selection moves *states* between slots,
never objects. ``size: 1`` is no population at all (the trainer's code path without it).

With ``optim.ema_decay`` every member has its own weight average
(:class:`~dbmm_rl.training.averaging.WeightAverage`), fed by that member's gradient steps and moved
between slots with the member's weights; members are scored with their averaged weights, the
weights slot 0 collects and is evaluated with. Slot 0's average is the trainer's own (the
checkpoint's ``average`` entry).

Shapes: ``sequences`` are ``[N, L]`` trials with ``observation``, ``action`` and ``mask`` (the
trainer's ``[N, T + 1]`` sequences of one loop).
"""
from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["Member", "Population", "PopulationLoss", "Together", "member_seed", "heldout_elbo",
           "POPULATION_COLUMNS"]

# metrics.csv columns written when loop.population.size > 1 (see docs/training.md).
POPULATION_COLUMNS = ("population_size", "population_member", "population_elbo_best", "population_elbo_worst")


def member_seed(seed: int, member: int) -> int:
    """The torch seed that initialises member ``member`` (>= 1) of run ``seed``'s population.

    Member 0 is the trainer's own DBMM, initialised as without a population.

    >>> member_seed(0, 1) != member_seed(0, 2) != member_seed(1, 1)
    True
    """
    if member < 1:
        raise ValueError(f"member: expected >= 1 (member 0 is the trainer's own DBMM), got {member}")
    # stream 10 of the trainer's (seed, loop, stream) seeds, with the member as a fourth word
    state = np.random.SeedSequence([int(seed), 0, 10, int(member)]).generate_state(1, np.uint64)[0]
    return int(state) % (2**62)


@dataclass
class Member:
    """One DBMM of the population with its loss module, optimiser and lr schedule; ``ident`` is
    its index at creation (member 0: the trainer's initialisation). ``average``: the member's
    :class:`~dbmm_rl.training.averaging.WeightAverage` (``optim.ema_decay``), or ``None``."""

    ident: int
    dbmm: Any
    loss_module: Any
    optimizer: torch.optim.Optimizer
    scheduler: Any
    average: Any = None

    def state_dict(self) -> dict[str, Any]:
        """Deep copies: a state moved to another slot must not share tensors with this one."""
        return copy.deepcopy({"ident": self.ident, "model": self.dbmm.state_dict(),
                              "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                              "average": None if self.average is None else self.average.state_dict()})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = copy.deepcopy(state)
        average = state.get("average")
        if (average is None) != (self.average is None):
            raise ValueError(f"population member: the state {'has no' if average is None else 'has a'} weight "
                             f"average, this member {'has one' if average is None else 'has none'}")
        self.ident = int(state["ident"])
        self.dbmm.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if average is not None:
            self.average.load_state_dict(average)

    def score(self, sequences, seed: int) -> float:
        """:func:`heldout_elbo` of ``sequences`` with the weights this member collects with (the
        averaged ones with a weight average; the trained ones are back afterwards)."""
        if self.average is None:
            return heldout_elbo(self.loss_module, sequences, seed)
        with self.average.applied(self.dbmm):
            return heldout_elbo(self.loss_module, sequences, seed)


@torch.no_grad()
def heldout_elbo(loss_module, sequences, seed: int) -> float:
    """ELBO per step (the full KL, Monte-Carlo draws seeded with ``seed``) of ``sequences``
    under ``loss_module``'s DBMM, in eval mode — the figure of the trainer's ``elbo`` column.

    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> from dbmm_rl.model.loss import DBMMLoss
    >>> from tensordict import TensorDict
    >>> d = build_dbmm(belief="categorical", n_states=2, n_actions=1, observation="categorical",
    ...                n_observations=3, architecture="bayes", hidden=4)
    >>> seq = TensorDict({"observation": torch.zeros(3, 4, dtype=torch.long),
    ...                   "action": torch.zeros(3, 4, dtype=torch.long)}, batch_size=[3, 4])
    >>> heldout_elbo(DBMMLoss(d), seq, seed=0) < 0
    True
    """
    dbmm = loss_module.dbmm
    was_training = dbmm.training
    dbmm.eval()
    try:
        torch.manual_seed(int(seed))
        return loss_module(sequences)["elbo"].item()  # -(nll + kl): the KL weight scales only the loss
    finally:
        dbmm.train(was_training)


@torch.no_grad()
def _scores(loss_modules: list, sequences, seed: int) -> list[float]:
    """:func:`heldout_elbo` of every loss module, the DBMMs filtering together."""
    from dbmm_rl.model.dbmm import filter_population

    if len(loss_modules) < 2 or any(lm.prior != loss_modules[0].prior for lm in loss_modules) \
            or loss_modules[0].prior == "open_loop":
        return [heldout_elbo(lm, sequences, seed) for lm in loss_modules]
    dbmms = [lm.dbmm for lm in loss_modules]
    modes = [d.training for d in dbmms]
    try:
        for d in dbmms:
            d.eval()
        filtered = filter_population(dbmms, **loss_modules[0].filter_inputs(sequences))
        out = []
        for lm, f in zip(loss_modules, filtered):
            torch.manual_seed(int(seed))
            out.append(lm.from_filtered(sequences, f)["elbo"].item())
        return out
    finally:
        for d, mode in zip(dbmms, modes):
            d.train(mode)


class PopulationLoss(nn.Module):
    """Every member's :class:`~dbmm_rl.model.loss.DBMMLoss` from one population filter call.

    The output is slot 0's loss ``TensorDict`` (its ``elbo``, ``nll``, ``kl`` and the values of
    its ``loss_*``), with the other members' losses added to ``loss_nll`` as ``rest − rest.detach()``:
    zero in value, so the trainer's logged loss is slot 0's exactly, and the members' own
    gradients in the backward. Every member draws the same Monte-Carlo numbers (the random
    state is rewound before each member's loss), as when the members train one after the other
    from the same seed.
    """

    def __init__(self, members: list[Member]):
        super().__init__()
        self.idents = [m.ident for m in members]
        self.members = nn.ModuleList([m.loss_module for m in members])

    @property
    def dbmm(self):
        """Slot 0's DBMM."""
        return self.members[0].dbmm

    @property
    def kl_weight(self) -> float:
        return self.members[0].kl_weight

    @kl_weight.setter
    def kl_weight(self, value: float) -> None:
        for lm in self.members:
            lm.kl_weight = value

    def member_losses(self, tensordict) -> list:
        """Every member's loss ``TensorDict`` (what each ``DBMMLoss`` alone returns)."""
        from dbmm_rl.model.dbmm import filter_population

        losses = list(self.members)
        if any(lm.prior == "open_loop" for lm in losses):
            filtered = [None] * len(losses)
        else:
            filtered = filter_population([lm.dbmm for lm in losses], **losses[0].filter_inputs(tensordict))
        states = [torch.random.get_rng_state()] + [None if lm.generator is None else lm.generator.get_state()
                                                   for lm in losses]
        out = []
        for i, (lm, f) in enumerate(zip(losses, filtered)):
            if i:  # the same draws for every member
                torch.random.set_rng_state(states[0])
                if lm.generator is not None:
                    lm.generator.set_state(states[1 + i])
            out.append(lm(tensordict) if f is None else lm.from_filtered(tensordict, f))
        return out

    def forward(self, tensordict):
        outs = self.member_losses(tensordict)
        first = outs[0]
        if len(outs) == 1:
            return first
        rest = 0.0
        for ident, out in zip(self.idents[1:], outs[1:]):
            loss = sum(v for k, v in out.items() if k.startswith("loss_"))
            if not torch.isfinite(loss):
                raise FloatingPointError(f"population member {ident}: the loss is {loss.item()} "
                                         f"(elbo {out['elbo'].item()})")
            rest = rest + loss
        first = first.clone(recurse=False)
        first["loss_nll"] = first["loss_nll"] + (rest - rest.detach())
        return first


class _Each:
    """Calls a method on every object of a list (the population's optimisers, schedules, averages)."""

    def __init__(self, items: list):
        self.items = items

    def zero_grad(self, set_to_none: bool = True) -> None:
        for item in self.items:
            item.zero_grad(set_to_none=set_to_none)

    def step(self) -> None:
        for item in self.items:
            item.step()

    @property
    def param_groups(self):
        return self.items[0].param_groups


class _EachAverage:
    def __init__(self, members: list[Member]):
        self.members = members

    def update(self, module=None) -> None:
        """Every member's average takes in that member's weights (``module``: slot 0's, ignored)."""
        for m in self.members:
            m.average.update(m.dbmm)


class Together:
    """The live members of a population as one trainable, for the trainer's ``update``:
    ``loss_module`` (a :class:`PopulationLoss`), ``optimizer`` and ``scheduler`` (each member's
    own, stepped together) and ``average`` (each member's weight average, or None).

    One gradient step of ``Together`` is one gradient step of every member on the same
    minibatch; the members' gradients, optimiser and schedule states and averages are those of
    stepping the members one after the other (tests/test_population.py compares them).
    """

    def __init__(self, members: list[Member]):
        self.members = list(members)
        self.loss_module = PopulationLoss(self.members)
        self.optimizer = _Each([m.optimizer for m in self.members])
        self.scheduler = _Each([m.scheduler for m in self.members])
        has_average = [m.average is not None for m in self.members]
        if any(has_average) and not all(has_average):
            raise ValueError("population: either every member has a weight average or none has")
        self.average = _EachAverage(self.members) if all(has_average) else None

    def train(self) -> None:
        for m in self.members:
            m.dbmm.train()


class Population:
    """``members[0]`` is the trainer's DBMM; ``members[1:]`` the other live restarts.

    Args:
        members: the live members, slot 0 first.
        select_at: loops whose scoring also drops members: after ``select_at[i]`` the best
            ``keep[i]`` survive.
        keep: survivors of each selection (non-increasing).

    Examples:
        >>> from hydra import compose, initialize_config_dir
        >>> from dbmm_rl.training.train import CONF_DIR, build_parts
        >>> with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        ...     cfg = compose("config", overrides=["env=railway", "loop.trials=2", "loop.batch_size=2",
        ...                                        "loop.population.size=3",
        ...                                        "loop.population.select_at=[1]", "loop.population.keep=[1]"])
        >>> parts = build_parts(cfg)
        >>> population = Population.build(cfg, parts)
        >>> population.size, [m.ident for m in population.members]
        (3, [0, 1, 2])
    """

    def __init__(self, members: list[Member], select_at: list[int], keep: list[int]):
        if len(select_at) != len(keep):
            raise ValueError(f"select_at / keep: expected equal lengths, got {len(select_at)} and {len(keep)}")
        self.members = members
        self.select_at = [int(i) for i in select_at]
        self.keep = [int(k) for k in keep]

    @property
    def size(self) -> int:
        return len(self.members)

    @classmethod
    def build(cls, cfg, parts, average=None) -> Population:
        """The population of ``cfg.loop.population`` around the trainer's ``parts`` (slot 0).

        Members 1.. are built with their own initialisation seeds (:func:`member_seed`) inside a
        forked torch RNG, so building them leaves every other random stream of the run as it was.
        ``average``: the trainer's :class:`~dbmm_rl.training.averaging.WeightAverage` of ``parts.dbmm``
        (``optim.ema_decay``; slot 0's), and every other member gets its own with the same decay.
        """
        from dbmm_rl.training import config as C
        from dbmm_rl.training.averaging import WeightAverage

        block = cfg.loop.population
        members = [Member(0, parts.dbmm, parts.loss_module, parts.optimizer, parts.scheduler, average)]
        with torch.random.fork_rng(devices=[]):
            probe_env = C.build_env(cfg, batch_size=1, seed=0)
            for ident in range(1, int(block.size)):
                torch.manual_seed(member_seed(int(cfg.seed), ident))
                dbmm = C.build_dbmm_from_config(cfg, probe_env)
                member_average = None if average is None else WeightAverage(dbmm, average.decay)
                members.append(Member(ident, dbmm, *C.build_training(cfg, dbmm), member_average))
        return cls(members, list(block.select_at), list(block.keep))

    # ------------------------------------------------------------------ checkpoint
    def state_dict(self) -> dict[str, Any]:
        """Slot 0's identity and the other members' full states (slot 0's weights, optimiser,
        schedule and weight average are the checkpoint's own ``model`` / ``optimizer`` /
        ``scheduler`` / ``average`` entries)."""
        return {"ident": self.members[0].ident, "members": [m.state_dict() for m in self.members[1:]]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a checkpoint's population: members that a selection dropped are dropped here."""
        others = state["members"]
        if len(others) > self.size - 1:
            raise ValueError(f"population state: {len(others) + 1} members, this population has {self.size}")
        self.members = self.members[: len(others) + 1]
        self.members[0].ident = int(state["ident"])
        for member, member_state in zip(self.members[1:], others):
            member.load_state_dict(member_state)

    # ------------------------------------------------------------------ selection
    def score(self, sequences, seed: int) -> Tensor:
        """Held-out ELBO per step of every live member on ``sequences`` (:meth:`Member.score`:
        with a member's averaged weights if it has a weight average): ``[size]`` float64.

        The members filter together (:func:`~dbmm_rl.model.dbmm.filter_population`); each score
        is the number :meth:`Member.score` returns."""
        with contextlib.ExitStack() as stack:
            for m in self.members:
                if m.average is not None:
                    stack.enter_context(m.average.applied(m.dbmm))
            values = _scores([m.loss_module for m in self.members], sequences, seed)
        return torch.tensor(values, dtype=torch.float64)

    def together(self) -> Together:
        """The live members as one trainable: a loss, optimiser, lr schedule and weight average with
        the interfaces of a single DBMM's, for the trainer's ``update`` (:class:`Together`)."""
        return Together(self.members)

    def select(self, scores: Tensor, loop: int) -> dict[str, Any]:
        """Move the best-scoring member (weights, optimiser, schedule and weight average) into
        slot 0 and, at a ``select_at`` loop, keep the best ``keep[i]``. Returns what the metrics
        row records: the best and worst score, the live members before the selection, and the
        identity of the member now in slot 0.

        Ties go to the lower slot (slot 0 first), so equal members never swap.
        """
        scores = torch.as_tensor(scores, dtype=torch.float64)
        if scores.shape != (self.size,):
            raise ValueError(f"scores: expected shape ({self.size},), got {tuple(scores.shape)}")
        if not torch.isfinite(scores).all():
            raise FloatingPointError(f"loop {loop}: a population member's held-out ELBO is not finite: "
                                     f"{scores.tolist()}")
        # stable sort of -score: the best first, ties in slot order
        order = sorted(range(self.size), key=lambda i: (-float(scores[i]), i))
        info = {"size": self.size, "elbo_best": float(scores[order[0]]), "elbo_worst": float(scores[order[-1]]),
                "scores": {self.members[i].ident: float(scores[i]) for i in range(self.size)}}
        states = [self.members[i].state_dict() for i in order]
        survivors = self.size
        if loop in self.select_at:
            survivors = min(self.size, self.keep[self.select_at.index(loop)])
        for member, state in zip(self.members[:survivors], states[:survivors]):
            member.load_state_dict(state)
        self.members = self.members[:survivors]
        info["ident"] = self.members[0].ident
        return info
