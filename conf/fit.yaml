# dbmm-fit: fit a DBMM from logged records (dbmm_rl/records/fit.py; record format: docs/records.md).
#   dbmm-fit data=records.csv model.n_states=5 hydra.run.dir=runs/fit1
defaults:
  - fit_schema
  - override hydra/help: fit
  - _self_

data: ???              # CSV or Parquet records file
actions: auto          # auto | discrete | continuous (auto: integers everywhere -> discrete)
observations: auto
n_actions: null        # null: inferred (largest action + 1), logged
n_observations: null
validation: 0.2        # fraction of trials held out (split by trial, seeded)
seed: 0
restarts: 4            # random initialisations per K
screen_epochs: 8       # every restart trains this long; the best one continues (0: each to the end)
mc_samples: 16         # Monte-Carlo draws of the Gaussian-belief ELBO
threads: 1             # torch intra-op threads (tiny ops: one thread is fastest)
progress: true
figures: true

model:
  n_states: 5          # an int, a list [2,3,4], or auto (= auto_states)
  auto_states: [2, 3, 4, 5, 6]
  architecture: bayes_kappa   # mlp | gated | bayes | bayes_kappa (dbmm_rl.build_dbmm)
  # Residual networks of the structured nets: null = off for categorical, non-autoregressive
  # models (a pure hidden Markov model; docs/records.md, "Measured"), on otherwise.
  residual: null
  hidden: 100
  depth: 1
  belief: null         # null: categorical for discrete observations, gaussian otherwise
  observation: null    # null: categorical / gaussian; or truncated_normal, truncated_student_t
  obs_upper_bound: null
  autoregressive_obs: false
  extra: {}            # more build_dbmm arguments, e.g. {obs_mean: identity}

optim:
  lr: 1.0e-2
  batch_size: 50       # trials per gradient step (global, over all torchrun processes)
  max_epochs: 300
  patience: 15         # early stopping: epochs without a better validation ELBO
  min_delta: 1.0e-5
  clip_value: 10.0     # element-wise gradient clipping; null = off

hydra:
  run:
    dir: outputs/fit/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
