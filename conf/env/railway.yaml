# @package _global_
defaults:
  # The paper's gated networks: measured (default optim/loop, seed 0) after 8 loops ELBO 1.127 vs
  # true 1.245, proper CE 2.04 vs exact 0.29; the Bayes-structured nets collapsed onto ~2 states
  # (CE 14.3 at loop 13, ELBO 1.109). MEASURED-DEFAULTS (DBMM engineer): revise.
  - override /model: dbmm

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
