# dbmm-train: the paper's Algorithm 1 (online DBMM training and evaluation loop).
# Default: the bridge benchmark. Groups mirror the code: env (envs/), model (dbmm_rl/model/dbmm.py),
# loss (dbmm_rl/model/loss.py), optim, loop (dbmm_rl/training/train.py), logger, collector (dbmm_rl/training/data.py).
defaults:
  # The schema (dbmm_rl/training/config.py TrainConfig): unknown keys and wrongly typed values are refused.
  - train_schema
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
  help:
    app_name: dbmm-train
    template: |-
      dbmm-train: train a Deep Belief Markov Model online on a benchmark POMDP and evaluate it
      against the known-model filters after every loop (the paper's Algorithm 1).

      Usage: dbmm-train [GROUP=OPTION ...] [KEY=VALUE ...]

      == Config groups (choose one option each, e.g. env=railway) ==
      $APP_CONFIG_GROUPS
      == Main overrides ==
        seed=0                  base seed; every loop's random streams derive from (seed, loop)
        loop.evaluations=20     evaluation loops (collect, evaluate, update)
        loop.trials=500         trials collected per loop
        loop.updates=100        gradient steps per loop (loop.epochs=N: N epochs instead)
        loop.batch_size=250     sequences per minibatch (default: 250 or loop.trials if fewer)
        optim.lr=0.01           Adam learning rate
        model.hidden=100        hidden units of every network
        env.horizon=20          shorter trials than the benchmark's own (quick runs)
        device=cpu              torch device (cuda needs a CUDA build of torch)
        threads=1               torch intra-op threads
        resume=true             continue the run in hydra.run.dir from its checkpoint
        loop.progress=false     no progress bars; loop.figures=false: no PNG figures
        hydra.run.dir=DIR       run directory (default outputs/<env>/<date>_<time>/)

      == Outputs (in the run directory) ==
        metrics.csv             one row per loop: ELBO, belief quality against the truth and the
                                reference filters, learned-simulator distance, timings
        summary.json            last row, the last five loops' quality (ELBO gap, CE ratio, …),
                                wall and CPU time, the full config
        checkpoint.pt           model, optimiser, replay buffer, RNG states (exact resume)
        figures/*.png           learning curves and the last loop's diagnostics
        logs/                   the csv or tensorboard logger's files
        .hydra/                 the composed config and the overrides of the run

      Print the composed config with `dbmm-train [overrides] --cfg job`; Hydra's own flags
      with `dbmm-train --hydra-help`. Documentation: README.md and docs/ of the project.
