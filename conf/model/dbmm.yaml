# DBMM architecture (dbmm_rl/model/dbmm.py build_dbmm). Paper: one hidden layer of 100 ReLU units;
# gated transition network (learned gate mixing a linear map and an MLP), MLP inference net.
name: dbmm
architecture: gated   # mlp | gated (the authors') | bayes | bayes_kappa (Bayes-structured T_ω, Q_ψ) | moment (Gaussian)
hidden: 100
depth: 1
matrix_init: sticky   # initial stochastic matrices of the Bayes-structured T_ω
min_scale: 1.0e-3     # floor of Gaussian scales
learn_initial_prior: true
n_latent: null        # latent states K (categorical) / dim D (Gaussian); null: env's state count / 1
init_scale: null      # initial std of T_ω's state-transition noise (moment transition); null: random init
