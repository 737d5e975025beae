# Gaussian beliefs in moment form (dbmm_rl/model/transition.py, dbmm_rl/model/inference.py): T_ω learns the
# Gaussian state transition s' | s, a (an MLP of the state and the action) and pushes the belief
# through it by Gauss-Hermite quadrature; Q_ψ is the Bayes update with the learned κ, projected on
# the Gaussian family (needs env.dbmm.obs_mean=identity). The same recursion run with the true
# model filters as well as the particle filter (docs/EXPERIMENTS.md, "Continuous benchmark:
# moment-matched Gaussian networks"). The continuous default.
defaults:
  - dbmm
  - _self_
architecture: moment
