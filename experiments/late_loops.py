"""Late-loop stability of a training run: score saved models on one common held-out set.

The per-loop rows of ``metrics.csv`` evaluate each loop's model on that loop's own trials, so a
jump between two rows mixes a change of the model with a change of the data. This script scores
models on *one* set of trials never used in training (the trainer's streams of loop ``--heldout``,
default 1000), with the trainer's own ``collect`` and ``evaluate``:

    python experiments/late_loops.py score RUN/ckpts/ckpt_15.pt RUN/ckpts/ckpt_16.pt ...
        the row metrics (ELBO gap, proper CE / exact, per-class accuracy / exact) of every model
    python experiments/late_loops.py swap GOOD.pt BAD.pt
        BAD with one parameter group (initial prior, transition, inference, observation) taken
        from GOOD, and GOOD with one group from BAD: which group carries the difference
    python experiments/late_loops.py steps CKPT.pt --every 20 --set optim.lr=1e-3 ...
        replays the next loop's update from a checkpoint (same minibatches as the run), scoring
        the model every ``--every`` steps; ``--set`` changes config keys for the replay
        (``optim.lr``, ``optim.ema_decay``, ``optim.lr_decay``), ``--reset-adam`` clears Adam's state.

The checkpoints are copies of a run's ``checkpoint.pt`` taken after each loop (the trainer keeps
only the newest). Results: docs/EXPERIMENTS.md, "Railway: late-loop stability".
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from omegaconf import OmegaConf

from dbmm_rl.common.checkpoint import load_checkpoint
from dbmm_rl.training import train as T
from dbmm_rl.training.averaging import WeightAverage, averaged_state_dict
from dbmm_rl.training.data import make_replay_buffer, trajectories_to_sequences

GROUPS = ("initial_prior", "transition", "inference", "observation")


def _parts(cfg):
    torch.manual_seed(0)
    return T.build_parts(cfg)


def _heldout(cfg, parts, loop: int):
    """The trials of held-out loop ``loop`` collected with ``parts.dbmm`` filtering online."""
    rollout = T.collect(cfg, parts.env, parts.policy, parts.dbmm, loop, parts.horizon)
    return rollout, trajectories_to_sequences(rollout)


def _row(cfg, parts, loop: int) -> dict:
    parts.dbmm.eval()
    rollout, sequences = _heldout(cfg, parts, loop)
    row, _ = T.evaluate(cfg, rollout, sequences, parts.dbmm, parts.loss_module, parts.model, loop)
    return row


def summarise(row: dict) -> dict:
    out = {"elbo": row["elbo"]}
    if "elbo_gap_pct" in row:
        out["gap_pct"] = row["elbo_gap_pct"]
    if "ce_exact" in row:
        out["ce_ratio"] = row["ce_dbmm"] / row["ce_exact"]
        k = 0
        ratios = []
        while f"mca_dbmm_{k}" in row:
            if row[f"mca_exact_{k}"] >= 0.3:
                ratios.append(row[f"mca_dbmm_{k}"] / row[f"mca_exact_{k}"])
            k += 1
        out["mca_ratio_min"] = min(ratios)
    for key in ("mse_dbmm", "mse_pf", "kl_pf_dbmm", "pit_ks_dbmm"):
        if key in row:
            out[key] = row[key]
    return {k: round(float(v), 5) for k, v in out.items()}


def _model_state(state: dict) -> dict:
    return averaged_state_dict(state["model"], state.get("average"))


def score(paths, heldout: int) -> None:
    cfg = OmegaConf.create(load_checkpoint(paths[0])["config"])
    parts = _parts(cfg)
    for path in paths:
        state = load_checkpoint(path)
        parts.dbmm.load_state_dict(_model_state(state))
        print(json.dumps({"model": str(path), "loop": state["loop"], **summarise(_row(cfg, parts, heldout))}),
              flush=True)


def _group(name: str) -> str:
    return "initial_prior" if name.startswith("initial_prior") else name.split(".")[0]


def swap(good_path, bad_path, heldout: int) -> None:
    good, bad = load_checkpoint(good_path), load_checkpoint(bad_path)
    cfg = OmegaConf.create(good["config"])
    parts = _parts(cfg)
    good_w, bad_w = _model_state(good), _model_state(bad)
    for base, donor, label in ((bad_w, good_w, "bad+good"), (good_w, bad_w, "good+bad")):
        for group in (None, *GROUPS):
            mixed = {k: (donor[k] if group is not None and _group(k) == group else v) for k, v in base.items()}
            parts.dbmm.load_state_dict(mixed)
            print(json.dumps({"model": label, "group": group, **summarise(_row(cfg, parts, heldout))}), flush=True)


def steps(path, heldout: int, every: int, sets: list[str], reset_adam: bool) -> None:
    state = load_checkpoint(path)
    cfg = OmegaConf.create(state["config"])
    for item in sets:
        key, value = item.split("=", 1)
        OmegaConf.update(cfg, key, None if value == "null" else float(value))
    parts = _parts(cfg)
    parts.dbmm.load_state_dict(state["model"])
    if not reset_adam:
        parts.optimizer.load_state_dict(state["optimizer"])
    if any(item.startswith("optim.lr=") for item in sets):  # the replay's lr, not the checkpoint's
        for group in parts.optimizer.param_groups:
            group["lr"] = float(cfg.optim.lr)
    parts.scheduler.load_state_dict(state["scheduler"])
    parts.scheduler.gamma = float(cfg.optim.lr_decay)
    buffer = make_replay_buffer(int(state["buffer"]["n_trials"]), buffer_mode=cfg.loop.buffer)
    buffer.load_state_dict(state["buffer"])
    average = None
    if cfg.optim.get("ema_decay") is not None:
        average = WeightAverage(parts.dbmm, float(cfg.optim.ema_decay))
        if state.get("average") is not None and float(state["average"]["decay"]) == average.decay:
            average.load_state_dict(state["average"])
    loop, global_step = int(state["loop"]), int(state["global_step"])
    T._seed_update(cfg, loop, buffer)
    done = 0
    n_steps = int(cfg.loop.updates)
    label = {"sets": sets, "reset_adam": reset_adam, "from": str(path)}
    while done < n_steps:
        chunk = OmegaConf.merge(cfg, {"loop": {"updates": min(every, n_steps - done), "progress": False}})
        parts.dbmm.train()
        global_step, _, taken = T.update(chunk, parts.loss_module, parts.optimizer, parts.scheduler, buffer,
                                         global_step, loop, average=average)
        done += taken
        rng = torch.get_rng_state()
        if average is not None:
            with average.applied(parts.dbmm):
                row = summarise(_row(cfg, parts, heldout))
        else:
            row = summarise(_row(cfg, parts, heldout))
        torch.set_rng_state(rng)  # the evaluation must not move the update's Monte-Carlo stream
        print(json.dumps({**label, "step": done, **row}), flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("score")
    p.add_argument("paths", nargs="+", type=Path)
    p = sub.add_parser("swap")
    p.add_argument("good", type=Path)
    p.add_argument("bad", type=Path)
    p = sub.add_parser("steps")
    p.add_argument("path", type=Path)
    p.add_argument("--every", type=int, default=20)
    p.add_argument("--set", dest="sets", action="append", default=[])
    p.add_argument("--reset-adam", action="store_true")
    for p in sub.choices.values():
        p.add_argument("--heldout", type=int, default=1000, help="loop index whose streams draw the held-out trials")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.cmd == "score":
        score(args.paths, args.heldout)
    elif args.cmd == "swap":
        swap(args.good, args.bad, args.heldout)
    else:
        steps(args.path, args.heldout, args.every, args.sets, args.reset_adam)


if __name__ == "__main__":
    sys.exit(main())
