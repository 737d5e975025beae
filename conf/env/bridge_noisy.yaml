# @package _global_
# The noisy bridge (docs/decisions.md, "The noisy bridge"): the bridge's transitions, start state,
# inspection cost and horizon; inspections O' = 0.6 O + 0.4/3; replacement 1 000 dearer.
# Training settings as for the bridge (conf/env/bridge.yaml).
env:
  name: bridge_noisy
  horizon: null      # null: the benchmark's own (bridge 100, continuous 100, railway 50)
  # The authors' behaviour policy: ε=0.2 uniform random, otherwise do nothing (action 0).
  # docs/benchmarks.md: the paper's bridge numbers come from this mixture, not from uniform random.
  policy:
    name: epsilon_do_nothing
    epsilon: 0.2
    do_nothing: 0
  # Known-model yardstick written into every rollout: bayes_belief (also env's exact_belief).
  reference_filters:
    exact: {}
  # Env-specific build_dbmm kwargs (belief family and observation likelihood of this benchmark).
  dbmm:
    belief: categorical
    observation: categorical
    autoregressive_obs: false

# The authors' discrete regime: train on all data collected so far.
loop:
  buffer: all
  # Global search of the likelihood basin (conf/loop/default.yaml): random starts of the DBMM
  # end in wrong basins of the likelihood only 0.1-0.5 % less likely (proper CE 2-4x exact);
  # batched Baum-Welch restarts on the buffer find the right one. Why: docs/EXPERIMENTS.md,
  # "Global search of the likelihood basin".
  init_search:
    loops: [0, 1, 2, 3, 5, 8, 12, 16]
    # Split-merge moves of the DBMM's IO-HMM diversify the starts: the ordered starts can all fall
    # into one wrong basin (a merged pair of true states, another duplicated). Why: docs/EXPERIMENTS.md,
    # "Split-merge moves in the basin search".
    split_merge_loops: [2, 5, 8, 12]
    split_merge_draws: 2
    split_merge_trials: 500
    # Adam at lr 1e-2 jitters 0.02-0.06 % below the top of the likelihood; EM from the DBMM's own
    # IO-HMM after every update removes that (same section).
    polish_from: 0
    polish_iterations: 10
    # From loop 8 on (4500+ buffer trials) L-BFGS in EM's metric instead: the top lies along a long
    # flat ridge (the boundary of the weakly separated states 1 and 2) that EM crawls along; on
    # the small buffers of the first loops the faster climb can carry the fit into a wrong basin.
    # Why: docs/EXPERIMENTS.md, "The polish by L-BFGS".
    polish_lbfgs_from: 8
    polish_lbfgs_passes: 20
# The search hands the gradient steps a maximum-likelihood start: KL annealing (a down-weighted
# KL in the first update) would pull it away from the ELBO's optimum.
loss:
  kl_anneal_steps: 0
