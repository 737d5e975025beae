# dbmm-train: the paper's Algorithm 1 (online DBMM training and evaluation loop).
# Default: the bridge benchmark. Groups mirror the code: env (envs/), model (dbmm_rl/dbmm.py),
# loss (dbmm_rl/loss.py), optim, loop (dbmm_rl/train.py), logger, collector (dbmm_rl/data.py).
defaults:
  # Bayes-structured networks (not the paper's gated MLPs): measured on the bridge default run
  # (20 loops, bayes, Adam 1e-2, batch 250, 100 steps per loop) ELBO -0.4192 vs true -0.4184 and
  # paper-CE 1.0764 vs exact 1.0710 at loop 19, at 67 ms CPU per step against the gated net's
  # 131 ms (REFERENCE.md pilots agree: 1.071 vs 1.103 paper-CE). `model=dbmm` is the paper's.
  - model: bayes
  - loss: elbo
  - optim: adam
  - loop: default
  - logger: csv
  - collector: single
  # Last among the groups: an env file is `@package _global_` and may retune the groups above
  # for its benchmark (e.g. continuous: newest-loop buffer, lr decay). CLI overrides win.
  - env: bridge
  - _self_

seed: 0          # base seed; every loop's env, policy and update seeds derive from (seed, loop)
resume: false    # continue from <run dir>/checkpoint.pt if it exists
device: cpu
# torch intra-op threads. 1: measured on this 2-core machine, a DBMM step's tiny ops
# (log_softmax of [500, 5], 100-unit matmuls) run 5× (idle) to 50× (loaded) faster on one
# thread than on two; null leaves torch's default.
threads: 1

hydra:
  run:
    dir: outputs/${env.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${env.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
