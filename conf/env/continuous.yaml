# @package _global_
defaults:
  # Gaussian beliefs: plain MLPs (CLI `model=...` still wins).
  - override /model: mlp

# Benchmark 2 (paper 4.2, REFERENCE.md, the code's equations): S = A = O = R, a ∈ [0, 1], T=100.
env:
  name: continuous
  horizon: null      # null: the benchmark's own (bridge 100, continuous 100, railway 50)
  policy:
    name: uniform
  # Gold standard per loop: bootstrap particle filter with 10^4 particles per trial
  # (REFERENCE.md: ample for the MSE over 500 trials); the paper's EnKF with 1000 members.
  reference_filters:
    enkf:
      members: 1000
    pf:
      particles: 10000
  dbmm:
    belief: gaussian
    observation: gaussian
    autoregressive_obs: false

# The authors' continuous regime: newest loop's trials only, 10 epochs per update at batch 50
# (100 steps per loop), lr decay 0.999 per step.
loop:
  buffer: newest
  epochs: 10
  batch_size: 50
optim:
  # MEASURED-DEFAULTS (DBMM engineer): 1e-3 untested beyond a 2-loop smoke run; the paper: 1e-4.
  lr: 1.0e-3
  lr_decay: 0.999
# Gaussian beliefs: the reparameterised Monte Carlo ELBO (nothing to enumerate).
loss:
  estimator: mc
