# Bayes-structured DBMM: T_ω a learned stochastic matrix per action with a
# zero-initialised logit residual; Q_ψ = softmax(log prior + g_ψ(prior, o)), g_ψ zero-initialised.
defaults:
  - dbmm
  - _self_
architecture: bayes
