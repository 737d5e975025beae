"""Belief quality of every member of a ``dbmm-train`` run's DBMM population, on fresh trials.

    python experiments/population_members.py runs/p_railway_4 [--loop 1000]

Loads ``checkpoint.pt`` (slot 0 and the live members of ``loop.population``), collects one
loop of fresh trials with the run's config (loop index ``--loop``, never one the run used, so
the trials are held out for every member), filters them offline with each member and prints the
trainer's metrics per member: held-out ELBO, its gap to the true log-likelihood, proper CE /
exact and the aligned per-class accuracy ratios. This tells which members sit in the right basin
(the selection by held-out ELBO cannot see the true states).
"""
import argparse
from pathlib import Path


def main() -> None:
    import torch
    from omegaconf import OmegaConf

    from dbmm_rl.common.checkpoint import load_checkpoint
    from dbmm_rl.training.averaging import WeightAverage, averaged_state_dict
    from dbmm_rl.training.data import trajectories_to_sequences
    from dbmm_rl.training.population import Population
    from dbmm_rl.training.train import build_parts, collect, evaluate

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--loop", type=int, default=1000, help="loop index that seeds the fresh trials")
    args = ap.parse_args()
    torch.set_num_threads(1)
    state = load_checkpoint(args.run / "checkpoint.pt")
    cfg = OmegaConf.create(state["config"])
    parts = build_parts(cfg)
    # with optim.ema_decay every member collects and is scored with its averaged weights
    average = None if cfg.optim.get("ema_decay") is None else WeightAverage(parts.dbmm, float(cfg.optim.ema_decay))
    members = [{"ident": (state.get("population") or {}).get("ident", 0),
                "model": averaged_state_dict(state["model"], state.get("average"))}]
    if state.get("population") is not None:
        restarts = Population.build(cfg, parts, average)
        restarts.load_state_dict(state["population"])
        members += [{"ident": m.ident, "model": averaged_state_dict(
            m.dbmm.state_dict(), None if m.average is None else m.average.state_dict())} for m in restarts.members[1:]]
    own = {k: v.clone() for k, v in parts.dbmm.state_dict().items()}
    parts.dbmm.load_state_dict(members[0]["model"])
    parts.dbmm.eval()
    rollout = collect(cfg, parts.env, parts.policy, parts.dbmm, args.loop, parts.horizon)
    sequences = trajectories_to_sequences(rollout)
    print(f"{args.run}: checkpoint after loop {state['loop'] - 1}, {len(members)} member(s), fresh trials of loop "
          f"{args.loop}")
    print("| member | held-out ELBO | gap % | proper CE / exact | per-class accuracy / exact |")
    print("|---|---|---|---|---|")
    for member in members:
        parts.dbmm.load_state_dict(member["model"])
        with torch.no_grad():
            filtered = parts.dbmm.filter(sequences["observation"], sequences["action"], mask=sequences["mask"])
        rollout.set(("next", "posterior_belief"), filtered["posterior_belief"][:, 1:])
        row, _ = evaluate(cfg, rollout, sequences, parts.dbmm, parts.loss_module, parts.model, args.loop)
        k = sum(1 for c in row if c.startswith("mca_exact_"))
        ratios = [row[f"mca_dbmm_{i}"] / row[f"mca_exact_{i}"] for i in range(k)]
        print(f"| {member['ident']} | {row['elbo']:.5f} | {row['elbo_gap_pct']:.3f} | "
              f"{row['ce_dbmm'] / row['ce_exact']:.3f} | {', '.join(f'{r:.2f}' for r in ratios)} |")
    parts.dbmm.load_state_dict(own)


if __name__ == "__main__":
    main()
