# @package _global_
defaults:
  # T_ω and Q_ψ in moment form (conf/model/moment.yaml; CLI `model=...` still wins, e.g. model=mlp).
  - override /model: moment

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
    belief: gaussian   # gaussian | mixture (n_components Gaussians; with model=mlp)
    n_components: null # mixture only (null: 2)
    observation: gaussian
    autoregressive_obs: false
    # κ's location (dbmm_rl/model/observation.py): free | identity | identity_residual. The sensor
    # measures the state with noise (paper 4.2), so μ_κ(s) = s: it pins the latent to the state's
    # scale, which the ELBO alone does not (measurements: docs/EXPERIMENTS.md, "Continuous
    # benchmark: moment-matched Gaussian networks").
    obs_mean: identity

# The authors' continuous regime: newest loop's trials only, at batch 50; 15 epochs per update
# (150 steps per loop, 3000 in all) instead of their 10: with 10 the belief of some seeds was still
# improving at the last loop (seed 22: PIT-KS 0.032, KL 0.045; with 15: 0.025, 0.023; README,
# "Continuous").
loop:
  buffer: latest
  epochs: 15
  batch_size: ${min:50,${loop.trials}}   # 50, or every trial of a smaller run
  # Two DBMM restarts scored by the ELBO on each loop's fresh (held-out) trials; the better one
  # survives loop 3. Some initialisations end in a wrong optimum in which the belief follows the
  # observations (mse_dbmm ≈ mse_obs); its held-out ELBO is ≈ 0.015 per step below the right
  # one's from loop 3 on. Each member has its own weight average (optim.ema_decay). Runs in
  # docs/EXPERIMENTS.md, "Continuous benchmark: lr schedule and weight averaging",
  # subsection "A population of two restarts".
  population:
    size: 2
    select_at: [3]
    keep: [1]
optim:
  # 1e-3 held for all 3000 steps (the paper: 1e-4 decaying 0.999 per step), collecting and
  # evaluating with the average of the weights over the last ≈ 100 steps (dbmm_rl/training/averaging.py):
  # the noise scales need the steps, the average removes the last steps' parameter noise. Runs
  # in docs/EXPERIMENTS.md, "Continuous benchmark: lr schedule and weight averaging".
  lr: 1.0e-3
  lr_decay: 1.0
  ema_decay: 0.99
# Gaussian beliefs: the reparameterised Monte Carlo ELBO (nothing to enumerate).
loss:
  estimator: mc
