# Bayes-structured DBMM: per-action stochastic matrix with zero-initialised logit residual for
# T_ω, Q_ψ = softmax(log prior + g_ψ(prior, o)) with g_ψ zero-initialised (issue 3 item 5).
name: dbmm
structure: bayes
hidden: 100
depth: 1
gated: true
n_latent: null
