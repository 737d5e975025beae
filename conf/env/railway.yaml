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
