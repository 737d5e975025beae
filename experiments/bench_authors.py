"""Benchmark: the default DBMM's gradient step side by side with the authors' Pyro code, in one process.

    python experiments/bench_authors.py --authors PATH [--rounds 7] [--threads 1]

``PATH`` is a checkout of the authors' public implementation (github.com/giarcieri/dmm-for-pomdps;
it is not part of this project and nothing of it is copied here); it needs ``pyro-ppl`` 1.8.5,
which is not a dependency of this project: install it into a separate virtual environment that
sees this one's packages, e.g.::

    python -m venv --system-site-packages /tmp/pyro && /tmp/pyro/bin/pip install --no-deps \\
        pyro-ppl==1.8.5 pyro-api opt_einsum
    /tmp/pyro/bin/python experiments/bench_authors.py --authors /path/to/dmm-for-pomdps

The problem is ``bench_grad_step``'s: 50 bridge trials × 100 steps of the ε = 0.2 do-nothing
mixture, hidden 100. Ours: one step (forward, backward, Adam) of the default ``bayes_kappa``
network with the enumerated ELBO; also the ``gated`` network (the paper's architecture). Theirs:
one ``svi.step`` of their discrete DMM with its defaults (gated transition, ``Trace_ELBO`` with one
particle, ``ClippedAdam``) on the same trials, one-hot encoded as their code expects. The pairs
run alternately (``bench_speedup.interleaved``), so a shared machine disturbs both alike; the
figures are medians of the per-round ratios (theirs / ours), wall and process CPU. ``--allocator``
(``kept``, as the ``dbmm-*`` commands run, or ``default``) applies to the whole process, so to
both codes alike.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parent
if str(EXPERIMENTS) not in sys.path:
    sys.path.insert(0, str(EXPERIMENTS))


def authors_step(path: Path, data):
    """One ``svi.step`` of the authors' discrete DMM on ``data`` (a callable)."""
    import torch

    sys.path.insert(0, str(path))
    try:
        from dmms.dmm import DMM
    except ImportError as err:
        raise SystemExit(f"--authors {path}: cannot import the authors' dmms.dmm ({err}); "
                         "it needs pyro-ppl 1.8.5 (see this script's docstring)") from None
    x = torch.nn.functional.one_hot(data["observation"], 3).float()
    a = torch.nn.functional.one_hot(data["action"], 4).float()
    pyro_dmm = DMM(mode="discrete", x_prob_dim=3, x_dim=3, a_dim=4, b_dim=5, z_dim=5, num_particles=1)
    return lambda: pyro_dmm.svi.step(x, a, 1.0)


def our_step(data, architecture: str):
    import torch
    from bench_speedup import _step

    from dbmm_rl.model.dbmm import build_dbmm
    from dbmm_rl.model.loss import DBMMLoss

    torch.manual_seed(0)
    model = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                       n_observations=3, architecture=architecture, hidden=100)
    loss_module = DBMMLoss(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    return lambda: _step(loss_module, optimizer, data, None)


def run(authors: Path, rounds: int) -> dict:
    from bench_grad_step import bridge_batch
    from bench_speedup import interleaved

    data = bridge_batch(50, 100)
    theirs = authors_step(authors, data)
    out = {"machine": platform.platform(), "cpus": os.cpu_count(), "load_before": os.getloadavg(),
           "rounds": rounds, "problem": "bridge, batch 50 x 100 steps, hidden 100"}
    for architecture in ("bayes_kappa", "gated"):
        pair = interleaved(our_step(data, architecture), theirs, rounds)
        out[architecture] = {"ours_ms": pair["fast_ms"], "authors_ms": pair["reference_ms"],
                             "ours_cpu_ms": pair["fast_cpu_ms"], "authors_cpu_ms": pair["reference_cpu_ms"],
                             "speedup": 1.0 / pair["ratio"],
                             "speedup_cpu": 1.0 / pair["cpu_ratio"] if pair["cpu_ratio"] else None}
    out["load_after"] = os.getloadavg()
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--authors", type=Path, required=True, help="a checkout of the authors' code")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    from bench_common import add_allocator_arg, apply_allocator

    add_allocator_arg(parser)
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    allocator = apply_allocator(args.allocator)  # one process: the setting applies to both codes alike
    out = {**run(args.authors.resolve(), args.rounds), **allocator}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
