# dbmm-solve: PBVI lower bound + policy and FIB/sawtooth upper bound of a known discrete POMDP.
defaults:
  - solve_schema
  # the benchmark (conf/env/): bridge; railway's continuous autoregressive observations are
  # not supported by the solver (docs/decisions.md)
  - model: bayes     # unused here; present because an env file may override it (railway)
  - env: bridge
  - override hydra/help: solve
  - _self_

gamma: 0.95
seed: 0
pbvi:
  max_beliefs: 300     # reachable beliefs kept (L1-separated by min_distance)
  min_distance: 1.0e-3
  expansions: 30
  backups: 400
  tol: 1.0e-6
  upper_sweeps: 200

hydra:
  run:
    dir: outputs/solve/${env.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
