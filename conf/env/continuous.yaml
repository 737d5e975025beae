# @package _global_
defaults:
  # Gaussian beliefs: plain MLPs (CLI `model=...` still wins).
  - override /model: mlp

# Benchmark 2 (paper 4.2, docs/benchmarks.md: the code's equations): S = A = O = R, a ∈ [0, 1], T=100.
env:
  name: continuous
  horizon: null      # null: the benchmark's own (bridge 100, continuous 100, railway 50)
  policy:
    name: uniform
  # Gold standard per loop: bootstrap particle filter with 10^4 particles per trial
  # (docs/benchmarks.md); the paper's EnKF with 1000 members. Both run on an evaluation subset,
  # the first 100 of the loop's trials (their cost is 3/4 of a run on all 500; the DBMM still
  # filters and trains on all trials); the columns that compare with them use that subset.
  reference_filters:
    enkf:
      members: 1000
      trials: 100
    pf:
      particles: 10000
      trials: 100
  dbmm:
    belief: gaussian   # gaussian | mixture (mixture of n_components Gaussians; needs an mlp inference net)
    n_components: null # mixture only (null: 2)
    observation: gaussian
    autoregressive_obs: false
    # κ's location (dbmm_rl/observation.py): free | identity | identity_residual. The sensor
    # measures the state with noise (paper 4.2), so μ_κ(s) = s: it pins the latent to the state's
    # scale, which the ELBO alone does not (any invertible reparametrisation is as good).
    # Measured (mlp inference), seed 0, 6 loops of 200 trials (PF 2000 / EnKF 200), last-loop
    # mse_dbmm (mse_pf 0.0019, mse_obs 0.014): free 3.18 (1.06, 2.0, 2.7, ...: grows),
    # identity_residual 1.67 (the residual drifts the same way after loop 2), identity 0.0060.
    obs_mean: identity
    # Q_ψ (dbmm_rl/inference.py): "kalman" = the Gaussian Bayes update with a learned gain,
    # loc = m̃ + k (o − m̃), scale = s̃ √(1 − k). Measured with obs_mean=identity, 500 trials per
    # loop, seed 0, mse_dbmm at loops 4 / 7: mlp 0.0051 / 0.0039 (posterior sd 0.066 ≈ constant
    # against the PF's 0.041), kalman 0.0037 / 0.0023 (mse_pf 0.0019-0.0020).
    # Default run (seed 0, 20 loops, PF 10^4 / EnKF 1000, 16 min): last loop mse_dbmm 0.00220,
    # mse_pf 0.00192 (1.15x), mse_enkf 0.00193, mse_obs 0.0140; loops 10-18 at 1.14-1.16x. About
    # 40 % of the gap is t = 0: b̃_0 learns at Adam's lr-limited pace (N(0.16, 0.93) after 20 loops
    # against the reset N(1, 1e-5)), but Adam lr x30 for b̃_0 alone (learns N(0.99, 0.07)) ended
    # no better (1.16x at loop 19). Seed 1 (PF 2000 / EnKF 200): 1.12x at loop 19 (0.00215 / 0.00193).
    inference_architecture: kalman

# The authors' continuous regime: newest loop's trials only, 10 epochs per update at batch 50
# (100 steps per loop), lr decay 0.999 per step.
loop:
  buffer: latest
  epochs: 10
  batch_size: 50
optim:
  # 1e-3 with decay 0.999 per step (the paper: 1e-4); runs in docs/EXPERIMENTS.md.
  lr: 1.0e-3
  lr_decay: 0.999
# Gaussian beliefs: the reparameterised Monte Carlo ELBO (nothing to enumerate).
loss:
  estimator: mc
