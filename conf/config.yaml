# dbmm-train: the paper's Algorithm 1 (online DBMM training and evaluation loop).
# Default: the bridge benchmark. Groups mirror the code: env (envs/), model (dbmm_rl/dbmm.py),
# loss (dbmm_rl/loss.py), optim, loop (dbmm_rl/train.py), logger, collector (dbmm_rl/data.py).
defaults:
  # Bayes-structured networks (not the paper's gated MLPs), measured on the bridge default run
  # (20 loops, Adam 1e-2, batch 250, 100 steps per loop; seeds 0-2): final ELBO within 0.1-0.5 %
  # of the true model's log-likelihood, paper-CE within 0.5-1.6 % of the exact belief's, proper
  # CE 2.0-3.7x exact; 67 ms CPU per step against the gated net's 131 ms. `model=dbmm`: the paper's.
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
checkpoint:
  # true: checkpoint.pt holds the replay buffer, so resume=true reproduces the run exactly
  # (it grows with the buffer). false: model, optimiser and metrics only; such a run cannot resume.
  buffer: true

hydra:
  run:
    dir: outputs/${env.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${env.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
