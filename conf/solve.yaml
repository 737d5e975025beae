# dbmm-solve: PBVI lower bound + policy and an upper bound (fast informed bound, Freudenthal grid,
# sawtooth with heuristic-search trials) of a known discrete POMDP (docs/decisions.md, "The solver").
defaults:
  - solve_schema
  # the benchmark (conf/env/): bridge or bridge_noisy; railway's continuous autoregressive observations are
  # not supported by the solver (docs/decisions.md)
  - model: bayes     # unused here; present because an env file may override it (railway)
  - env: bridge
  - _self_

# run=FIT_DIR: solve the model dbmm-fit learned (the env is then not used); its rewards come from
# costs=FILE or, without it, from the fit's reward model (docs/decisions.md, "dbmm-solve run=")
run: null
costs: null
gamma: 0.95
horizon: null      # recorded in solution.json; null: the benchmark's own (none for a learned model)
seed: 0
# exact values of the best rule on the last / last two inspections, the best periodic policy and
# the fully observed MDP, with their loss against the lower bound (solution.json "heuristics")
heuristics: true
pbvi:
  max_beliefs: 300     # reachable beliefs kept (L1-separated by min_distance)
  min_distance: 1.0e-3
  expansions: 30
  backups: 400
  tol: 1.0e-6
  upper_sweeps: 200
  grid_points: 150000  # the finest Freudenthal grid with at most this many beliefs (5 states: resolution 41)
  trials: 2000         # heuristic-search trials while the gap is above target_gap ...
  target_gap: 2.5e-3   # ... relative gap (upper - lower) / |lower| at the start
  max_depth: 150
  max_seconds: 100.0   # wall-clock limit of the trials

hydra:
  run:
    dir: outputs/solve/${env.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
