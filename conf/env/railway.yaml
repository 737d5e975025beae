# @package _global_
defaults:
  # Bayes-structured networks with log κ inside Q_ψ (conf/model/bayes_kappa.yaml): measured
  # proper CE 1.04x exact on held-out railway trials, where the gated nets reached 3.6x and the
  # plain Bayes-structured nets collapsed onto ~2 states (CE 14).
  - override /model: bayes_kappa

# Benchmark 3 (paper 4.3): railway track maintenance, |S|=4, |A|=3, O = R⁻, T=50.
# Observations follow a truncated Student-t autoregressive process (needs o_{t-1}).
env:
  name: railway
  horizon: null      # null: the benchmark's own (bridge 100, continuous 100, railway 50)
  policy:
    name: uniform
  reference_filters:
    exact: {}
  dbmm:
    belief: categorical
    # The true family; the paper used a truncated normal only because Pyro lacked this one.
    observation: truncated_student_t
    obs_upper_bound: 0.0
    autoregressive_obs: true

loop:
  buffer: all
  batch_size: ${min:50,${loop.trials}}   # 50, or every trial of a smaller run
  updates: 200
  # Twelve DBMM restarts selected by the ELBO on each loop's fresh (held-out) trials: the best
  # three survive loop 2, the best one loop 4. Most initialisations miss a state for the whole
  # run (all six of a smaller population on one seed); the held-out ELBO separates the basins
  # clearly from loop 4 on (docs/EXPERIMENTS.md, "Railway: a population of restarts selected
  # by held-out ELBO").
  population:
    size: 12
    select_at: [2, 4]
    keep: [3, 1]
# Measured (seed 0, 10 loops, dbmm-train env=railway loop.evaluations=10 …): with Adam 3e-3,
# batch 50, 200 steps per loop and no KL annealing, loop 8 reached proper CE 0.299 vs exact
# 0.290 (1.03x) and per-class accuracy [0.933, 0.883, 0.727, 0.890] vs exact ≈ [0.94, 0.87,
# 0.75, 0.89]; the bridge optimiser (1e-2, batch 250, 100 steps, annealing) stayed at 3.7x
# after 5 loops, and 100 steps per loop at 3e-3 reached 1.31x after 8 loops.
optim:
  lr: 3.0e-3
  # Late loops: Adam moves κ's location (a sharp direction of the Student-t likelihood) by about
  # the lr per step, so the raw weights jitter across the optimum from loop to loop (ELBO gap
  # 0.2–1.6 %). The lr decays to ≈ 0.3× by the last loop, and the weights that collect, are
  # evaluated and saved are their average over ≈ 100 steps (docs/EXPERIMENTS.md, "Railway:
  # late-loop stability").
  lr_decay: 0.9997
  ema_decay: 0.99
loss:
  kl_anneal_steps: 0
