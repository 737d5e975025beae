# @package _global_
# Benchmark 1 (paper 4.1, docs/benchmarks.md): bridge maintenance, |S|=5, |A|=4, |O|=3, T=100.
env:
  name: bridge
  horizon: null      # null: the benchmark's own (bridge 100, continuous 100, railway 50)
  # The authors' behaviour policy: ε=0.2 uniform random, otherwise do nothing (action 0).
  # docs/benchmarks.md: the paper's bridge numbers come from this mixture, not from uniform random.
  policy:
    name: epsilon_do_nothing
    epsilon: 0.2
    do_nothing: 0
  # Known-model yardstick written into every rollout: bayes_belief (also env's exact_belief).
  reference_filters:
    exact: {}
  # Env-specific build_dbmm kwargs (belief family and observation likelihood of this benchmark).
  dbmm:
    belief: categorical
    observation: categorical
    autoregressive_obs: false

# The authors' discrete regime: train on all data collected so far.
loop:
  buffer: all
