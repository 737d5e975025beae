"""Benchmark: one DBMM ELBO gradient step (forward + backward + Adam step) on bridge data.

Default: batch 50 × T 100 × hidden 100 (the ``grad_step_ms`` figure of ``bench.py``), the
``bayes_kappa`` architecture and the enumerated ELBO with the filtering prior. Prints JSON::

    python experiments/bench_grad_step.py [--architecture bayes] [--estimator enumerate]
        [--threads 1] [--repeats 30] [--scaling] [--variants]

``grad_step_ms`` is the median over ``--repeats`` steps after warm-up; ``compile_s`` is the time of
the warm-up steps (nothing is compiled by default, so it is just the first-step overhead).
``--scaling`` adds ``grad_step_ms`` against T (50, 100, 200, 400), batch (50 … 1000) and hidden
(100 … 400). ``--variants`` times every architecture × estimator × prior.

``measure``, ``scaling`` and ``threads`` are the parts ``bench.py`` runs with the trainer's
config (its architecture, estimator and prior).
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch
from tensordict import TensorDict

from dbmm_rl.model.dbmm import build_dbmm
from dbmm_rl.model.loss import DBMMLoss


def bridge_batch(batch: int, length: int, seed: int = 0) -> TensorDict:
    """Bridge trials under the ε = 0.2 do-nothing mixture, sampled from the true matrices.

    Examples:
        >>> bridge_batch(2, 3).batch_size
        torch.Size([2, 3])
    """
    from envs.bridge import BridgeModel

    model = BridgeModel()
    g = torch.Generator().manual_seed(seed)
    state = model.sample_initial_state((batch,), g)
    obs, act = [], []
    for _ in range(length):
        obs.append(model.sample_observation(state, generator=g))
        explore = torch.rand(batch, generator=g) < 0.2
        a = torch.where(explore, torch.randint(0, 4, (batch,), generator=g), torch.zeros(batch, dtype=torch.int64))
        act.append(a)
        state = model.sample_transition(state, a, g)
    return TensorDict({"observation": torch.stack(obs, 1), "action": torch.stack(act, 1),
                       "mask": torch.ones(batch, length, dtype=torch.bool)}, batch_size=[batch, length])


def time_grad_step(*, batch=50, length=100, hidden=100, architecture="bayes_kappa", estimator="enumerate",
                   prior="filtering", repeats=30, warmup=3) -> dict:
    """Median wall milliseconds of one ELBO gradient step (forward, backward, Adam) on bridge data.

    Examples:
        >>> out = time_grad_step(batch=2, length=3, hidden=4, repeats=1, warmup=0)
        >>> out["grad_step_ms"] > 0, out["T"]
        (True, 3)
    """
    torch.manual_seed(0)
    data = bridge_batch(batch, length)
    model = build_dbmm(belief="categorical", n_states=5, n_actions=4, observation="categorical",
                       n_observations=3, architecture=architecture, hidden=hidden)
    loss_fn = DBMMLoss(model, estimator=estimator, prior=prior)
    optim = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step():
        out = loss_fn(data)
        loss = out["loss_nll"] + out["loss_kl"]
        optim.zero_grad(set_to_none=True)
        loss.backward()
        optim.step()

    t0 = time.perf_counter()
    for _ in range(warmup):
        step()
    warm = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.thread_time()
        step()
        times.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.thread_time() - c) * 1e3)
    # cpu_ms (this thread's CPU time) is robust to other processes competing for the cores
    return {"grad_step_ms": statistics.median(times), "grad_step_min_ms": min(times),
            "cpu_ms": statistics.median(cpu), "compile_s": warm, "batch": batch, "T": length,
            "hidden": hidden, "architecture": architecture, "estimator": estimator, "prior": prior}



# ----------------------------------------------------------------------------- parts of bench.py
def measure(cfg, bench) -> dict:
    """``grad_step_ms`` with the trainer's architecture / estimator / prior (``cfg.model``, ``cfg.loss``)
    on the ``bench.grad_*`` problem; ``grad_step_ms_cpu`` scales it by the share of a core the
    process got (the idle-machine figure)."""
    from bench_common import cpu_share

    out, share = cpu_share(lambda: time_grad_step(
        batch=bench.grad_batch, length=bench.grad_length, hidden=bench.grad_hidden,
        architecture=cfg.model.architecture, estimator=cfg.loss.estimator, prior=cfg.loss.prior,
        repeats=max(bench.repeats, 5), warmup=max(bench.warmup, 1)))
    return {"grad_step_ms": out["grad_step_ms"], "grad_step_ms_cpu": out["grad_step_ms"] * min(share, 1.0),
            "warmup_s": out["compile_s"], "cpu_share": share,
            **{k: out[k] for k in ("batch", "T", "hidden", "architecture", "estimator", "prior")}}


def scaling(cfg, bench) -> dict:
    """``grad_step_ms`` along T, batch and hidden (the others at the ``bench.grad_*`` sizes)."""
    common = dict(architecture=cfg.model.architecture, estimator=cfg.loss.estimator, prior=cfg.loss.prior,
                  repeats=bench.scaling_repeats, warmup=1)
    base = dict(batch=bench.grad_batch, length=bench.grad_length, hidden=bench.grad_hidden)

    def point(**change) -> float:
        return round(time_grad_step(**{**base, **change}, **common)["grad_step_ms"], 3)

    return {"T": {t: point(length=t) for t in bench.scaling_T},
            "batch": {b: point(batch=b) for b in bench.scaling_batch},
            "hidden": {h: point(hidden=h) for h in bench.scaling_hidden}}


def threads(cfg, bench, counts: tuple[int, ...] = (1, 2)) -> dict:
    """``grad_step_ms`` with each torch intra-op thread count (the previous setting restored after)."""
    before = torch.get_num_threads()
    out = {}
    try:
        for n in counts:
            torch.set_num_threads(n)
            out[n] = measure(cfg, bench)["grad_step_ms"]
    finally:
        torch.set_num_threads(before)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--architecture", default="bayes_kappa")
    parser.add_argument("--estimator", default="enumerate")
    parser.add_argument("--prior", default="filtering")
    # One thread by default: every tensor in the time loop is tiny ([50, 100] at most), so a
    # second thread only adds an OpenMP barrier per op (milliseconds when the cores are shared).
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--scaling", action="store_true")
    parser.add_argument("--variants", action="store_true")
    from bench_common import add_allocator_arg, apply_allocator

    add_allocator_arg(parser)
    args = parser.parse_args()
    allocator = apply_allocator(args.allocator)
    if args.threads:
        torch.set_num_threads(args.threads)
    common = dict(architecture=args.architecture, estimator=args.estimator, prior=args.prior)
    result = time_grad_step(repeats=args.repeats, **common)
    result["machine"] = {"torch": torch.__version__, "threads": torch.get_num_threads(),
                         "cpu_count": torch.multiprocessing.cpu_count(), "python": platform.python_version(),
                         **allocator}
    if args.variants:
        result["variants"] = [
            {k: v for k, v in time_grad_step(architecture=a, estimator=e, prior=p, repeats=args.repeats).items()
             if k in ("grad_step_ms", "cpu_ms", "architecture", "estimator", "prior")}
            for a in ("mlp", "gated", "bayes", "bayes_kappa") for e in ("enumerate", "mc")
            for p in ("filtering", "open_loop")]
    if args.scaling:
        reps = max(5, args.repeats // 3)
        result["scaling"] = {
            "T": {t: time_grad_step(length=t, repeats=reps, **common)["grad_step_ms"] for t in (50, 100, 200, 400)},
            "batch": {b: time_grad_step(batch=b, repeats=reps, **common)["grad_step_ms"]
                      for b in (50, 100, 250, 500, 1000)},
            "hidden": {h: time_grad_step(hidden=h, repeats=reps, **common)["grad_step_ms"] for h in (100, 200, 400)},
        }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
