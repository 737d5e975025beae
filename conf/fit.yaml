# dbmm-fit: fit a DBMM from logged records (dbmm_rl/records/fit.py; record format and the fit's
# search, validation and choice of K: docs/records.md).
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
validation: 0.2        # trials scheme: fraction of trials held out (split by trial, seeded)
validation_scheme: auto   # trials | blocks | auto (trials when >= min_validation_trials are held out)
block: 0.2             # blocks scheme: the last fraction of every trial is held out and scored
min_validation_trials: 10
select_k: one_se       # one_se: the smallest K within one standard error of the best; best
refit: true            # refit the chosen model on every record (validation included) before export
seed: 0
restarts: 4            # Adam restarts per K (models the basin search does not fit)
screen_steps: 64       # every Adam restart trains this many steps; the best one continues (0: each to the end)
mc_samples: 16         # Monte-Carlo draws of the Gaussian-belief ELBO
threads: 1             # torch intra-op threads (tiny ops: one thread is fastest)
progress: true
figures: true
# Model uncertainty: ensemble=N also writes N members into <run dir>/members/<i>/ (dbmm-solve
# evaluates a policy under every member and solves one robust across them). bootstrap: N fits on
# resamples of the trials; posterior: N draws of the fitted hidden Markov model's probability rows
# from Dirichlet(expected counts + ensemble_prior) and their posterior-mean model (no refit; hidden
# Markov models only); auto: posterior where it applies, else bootstrap.
ensemble: 0
ensemble_kind: auto
ensemble_prior: 1.0    # posterior: pseudo count per entry of every row (1: the uniform prior)
# Reward model of the records' 'reward' column: joint (EM on inspections and rewards together: the
# rewards help tell the states apart; hidden Markov models only), least_squares (of the logged reward
# on the smoothed belief; the rewards do not touch the fit), or auto (joint where it applies, else
# least squares). Either way the belief reads the inspections only.
reward_model: auto
reward_em:             # reward_model=joint
  random: 12           # random starts (beside the inspection fit)
  structured: 12       # starts around an ordered deterioration model
  screen_iterations: 40   # EM iterations of every start
  keep: 4              # the most likely starts continue
  iterations: 400      # EM iterations in all (stops earlier at a gain below tol per trial)
  tol: 1.0e-6
  sd_floor: 1.0e-3     # smallest reward sd, as a fraction of the sd of the rewards logged with the action
  pseudo_count: 1.0e-3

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
  # Initial distribution b̃_0: learned | stationary (of the action-0 transition matrix) | fixed
  # (initial_probs, e.g. [0.9, 0.1]): docs/records.md, "Initial distribution".
  initial: learned
  initial_probs: null
  extra: {}            # more build_dbmm arguments, e.g. {obs_mean: identity}

optim:                 # Adam (models the basin search does not fit; refits of those)
  lr: 1.0e-2
  batch_size: 50       # trials per gradient step (global, over all torchrun processes)
  max_steps: 2400      # optimiser steps per restart
  patience_steps: 120  # early stopping: optimiser steps without a better validation score
  min_delta: 1.0e-5
  clip_value: 10.0     # element-wise gradient clipping; null = off

search:                # basin search of hidden Markov models (dbmm_rl.training.global_init.basin_search)
  enabled: auto        # auto: categorical beliefs, bayes/bayes_kappa, no residual, categorical observations
  random: 8            # starts with every row ~ Dirichlet(concentration)
  structured: 4        # starts around an ordered deterioration model
  concentration: 1.0
  em_iterations: 60    # Baum-Welch iterations of every start
  keep: 3              # the most likely starts polished by L-BFGS
  lbfgs_passes: 150    # forward-backward passes per L-BFGS polish (and of the refit)
  split_merge_rounds: 2   # rounds of split-merge moves from the most likely fit (K >= 3)
  split_merge_top: 3   # candidates per round polished by L-BFGS
  split_merge_screen: 10  # EM iterations screening every split-merge candidate
  polish_steps: 0      # Adam steps after the search (kept only if validation improves)

hydra:
  run:
    dir: outputs/fit/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
