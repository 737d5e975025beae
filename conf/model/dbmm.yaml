# DBMM architecture (dbmm_rl/dbmm.py build_dbmm). Paper: one hidden layer of 100 ReLU units,
# gated transition for categorical beliefs.
# MEASURED-DEFAULTS (DBMM engineer): structure/hidden/init to be set from the bridge measurements.
name: dbmm
structure: mlp        # mlp (the paper's plain networks) | bayes (Bayes-structured, issue 3 item 5)
hidden: 100
depth: 1
gated: true
n_latent: null        # null: the env's true state count (discrete) / 1 (continuous)
