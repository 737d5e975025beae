# Bayes-structured DBMM with the learned observation model inside the inference network:
# Q_ψ = softmax(log prior + log κ(o | s) + g_ψ(prior, o)), g_ψ zero-initialised, so at
# initialisation Q_ψ is the exact Bayes update of the learned model (dbmm_rl/model/inference.py).
# Measured (experiments/compare_priors.py --env railway, 200 s): ELBO 1.2526 vs exact 1.2636,
# proper CE 1.04x exact; `bayes` collapses onto ~2 states there (CE 15.3), gated CE 1.06/0.29.
defaults:
  - dbmm
  - _self_
architecture: bayes_kappa
