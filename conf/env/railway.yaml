# @package _global_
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
