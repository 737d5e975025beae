# `dbmm-fit --help` (selected in conf/fit.yaml's defaults).
app_name: dbmm-fit
header: ""
footer: ""
template: |-
  dbmm-fit: fit a Deep Belief Markov Model to logged records (no simulator): one row per
  (trial, t) with an action and an observation (format: docs/records.md).

  Usage: dbmm-fit data=PATH [KEY=VALUE ...]

  == Main keys ==
    data=PATH               CSV or Parquet records file (required)
    model.n_states=5        number of hidden states: an int, a list [2,3,4], or auto (model.auto_states)
    actions=auto            auto | discrete | continuous (observations=... likewise)
    n_actions=null          discrete spaces: the number of levels (null: inferred, logged)
    n_observations=null
    validation=0.2          fraction of trials held out (split by trial, seeded by seed=0)
    restarts=4              random initialisations per number of states
    screen_epochs=8         every restart trains this long; the best one continues
    model.architecture=bayes_kappa   mlp | gated | bayes | bayes_kappa
    model.initial=learned   initial distribution: learned | stationary (of action 0's matrix) | fixed
                            (with model.initial_probs=[...])
    optim.lr=0.01           Adam learning rate; optim.batch_size=50 trials per step
    optim.max_epochs=300    optim.patience=15: early stopping on the validation ELBO
    reward_model=auto       the records' 'reward' column: joint (EM on inspections and rewards together;
                            hidden Markov models) | least_squares (on the smoothed belief) | auto (joint
                            where it applies); the belief reads the inspections only either way
    ensemble=0              N > 0: also N members beside the fit (model uncertainty), in members/<i>/
    ensemble_kind=auto      bootstrap: N fits on resamples of the trials; posterior: N draws of the
                            fitted hidden Markov model from an approximate posterior (no
                            refit); auto: posterior for hidden Markov models, else bootstrap
    ensemble_prior=1.0      posterior: Dirichlet pseudo count per entry of every probability row
    progress=false          no progress bars; figures=false: no PNG figures
    hydra.run.dir=DIR       run directory (default outputs/fit/<date>_<time>/)

  == Outputs (in the run directory) ==
    model.pt                the fitted model (dbmm-filter run=DIR, dbmm_rl.load_model)
    learned_model.json      the model: initial belief, transition matrices per action, per-state
                            observation parameters, the reward model R[a][k], in the state order of
                            every output
    metrics.csv             one row per epoch of every restart: training and validation ELBO per step
    summary.json            chosen number of states, validation ELBO, what was inferred, the config
    figures/*.png           ELBO curves, ELBO per number of states, the learned model
    fit.log, .hydra/        the log and the composed config of the run

  Example: dbmm-fit data=records.csv model.n_states=auto hydra.run.dir=runs/fit1

  All keys with their values: `dbmm-fit data=PATH --cfg job`. Documentation: docs/records.md.
